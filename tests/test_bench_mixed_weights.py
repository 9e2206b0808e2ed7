"""Smoke run of bench/mixed_weights.py (--quick --json): filtered queries on a store of several weights ids."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_mixed_weights_quick_json():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(str(ROOT / p) for p in ("schemas", "server", "client"))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "mixed_weights.py"), "--quick", "--json"],
        check=False, capture_output=True, text=True, timeout=600, env=env, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["machine"] and "--quick" in report["command"]
    assert [r["kind"] for r in report["results"]] == ["flat", "ivf"]
    for res in report["results"]:
        rows = res["rows"]
        assert [r["old_fraction"] for r in rows] == [0.0, 0.1, 0.5, 0.9]
        allowed = [r["allowed_objects"] for r in rows]
        assert allowed[0] == res["objects"] == 3000 and allowed == sorted(allowed, reverse=True) and allowed[-1] > 0
        assert rows[0]["p50_vs_one_id"] == 1.0
        for r in rows:
            assert 0 < r["p50_ms"] <= r["p99_ms"]
            # The truth is exact search over the allowed objects only: an old object in the
            # answers (a filter not applied) would cost recall.
            assert r["recall"] >= (1.0 if res["kind"] == "flat" else 0.8), (res["kind"], r)
    assert report["results"][1]["index_active"] == "ivf"
