"""Mean pooling, k-means and VLAD on toy data with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from aircode_server.evaluation.baselines import VladCodebook, kmeans, mean_pool, vlad, vlad_sets


def _clusters(rng, centers, n_per, sigma=0.05):
    return np.concatenate([c + sigma * rng.standard_normal((n_per, centers.shape[1])) for c in centers]).astype(np.float32)


def test_kmeans_recovers_separated_clusters():
    rng = np.random.default_rng(1)
    true = np.eye(4, 8, dtype=np.float32) * 5
    found = kmeans(_clusters(rng, true, 50), num_words=4, seed=0)
    # Every true centre has a found centre within a small distance.
    dist = np.linalg.norm(true[:, None] - found[None], axis=-1)
    assert dist.min(axis=1).max() < 0.1


def test_kmeans_is_seeded():
    x = np.random.default_rng(0).standard_normal((300, 6)).astype(np.float32)
    np.testing.assert_array_equal(kmeans(x, num_words=5, seed=3), kmeans(x, num_words=5, seed=3))


def test_kmeans_needs_enough_data():
    with pytest.raises(ValueError, match="at least num_words"):
        kmeans(np.zeros((3, 2), np.float32), num_words=4)


def test_vlad_same_set_cosine_one_and_different_sets_differ(tmp_path):
    rng = np.random.default_rng(2)
    words = np.eye(4, 16, dtype=np.float32)
    codebook = VladCodebook(words)
    set_a = _clusters(rng, words[:2], 20)  # uses words 0 and 1
    set_b = _clusters(rng, words[2:], 20)  # uses words 2 and 3
    va, vb = vlad(set_a, words), vlad(set_b, words)
    assert va.shape == (64,)
    assert np.linalg.norm(va) == pytest.approx(1.0, abs=1e-5)
    assert float(va @ vlad(set_a.copy()[::-1], words)) == pytest.approx(1.0, abs=1e-5)  # order-invariant
    assert float(va @ vb) == pytest.approx(0.0, abs=1e-6)  # disjoint words -> orthogonal
    out = vlad_sets([set_a, set_b], codebook)
    assert out.shape == (2, 64)
    codebook.save(tmp_path / "cb.npz")
    np.testing.assert_array_equal(VladCodebook.load(tmp_path / "cb.npz").centers, words)


def test_vlad_power_norm_damps_bursts():
    words = np.eye(2, 4, dtype=np.float32)
    # Many copies of one residual plus one other: without power norm the burst dominates.
    burst = np.array([[1.0, 0.2, 0, 0]] * 50 + [[0.0, 1.0, 0.3, 0]], np.float32)
    v = vlad(burst, words).reshape(2, 4)
    assert np.abs(v[1]).max() > 0.3


def test_vlad_shape_error_names_shapes():
    with pytest.raises(ValueError, match=r"\(3, 5\).*\(n, 4\)"):
        vlad(np.zeros((3, 5), np.float32), np.eye(2, 4, dtype=np.float32))


def test_mean_pool_unit_norm_and_empty_rejected():
    d = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    np.testing.assert_allclose(mean_pool(d), [2 ** -0.5, 2 ** -0.5], atol=1e-6)
    with pytest.raises(ValueError, match="empty"):
        mean_pool(np.zeros((0, 2), np.float32))


class _Features:
    """Key-point descriptors by image path (a stand-in for FeatureCache at the edge of this unit test)."""

    _tag = "hand-made"

    def __init__(self):
        self.seen: list[str] = []

    def __call__(self, path):
        self.seen.append(path.name)
        rng = np.random.default_rng(sum(path.name.encode()))
        return {"descriptors": rng.standard_normal((90, 8)).astype(np.float32)}


def test_eval_vlad_codebook_is_the_evals_default_codebook(tmp_path):
    """The benches' VLAD row learns what `aircode-db eval` learns with no VLAD options: its images, words, seed."""
    from aircode_server.evaluation.run import build_parser, default_vlad_train, eval_vlad_codebook, train_vlad

    folder = default_vlad_train(tmp_path)
    folder.mkdir(parents=True)
    for i in range(3):
        (folder / f"{i:03d}.jpg").write_bytes(b"")
    (folder / "notes.txt").write_text("not an image")
    defaults = build_parser()
    features = _Features()
    got = eval_vlad_codebook(tmp_path, features, tmp_path / "cache", max_images=2, progress=False)
    assert features.seen == ["000.jpg", "001.jpg"]  # the first images in name order, the cut honoured
    assert got.num_words == defaults.get_default("vlad_words")
    assert got.source.startswith("2 images from ")
    want = train_vlad(sorted(folder.glob("*.jpg"))[:2], _Features(), defaults.get_default("vlad_words"),
                      defaults.get_default("seed"), None, progress=False)
    np.testing.assert_array_equal(got.centers, want.centers)
    # Cached under the eval's key: a second call reads the file, extracting nothing.
    again = _Features()
    np.testing.assert_array_equal(eval_vlad_codebook(tmp_path, again, tmp_path / "cache", max_images=2,
                                                     progress=False).centers, got.centers)
    assert again.seen == []
    # With no cut, every image (up to the eval's --vlad-max-images) is used.
    everything = _Features()
    eval_vlad_codebook(tmp_path, everything, None, progress=False)
    assert everything.seen == ["000.jpg", "001.jpg", "002.jpg"]
