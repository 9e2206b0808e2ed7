"""Queries on a store that holds descriptors of several weights ids (after an upgrade).

    python bench/mixed_weights.py                    # 100,000 objects, flat and IVF
    python bench/mixed_weights.py --quick --json     # CI smoke run (3,000 objects)

After a weights upgrade the service searches only its own weights' descriptors
(``SearchFilters.encoder_versions``), so until the old frames are deleted every query is a
filtered search. This script measures what that costs, in-process on a real ``Store`` (SQLite
file + FAISS index), because the HTTP descriptor API refuses descriptors of other weights.

The store holds ``--objects`` synthetic descriptors (``index.Synth``, as ``bench/index.py``)
in frames of 8 objects; each frame's weights id is one of 10 ids, 10 % of the frames each. A
query allows j of them, so j = 10 is a store of one weights id (the filter is dropped: the
plain search), j = 9 / 5 / 1 a store where 10 / 50 / 90 % of the objects are old. For each
kind (flat, IVF) it prints p50 / p99 latency of ``Store.search`` (k = 10, one query at a time),
the ratio of p50 to the unfiltered search in the same run, and recall@10 against exact search
over the allowed objects.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for sub in ("schemas", "server", "client"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

from _machine import machine_line  # bench/ is the script's directory
from aircode_server.store import FrameRecord, ObjectRecord, SearchFilters, Store
from index import RunningTopK, Synth, pct, recall_at_k
from tqdm import tqdm

DIM = 2048
VERSIONS = [f"aircode-sift128-v{i}" for i in range(10)]
PER_FRAME = 8
ALLOWED = (10, 9, 5, 1)  # weights ids a query may return: 10 = all (one-id store) ... 1 = 90 % old


def build_store(
    path: Path, kind: str, n: int, synth: Synth, queries: np.ndarray, k: int, *, progress: bool
) -> tuple[Store, dict[int, RunningTopK], dict[int, int]]:
    """A store of n synthetic objects -> (store, for each of ALLOWED the exact top-k of the
    queries among the objects of that many weights ids, and how many objects those are); the
    truth is kept chunk by chunk as the rows go in, so no copy of the vectors is kept."""
    options = {"nlist": 0, "nprobe": 16} if kind == "ivf" else None
    store = Store(path, dim=DIM, index_kind=kind, index_options=options)
    truths = {j: RunningTopK(queries, k) for j in ALLOWED}
    counts = dict.fromkeys(ALLOWED, 0)
    rng = np.random.default_rng(7)
    bar = tqdm(total=n, desc=f"{kind}: insert", unit="obj", disable=not progress)
    for start, rows in synth.iter_chunks(n):
        batch = []
        version_of = np.empty(len(rows), np.int16)
        for f0 in range(0, len(rows), PER_FRAME):
            v = int(rng.integers(len(VERSIONS)))
            part = rows[f0 : f0 + PER_FRAME]
            version_of[f0 : f0 + len(part)] = v
            objects = [ObjectRecord(i, [0, 0, 10, 10], row, encoder_version=VERSIONS[v]) for i, row in enumerate(part)]
            batch.append((FrameRecord("r0", "m0", timestamp=float(start + f0)), objects))
        ids = np.array([i for _, frame_ids in store.add_frames(batch) for i in frame_ids], np.int64)
        for j in ALLOWED:
            truths[j].update(rows, ids, version_of < j)
            counts[j] += int((version_of < j).sum())
        bar.update(len(rows))
    bar.close()
    if kind == "ivf":
        store.rebuild_index()  # train the lists on all the data, as the auto switch does
    return store, truths, counts


def run_kind(kind: str, args, workdir: Path) -> dict:
    synth = Synth(seed=args.seed)
    queries, _ = synth.queries(args.objects, args.queries)
    store, truths, counts = build_store(workdir / kind, kind, args.objects, synth, queries, args.k,
                                        progress=not args.json)
    try:
        rows = []
        baseline = None
        for allowed_versions in ALLOWED:
            filters = None if allowed_versions == len(VERSIONS) else SearchFilters(
                encoder_versions=tuple(VERSIONS[:allowed_versions]))
            truth = truths[allowed_versions].ids
            times, got = [], []
            for i in range(-min(5, len(queries)), len(queries)):  # 5 warm-up queries
                q = queries[i][None]
                t0 = time.perf_counter()
                hits = store.search(q, args.k, filters)
                dt = time.perf_counter() - t0
                if i >= 0:
                    times.append(dt)
                    got.append([h.object_id for h in hits[0]])
            row = {
                "old_fraction": round(1 - allowed_versions / len(VERSIONS), 2),
                "allowed_objects": counts[allowed_versions],
                "p50_ms": pct(times, 50),
                "p99_ms": pct(times, 99),
                "recall": recall_at_k(truth, got, args.k),
            }
            if baseline is None:
                baseline = row["p50_ms"]
            row["p50_vs_one_id"] = row["p50_ms"] / baseline
            rows.append(row)
        return {"kind": kind, "objects": args.objects, "index_active": store.stats()["index_active"], "rows": rows}
    finally:
        store.close()


def table(results: list[dict]) -> str:
    lines = ["| index | objects | old objects | allowed | p50 (ms) | p99 (ms) | p50 / one id | recall@10 |",
             "|---|---|---|---|---|---|---|---|"]
    for res in results:
        for r in res["rows"]:
            lines.append(f"| {res['index_active']} | {res['objects']:,} | {100 * r['old_fraction']:.0f} % | "
                         f"{r['allowed_objects']:,} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | "
                         f"{r['p50_vs_one_id']:.2f}x | {r['recall']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", type=int, default=100_000)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--kinds", default="flat,ivf", help="comma-separated Store index kinds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="smoke run: 3,000 objects, 20 queries")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    args = p.parse_args(argv)
    if args.quick:
        args.objects, args.queries = 3_000, 20
    if args.objects < PER_FRAME * len(VERSIONS) or args.queries < 1:
        p.error(f"need --objects >= {PER_FRAME * len(VERSIONS)} and --queries >= 1")
    with tempfile.TemporaryDirectory(prefix="aircode-mixed-") as tmp:
        results = [run_kind(kind, args, Path(tmp)) for kind in args.kinds.split(",")]
    if args.json:
        print(json.dumps({"machine": machine_line(), "command": " ".join(["python", "bench/mixed_weights.py", *sys.argv[1:]]),
                          "results": results}, indent=2))
    else:
        print(machine_line())
        print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
