"""Whole frames' own learned whitening (aircode-db whiten-frames): the maths, the weights file,
the service's and validation's frame encoding, and the CLI on real images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from aircode_server.cli import main
from aircode_server.encoder.aircode import AirCode, whiten_frame_descriptors
from aircode_server.encoder.keypoints import ScaledExtractor, build_keypoint_extractor
from aircode_server.encoder.pipeline import EncoderPipeline
from aircode_server.encoder.weights import load_weights, save_weights, weights_id_for
from aircode_server.training.data import load_datasets
from aircode_server.training.frame_whiten import (
    fit_frame_whitening,
    frame_pair_sides,
    frame_pairs,
    with_frame_whitening,
)
from aircode_server.training.validate import encode_pair_side
from aircode_server.training.views import WHOLE_FRAME_INDEX, ObjectPair
from aircode_server.training.whiten import fit_whitening
from conftest import camera_path

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"
TINY_MODEL = {"head_dim": 16, "num_heads": 2, "output_dim": 64, "descriptor_dim": 128}


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _pairs(rng: np.random.Generator, n: int = 300, dim: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Two views of n places: each view moves a lot along axis 0 and a little along the rest."""
    places = rng.normal(size=(n, dim))
    noise = rng.normal(size=(2, n, dim)) * 0.05
    noise[:, :, 0] = rng.normal(size=(2, n)) * 3.0
    return places + noise[0], places + noise[1]


def test_full_rank_frame_whitening_is_the_learned_whitening_up_to_scale():
    a, b = _pairs(np.random.default_rng(0))
    mean, basis, shrink = fit_frame_whitening(a, b, 0.3, rank=a.shape[1])
    projection, mean_full = fit_whitening(a, b, 0.3)
    np.testing.assert_allclose(mean, mean_full)
    rows = np.random.default_rng(1).normal(size=(5, a.shape[1]))
    ours = whiten_frame_descriptors(rows, (mean, basis, shrink))
    np.testing.assert_allclose(ours, _unit((rows - mean_full) @ projection), atol=1e-5)
    assert np.all((shrink >= 0) & (shrink < 1)) and np.all(np.diff(shrink) <= 1e-12)  # largest change first
    np.testing.assert_allclose(basis.T @ basis, np.eye(a.shape[1]), atol=1e-8)


def test_frame_whitening_scales_down_the_direction_views_move_along_and_raises_retrieval():
    a, b = _pairs(np.random.default_rng(2))
    mean, basis, shrink = fit_frame_whitening(a, b, 1.0, rank=1)
    assert abs(basis[0, 0]) > 0.99 and shrink[0] > 0.5  # the nuisance axis, strongly damped
    before = (_unit(a) @ _unit(b).T).argmax(axis=1)
    wa, wb = (whiten_frame_descriptors(x, (mean, basis, shrink)) for x in (a, b))
    after = (wa @ wb.T).argmax(axis=1)
    n = len(a)
    assert (after == np.arange(n)).mean() > (before == np.arange(n)).mean() + 0.2
    np.testing.assert_allclose(np.linalg.norm(wa, axis=1), 1.0, atol=1e-6)
    # No whitening: the rows as they are.
    np.testing.assert_array_equal(whiten_frame_descriptors(a, None), a.astype(np.float32))


def test_fit_frame_whitening_rejects_bad_arguments():
    a, b = _pairs(np.random.default_rng(3), n=10, dim=4)
    with pytest.raises(ValueError, match="shrinkage"):
        fit_frame_whitening(a, b, 0.0, 2)
    with pytest.raises(ValueError, match="rank"):
        fit_frame_whitening(a, b, 1.0, 5)
    with pytest.raises(ValueError, match="same shape"):
        fit_frame_whitening(a, b[:3], 1.0, 2)


def test_frame_whitening_conf_buffers_and_weights_ids(tmp_path):
    torch.manual_seed(0)
    plain = AirCode(TINY_MODEL).eval()
    assert plain.frame_whitening_rank == 0 and "frame_whitening_rank" not in plain.conf
    assert not any(k.startswith("frame_") for k in plain.state_dict())  # earlier files keep their bytes
    for bad in (-1, 65, 2.0, True):
        with pytest.raises(ValueError, match="frame_whitening_rank"):
            AirCode({**TINY_MODEL, "frame_whitening_rank": bad})
    rng = np.random.default_rng(4)
    basis = np.linalg.qr(rng.normal(size=(64, 3)))[0]
    whitened = with_frame_whitening(plain, rng.normal(size=64) * 0.01, basis, np.array([0.6, 0.3, 0.1]))
    assert whitened.conf["frame_whitening_rank"] == 3
    for name, value in plain.state_dict().items():
        assert whitened.state_dict()[name].equal(value), name  # the encoder itself is untouched
    ids = {weights_id_for(m, keypoints="sift", trained=True) for m in (plain, whitened)}
    assert len(ids) == 2
    path = tmp_path / "w.pt"
    written = save_weights(path, whitened, keypoints="sift", trained=True)
    loaded, info = load_weights(path)
    assert info.id == written and loaded.frame_whitening_rank == 3
    rows = _unit(rng.normal(size=(4, 64))).astype(np.float32)
    # float16 storage of the buffers moves the result by little; the inference copy agrees.
    np.testing.assert_allclose(loaded.whiten_frames(rows), whitened.whiten_frames(rows), atol=2e-3)
    np.testing.assert_allclose(loaded.optimize_for_inference().whiten_frames(rows), loaded.whiten_frames(rows), atol=1e-6)
    assert not np.allclose(loaded.whiten_frames(rows), rows, atol=1e-3)


def _frame_pair(rng: np.random.Generator, whole: bool) -> ObjectPair:
    n = 40
    pos, desc = rng.uniform(-1, 1, (n, 2)).astype(np.float32), _unit(rng.random((n, 128))).astype(np.float32)
    return ObjectPair(0, WHOLE_FRAME_INDEX if whole else 0, pos, desc, pos.copy(), desc.copy())


def test_validation_whitens_whole_frames_only():
    torch.manual_seed(1)
    plain = AirCode(TINY_MODEL).eval()
    rng = np.random.default_rng(5)
    basis = np.linalg.qr(rng.normal(size=(64, 4)))[0]
    whitened = with_frame_whitening(plain, rng.normal(size=64) * 0.05, basis, np.full(4, 0.7))
    pairs = [_frame_pair(rng, True), _frame_pair(rng, False), _frame_pair(rng, True)]
    before = encode_pair_side(plain, pairs, "a")
    after = encode_pair_side(whitened, pairs, "a")
    np.testing.assert_allclose(after[1], before[1], atol=1e-6)  # an object: as it was
    np.testing.assert_allclose(after[[0, 2]], plain_whitened := whitened.whiten_frames(before[[0, 2]]), atol=1e-5)
    assert not np.allclose(plain_whitened, before[[0, 2]], atol=1e-3)


def test_the_service_whitens_a_region_less_frame_and_leaves_objects_as_they_were(tmp_path, rgb):
    torch.manual_seed(2)
    plain = AirCode().eval()
    rng = np.random.default_rng(6)
    basis = np.linalg.qr(rng.normal(size=(2048, 8)))[0]
    whitened = with_frame_whitening(plain, rng.normal(size=2048) * 0.01, basis, np.full(8, 0.8))
    for name, model in (("plain", plain), ("white", whitened)):
        save_weights(tmp_path / f"{name}.pt", model, keypoints="sift", trained=True)
    pipelines = {name: EncoderPipeline(weights_path=tmp_path / f"{name}.pt", num_threads=1) for name in ("plain", "white")}
    box = [{"bbox": [0, 0, 320, 240]}]
    objects = {n: p.encode(rgb, box).objects[0].descriptor for n, p in pipelines.items()}
    np.testing.assert_allclose(objects["white"], objects["plain"], atol=1e-6)
    frames = {n: p.encode(rgb).objects[0].descriptor for n, p in pipelines.items()}
    expected = pipelines["white"].model.whiten_frames(frames["plain"][None])[0]
    np.testing.assert_allclose(frames["white"], expected, atol=1e-4)
    assert abs(np.linalg.norm(frames["white"]) - 1) < 1e-5 and not np.allclose(frames["white"], frames["plain"], atol=1e-3)


def _common(tmp_path: Path) -> list[str]:
    return ["--data", str(COCO128), "--max-images", "4", "--val-data", f"{COCO128}::val2017", "--val-max-images", "3",
            "--seeds", "5", "--val-seeds", "1", "--rank", "8", "--shrinkage", "1", "10", "--cache-dir", str(tmp_path / "cache"),
            "--no-progress", "--threads", "1", "--frame-scales", "1"]


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_whiten_frames_cli_writes_the_chosen_whitening_with_its_figures(tmp_path, capsys):
    torch.manual_seed(3)
    card = {"view": {"max_keypoints_per_object": 32}, "training_stages": [{"steps": "0-10"}]}
    save_weights(tmp_path / "in.pt", AirCode(TINY_MODEL).eval(), keypoints="sift", trained=True, model_card=card)
    # --min-gain -1 --max-loss 1: a random model's frames need not gain; the choice is still the best mean gain.
    assert main(["whiten-frames", str(tmp_path / "in.pt"), "--out", str(tmp_path / "out.pt"), "--min-gain", "-1",
                 "--max-loss", "1", *_common(tmp_path)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model, info = load_weights(tmp_path / "out.pt")
    side = json.loads((tmp_path / "out.json").read_text())
    assert printed["written"] and info.id == printed["weights_id"] == side["weights_id"]
    assert model.frame_whitening_rank == 8 and side["model_conf"]["frame_whitening_rank"] == 8
    fw = side["frame_whitening"]
    assert set(fw["candidates"]) == {"1", "10"} and fw["shrinkage"] == printed["shrinkage"]
    assert fw["num_train_images"] == 4 and fw["num_pairs"] == 4 and fw["rank"] == 8 and fw["frame_scales"] == [1.0]
    assert "input_frame_ap" in printed and "against" not in fw
    gains = {k: np.mean([v for g, v in c.items() if g.startswith("gain")]) for k, c in fw["candidates"].items()}
    assert gains[f"{printed['shrinkage']:g}"] == max(gains.values())
    assert side["view"] == card["view"] and side["training_stages"][0] == {"steps": "0-10"}
    assert "whole frames" in side["training_stages"][1]["steps"]
    assert side["validation_best"]["selection"] == pytest.approx(printed["selection"]) and "frame_ap" in side["validation_best"]
    source = load_weights(tmp_path / "in.pt")[0]
    for name, value in source.state_dict().items():
        assert model.state_dict()[name].equal(value), name
    # Its output cannot be whitened again, nor rescaled, averaged or frame-whitened: all fitted on it.
    for argv in (["whiten-frames", str(tmp_path / "out.pt"), "--out", str(tmp_path / "x.pt"), *_common(tmp_path)],
                 ["scale-positions", str(tmp_path / "out.pt"), "--out", str(tmp_path / "x.pt"), "--scale", "1",
                  "--val-data", f"{COCO128}::val2017"],
                 ["average-weights", str(tmp_path / "out.pt"), str(tmp_path / "in.pt"), "--out", str(tmp_path / "x.pt"),
                  "--val-data", f"{COCO128}::val2017"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert "whitens its whole frames" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_whiten_frames_cli_writes_nothing_when_no_candidate_gains_enough(tmp_path, capsys):
    torch.manual_seed(4)
    save_weights(tmp_path / "in.pt", AirCode(TINY_MODEL).eval(), keypoints="sift", trained=True)
    assert main(["whiten-frames", str(tmp_path / "in.pt"), "--out", str(tmp_path / "out.pt"), "--min-gain", "2",
                 *_common(tmp_path)]) == 1
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["written"] is False and set(printed["candidates"]) == {"1", "10"}
    assert not (tmp_path / "out.pt").exists()


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_frame_pair_sides_sum_each_frames_scales_as_the_service(tmp_path):
    """Each side is the normalised sum of the frame's pooled descriptors at every scale, over the
    frames all scales describe, before any frame whitening."""
    torch.manual_seed(6)
    encoder = AirCode(TINY_MODEL).eval().optimize_for_inference("fp32")
    records = load_datasets([COCO128], split="train")[:3]
    extractor = build_keypoint_extractor("sift")
    kw = {"crop": (0.5, 1.0), "seed": 3, "cache_dir": tmp_path / "cache"}
    a, b = frame_pair_sides(encoder, records, extractor, scales=(1.0, 0.5), **kw)
    by_scale = [frame_pairs(records, ScaledExtractor(extractor, v), **kw) for v in (1.0, 0.5)]
    common = {p.image_index for p in by_scale[0]} & {p.image_index for p in by_scale[1]}
    assert len(a) == len(b) == len(common) >= 2
    for side, got in (("a", a), ("b", b)):
        parts = [encode_pair_side(encoder, [p for p in ps if p.image_index in common], side, whiten=False) for ps in by_scale]
        np.testing.assert_allclose(got, _unit(parts[0] + parts[1]), atol=1e-5)
    one_a, _ = frame_pair_sides(encoder, records, extractor, scales=(1.0,), **kw)
    assert not np.allclose(one_a[: len(a)], a, atol=1e-3)  # the second scale changes the descriptor


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_whiten_frames_cli_at_several_scales_against_a_shipped_whitening(tmp_path, capsys):
    torch.manual_seed(5)
    save_weights(tmp_path / "in.pt", AirCode(TINY_MODEL).eval(), keypoints="sift", trained=True)
    common = [*_common(tmp_path), "--frame-scales", "1", "0.5"]  # the last --frame-scales counts
    assert main(["whiten-frames", str(tmp_path / "in.pt"), "--out", str(tmp_path / "first.pt"), "--min-gain", "-1",
                 "--max-loss", "1", *common]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert json.loads((tmp_path / "first.json").read_text())["frame_whitening"]["frame_scales"] == [1.0, 0.5]
    # Against the first file: its own whitening is the reference, so a refit at the same scales,
    # seeds and shrinkage gains nothing, and a rule asking for any gain writes nothing.
    assert main(["whiten-frames", str(tmp_path / "in.pt"), "--out", str(tmp_path / "second.pt"), "--against",
                 str(tmp_path / "first.pt"), "--min-gain", "0.0001", *common, "--shrinkage", f"{first['shrinkage']:g}"]) == 1
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["written"] is False and "against_frame_ap" in printed
    (only,) = printed["candidates"].values()
    assert all(abs(v) < 1e-6 for k, v in only.items() if k.startswith("gain"))
    assert not (tmp_path / "second.pt").exists()
    # --against must be the same tensors with a frame whitening.
    torch.manual_seed(9)
    save_weights(tmp_path / "other.pt", AirCode(TINY_MODEL).eval(), keypoints="sift", trained=True)
    for against, words in ((tmp_path / "other.pt", "does not whiten"), (tmp_path / "missing.pt", "missing.pt")):
        with pytest.raises(SystemExit) as exc:
            main(["whiten-frames", str(tmp_path / "in.pt"), "--out", str(tmp_path / "x.pt"), "--against", str(against),
                  *common])
        assert exc.value.code == 2 and words in capsys.readouterr().err
    save_weights(tmp_path / "other_white.pt", with_frame_whitening(load_weights(tmp_path / "other.pt")[0],
                                                                   *fit_frame_whitening(*_pairs(np.random.default_rng(1), 100, 64), 1.0, 8)),
                 keypoints="sift", trained=True)
    with pytest.raises(SystemExit) as exc:
        main(["whiten-frames", str(tmp_path / "in.pt"), "--out", str(tmp_path / "x.pt"), "--against",
              str(tmp_path / "other_white.pt"), *common])
    assert exc.value.code == 2 and "other tensors" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["whiten-frames", str(tmp_path / "in.pt"), "--out", str(tmp_path / "x.pt"), *common, "--frame-scales", "0.5", "1"])
    assert exc.value.code == 2 and "--frame-scales" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_bent_frame_pairs_bend_only_the_warped_view(tmp_path):
    """--bent-seeds' pairs: the same frames and crops, the warped view also bent (other key-points there)."""
    records = load_datasets([COCO128], split="train")[:3]
    extractor = build_keypoint_extractor("sift")
    kw = {"crop": (0.5, 1.0), "seed": 3, "cache_dir": tmp_path / "cache"}
    plain, bent = frame_pairs(records, extractor, **kw), frame_pairs(records, extractor, bent=True, **kw)
    assert [p.image_index for p in plain] == [p.image_index for p in bent] and len(plain) >= 2
    assert all(p.object_index == WHOLE_FRAME_INDEX for p in bent)
    for p, q in zip(plain, bent):
        np.testing.assert_array_equal(p.positions_a, q.positions_a)  # the frame itself is not bent
    assert any(p.positions_b.shape != q.positions_b.shape or not np.allclose(p.positions_b, q.positions_b)
               for p, q in zip(plain, bent))


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_whiten_frames_cli_fits_on_bent_frame_pairs_too(tmp_path, capsys):
    torch.manual_seed(3)
    save_weights(tmp_path / "in.pt", AirCode(TINY_MODEL).eval(), keypoints="sift", trained=True)
    args = ["whiten-frames", str(tmp_path / "in.pt"), "--min-gain", "-1", "--max-loss", "1", *_common(tmp_path)]
    assert main([*args, "--out", str(tmp_path / "plain.pt")]) == 0
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "bent.pt"), "--bent-seeds", "5", "--shrinkage", "1"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    fw = json.loads((tmp_path / "bent.json").read_text())["frame_whitening"]
    assert fw["bent_seeds"] == [5] and fw["num_bent_pairs"] == 4 and fw["num_pairs"] == 8 and fw["seeds"] == [5]
    assert fw["bent_deformation"]["probability"] == 1.0
    assert "bent seeds [5]" in json.loads((tmp_path / "bent.json").read_text())["training_stages"][-1]["note"]
    assert "bent_seeds" not in json.loads((tmp_path / "plain.json").read_text())["frame_whitening"]
    assert printed["weights_id"] != json.loads((tmp_path / "plain.json").read_text())["weights_id"]


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_sequence_pairs_are_frames_of_a_camera_path_described_as_the_service_does(tmp_path):
    from aircode_server.evaluation.harness import load_gray
    from aircode_server.training.frame_whiten import (
        parse_sequence_pairs,
        sequence_pair_sides,
    )

    torch.manual_seed(5)
    save_weights(tmp_path / "in.pt", AirCode(TINY_MODEL).eval(), keypoints="sift", trained=True)
    paths = camera_path(tmp_path / "path", frames=7)
    pipeline = EncoderPipeline(keypoints="sift", weights_path=tmp_path / "in.pt", frame_scales=(1.0,))
    a, b = sequence_pair_sides(pipeline, tmp_path / "path", stride=2, gaps=(1, 2))
    # stride 2 keeps frames 0, 2, 4, 6; gaps 1-2 of those: (0,2) (0,4) (2,4) (2,6) (4,6)
    assert a.shape == b.shape == (5, 64)
    served = [pipeline.encode(load_gray(p)).objects[0].descriptor for p in paths[::2]]
    for row, (i, j) in enumerate([(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]):
        np.testing.assert_allclose(a[row], served[i], atol=1e-5)
        np.testing.assert_allclose(b[row], served[j], atol=1e-5)
    with pytest.raises(ValueError, match="at least 2"):
        sequence_pair_sides(pipeline, tmp_path / "path", stride=7, gaps=(1, 2))
    assert parse_sequence_pairs("/x/y:3") == (Path("/x/y"), 3) and parse_sequence_pairs("/x/y") == (Path("/x/y"), 1)


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_whiten_frames_cli_fits_on_real_camera_pairs_too(tmp_path, capsys):
    torch.manual_seed(3)
    save_weights(tmp_path / "in.pt", AirCode(TINY_MODEL).eval(), keypoints="sift", trained=True)
    camera_path(tmp_path / "path", frames=4)
    args = ["whiten-frames", str(tmp_path / "in.pt"), "--min-gain", "-1", "--max-loss", "1", *_common(tmp_path),
            "--shrinkage", "1"]
    assert main([*args, "--out", str(tmp_path / "real.pt"), "--sequence-pairs", str(tmp_path / "path"),
                 "--sequence-gaps", "1", "2"]) == 0
    fw = json.loads((tmp_path / "real.json").read_text())["frame_whitening"]
    assert fw["num_real_pairs"] == 5 and fw["num_pairs"] == 4 + 5  # (0,1) (0,2) (1,2) (1,3) (2,3)
    assert fw["sequence_pairs"] == [{"path": str(tmp_path / "path"), "stride": 1, "pairs": 5}]
    assert "5 real pairs of 1 camera paths" in json.loads((tmp_path / "real.json").read_text())["training_stages"][-1]["note"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main([*args, "--out", str(tmp_path / "x.pt"), "--sequence-pairs", str(tmp_path / "nowhere")])
    assert exc.value.code == 2 and "no such folder" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "x.pt"), "--sequence-pairs", f"{tmp_path / 'path'}:9"]) == 2
    assert not (tmp_path / "x.pt").exists()
