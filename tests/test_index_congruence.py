"""NumpyIndex (brute force reference) and FaissFlatIndex must agree on seeded data."""

from __future__ import annotations

import numpy as np
import pytest

from aircode_server.store.index import (
    EMPTY_ID,
    FaissFlatIndex,
    NumpyIndex,
    load_index,
    make_index,
)

DIM = 32


def unit(rng, n, dim=DIM):
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.fixture
def data():
    rng = np.random.default_rng(1234)
    ids = rng.choice(10_000, size=300, replace=False).astype(np.int64)
    vectors = unit(rng, 300)
    queries = unit(rng, 7)
    return rng, ids, vectors, queries


def both(ids, vectors):
    out = []
    for cls in (NumpyIndex, FaissFlatIndex):
        index = cls(DIM)
        index.add(ids, vectors)
        out.append(index)
    return out


def brute_force(ids, vectors, queries, k, allowed=None):
    mask = np.ones(ids.size, bool) if allowed is None else np.isin(ids, allowed)
    sims = queries @ vectors[mask].T
    order = np.argsort(-sims, axis=1)[:, :k]
    return ids[mask][order]


def test_same_ids_without_filter(data):
    _, ids, vectors, queries = data
    np_index, faiss_index = both(ids, vectors)
    s1, i1 = np_index.search(queries, 10)
    s2, i2 = faiss_index.search(queries, 10)
    np.testing.assert_array_equal(i1, i2)
    np.testing.assert_allclose(s1, s2, atol=1e-5)
    np.testing.assert_array_equal(i1, brute_force(ids, vectors, queries, 10))
    assert (np.diff(s1, axis=1) <= 1e-7).all(), "rows must be best first"


def test_same_ids_with_allowed_ids(data):
    rng, ids, vectors, queries = data
    allowed = rng.choice(ids, size=40, replace=False)
    np_index, faiss_index = both(ids, vectors)
    _, i1 = np_index.search(queries, 10, allowed_ids=allowed)
    _, i2 = faiss_index.search(queries, 10, allowed_ids=allowed)
    np.testing.assert_array_equal(i1, i2)
    np.testing.assert_array_equal(i1, brute_force(ids, vectors, queries, 10, allowed))
    assert np.isin(i1, allowed).all()
    # Filtering happens inside the search: k results although the unfiltered top-10
    # holds few allowed ids.
    assert (i1 != EMPTY_ID).all()


def test_same_ids_with_excluded_ids(data):
    _, ids, vectors, queries = data
    np_index, faiss_index = both(ids, vectors)
    _, top = np_index.search(queries, 3)
    excluded = np.unique(top)
    _, i1 = np_index.search(queries, 10, excluded_ids=excluded)
    _, i2 = faiss_index.search(queries, 10, excluded_ids=excluded)
    np.testing.assert_array_equal(i1, i2)
    assert not np.isin(i1, excluded).any()
    allowed = np.setdiff1d(ids, excluded)
    np.testing.assert_array_equal(i1, brute_force(ids, vectors, queries, 10, allowed))


def test_same_ids_after_removals(data):
    rng, ids, vectors, queries = data
    np_index, faiss_index = both(ids, vectors)
    _, top = np_index.search(queries, 5)
    gone = np.concatenate([np.unique(top), rng.choice(ids, 50, replace=False)])
    n1 = np_index.remove(gone)
    n2 = faiss_index.remove(np.concatenate([gone, [999_999]]))  # unknown ids are ignored
    assert n1 == n2 == np.unique(gone).size
    assert len(np_index) == len(faiss_index) == ids.size - n1
    np.testing.assert_array_equal(np.sort(np_index.ids()), np.sort(faiss_index.ids()))
    _, i1 = np_index.search(queries, 10)
    _, i2 = faiss_index.search(queries, 10)
    np.testing.assert_array_equal(i1, i2)
    assert not np.isin(i1, gone).any()
    keep = ~np.isin(ids, gone)
    np.testing.assert_array_equal(i1, brute_force(ids[keep], vectors[keep], queries, 10))
    allowed = rng.choice(ids, 60, replace=False)  # includes some removed ids
    _, a1 = np_index.search(queries, 8, allowed_ids=allowed)
    _, a2 = faiss_index.search(queries, 8, allowed_ids=allowed)
    np.testing.assert_array_equal(a1, a2)


@pytest.mark.parametrize("kind", ["numpy", "flat"])
def test_fewer_allowed_than_k_pads_with_empty(kind, data):
    _, ids, vectors, queries = data
    index = make_index(kind, DIM)
    index.add(ids, vectors)
    scores, out = index.search(queries, 5, allowed_ids=ids[:3])
    assert out.shape == scores.shape == (queries.shape[0], 5)
    assert (out[:, :3] != EMPTY_ID).all() and (out[:, 3:] == EMPTY_ID).all()
    assert np.isneginf(scores[:, 3:]).all()
    _, none = index.search(queries, 5, allowed_ids=np.array([], dtype=np.int64))
    assert (none == EMPTY_ID).all()
    _, empty_index = make_index(kind, DIM).search(queries, 4)
    assert (empty_index == EMPTY_ID).all()


@pytest.mark.parametrize("kind", ["numpy", "flat"])
def test_bad_input_names_shapes(kind):
    index = make_index(kind, DIM)
    with pytest.raises(ValueError, match=r"\(n, 32\).*\(3, 16\)"):
        index.add(np.arange(3), np.zeros((3, 16), np.float32))
    with pytest.raises(ValueError, match="disagree"):
        index.add(np.arange(2), np.zeros((3, DIM), np.float32))
    index.add(np.arange(3), np.eye(3, DIM, dtype=np.float32))
    with pytest.raises(ValueError, match="already in the index"):
        index.add(np.array([2]), np.ones((1, DIM), np.float32))
    with pytest.raises(ValueError, match="duplicates"):
        index.add(np.array([7, 7]), np.ones((2, DIM), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        index.add(np.array([9]), np.full((1, DIM), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"queries.*\(5,\)"):
        index.search(np.zeros(5, np.float32), 1)
    with pytest.raises(ValueError, match="k must be"):
        index.search(np.zeros((1, DIM), np.float32), 0)
    assert len(index) == 3
    with pytest.raises(ValueError, match="unknown index kind"):
        make_index("nope", DIM)


@pytest.mark.parametrize("kind", ["numpy", "flat"])
def test_save_load_roundtrip(kind, data, tmp_path):
    _, ids, vectors, queries = data
    index = make_index(kind, DIM)
    index.add(ids, vectors)
    index.remove(ids[:10])
    path = tmp_path / "idx"
    index.save(path)
    loaded = load_index(kind, path, DIM)
    assert type(loaded) is type(index) and len(loaded) == len(index)
    np.testing.assert_array_equal(index.search(queries, 6)[1], loaded.search(queries, 6)[1])
    np.testing.assert_array_equal(loaded.reconstruct(ids[10:13]), vectors[10:13])
    with pytest.raises(KeyError):
        loaded.reconstruct(ids[:1])
    with pytest.raises(ValueError, match="dim"):
        load_index(kind, path, DIM * 2)
    assert not list(tmp_path.glob("*.tmp")), "atomic save must not leave temp files"


def test_loading_the_other_kind_fails(data, tmp_path):
    _, ids, vectors, _ = data
    index = make_index("flat", DIM)
    index.add(ids, vectors)
    index.save(tmp_path / "f")
    with pytest.raises(ValueError):
        load_index("numpy", tmp_path / "f", DIM)
