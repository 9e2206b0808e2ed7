"""IVF-SQ8 and auto (flat -> IVF) indexes: recall vs flat, tombstones, persistence, filters."""

from __future__ import annotations

import numpy as np
import pytest

from aircode_server.store import FrameRecord, ObjectRecord, SearchFilters, Store
from aircode_server.store.ann import AutoIndex, IVFIndex, auto_nlist
from aircode_server.store.index import FaissFlatIndex, make_index

DIM = 96


def clustered(n, seed=0, n_classes=24, views=4):
    """Sparse non-negative clustered unit vectors: class centre + own pattern, `views` noisy copies."""
    rng = np.random.default_rng(seed)

    def sparse(m):
        v = np.abs(rng.standard_normal((m, DIM))) * (rng.random((m, DIM)) < 0.35)
        return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)

    classes = sparse(n_classes)
    n_obj = -(-n // views)
    w = rng.uniform(0.3, 0.85, (n_obj, 1))
    obj = w * classes[rng.integers(0, n_classes, n_obj)] + np.sqrt(1 - w**2) * sparse(n_obj)
    x = np.repeat(obj, views, axis=0)[:n] + 0.35 * sparse(n)
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def data():
    x = clustered(4200, seed=1)
    return np.arange(100, 4100, dtype=np.int64), x[:4000], x[4000:]


def recall_at(flat_ids, approx_ids, k=10):
    hits = [len(set(f[:k][f[:k] >= 0]) & set(a[:k][a[:k] >= 0])) / k for f, a in zip(flat_ids, approx_ids)]
    return float(np.mean(hits))


def build(kind, ids, vectors, **conf):
    index = make_index(kind, DIM, **conf) if conf else make_index(kind, DIM)
    index.add(ids, vectors)
    return index


def test_auto_nlist_grows_with_size():
    assert auto_nlist(10) == 1
    assert auto_nlist(10_000) < auto_nlist(1_000_000) <= 4096


def test_ivf_recall_vs_flat(data):
    ids, x, q = data
    flat = build("flat", ids, x)
    ivf = IVFIndex(DIM, nlist=32, nprobe=6)
    ivf.train(x)
    ivf.add(ids, x)
    assert ivf.nlist == 32 and len(ivf) == len(ids)
    _, fi = flat.search(q, 10)
    s, ai = ivf.search(q, 10)
    assert recall_at(fi, ai) >= 0.95
    assert (ai >= 0).all() and np.isfinite(s).all()
    # Scores from 8-bit codes stay close to the exact inner products.
    exact = np.einsum("md,mkd->mk", q, flat.reconstruct(ai.ravel()).reshape(*ai.shape, DIM))
    assert np.abs(exact - s).max() < 0.02


def test_untrained_ivf_trains_on_first_add(data):
    ids, x, q = data
    ivf = IVFIndex(DIM)
    assert not ivf.is_trained
    ivf.add(ids, x)
    assert ivf.is_trained and ivf.nlist == auto_nlist(len(ids))
    assert ivf.search(q[:2], 5)[1].shape == (2, 5)


def test_tombstones_never_returned_then_compacted(data):
    ids, x, q = data
    ivf = IVFIndex(DIM, nlist=16, nprobe=16, compact_min=10**9)  # no compaction yet
    ivf.train(x)
    ivf.add(ids, x)
    _, before = ivf.search(q, 20)
    gone = np.unique(before[:, :5])  # the best answers of every query
    assert ivf.remove(gone) == gone.size
    assert ivf.tombstones == gone.size and len(ivf) == len(ids) - gone.size
    assert ivf.remove(gone) == 0  # removing again changes nothing
    _, after = ivf.search(q, 20)
    assert not np.isin(after, gone).any()
    assert (after >= 0).all()  # still k results: tombstones are filtered inside the scan
    assert not any(i in ivf for i in gone[:5])
    assert ivf.compact() == gone.size and ivf.tombstones == 0
    _, compacted = ivf.search(q, 20)
    np.testing.assert_array_equal(after, compacted)
    # A removed id may come back (with its vector) and is found again.
    back = gone[:3]
    ivf.add(back, x[np.searchsorted(ids, back)])
    assert all(i in ivf for i in back)


def test_tombstones_compact_automatically(data):
    ids, x, _ = data
    ivf = IVFIndex(DIM, nlist=16, compact_fraction=0.01, compact_min=1)
    ivf.train(x)
    ivf.add(ids, x)
    ivf.remove(ids[:100])
    assert ivf.tombstones == 0 and len(ivf) == len(ids) - 100
    assert ivf._ivf.ntotal == len(ids) - 100


@pytest.mark.parametrize("fraction", [0.5, 0.05, 0.004])
def test_filters_inside_search_return_k(data, fraction):
    ids, x, q = data
    ivf = IVFIndex(DIM, nlist=32, nprobe=4)
    ivf.train(x)
    ivf.add(ids, x)
    rng = np.random.default_rng(3)
    allowed = np.sort(rng.choice(ids, max(12, int(fraction * ids.size)), replace=False))
    mask = np.zeros(ids.max() + 1, dtype=bool)
    mask[allowed] = True
    flat = build("flat", ids, x)
    _, fi = flat.search(q, 10, allowed_ids=allowed)
    _, ai = ivf.search(q, 10, allowed_mask=mask)
    assert (ai >= 0).all(), "fewer than k results although k allowed objects exist"
    assert np.isin(ai, allowed).all()
    assert recall_at(fi, ai) >= 0.95  # nprobe grows as the filter gets more selective
    # the same through allowed_ids and with exclusions on top
    _, ai2 = ivf.search(q, 10, allowed_ids=allowed, excluded_ids=allowed[:3])
    assert not np.isin(ai2, allowed[:3]).any() and np.isin(ai2, allowed).all()


def test_mask_congruent_across_kinds(data):
    ids, x, q = data
    mask = np.zeros(ids.max() + 50, dtype=bool)
    mask[ids[::7]] = True
    results = [build(kind, ids, x).search(q, 8, allowed_mask=mask)[1] for kind in ("numpy", "flat")]
    np.testing.assert_array_equal(results[0], results[1])
    assert np.isin(results[0], ids[::7]).all()
    empty = np.zeros(5, dtype=bool)
    assert (build("flat", ids, x).search(q, 3, allowed_mask=empty)[1] == -1).all()
    with pytest.raises(ValueError, match="bool"):
        build("numpy", ids[:5], x[:5]).search(q, 3, allowed_mask=np.zeros(4, dtype=np.int64))


def test_ivf_save_load_identical(data, tmp_path):
    ids, x, q = data
    ivf = IVFIndex(DIM, nlist=16, nprobe=5, compact_min=10**9)
    ivf.train(x)
    ivf.add(ids, x)
    ivf.remove(ids[::50])  # tombstones survive the round trip
    path = tmp_path / "index.ivf"
    ivf.save(path)
    loaded = IVFIndex.load(path)
    assert len(loaded) == len(ivf) and loaded.tombstones == ivf.tombstones and loaded.nlist == 16
    for a, b in zip(ivf.search(q, 10), loaded.search(q, 10)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.sort(loaded.ids()), np.sort(ivf.ids()))
    # search-time settings may be overridden at load, the structure may not change
    assert IVFIndex.load(path, nprobe=16).conf["nprobe"] == 16
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(Exception):
        IVFIndex.load(path)


def test_auto_switches_at_threshold(data, tmp_path):
    ids, x, q = data
    auto = AutoIndex(DIM, threshold=1000, background=False, ivf={"nlist": 16, "nprobe": 16})
    auto.add(ids[:999], x[:999])
    assert auto.active_kind == "flat" and auto.exact
    auto.add(ids[999:1500], x[999:1500])  # crosses the threshold
    assert auto.active_kind == "ivf" and not auto.exact and len(auto) == 1500
    auto.add(ids[1500:], x[1500:])
    flat = build("flat", ids, x)
    assert recall_at(flat.search(q, 10)[1], auto.search(q, 10)[1]) >= 0.95
    path = tmp_path / "index.auto"
    auto.save(path)
    loaded = AutoIndex.load(path)
    assert loaded.active_kind == "ivf"
    for a, b in zip(auto.search(q, 10), loaded.search(q, 10)):
        np.testing.assert_array_equal(a, b)


def test_auto_background_switch_keeps_writes(data):
    ids, x, q = data
    auto = AutoIndex(DIM, threshold=2000, ivf={"nlist": 16, "nprobe": 16}, copy_batch=300)
    auto.add(ids[:2000], x[:2000])  # starts the background switch
    # Writes racing the switch: all must be reflected after it.
    auto.add(ids[2000:2400], x[2000:2400])
    auto.remove(ids[:50])
    assert auto.wait_for_switch(timeout=60)
    assert auto.switch_error is None and auto.active_kind == "ivf"
    assert len(auto) == 2400 - 50
    live = np.sort(auto.ids())
    np.testing.assert_array_equal(live, ids[50:2400])
    _, got = auto.search(q, 10)
    assert not np.isin(got, ids[:50]).any() and (got >= 0).all()


def test_auto_flat_round_trip_and_switch_on_load(data, tmp_path):
    ids, x, q = data
    auto = AutoIndex(DIM, threshold=10_000)
    auto.add(ids[:500], x[:500])
    path = tmp_path / "index.auto"
    auto.save(path)
    loaded = AutoIndex.load(path, threshold=400, background=False, ivf={"nlist": 8})
    assert loaded.active_kind == "flat"
    for a, b in zip(auto.search(q, 5), loaded.search(q, 5)):
        np.testing.assert_array_equal(a, b)
    loaded.maybe_switch()  # the store calls this after loading: now above the threshold
    assert loaded.active_kind == "ivf" and len(loaded) == 500


# ---------------------------------------------------------------------------- store level


def fill(store, x, n_frames=100, per_frame=None):
    per_frame = per_frame or len(x) // n_frames
    frame_ids = []
    for f in range(n_frames):
        rows = x[f * per_frame : (f + 1) * per_frame]
        # Every fifth frame was encoded by other weights (the encoder filter's share to skip).
        version = "old-weights" if f % 5 == 4 else "weights"
        objs = [ObjectRecord(region_index=i, bbox=(0, 0, 1, 1), descriptor=d, encoder_version=version)
                for i, d in enumerate(rows)]
        fid, _ = store.add_frame(
            FrameRecord(robot_id=f"r{f % 3}", map_id=f"m{f % 2}", timestamp=float(f)), objs
        )
        frame_ids.append(fid)
    return frame_ids


@pytest.fixture
def stores(tmp_path, data):
    _, x, _ = data
    opts = {"threshold": 1500, "background": False, "ivf": {"nlist": 16, "nprobe": 8}}
    approx = Store(tmp_path / "auto", dim=DIM, index_kind="auto", index_options=opts)
    exact = Store(tmp_path / "flat", dim=DIM, index_kind="flat")
    for s in (approx, exact):
        fill(s, x[:3000])
    yield approx, exact
    approx.close()
    exact.close()


def hit_ids(hits):
    return [[h.object_id for h in row] for row in hits]


def test_store_auto_reranks_to_exact_scores(stores, data):
    approx, exact = stores
    _, _, q = data
    assert approx.stats()["index_active"] == "ivf" and approx.stats()["index_type"] == "auto/ivf"
    a, e = approx.search(q, 10), exact.search(q, 10)
    rec = np.mean([len(set(r1) & set(r2)) / 10 for r1, r2 in zip(hit_ids(a), hit_ids(e))])
    assert rec >= 0.95
    # Re-ranked scores are the float32 cosines, identical to the flat store's.
    for ra, re_ in zip(a, e):
        same = {h.object_id: h.score for h in re_}
        for h in ra:
            if h.object_id in same:
                assert h.score == pytest.approx(same[h.object_id], abs=1e-6)
        assert [h.score for h in ra] == sorted((h.score for h in ra), reverse=True)


@pytest.mark.parametrize(
    "filters",
    [
        SearchFilters(map_id="m1"),
        SearchFilters(robot_id="r2", time_min=10, time_max=60),
        SearchFilters(map_ids=("m0",), exclude_frame_ids=(1, 2, 3)),
        SearchFilters(map_ids=("m0", "m1"), robot_id="r0"),
        SearchFilters(time_min=97),  # 3 frames: very selective
        SearchFilters(exclude_frame_ids=tuple(range(1, 30))),
        SearchFilters(map_ids=()),
        SearchFilters(map_id="nowhere"),
        SearchFilters(encoder_versions=("weights",)),
        SearchFilters(encoder_versions=("old-weights",), map_id="m0"),
        SearchFilters(encoder_versions=("unknown",)),
    ],
)
def test_store_filters_match_flat(stores, data, filters):
    approx, exact = stores
    _, _, q = data
    a, e = hit_ids(approx.search(q, 10, filters)), hit_ids(exact.search(q, 10, filters))
    assert [len(r) for r in a] == [len(r) for r in e]  # k results whenever k objects pass
    if e[0]:
        rec = np.mean([len(set(r1) & set(r2)) / len(r2) for r1, r2 in zip(a, e)])
        assert rec >= 0.95


def assert_same_hits(hits, expected):
    assert [[h.object_id for h in row] for row in hits] == [[i for i, _ in row] for row in expected]
    got = np.array([[h.score for h in row] for row in hits])
    np.testing.assert_allclose(got, np.array([[s for _, s in row] for row in expected]), atol=1e-6)


def test_store_auto_deletes_and_reopen(tmp_path, data):
    _, x, q = data
    # nprobe = nlist: every list is scanned, so answers are exact and must survive the
    # reopen and the rebuild unchanged (recall itself is tested above).
    opts = {"threshold": 1000, "background": False, "ivf": {"nlist": 16, "nprobe": 16}}
    store = Store(tmp_path / "d", dim=DIM, index_kind="auto", index_options=opts)
    frames = fill(store, x[:2000])
    top = {h.object_id for row in store.search(q, 5) for h in row}
    doomed = [fid for fid in frames if any(o.object_id in top for o in store.get_frame(fid).objects)]
    # /v1/stats shows the IVF's tombstones: a few deletes stay as tombstones, a large
    # share of the codes gets compacted away.
    first = doomed[0]
    n_first = len(store.get_frame(first).objects)
    store.delete_frames([first])
    stats = store.stats()
    assert stats["index_tombstones"] == store.index.tombstones == n_first > 0
    assert stats["index_switching"] is False
    store.delete_frames(doomed[1:])
    assert store.stats()["index_tombstones"] == store.index.tombstones == 0
    after = store.search(q, 5)
    assert not top & {h.object_id for row in after for h in row}
    assert all(len(row) == 5 for row in after)
    before = [[(h.object_id, h.score) for h in row] for row in after]
    store.close()
    again = Store(tmp_path / "d", dim=DIM, index_kind="auto", index_options=opts)
    assert again.index_status["action"] == "loaded" and again.stats()["index_active"] == "ivf"
    assert_same_hits(again.search(q, 5), before)
    # A rebuild from SQLite trains the IVF on a sample first and gives the same answers.
    again.rebuild_index()
    rebuilt = [[h.object_id for h in row] for row in again.search(q, 5)]
    # 8-bit ranges come from a new sample, so near-ties among the codes may reorder.
    assert np.mean([len(set(r) & {i for i, _ in b}) / 5 for r, b in zip(rebuilt, before)]) >= 0.98
    again.close()


def test_store_ivf_kind_rebuild_trains_first(tmp_path, data):
    _, x, q = data
    store = Store(tmp_path / "d", dim=DIM, index_kind="flat")
    fill(store, x[:2000])
    store.close()
    ivf = Store(tmp_path / "d", dim=DIM, index_kind="ivf", index_options={"nlist": 16, "nprobe": 8})
    assert ivf.index_status["action"] == "rebuilt" and ivf.index.nlist == 16
    assert isinstance(ivf.index, IVFIndex) and len(ivf) == 2000
    flat = FaissFlatIndex(DIM)
    flat.add(np.arange(1, 2001), x[:2000])
    exp = flat.search(q, 10)[1]
    got = np.array([[h.object_id for h in row] for row in ivf.search(q, 10)])
    assert recall_at(exp, got) >= 0.95
    ivf.close()
