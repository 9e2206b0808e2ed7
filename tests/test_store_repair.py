"""The index file is derived: deleted, corrupt, stale or foreign -> repaired from SQLite."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from aircode_server.store import FrameRecord, ObjectRecord, SearchFilters, Store

DIM = 48


def unit(rng, n, dim=DIM):
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def fill(store, rng, n_frames=8, per_frame=3):
    for t in range(n_frames):
        store.add_frame(
            FrameRecord(f"r{t % 2}", f"m{t % 3}", timestamp=float(t)),
            [ObjectRecord(i, [0, 0, 5, 5], v, 7) for i, v in enumerate(unit(rng, per_frame))],
        )


def answers(store, queries, k=5, filters=None):
    return [[(h.object_id, round(h.score, 5)) for h in hits] for hits in store.search(queries, k, filters)]


@pytest.fixture(params=["flat", "numpy"])
def kind(request):
    return request.param


@pytest.fixture
def populated(tmp_path, kind):
    rng = np.random.default_rng(42)
    data_dir = tmp_path / "data"
    store = Store(data_dir, dim=DIM, index_kind=kind)
    fill(store, rng)
    queries = unit(rng, 4)
    before = answers(store, queries), answers(store, queries, 3, SearchFilters(map_id="m1"))
    store.close()
    return data_dir, queries, before


def reopen(data_dir, kind, queries):
    store = Store(data_dir, dim=DIM, index_kind=kind)
    after = answers(store, queries), answers(store, queries, 3, SearchFilters(map_id="m1"))
    return store, after


def test_reopen_after_close_gives_same_results(populated, kind):
    data_dir, queries, before = populated
    store, after = reopen(data_dir, kind, queries)
    assert store.index_status["action"] == "loaded"
    assert after == before
    store.close()


def test_deleted_index_file_is_rebuilt(populated, kind, caplog):
    data_dir, queries, before = populated
    index_files = list(data_dir.glob("index.*"))
    assert index_files, "close() must have saved the index"
    for p in index_files:
        p.unlink()
    with caplog.at_level(logging.WARNING, logger="aircode_server.store.store"):
        store, after = reopen(data_dir, kind, queries)
    assert store.index_status["action"] == "rebuilt"
    assert store.index_status["added"] == 24
    assert "rebuilt" in caplog.text
    assert after == before
    store.close()


def test_corrupt_index_file_is_rebuilt(populated, kind):
    data_dir, queries, before = populated
    store = Store(data_dir, dim=DIM, index_kind=kind)
    path = store.index_path
    store.close()
    path.write_bytes(path.read_bytes()[:100])
    store, after = reopen(data_dir, kind, queries)
    assert store.index_status["action"] == "rebuilt"
    assert "unreadable" in store.index_status["reason"]
    assert after == before
    store.close()


def test_index_with_extra_and_missing_ids_is_repaired(populated, kind):
    data_dir, queries, before = populated
    store = Store(data_dir, dim=DIM, index_kind=kind)
    ids = np.sort(store.index.ids())
    # Make the saved index out of step: drop two real ids, add one SQLite never had.
    store.index.remove(ids[:2])
    store.index.add(np.array([10_000]), unit(np.random.default_rng(0), 1))
    store.save_index()
    store._closed = True  # leave without close() re-saving a correct index
    store._writer.close()

    store, after = reopen(data_dir, kind, queries)
    assert store.index_status["action"] == "repaired"
    assert (store.index_status["added"], store.index_status["removed"]) == (2, 1)
    assert store.stats()["index_status"] == store.index_status  # what /v1/stats reports
    assert after == before
    assert 10_000 not in store.index and all(int(i) in store.index for i in ids[:2])
    store.close()
    # The repaired index was saved: next open just loads it.
    store, again = reopen(data_dir, kind, queries)
    assert store.index_status["action"] == "loaded" and again == before
    store.close()


def test_index_from_another_database_is_not_trusted(tmp_path, kind):
    """Same id range, different vectors: the uuid check must force a rebuild."""
    rng = np.random.default_rng(1)
    a, b = tmp_path / "a", tmp_path / "b"
    with Store(a, dim=DIM, index_kind=kind) as sa:
        fill(sa, rng)
    with Store(b, dim=DIM, index_kind=kind) as sb:
        fill(sb, rng)
        index_name, meta_name = sb.index_path.name, sb.index_meta_path.name
    queries = unit(rng, 3)
    with Store(b, dim=DIM, index_kind=kind) as sb:
        expect = answers(sb, queries)
    (b / index_name).write_bytes((a / index_name).read_bytes())
    (b / meta_name).write_bytes((a / meta_name).read_bytes())
    with Store(b, dim=DIM, index_kind=kind) as sb:
        assert sb.index_status["action"] == "rebuilt"
        assert "another database" in sb.index_status["reason"]
        assert answers(sb, queries) == expect


def test_vectors_differing_from_sqlite_force_rebuild(populated, kind):
    data_dir, queries, before = populated
    store = Store(data_dir, dim=DIM, index_kind=kind)
    ids = store.index.ids()
    rng = np.random.default_rng(5)
    store.index.remove(ids)
    store.index.add(ids, unit(rng, ids.size))  # same id set, wrong vectors
    store.save_index()
    store._closed = True
    store._writer.close()
    store, after = reopen(data_dir, kind, queries)
    assert store.index_status["action"] == "rebuilt"
    assert "differ" in store.index_status["reason"]
    assert after == before
    store.close()


def test_writes_after_last_save_are_recovered(tmp_path, kind):
    """A crash (no close) after more writes: SQLite has them, the index file does not."""
    rng = np.random.default_rng(2)
    data_dir = tmp_path / "d"
    store = Store(data_dir, dim=DIM, index_kind=kind, save_every=0)
    fill(store, rng, n_frames=3)
    store.save_index()
    fill(store, rng, n_frames=2)
    fid = store.get_frame(1).frame_id
    store.delete_frame(fid)
    queries = unit(rng, 3)
    expect = answers(store, queries)
    store._writer.close()  # simulated crash: no index save
    store, after = reopen(data_dir, kind, queries)
    assert store.index_status["action"] == "repaired"
    assert (store.index_status["added"], store.index_status["removed"]) == (6, 3)
    assert after[0] == expect
    store.close()


def test_periodic_save(tmp_path):
    rng = np.random.default_rng(3)
    store = Store(tmp_path / "d", dim=DIM, save_every=2)
    path = store.index_path
    fill(store, rng, n_frames=1)
    side = json.loads(store.index_meta_path.read_text())
    assert side["count"] == 0  # saved at creation, not yet after one write
    fill(store, rng, n_frames=1)
    assert json.loads(store.index_meta_path.read_text())["count"] == 6
    assert path.exists()
    store.close()


def test_rebuild_on_request_keeps_answers(populated, kind):
    data_dir, queries, before = populated
    store = Store(data_dir, dim=DIM, index_kind=kind, index_threads=1)
    old = store.index
    status = store.rebuild_index()
    assert status["action"] == "rebuilt" and status["added"] == 24
    assert store.index is not old
    assert answers(store, queries) == before[0]
    store.close()
