"""Store add / get / delete / search on a real SQLite file, atomicity and filters."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from aircode_server.store import (
    FrameRecord,
    ObjectRecord,
    PoseRecord,
    SearchFilters,
    Store,
    StoreError,
    StoreSchemaError,
    StoreValidationError,
)

DIM = 64


def unit(rng, n, dim=DIM):
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def objects(vectors, label="car"):
    return [
        ObjectRecord(region_index=i, bbox=[i, 2 * i, i + 10, 2 * i + 20], descriptor=v,
                     num_keypoints=10 + i, label=label, track_id=i, encoder_version="test-v1")
        for i, v in enumerate(vectors)
    ]


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "data", dim=DIM)
    yield s
    s.close()


def test_add_get_delete_roundtrip(store, tmp_path):
    rng = np.random.default_rng(0)
    vecs = unit(rng, 3)
    pose = PoseRecord((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    frame_id, object_ids = store.add_frame(
        FrameRecord("robot-a", "map-1", timestamp=12.5, pose=pose, width=640, height=480), objects(vecs)
    )
    assert len(object_ids) == 3 and len(set(object_ids)) == 3
    row = store.get_frame(frame_id)
    assert (row.robot_id, row.map_id, row.timestamp, row.width, row.height) == ("robot-a", "map-1", 12.5, 640, 480)
    assert row.pose == pose and row.created_at > 0
    assert [o.object_id for o in row.objects] == object_ids
    o = row.objects[1]
    assert (o.region_index, o.bbox, o.num_keypoints, o.label, o.track_id, o.encoder_version) == (
        1, (1.0, 2.0, 11.0, 22.0), 11, "car", 1, "test-v1")
    assert (o.frame_id, o.robot_id, o.map_id, o.timestamp, o.pose) == (frame_id, "robot-a", "map-1", 12.5, pose)

    rows = store.objects_by_id(object_ids + [10_000])
    assert sorted(rows) == object_ids
    stored = store.descriptors_by_id(object_ids)
    for oid, v in zip(object_ids, vecs):
        np.testing.assert_array_equal(stored[oid], v)  # BLOB round trip is bit exact

    hits = store.search(vecs, k=1)
    assert [h[0].object_id for h in hits] == object_ids
    assert all(h[0].score == pytest.approx(1.0, abs=1e-5) for h in hits)

    assert store.delete_frame(frame_id) is True
    assert store.delete_frame(frame_id) is False
    assert store.get_frame(frame_id) is None
    assert store.objects_by_id(object_ids) == {}
    assert store.search(vecs, k=3) == [[], [], []]
    # ON DELETE CASCADE removed the objects in SQLite, not just in the index.
    with sqlite3.connect(store.db_path) as conn:
        assert conn.execute("SELECT COUNT(*) FROM objects").fetchone()[0] == 0


def test_defaults_and_no_pose(store):
    rng = np.random.default_rng(1)
    frame_id, ids = store.add_frame(FrameRecord("r"), objects(unit(rng, 1)))
    row = store.get_frame(frame_id)
    assert row.map_id == "default" and row.pose is None
    assert row.timestamp == pytest.approx(row.created_at)  # server time when omitted
    frame_id2, ids2 = store.add_frame(FrameRecord("r"), [])
    assert ids2 == [] and store.get_frame(frame_id2).objects == []


def test_full_size_descriptors(tmp_path):
    rng = np.random.default_rng(2)
    with Store(tmp_path / "d") as s:  # default dim 2048, as the encoder outputs
        v = unit(rng, 2, 2048)
        _, ids = s.add_frame(FrameRecord("r"), objects(v))
        assert [h[0].object_id for h in s.search(v, 1)] == ids


def test_sqlite_settings(store):
    conn = store._reader()
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
    names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='index'")}
    assert {"frames_map_id", "frames_robot_id", "frames_timestamp", "objects_frame_id", "objects_encoder_version"} <= names


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(descriptor=np.ones(DIM + 1, np.float32)), r"shape \(65,\), expected \(64,\)"),
        (dict(descriptor=np.ones((1, DIM), np.float32)), r"shape \(1, 64\)"),
        (dict(descriptor=np.full(DIM, np.nan, np.float32)), "NaN"),
        (dict(descriptor=np.full(DIM, 3.0, np.float32)), "L2-normalised"),
        (dict(bbox=[0, 0, 1]), "4 values"),
        (dict(label=123), "label"),
        (dict(region_index=-1), "region_index"),
    ],
)
def test_invalid_object_leaves_no_frame(store, bad, match):
    rng = np.random.default_rng(3)
    good = objects(unit(rng, 2))
    fields = dict(region_index=5, bbox=[0, 0, 1, 1], descriptor=unit(rng, 1)[0])
    fields.update(bad)
    with pytest.raises(StoreValidationError, match=match):
        store.add_frame(FrameRecord("r", "m"), good + [ObjectRecord(**fields)])
    st = store.stats()
    assert (st["frames"], st["objects"], st["index_size"]) == (0, 0, 0)


def test_failure_mid_transaction_rolls_back(store, monkeypatch):
    """A failure after the frame row was inserted must roll the whole frame back."""
    rng = np.random.default_rng(4)
    store.add_frame(FrameRecord("r", "m"), objects(unit(rng, 1)))
    real = Store._insert_objects
    calls = []

    def flaky(self, conn, frame_id, objs, descs):
        calls.append(frame_id)
        if len(calls) == 2:  # the second frame's objects, after both frame rows exist
            raise sqlite3.OperationalError("disk I/O error (simulated)")
        return real(self, conn, frame_id, objs, descs)

    monkeypatch.setattr(Store, "_insert_objects", flaky)
    with pytest.raises(sqlite3.OperationalError):
        store.add_frames([(FrameRecord("r", "m"), objects(unit(rng, 3))), (FrameRecord("r", "m"), objects(unit(rng, 2)))])
    monkeypatch.setattr(Store, "_insert_objects", real)
    st = store.stats()
    assert (st["frames"], st["objects"], st["index_size"]) == (1, 1, 1)
    # The store keeps working and ids continue after the rolled-back ones.
    frame_id, ids = store.add_frame(FrameRecord("r", "m"), objects(unit(rng, 2)))
    assert store.get_frame(frame_id) is not None and len(ids) == 2


def test_index_failure_undoes_the_commit(store, monkeypatch):
    rng = np.random.default_rng(5)

    def boom(ids, vectors):
        raise MemoryError("simulated")

    monkeypatch.setattr(store.index, "add", boom)
    with pytest.raises(MemoryError):
        store.add_frame(FrameRecord("r"), objects(unit(rng, 2)))
    assert store.stats()["frames"] == 0


def test_bulk_add_frames_is_one_transaction(store):
    rng = np.random.default_rng(6)
    items = [(FrameRecord("r", f"m{i % 2}", timestamp=float(i)), objects(unit(rng, 2))) for i in range(5)]
    out = store.add_frames(items)
    assert [len(ids) for _, ids in out] == [2] * 5
    assert [store.get_frame(f).timestamp for f, _ in out] == [0.0, 1.0, 2.0, 3.0, 4.0]
    bad = items[:2] + [(FrameRecord("r"), [ObjectRecord(0, [0, 0, 1, 1], np.zeros(3, np.float32))])]
    with pytest.raises(StoreValidationError):
        store.add_frames(bad)
    assert store.stats()["frames"] == 5
    assert store.add_frames([]) == []


def test_stats(store):
    rng = np.random.default_rng(7)
    store.add_frame(FrameRecord("r", "a"), objects(unit(rng, 2)))
    store.add_frame(FrameRecord("r", "a"), objects(unit(rng, 1)))
    fid, _ = store.add_frame(FrameRecord("r", "b"), objects(unit(rng, 3)))
    store.delete_frame(fid)
    st = store.stats()
    assert st.pop("index_memory_bytes") >= 3 * DIM * 4
    assert st.pop("filter_memory_bytes") > 0
    assert st.pop("index_status")["action"] == "created"
    assert st == {
        "maps": 2, "frames": 2, "objects": 3, "index_size": 3, "index_type": "flat", "index_active": "flat",
        "index_switching": False, "index_tombstones": 0,
        "per_map": {"a": {"frames": 2, "objects": 3}, "b": {"frames": 0, "objects": 0}},
        "per_encoder": {"test-v1": 3},
    }


def _filter_fixture(store, rng):
    """12 frames over 2 maps, 2 robots, timestamps 0..11; 4 objects each."""
    meta = {}
    for t in range(12):
        frame = FrameRecord(robot_id=f"r{t % 2}", map_id=f"m{(t // 2) % 2}", timestamp=float(t))
        fid, ids = store.add_frame(frame, objects(unit(rng, 4)))
        for oid in ids:
            meta[oid] = (fid, frame)
    return meta


@pytest.mark.parametrize(
    "filters, keep",
    [
        (SearchFilters(map_id="m1"), lambda fid, f: f.map_id == "m1"),
        (SearchFilters(robot_id="r0"), lambda fid, f: f.robot_id == "r0"),
        (SearchFilters(time_min=3.0, time_max=7.0), lambda fid, f: 3.0 <= f.timestamp <= 7.0),
        (SearchFilters(time_max=2.0), lambda fid, f: f.timestamp <= 2.0),
        (SearchFilters(exclude_frame_ids=[1, 2, 3, 4, 5, 6]), lambda fid, f: fid > 6),
        (SearchFilters(map_ids=("m1", "nowhere")), lambda fid, f: f.map_id == "m1"),
        (SearchFilters(map_id="m0", map_ids=("m0", "m1"), time_min=4.0), lambda fid, f: f.map_id == "m0" and f.timestamp >= 4.0),
        (SearchFilters(map_id="m0", robot_id="r1", exclude_frame_ids=[2]),
         lambda fid, f: f.map_id == "m0" and f.robot_id == "r1" and fid != 2),
    ],
)
def test_filters_inside_the_search(store, filters, keep):
    rng = np.random.default_rng(8)
    meta = _filter_fixture(store, rng)
    allowed = {oid for oid, (fid, f) in meta.items() if keep(fid, f)}
    assert 0 < len(allowed) < len(meta)
    queries = unit(rng, 5)
    k = min(8, len(allowed))
    results = store.search(queries, k, filters)
    for hits in results:
        assert len(hits) == k, "k allowed objects exist, so k must come back"
        assert {h.object_id for h in hits} <= allowed
        assert [h.score for h in hits] == sorted((h.score for h in hits), reverse=True)
    # Same answer as brute force over the allowed objects only.
    ids = np.array(sorted(allowed))
    vecs = np.stack([store.descriptors_by_id(ids.tolist())[i] for i in ids])
    expect = ids[np.argsort(-(queries @ vecs.T), axis=1)[:, :k]]
    assert [[h.object_id for h in hits] for hits in results] == expect.tolist()
    # Asking for more than exist returns exactly what exists.
    assert all(len(h) == len(allowed) for h in store.search(queries, len(meta), filters))


def test_filter_matching_nothing(store):
    rng = np.random.default_rng(9)
    _filter_fixture(store, rng)
    assert store.search(unit(rng, 2), 3, SearchFilters(map_id="nowhere")) == [[], []]
    assert store.search(unit(rng, 1), 3, SearchFilters(time_min=100.0)) == [[]]
    assert store.search(unit(rng, 1), 3, SearchFilters(map_ids=())) == [[]]
    assert store.search(unit(rng, 1), 3, SearchFilters(map_id="m0", map_ids=("m1",))) == [[]]


def test_search_bad_input(store):
    with pytest.raises(StoreValidationError, match=r"\(m, 64\).*\(64,\)"):
        store.search(np.zeros(DIM, np.float32), 1)
    with pytest.raises(StoreValidationError, match="k must be"):
        store.search(np.zeros((1, DIM), np.float32), 0)


def test_hits_missing_from_sqlite_are_dropped(store):
    rng = np.random.default_rng(10)
    v = unit(rng, 2)
    _, ids = store.add_frame(FrameRecord("r"), objects(v))
    # Simulate an index that is ahead of SQLite (e.g. between a delete's commit and
    # its index removal): a stray vector that SQLite does not know.
    with store._index_lock.write():
        store.index.add(np.array([999]), v[:1])
    hits = store.search(v[:1], 3)[0]
    assert [h.object_id for h in hits] == [ids[0], ids[1]]


def test_reopen_dim_mismatch_and_closed_store(tmp_path):
    s = Store(tmp_path / "d", dim=DIM)
    s.close()
    s.close()  # idempotent
    with pytest.raises(StoreError, match="closed"):
        s.search(np.zeros((1, DIM), np.float32), 1)
    with pytest.raises(StoreSchemaError, match="64-d"):
        Store(tmp_path / "d", dim=32)
    with pytest.raises(TypeError, match="unknown Store options"):
        Store(tmp_path / "d", dim=DIM, bogus=1)


def test_newer_schema_is_refused(tmp_path):
    Store(tmp_path / "d", dim=DIM).close()
    with sqlite3.connect(tmp_path / "d" / "aircode.sqlite3") as conn:
        conn.execute("PRAGMA user_version = 99")
    with pytest.raises(StoreSchemaError, match="newer"):
        Store(tmp_path / "d", dim=DIM)


def test_store_and_query_do_not_import_torch(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "import aircode_server.query\n"
        "assert 'faiss' not in sys.modules, 'query must stay pure'\n"
        "from aircode_server.store import Store, FrameRecord\n"
        "with Store(sys.argv[1], dim=8) as s: s.add_frame(FrameRecord('r'), [])\n"
        "bad = [m for m in ('torch', 'fastapi', 'pydantic') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {"PYTHONPATH": f"{root / 'schemas'}:{root / 'server'}", "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "data")], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def test_a_version_1_store_migrates_and_counts_objects_per_encoder(tmp_path):
    from aircode_server.store.schema import MIGRATIONS
    from aircode_server.store.store import DB_FILENAME

    rng = np.random.default_rng(3)
    with Store(tmp_path / "data", dim=DIM) as s:
        s.add_frame(FrameRecord("r"), objects(unit(rng, 2)))
        s.add_frame(FrameRecord("r"), [ObjectRecord(0, [0, 0, 5, 5], unit(rng, 1)[0], encoder_version="old-v0")])
    # Take the file back to version 1, as a server before the per-encoder index wrote it.
    conn = sqlite3.connect(tmp_path / "data" / DB_FILENAME)
    conn.execute("DROP INDEX objects_encoder_version")
    conn.execute("PRAGMA user_version = 1")
    conn.commit()
    conn.close()
    assert 1 in MIGRATIONS
    with Store(tmp_path / "data", dim=DIM) as s:
        conn = s._reader()
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
        assert s.stats()["per_encoder"] == {"test-v1": 2, "old-v0": 1}
        plan = " ".join(str(r[-1]) for r in conn.execute(
            "EXPLAIN QUERY PLAN SELECT encoder_version, COUNT(*) FROM objects GROUP BY encoder_version"))
        assert "COVERING INDEX objects_encoder_version" in plan  # never reads the descriptor blobs
        assert len(s.search(unit(rng, 1), 5)[0]) == 3  # the data is intact


def test_encoder_filter_keeps_other_weights_out_of_the_search(tmp_path):
    """Descriptors of other weights are filtered inside the search (k still comes back),
    across a reopen (the column is rebuilt from SQLite's index), and a filter that every
    object passes is dropped so the unfiltered search path stays."""
    rng = np.random.default_rng(12)
    new_vecs, old_vecs = unit(rng, 6), unit(rng, 6)

    def recs(vecs, version):
        return [ObjectRecord(i, [0, 0, 5, 5], v, encoder_version=version) for i, v in enumerate(vecs)]

    only_new = SearchFilters(encoder_versions=("new-v2",))
    with Store(tmp_path / "data", dim=DIM) as s:
        s.add_frame(FrameRecord("r"), recs(new_vecs[:3], "new-v2"))
        old_frame, old_ids = s.add_frame(FrameRecord("r"), recs(old_vecs, "old-v1"))
        s.add_frame(FrameRecord("r"), recs(new_vecs[3:], "new-v2"))
    for reopen in range(2):
        with Store(tmp_path / "data", dim=DIM) as s:
            hits = s.search(old_vecs, 6, only_new)
            assert all(len(h) == 6 for h in hits)
            assert not {h.object_id for hs in hits for h in hs} & set(old_ids)
            # Unfiltered, each old vector finds itself first.
            assert [hs[0].object_id for hs in s.search(old_vecs, 1)] == old_ids
            assert s.search(old_vecs[:1], 3, SearchFilters(encoder_versions=("unknown",))) == [[]]
            both = s.search(old_vecs[:1], 12, SearchFilters(encoder_versions=("new-v2", "old-v1")))
            assert len(both[0]) == 12
            assert s._filter_mask(SearchFilters(encoder_versions=("new-v2", "old-v1"))) == (None, None)
            if reopen:
                s.delete_frames([old_frame])
                assert s._filter_mask(only_new) == (None, None)  # every object passes now
                assert len(s.search(old_vecs[:1], 20, only_new)[0]) == 6


def test_delete_map_removes_its_frames_objects_and_index_entries(tmp_path):
    rng = np.random.default_rng(5)
    keep, doomed = unit(rng, 2), unit(rng, 3)
    with Store(tmp_path / "d", dim=DIM) as store:
        kept_id, kept_objects = store.add_frame(FrameRecord("r", "keep"), objects(keep))
        doomed_ids = [store.add_frame(FrameRecord("r", "doomed"), objects(doomed[i : i + 2]))[0] for i in (0, 2)]
        assert store.delete_map("doomed") == (2, 3)
        assert store.delete_map("doomed") is None and store.delete_map("never") is None
        assert all(store.get_frame(f) is None for f in doomed_ids)
        assert [r.frame_id for r, _ in store.list_frames()] == [kept_id]
        stats = store.stats()
        assert (stats["maps"], stats["frames"], stats["objects"], stats["index_size"]) == (1, 1, 2, 2)
        assert {h.object_id for hs in store.search(doomed, k=5) for h in hs} == set(kept_objects)
    with Store(tmp_path / "d", dim=DIM) as store:  # reopened: SQLite and the saved index agree
        assert store.stats()["index_size"] == 2 and store.index_status["action"] == "loaded"
        assert store.get_frame(kept_id) is not None
