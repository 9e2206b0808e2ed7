"""Request ids, JSON access log, /metrics, /readyz, and online backup + restore."""

from __future__ import annotations

import json
import re
import sqlite3
import tarfile
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from aircode_client import Client
from aircode_server.samples import changed_view, encode_jpeg, render_scene
from conftest import ServerProcess, ops_server_env, run_cli

DIM = 2048


@pytest.fixture(scope="module")
def scenes():
    return [render_scene(s) for s in range(3)]


@pytest.fixture(scope="module")
def live(tmp_path_factory, scenes):
    srv = ServerProcess(tmp_path_factory.mktemp("ops") / "data", extra_env=ops_server_env()).start()
    db = Client(srv.url, timeout=60)
    for i, sc in enumerate(scenes):
        db.add_frame(encode_jpeg(sc.image), robot_id="r", map_id="lab", pose=sc.pose, timestamp=10.0 + i,
                     regions=[{"bbox": b} for b in sc.boxes])
    yield srv, db
    db.close()
    srv.stop()


# ---- request ids and access log ---------------------------------------------------------------
def test_request_id_is_echoed_or_made(live):
    srv, db = live
    r = httpx.get(srv.url + "/healthz", headers={"X-Request-ID": "robot7-frame-000123"})
    assert r.headers["x-request-id"] == "robot7-frame-000123"
    made = httpx.get(srv.url + "/healthz").headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", made)
    assert httpx.get(srv.url + "/healthz").headers["x-request-id"] != made
    # A header that is not a sane token (log injection, huge) is replaced, not echoed.
    r = httpx.get(srv.url + "/healthz", headers={"X-Request-ID": "a b\tc" + "x" * 300})
    assert re.fullmatch(r"[0-9a-f]{32}", r.headers["x-request-id"])
    # Error responses carry it too.
    r = httpx.get(srv.url + "/v1/frames/999999", headers={"X-Request-ID": "missing-frame"})
    assert r.status_code == 404 and r.headers["x-request-id"] == "missing-frame"


def test_one_json_log_line_per_request(live):
    srv, db = live
    httpx.get(srv.url + "/v1/frames/424242", headers={"X-Request-ID": "log-check-1"})
    httpx.get(srv.url + "/v1/stats", headers={"X-Request-ID": "log-check-2"})

    def request_lines() -> list[dict]:
        lines = []
        for raw in srv.log.read_text().splitlines():
            try:
                rec = json.loads(raw)
            except ValueError:
                continue
            if rec.get("event") == "request" and rec.get("request_id", "").startswith("log-check-"):
                lines.append(rec)
        return lines

    # The server writes a request's line after the response has gone out, so the client can
    # read the file first (seen on a loaded machine): wait for the lines, do not time them.
    deadline = time.monotonic() + 10
    lines = request_lines()
    while len(lines) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
        lines = request_lines()
    by_id = {r["request_id"]: r for r in lines}
    assert set(by_id) == {"log-check-1", "log-check-2"} and len(lines) == 2
    miss = by_id["log-check-1"]
    assert miss["method"] == "GET" and miss["path"] == "/v1/frames/424242"
    assert miss["route"] == "/v1/frames/{frame_id}" and miss["status"] == 404
    assert isinstance(miss["duration_ms"], float) and miss["duration_ms"] >= 0
    assert by_id["log-check-2"]["status"] == 200 and by_id["log-check-2"]["level"] == "info"


# ---- metrics and readiness --------------------------------------------------------------------
def _metric(text: str, name: str, **labels) -> float | None:
    for line in text.splitlines():
        if line.startswith("#") or not line.startswith(name):
            continue
        m = re.fullmatch(r"([a-zA-Z_:][a-zA-Z0-9_:]*)(\{(.*)\})? (\S+)", line)
        if not m or m.group(1) != name:
            continue
        got = dict(re.findall(r'(\w+)="([^"]*)"', m.group(3) or ""))
        if all(got.get(k) == v for k, v in labels.items()):
            return float(m.group(4))
    return None


def test_metrics_after_some_requests(live, scenes):
    srv, db = live
    before = httpx.get(srv.url + "/metrics").text
    n_before = _metric(before, "aircode_http_requests_total", method="GET", route="/v1/frames/{frame_id}", status="404") or 0
    enc_before = _metric(before, "aircode_encoder_seconds_count") or 0
    for fid in (91, 92, 93):
        httpx.get(srv.url + f"/v1/frames/{fid}")
    db.query_objects(scenes[0].image, regions=[{"bbox": scenes[0].boxes[0]}], k=2, min_score=-1.0)
    httpx.get(srv.url + "/no/such/route")
    r = httpx.get(srv.url + "/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    for name in ("aircode_http_requests_total", "aircode_http_request_duration_seconds_bucket",
                 "aircode_http_request_duration_seconds_count", "aircode_http_requests_in_progress",
                 "aircode_encoder_seconds_bucket", "aircode_objects_stored", "aircode_index_size",
                 "aircode_frames_stored", "aircode_ready"):
        assert f"\n{name}" in text, name
    # Counted by route template (not raw path) and status.
    assert _metric(text, "aircode_http_requests_total", method="GET", route="/v1/frames/{frame_id}", status="404") == n_before + 3
    assert _metric(text, "aircode_http_requests_total", method="GET", route="<unmatched>", status="404") >= 1
    assert "/v1/frames/91" not in text
    assert _metric(text, "aircode_http_request_duration_seconds_count", method="POST", route="/v1/query/objects", status="200") >= 1
    assert _metric(text, "aircode_encoder_seconds_count") >= enc_before + 1
    stats = db.stats()
    assert _metric(text, "aircode_objects_stored") == stats.objects == 9
    assert _metric(text, "aircode_index_size") == stats.index_size
    assert _metric(text, "aircode_frames_stored") == stats.frames
    assert _metric(text, "aircode_ready") == 1.0


def test_readyz_when_loaded(live):
    srv, db = live
    r = httpx.get(srv.url + "/readyz")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ready" and body["weights"] == db.health().weights


def test_readyz_is_503_until_the_lifespan_loaded_the_service(tmp_path):
    from aircode_server.app import create_app
    from aircode_server.config import Settings

    app = create_app(Settings(data_dir=tmp_path / "d", allow_untrained=True))
    client = TestClient(app)  # not entered: the lifespan has not run, nothing is loaded
    r = client.get("/readyz")
    assert r.status_code == 503
    assert r.json()["error"]["code"] == "not_ready" and r.json()["status"] == "starting"
    assert "x-request-id" in r.headers
    metrics = client.get("/metrics").text
    assert _metric(metrics, "aircode_ready") == 0.0

    from aircode_server.observability import mark_ready, mark_stopping

    class _Svc:
        weights_id, keypoints_name = "w", "sift"

        def stats(self):
            return {"objects": 7, "frames": 2, "index_size": 7}

    app.state.service = _Svc()  # what the lifespan does before it marks the app ready
    assert client.get("/readyz").status_code == 503
    mark_ready(app, app.state.service)
    assert client.get("/readyz").status_code == 200
    assert _metric(client.get("/metrics").text, "aircode_objects_stored") == 7
    mark_stopping(app)
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["status"] == "stopping"


# ---- backup and restore -----------------------------------------------------------------------
def _answers(db: Client, scenes):
    out = []
    for i, sc in enumerate(scenes):
        view = changed_view(sc, seed=300 + i)
        res = db.query_objects(view.image, regions=[{"bbox": b} for b in view.boxes], k=3, min_score=-1.0, map_id="lab")
        out.append([[(m.object_id, round(m.score, 4)) for m in o.matches] for o in res.objects])
        reloc = db.relocalize(view.image, regions=[{"bbox": b} for b in view.boxes], top_n=3, min_score=-1.0, map_id="lab")
        out.append([(c.frame_id, round(c.score, 4)) for c in reloc.candidates])
    return out


def test_backup_while_serving_then_restore_gives_same_answers(live, scenes, tmp_path):
    srv, db = live
    expected = _answers(db, scenes)
    stop = threading.Event()
    written = []

    def ingest():
        # Writes to another map while the backup runs: the copy must hold whole frames only.
        rng = np.random.default_rng(5)
        with Client(srv.url, timeout=60) as w:
            while not stop.is_set():
                vecs = rng.normal(size=(2, DIM)).astype(np.float32)
                vecs /= np.linalg.norm(vecs, axis=1, keepdims=True)
                res = w.add_descriptors(vecs, [{"robot_id": "w", "map_id": "noise",
                                                "regions": [{"bbox": [0, 0, 4, 4]}, {"bbox": [1, 1, 5, 5]}]}])
                written.append(res.frames[0].frame_id)

    t = threading.Thread(target=ingest)
    t.start()
    try:
        while len(written) < 3:
            stop.wait(0.05)
        out_dir = tmp_path / "snap"
        out = run_cli("backup", "--data-dir", str(srv.data_dir), "--out", str(out_dir))
        tar = tmp_path / "snap.tar"
        out_tar = run_cli("backup", "--data-dir", str(srv.data_dir), "--out", str(tar))
    finally:
        stop.set()
        t.join(timeout=60)
    assert out.returncode == 0, out.stderr
    assert out_tar.returncode == 0, out_tar.stderr
    manifest = json.loads((out_dir / "manifest.json").read_text())
    index_files = {f.name for f in srv.data_dir.glob("index.*")}
    assert index_files, "the server saved no index file"
    assert {"aircode.sqlite3"} | index_files <= set(manifest["files"])
    assert manifest["database"]["objects"] == 9 + 2 * (manifest["database"]["frames"] - 3)
    with tarfile.open(tar) as tf:
        assert "manifest.json" in tf.getnames()
    assert written, "the concurrent writer did not run"

    # Restoring into a non-empty dir is refused without --force.
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "something").write_text("x")
    refused = run_cli("restore", "--from", str(out_dir), "--data-dir", str(busy))
    assert refused.returncode == 1 and "--force" in refused.stderr
    assert (busy / "something").read_text() == "x" and not (busy / "aircode.sqlite3").exists()

    for source, name in ((out_dir, "from-dir"), (tar, "from-tar")):
        target = tmp_path / name
        res = run_cli("restore", "--from", str(source), "--data-dir", str(target))
        assert res.returncode == 0, res.stderr
        restored = ServerProcess(target, extra_env=ops_server_env()).start()
        try:
            with Client(restored.url, timeout=60) as rdb:
                st = rdb.stats()
                assert st.per_map["lab"] == {"frames": 3, "objects": 9}
                noise = st.per_map.get("noise", {"frames": 0, "objects": 0})
                assert noise["objects"] == 2 * noise["frames"], "half-written frame in the backup"
                assert st.index_size == st.objects
                assert _answers(rdb, scenes) == expected
        finally:
            restored.stop()


def test_backup_and_restore_api_without_a_server(tmp_path):
    from aircode_server.backup import BackupError, backup, restore
    from aircode_server.store import FrameRecord, ObjectRecord, SearchFilters, Store

    rng = np.random.default_rng(0)
    vecs = rng.normal(size=(4, DIM)).astype(np.float32)
    vecs /= np.linalg.norm(vecs, axis=1, keepdims=True)
    src = tmp_path / "src"
    with Store(src, dim=DIM) as store:
        for v in vecs:
            store.add_frame(FrameRecord(robot_id="r", map_id="m"), [ObjectRecord(0, (0, 0, 1, 1), v)])
        expected = store.search(vecs, 2, SearchFilters())
    with pytest.raises(BackupError, match="no database"):
        backup(tmp_path / "nothing-here", tmp_path / "x")
    manifest = backup(src, tmp_path / "b.tar.gz")
    assert manifest["database"]["frames"] == 4
    with pytest.raises(BackupError, match="already exists"):
        backup(src, tmp_path / "b.tar.gz")
    restore(tmp_path / "b.tar.gz", tmp_path / "dst")
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir()), "temp files left behind"
    with Store(tmp_path / "dst", dim=DIM) as store:
        assert store.index_status["action"] == "loaded"
        assert store.search(vecs, 2, SearchFilters()) == expected
    # --force replaces the database, its WAL and the index of a used data dir.
    with Store(tmp_path / "dst", dim=DIM) as store:
        store.add_frame(FrameRecord(robot_id="r", map_id="m"), [ObjectRecord(0, (0, 0, 1, 1), vecs[0])])
    with pytest.raises(BackupError, match="not empty"):
        restore(tmp_path / "b.tar.gz", tmp_path / "dst")
    restore(tmp_path / "b.tar.gz", tmp_path / "dst", force=True)
    with Store(tmp_path / "dst", dim=DIM) as store:
        assert store.stats()["frames"] == 4


def test_restore_rejects_a_corrupt_backup(tmp_path):
    from aircode_server.backup import BackupError, backup, restore
    from aircode_server.store import FrameRecord, ObjectRecord, Store

    v = np.zeros(DIM, np.float32)
    v[0] = 1.0
    with Store(tmp_path / "src", dim=DIM) as store:
        store.add_frame(FrameRecord(robot_id="r"), [ObjectRecord(0, (0, 0, 1, 1), v)])
    backup(tmp_path / "src", tmp_path / "snap")
    db = tmp_path / "snap" / "aircode.sqlite3"
    data = bytearray(db.read_bytes())
    data[-100] ^= 0xFF
    db.write_bytes(bytes(data))
    with pytest.raises(BackupError, match="checksum"):
        restore(tmp_path / "snap", tmp_path / "dst")
    assert not (tmp_path / "dst" / "aircode.sqlite3").exists()
    # The source database was opened read-only and is untouched.
    conn = sqlite3.connect(tmp_path / "src" / "aircode.sqlite3")
    assert conn.execute("SELECT COUNT(*) FROM objects").fetchone()[0] == 1
    conn.close()


def test_graceful_shutdown_finishes_in_flight_requests_and_saves_the_index(tmp_path, scenes):
    """SIGTERM while an upload is still arriving: the request completes, then the index is saved."""
    import time

    from aircode_server.samples import encode_png

    srv = ServerProcess(tmp_path / "data", extra_env=ops_server_env()).start()
    sc = scenes[0]
    files_meta = json.dumps({"robot_id": "r", "map_id": "lab", "regions": [{"bbox": b} for b in sc.boxes]})
    boundary = "gracefulboundary"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"metadata\"\r\n\r\n{files_meta}\r\n"
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"f.png\"\r\n"
            "Content-Type: image/png\r\n\r\n").encode() + encode_png(sc.image) + f"\r\n--{boundary}--\r\n".encode()
    started = threading.Event()

    def slow_body():
        step = len(body) // 10 + 1
        for i in range(0, len(body), step):
            yield body[i:i + step]
            started.set()
            time.sleep(0.15)

    result = {}

    def send():
        try:
            result["r"] = httpx.post(srv.url + "/v1/frames", content=slow_body(), timeout=60,
                                     headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
        except httpx.HTTPError as exc:  # reported below
            result["exc"] = exc

    t = threading.Thread(target=send)
    t.start()
    started.wait(10)
    time.sleep(0.2)
    srv.proc.terminate()  # SIGTERM, as docker stop / systemd send it
    t.join(60)
    rc = srv.proc.wait(60)
    assert "exc" not in result, result.get("exc")
    assert result["r"].status_code == 201, result["r"].text
    # uvicorn re-raises the captured SIGTERM after its graceful shutdown has run.
    assert rc in (0, -15), rc
    (side_path,) = (tmp_path / "data").glob("index.*.json")  # the store's index side file, whatever its kind
    side = json.loads(side_path.read_text())
    import sqlite3 as _sq

    conn = _sq.connect(tmp_path / "data" / "aircode.sqlite3")
    n_objects = conn.execute("SELECT COUNT(*) FROM objects").fetchone()[0]
    conn.close()
    assert n_objects == len(result["r"].json()["objects"]) == 3
    assert side["count"] == n_objects, "index not saved at shutdown"
    log = srv.log.read_text()
    assert "index saved" in log
    srv.stop()


def test_objects_of_other_weights_are_counted_and_warned_about(tmp_path):
    """A store kept across a weights upgrade: /healthz and /v1/stats say how many stored
    descriptors the loaded weights did not make, and the server warns at start."""
    from aircode_server.store import FrameRecord, ObjectRecord, Store

    rng = np.random.default_rng(0)
    vectors = rng.standard_normal((3, DIM)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    with Store(tmp_path / "data", dim=DIM) as store:
        store.add_frame(FrameRecord("r", "lab"), [
            ObjectRecord(i, [0, 0, 10, 10], v, encoder_version="aircode-sift128-000000000000") for i, v in enumerate(vectors)
        ])
    srv = ServerProcess(tmp_path / "data", extra_env=ops_server_env()).start()
    try:
        with Client(srv.url, timeout=60) as db:
            health = db.health()
            assert health.objects == 3 and health.objects_other_encoders == 3
            db.add_frame(encode_jpeg(render_scene(0).image), robot_id="r", map_id="lab", timestamp=1.0,
                         regions=[{"bbox": b} for b in render_scene(0).boxes])
            health, stats = db.health(), db.stats()
            assert health.objects_other_encoders == 3 and health.objects > 3
            assert stats.per_encoder == {"aircode-sift128-000000000000": 3, health.object_encoder: health.objects - 3}
            # Queries search only this server's descriptors: an old one's own vector does
            # not find it, and the k answers are all of this server's weights.
            own = db.add_descriptors(vectors[:1], [{"robot_id": "r", "map_id": "lab", "regions": [{"bbox": [0, 0, 9, 9]}]}])
            own_id = own.frames[0].objects[0].object_id
            (found,) = db.search_descriptors(vectors, k=4, min_score=-1.0).results[:1]
            assert found[0].object_id == own_id and found[0].score > 0.999
            old_ids = {o.object_id for o in db.get_frame(1).objects}
            results = db.search_descriptors(vectors, k=4, min_score=-1.0).results
            assert all(len(r) == 4 for r in results)
            assert not {m.object_id for r in results for m in r} & old_ids
    finally:
        srv.stop()
    log = srv.log.read_text()
    assert "3 stored objects were encoded by other encoders (aircode-sift128-000000000000: 3)" in log


def test_region_less_frames_described_otherwise_are_counted_and_not_searched(tmp_path):
    """The weights id does not say how a region-less frame was described (its image scales and
    pooling boxes), so such a frame's descriptor is stored under the server's ``frame_encoder``.
    Served with other frame scales, the same weights count it as another encoder's: /healthz and
    the start log say so, queries skip it, and the bulk API refuses the old frame encoder."""
    from aircode_client import AirCodeAPIError

    scene = render_scene(0)
    jpeg = encode_jpeg(scene.image)
    one_scale = ops_server_env(AIRCODE_FRAME_SCALES="[1]")
    srv = ServerProcess(tmp_path / "data", extra_env=one_scale).start()
    try:
        with Client(srv.url, timeout=60) as db:
            health = db.health()
            assert health.frame_encoder == f"{health.weights}+frames:scales=1;pool=2x2@0.7,3x3@0.4"
            whole = db.add_frame(jpeg, robot_id="r", map_id="lab", timestamp=1.0)
            boxed = db.add_frame(jpeg, robot_id="r", map_id="lab", timestamp=2.0,
                                 regions=[{"bbox": b} for b in scene.boxes])
            (whole_obj,) = db.get_frame(whole.frame_id).objects
            assert whole_obj.encoder_version == health.frame_encoder
            assert {o.encoder_version for o in db.get_frame(boxed.frame_id).objects} == {health.object_encoder}
            assert db.health().objects_other_encoders == 0
            found = db.relocalize(jpeg, min_score=-1.0).candidates
            assert found[0].frame_id == whole.frame_id and found[0].score > 0.999
            old_frame_encoder = health.frame_encoder
    finally:
        srv.stop()

    srv = ServerProcess(tmp_path / "data", extra_env=ops_server_env(AIRCODE_FRAME_SCALES="[1, 0.5]")).start()
    try:
        with Client(srv.url, timeout=60) as db:
            health = db.health()
            assert health.weights in old_frame_encoder and health.frame_encoder != old_frame_encoder
            assert health.objects_other_encoders == 1
            assert db.stats().per_encoder == {old_frame_encoder: 1, health.object_encoder: len(scene.boxes)}
            # The old region-less frame is not searched; the boxed frame's objects still are.
            found = db.relocalize(jpeg, min_score=-1.0, top_n=5).candidates
            assert found and whole.frame_id not in {c.frame_id for c in found}
            assert {c.frame_id for c in found} == {boxed.frame_id}
            with pytest.raises(AirCodeAPIError) as refused:
                db.add_descriptors(np.eye(1, DIM, dtype=np.float32), [{"robot_id": "r", "regions": [{"bbox": [0, 0, 9, 9]}]}],
                                   encoder_version=old_frame_encoder)
            assert refused.value.status == 409 and health.frame_encoder in refused.value.message
            added = db.add_descriptors(np.eye(1, DIM, dtype=np.float32), [{"robot_id": "r", "regions": [{"bbox": [0, 0, 9, 9]}]}],
                                       encoder_version=health.frame_encoder)
            assert db.get_frame(added.frames[0].frame_id).objects[0].encoder_version == health.frame_encoder
            assert db.health().objects_other_encoders == 1
    finally:
        srv.stop()
    assert f"1 stored objects were encoded by other encoders ({old_frame_encoder}: 1)" in srv.log.read_text()
