"""Smoke run of bench/index.py (--quick --json): a real server, SDK ingest, auto switch, all keys."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_index_quick_json(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(str(ROOT / p) for p in ("schemas", "server", "client"))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "index.py"), "--quick", "--json", "--workdir", str(tmp_path)],
        capture_output=True, text=True, timeout=600, env=env, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert {"machine", "command", "config", "results"} <= set(report)
    assert report["machine"]["cores"] >= 1 and report["machine"]["faiss"]
    (row,) = report["results"]
    assert row["size"] == 2000
    # --quick puts the auto threshold below the size, so the IVF must have taken over.
    assert row["index_type"] == "auto/ivf" and row["index_active"] == "ivf"
    assert row["load_action"] == "loaded"  # the saved index passed the store's checks
    for key in ("build_s", "insert_per_s", "index_bytes_per_object", "speedup_inproc", "speedup_http"):
        assert math.isfinite(row[key]) and row[key] > 0, key
    assert row["index_bytes_per_object"] < 3 * 1024
    for part in ("inproc", "inproc_filtered", "http", "http_filtered", "flat"):
        stats = row[part]
        assert 0 < stats["p50_ms"] <= stats["p99_ms"], part
        assert 0.0 <= stats["recall"] <= 1.0, part
    assert row["flat"]["recall"] == 1.0  # the baseline is the exact search the truth came from
    assert row["http_filtered"]["results_per_query"] == row["k"]  # filters still give k results
    jitter = row["machine_jitter"]  # the same-run tail of a fixed computation as long as a query
    assert 0 < jitter["p50_ms"] <= jitter["p99_ms"] <= jitter["max_ms"] and jitter["reps"] == row["queries"]
