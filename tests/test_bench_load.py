"""The load benchmark's smoke run, and the locking property it relies on.

* ``bench/load.py --quick --seconds 5 --clients 4 --json`` in a subprocess: every operation
  ran, zero 5xx, zero other errors, zero lost writes, a consistent store.
* Reads do not wait behind a long write: while one ``add_frames`` transaction of thousands
  of frames holds the store's writer lock, searches, ``get_frame`` and ``stats`` keep
  answering in a small fraction of the write's duration (see bench/load.py's docstring for
  how the locks are laid out).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from aircode_server.store.records import FrameRecord, ObjectRecord
from aircode_server.store.store import Store
from conftest import ROOT, SHIPPED_WEIGHTS

DIM = 2048


@pytest.mark.integration
def test_quick_load_run_has_no_5xx_and_loses_nothing():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT / "schemas"), str(ROOT / "server"), str(ROOT / "client"), env.get("PYTHONPATH", "")]
    )
    cmd = [sys.executable, str(ROOT / "bench" / "load.py"), "--quick", "--seconds", "5", "--clients", "4", "--json"]
    if not SHIPPED_WEIGHTS.exists():
        cmd.append("--allow-untrained")
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["status_5xx"] == 0, report["error_samples"]
    assert report["errors_other"] == 0, report["error_samples"]
    assert report["lost_writes"] == 0 and report["resurrected_deletes"] == 0
    assert report["index_matches_sqlite"] and report["counts_match_acks"], report["store_after"]
    assert report["ok"] and proc.returncode == 0
    assert set(report["config"]["mix"]) == {"ingest", "revisit", "relocalize", "search", "delete"}
    for op in report["config"]["mix"]:
        o = report["operations"][op]
        assert o["count"] > 0, f"{op} never ran: {report['operations']}"
        assert o["p50_ms"] <= o["p95_ms"] <= o["p99_ms"] <= o["max_ms"]
    assert report["store_after"]["objects"] == report["store_after"]["index_size"] > 0


def _unit(rng, n):
    v = rng.normal(size=(n, DIM)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_reads_do_not_wait_behind_a_long_write(tmp_path):
    rng = np.random.default_rng(0)
    store = Store(tmp_path / "d", dim=DIM, index_kind="flat")
    try:
        seed = [(FrameRecord(robot_id="r", timestamp=float(i), width=64, height=64),
                 [ObjectRecord(region_index=0, bbox=(0, 0, 8, 8), descriptor=d)]) for i, d in enumerate(_unit(rng, 200))]
        (first_id, _), *_ = store.add_frames(seed)
        n_big = 3000
        big = [(FrameRecord(robot_id="bulk", timestamp=float(i), width=64, height=64),
                [ObjectRecord(region_index=j, bbox=(0, 0, 8, 8), descriptor=d) for j, d in enumerate(pair)])
               for i, pair in enumerate(_unit(rng, 2 * n_big).reshape(n_big, 2, DIM))]
        queries = _unit(rng, 4)
        window = {}
        reads: list[tuple[float, float]] = []  # (start, duration) of each read
        under_lock = 0  # reads that began and ended while the writer held the write lock

        def write():
            window["start"] = time.perf_counter()
            store.add_frames(big)
            window["end"] = time.perf_counter()

        writer = threading.Thread(target=write)
        writer.start()
        while "start" not in window:
            time.sleep(0.001)
        while writer.is_alive():
            # _write_lock is private; peeking at it proves the reads overlapped the transaction.
            locked_before = store._write_lock.locked()
            t0 = time.perf_counter()
            hits = store.search(queries, 5)
            frame = store.get_frame(first_id)
            stats = store.stats()
            reads.append((t0, time.perf_counter() - t0))
            under_lock += locked_before and store._write_lock.locked()
            assert len(hits) == 4 and frame is not None
            # All of a frame's objects appear at once: index and rows move together.
            assert stats["objects"] in (200, 200 + 2 * n_big) and stats["index_size"] in (200, 200 + 2 * n_big)
        writer.join()
        write_s = window["end"] - window["start"]
        during = [d for t0, d in reads if t0 + d < window["end"]]
        print(f"bulk write {write_s:.2f} s; {len(during)} reads during it ({under_lock} inside the write lock), "
              f"slowest {max(during or [0]) * 1000:.1f} ms")
        assert len(during) >= 3, f"only {len(during)} reads finished during a {write_s:.2f} s write"
        assert under_lock >= 3, f"only {under_lock} reads ran while the write lock was held"
        # A read never waited for the write: each took a small part of the write's time.
        assert max(during) < 0.5 * write_s, (max(during), write_s)
        assert store.stats()["objects"] == store.stats()["index_size"] == 200 + 2 * n_big
    finally:
        store.close()
