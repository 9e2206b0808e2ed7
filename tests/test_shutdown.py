"""Graceful shutdown: SIGTERM lets in-flight requests finish, and the index is saved.

A slow ingest (a large frame with 120 regions, a few seconds of encoding) and a revisit
query are in flight when the server gets SIGTERM. Both must complete (201 / 200), the
process must end only after closing the store, and on restart the store must *load* the
saved index file (not repair or rebuild it from SQLite) with the new frame's objects in it.
"""

from __future__ import annotations

import json
import signal
import threading
import time

import httpx
import pytest

from aircode_client import Client
from aircode_server.samples import encode_jpeg, render_scene
from conftest import ServerProcess, ops_server_env

pytestmark = pytest.mark.integration


def _regions(boxes, n):
    # Many slightly different boxes around the scene's textured objects: every one has
    # plenty of key-points, so the encoder cannot skip them and the ingest stays slow.
    out = []
    for i in range(n):
        x0, y0, x1, y1 = boxes[i % len(boxes)]
        j = float((i // len(boxes)) % 12)
        out.append({"bbox": [x0 - j, y0 - j, x1 + j, y1 + j]})
    return out


def _in_progress(url: str) -> float:
    text = httpx.get(url + "/metrics", timeout=5).text
    for line in text.splitlines():
        if line.startswith("aircode_http_requests_in_progress "):
            return float(line.split()[1])
    raise AssertionError("no aircode_http_requests_in_progress gauge in /metrics")


def _store_log(path) -> list[str]:
    msgs = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("logger", "").startswith("aircode_server"):
            msgs.append(rec.get("msg", ""))
    return msgs


def test_sigterm_finishes_in_flight_requests_and_saves_the_index(tmp_path):
    data_dir = tmp_path / "data"
    env = ops_server_env()
    scene = render_scene(11, 1280, 960, 7)
    jpeg = encode_jpeg(scene.image)
    regions = _regions(scene.boxes, 120)

    srv = ServerProcess(data_dir, extra_env=env).start()
    results: dict[str, object] = {}

    def ingest():
        with Client(srv.url, timeout=120) as db:
            try:
                results["ingest"] = db.add_frame(jpeg, robot_id="r1", pose=scene.pose, regions=regions)
            except Exception as exc:  # noqa: BLE001 - the assertion below reports it
                results["ingest"] = exc

    def revisit():
        with Client(srv.url, timeout=120) as db:
            try:
                results["revisit"] = db.query_objects(jpeg, regions=regions, k=3)
            except Exception as exc:  # noqa: BLE001
                results["revisit"] = exc

    try:
        threads = [threading.Thread(target=ingest), threading.Thread(target=revisit)]
        started = time.monotonic()
        for t in threads:
            t.start()
        # Both requests in the server (the scrape itself is the third), then into the encoder.
        while _in_progress(srv.url) < 3:
            assert time.monotonic() - started < 30, "the requests never reached the server"
            time.sleep(0.02)
        time.sleep(0.1)
        assert all(t.is_alive() for t in threads), "the requests finished before SIGTERM; make them slower"
        srv.proc.send_signal(signal.SIGTERM)
        sent_at = time.monotonic()
        for t in threads:
            t.join(timeout=90)
        code = srv.proc.wait(timeout=60)
    finally:
        srv.stop()
    ingest_result, revisit_result = results.get("ingest"), results.get("revisit")
    assert not isinstance(ingest_result, Exception) and ingest_result is not None, ingest_result
    assert not isinstance(revisit_result, Exception) and revisit_result is not None, revisit_result
    assert len(ingest_result.objects) == 120, ingest_result.skipped
    assert len(revisit_result.objects) == 120
    # uvicorn >= 0.29 re-raises the captured SIGTERM once its graceful shutdown is done, so
    # "terminated by SIGTERM" is the normal end; the log lines say the shutdown was clean.
    assert code in (0, -signal.SIGTERM), f"server exited with {code} after SIGTERM"
    shutdown_log = _store_log(srv.log)
    assert any("index saved" in m for m in shutdown_log), shutdown_log[-10:]
    assert "Application shutdown complete." in srv.log.read_text()
    # The saved index file already holds the frame (its sidecar counts the vectors).
    (sidecar,) = data_dir.glob("index*.json")  # the suffix depends on the index kind
    assert json.loads(sidecar.read_text())["count"] == 120
    assert time.monotonic() - sent_at < 60

    again = ServerProcess(data_dir, extra_env=env).start()
    try:
        with Client(again.url) as db:
            frame = db.get_frame(ingest_result.frame_id)
            assert sorted(o.object_id for o in frame.objects) == sorted(o.object_id for o in ingest_result.objects)
            stats = db.stats()
            assert stats.objects == stats.index_size == 120
            # /v1/stats says what the store did with the index file at open.
            assert stats.index_status is not None and stats.index_status.action == "loaded"
            assert stats.index_status.added == stats.index_status.removed == 0
        open_log = [m for m in _store_log(again.log) if " index " in f" {m} " or m.startswith("index ")]
        assert any("loaded: 120 vectors" in m for m in open_log), open_log
        assert not any(w in m for m in open_log for w in ("repaired", "rebuilt")), open_log
    finally:
        again.stop()
