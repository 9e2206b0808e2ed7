"""Load benchmark: concurrent clients mixing ingest, revisit, relocalize and delete.

    python bench/load.py                      # 16 clients, 60 s, against a server it starts
    python bench/load.py --url http://host:8000 --api-key KEY
    python bench/load.py --quick --seconds 5 --clients 4 --json   # CI smoke run

Each client thread loops for ``--seconds``, picking an operation by the ``--mix`` weights:
``ingest`` (a rendered frame with its object boxes), ``revisit`` and ``relocalize`` (a
changed view of a stored scene: homography, brightness, noise), ``search`` (a stored
descriptor through ``/v1/descriptors/search``: a read with no encoder work, so its latency
shows lock waits rather than CPU), ``delete`` (one of this client's own frames) and, when
given a weight, ``bulk`` (``--bulk-frames`` frames of precomputed descriptors through
``/v1/descriptors``: one long write transaction with no encoder work; ``--mix
bulk=1,search=3`` shows whether reads wait behind long writes). It
prints, per operation, count, throughput and latency p50/p95/p99/max, then the checks the
run must pass (the exit status is 1 when one fails):

* zero 5xx answers (and zero other unexpected errors);
* zero lost writes: every acknowledged frame is still there with exactly the acknowledged
  objects, and every acknowledged delete stayed deleted;
* a consistent store: ``/v1/stats`` index_size == objects, and the frame/object counts
  moved by exactly the acknowledged ingests and deletes (when the server was started here).

How the locking keeps reads from waiting behind a long write
-------------------------------------------------------------
(server/aircode_server/service.py and store/store.py; tests/test_bench_load.py checks it.)

* Encoding (key-points + AirCode, the slow part of an ingest or a query, 10-300 ms) runs in
  the request's threadpool thread *outside any lock*; many encodes run at once.
* A write takes the store's ``_write_lock`` (one writer at a time) for its SQLite
  transaction (``BEGIN IMMEDIATE`` .. ``COMMIT`` with ``synchronous=FULL``, i.e. the fsync)
  and the index update that follows. Readers never take ``_write_lock``.
* SQLite runs in WAL mode and every reader thread has its own connection, so the SELECTs
  of a search, ``GET /v1/frames`` or ``/v1/stats`` read the last committed snapshot while a
  write transaction is open or committing; they never wait for the writer's fsync.
* The in-memory index is behind a readers-writer lock: searches share it; a write holds it
  exclusively only for ``index.add`` / ``index.remove`` of that request's vectors (after the
  commit, microseconds to a few ms), so a frame's objects appear all at once. The lock
  prefers writers (a queue of searches cannot starve ingest), so a search waits at most for
  the searches already running plus that one short index update -- never for a SQLite
  transaction, an fsync, or an encoder pass.
* The periodic index save (every ``save_every`` writes) and ``rebuild_index`` hold the
  index lock only as readers (the rebuild builds a new index aside and swaps it in), so
  searches go on while they run; writes wait for them.

So "long writes" (a big ``/v1/descriptors`` batch, a slow disk) delay other writes, not reads.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _p in ("schemas", "server", "client"):
    if str(ROOT / _p) not in sys.path:
        sys.path.insert(0, str(ROOT / _p))

from _server import LocalServer  # noqa: E402
from aircode_client import Client  # noqa: E402
from aircode_client.errors import AirCodeAPIError, AirCodeConnectionError  # noqa: E402

OPERATIONS = ("ingest", "revisit", "relocalize", "search", "delete", "bulk")
DEFAULT_MIX = "ingest=3,revisit=3,relocalize=2,search=1,delete=1"
SHIPPED_WEIGHTS = ROOT / "server" / "aircode_server" / "weights" / "aircode_sift.pt"


# ------------------------------------------------------------------ server
# ------------------------------------------------------------------ workload
@dataclass
class Scene:
    jpeg: bytes
    regions: list[dict]
    pose: dict
    views: list[tuple[bytes, list[dict]]]  # changed views for revisit / relocalize


def make_scenes(n: int, width: int, height: int, n_objects: int, n_views: int, seed: int) -> list[Scene]:
    from aircode_server.samples import changed_view, encode_jpeg, render_scene

    scenes = []
    for i in range(n):
        s = render_scene(seed * 1000 + i, width, height, n_objects)
        views = []
        for j in range(n_views):
            v = changed_view(s, seed * 1000 + i * 17 + j, strength=0.5)
            views.append((encode_jpeg(v.image), [{"bbox": b} for b in v.boxes]))
        scenes.append(Scene(encode_jpeg(s.image), [{"bbox": b} for b in s.boxes], s.pose, views))
    return scenes


@dataclass
class Shared:
    """State shared by the client threads (guarded by ``lock``)."""

    acked: dict[int, set[int]] = field(default_factory=dict)  # frame_id -> object ids (ack)
    owner: dict[int, int] = field(default_factory=dict)  # frame_id -> client that wrote it
    deleted: set[int] = field(default_factory=set)
    object_ids: list[int] = field(default_factory=list)  # for descriptor searches
    latencies: dict[str, list[float]] = field(default_factory=lambda: {op: [] for op in OPERATIONS})
    errors: dict[str, int] = field(default_factory=lambda: {op: 0 for op in OPERATIONS})
    status_5xx: int = 0
    error_samples: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def record_error(self, op: str, text: str, is_5xx: bool) -> None:
        with self.lock:
            self.errors[op] += 1
            if is_5xx:
                self.status_5xx += 1
            if len(self.error_samples) < 20:
                self.error_samples.append(f"{op}: {text}")


def parse_mix(text: str) -> dict[str, float]:
    mix = {}
    for item in text.split(","):
        name, _, weight = item.partition("=")
        name = name.strip()
        if name not in OPERATIONS:
            raise SystemExit(f"--mix: unknown operation {name!r}; known: {', '.join(OPERATIONS)}")
        mix[name] = float(weight)
    if not any(w > 0 for w in mix.values()):
        raise SystemExit("--mix needs at least one positive weight")
    return mix


def ingest(db: Client, scene: Scene, client_id: int, shared: Shared) -> None:
    created = db.add_frame(scene.jpeg, robot_id=f"load-{client_id}", pose=scene.pose, regions=scene.regions)
    ids = {o.object_id for o in created.objects}
    with shared.lock:
        shared.acked[created.frame_id] = ids
        shared.owner[created.frame_id] = client_id
        shared.object_ids.extend(ids)


def bulk_ingest(db: Client, n_frames: int, client_id: int, shared: Shared, rng: random.Random) -> None:
    """One /v1/descriptors call with ``n_frames`` frames of 3 random unit descriptors each."""
    gen = np.random.default_rng(rng.randrange(2**32))
    desc = gen.normal(size=(3 * n_frames, 2048)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    boxes = [{"bbox": [0, 0, 40, 40]}, {"bbox": [40, 0, 80, 40]}, {"bbox": [0, 40, 40, 80]}]
    frames = [{"robot_id": f"bulk-{client_id}", "width": 80, "height": 80, "regions": boxes} for _ in range(n_frames)]
    added = db.add_descriptors(desc, frames)
    with shared.lock:
        for f in added.frames:
            ids = {o.object_id for o in f.objects}
            shared.acked[f.frame_id] = ids
            shared.owner[f.frame_id] = client_id
            shared.object_ids.extend(ids)


def client_loop(url: str, api_key: str | None, client_id: int, scenes: list[Scene], mix: dict[str, float],
                shared: Shared, stop_at: float, seed: int, db_descriptors, bulk_frames: int) -> None:
    rng = random.Random(seed)
    ops, weights = zip(*mix.items())
    with Client(url, api_key=api_key, timeout=120) as db:
        while time.monotonic() < stop_at:
            op = rng.choices(ops, weights)[0]
            scene = rng.choice(scenes)
            target = None
            if op == "delete":
                with shared.lock:
                    mine = [f for f, c in shared.owner.items() if c == client_id and f in shared.acked]
                if not mine:
                    op = "ingest"
                else:
                    target = rng.choice(mine)
            started = time.perf_counter()
            try:
                if op == "ingest":
                    ingest(db, scene, client_id, shared)
                elif op == "revisit":
                    jpeg, regions = rng.choice(scene.views)
                    db.query_objects(jpeg, regions=regions, k=5)
                elif op == "relocalize":
                    jpeg, regions = rng.choice(scene.views)
                    db.relocalize(jpeg, regions=regions, top_n=5)
                elif op == "search":
                    db.search_descriptors(db_descriptors(rng), k=5)
                elif op == "bulk":
                    bulk_ingest(db, bulk_frames, client_id, shared, rng)
                else:
                    db.delete_frame(target)
                    with shared.lock:
                        shared.acked.pop(target, None)
                        shared.deleted.add(target)
            except AirCodeAPIError as exc:
                shared.record_error(op, f"{exc.status} {exc.code}: {exc.message}", exc.status >= 500)
                continue
            except AirCodeConnectionError as exc:
                shared.record_error(op, f"connection: {exc}", False)
                continue
            elapsed = time.perf_counter() - started
            with shared.lock:
                shared.latencies[op].append(elapsed)


def verify(db: Client, shared: Shared) -> dict:
    """Lost writes (acked frames missing or changed), resurrected deletes, index == SQLite."""
    lost, changed, resurrected = [], [], []
    for fid, ids in sorted(shared.acked.items()):
        try:
            frame = db.get_frame(fid)
        except AirCodeAPIError as exc:
            if exc.status == 404:
                lost.append(fid)
                continue
            raise
        if {o.object_id for o in frame.objects} != ids:
            changed.append(fid)
    for fid in sorted(shared.deleted):
        try:
            db.get_frame(fid)
            resurrected.append(fid)
        except AirCodeAPIError as exc:
            if exc.status != 404:
                raise
    stats = db.stats()
    return {
        "lost_writes": len(lost) + len(changed),
        "lost_frame_ids": (lost + changed)[:20],
        "resurrected_deletes": len(resurrected),
        "stats": stats.model_dump(),
        "index_matches_sqlite": stats.index_size == stats.objects,
    }


def percentiles(samples: list[float]) -> dict:
    if not samples:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None, "max_ms": None}
    a = np.asarray(samples) * 1000.0
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"p50_ms": round(float(p50), 2), "p95_ms": round(float(p95), 2), "p99_ms": round(float(p99), 2),
            "max_ms": round(float(a.max()), 2)}


def run(args: argparse.Namespace) -> dict:
    mix = parse_mix(args.mix)
    rng = np.random.default_rng(args.seed)
    scenes = make_scenes(args.scenes, args.width, args.height, args.objects, 2, args.seed)
    server = None
    tmp = None
    if args.url:
        url = args.url.rstrip("/")
    else:
        tmp = tempfile.TemporaryDirectory(prefix="aircode-load-")
        data_dir = Path(args.data_dir) if args.data_dir else Path(tmp.name) / "data"
        allow_untrained = args.allow_untrained or not SHIPPED_WEIGHTS.exists()
        env = {"AIRCODE_TORCH_THREADS": str(args.torch_threads)}
        if allow_untrained:
            env["AIRCODE_ALLOW_UNTRAINED"] = "1"
        server = LocalServer(data_dir, env)
        url = server.url
    try:
        if server is not None:
            server.wait_ready()
        shared = Shared()
        with Client(url, api_key=args.api_key, timeout=120) as db:
            health = db.health()
            before = db.stats()
            for i in range(args.seed_frames):  # something to find, and frames to delete
                ingest(db, scenes[i % len(scenes)], i % args.clients, shared)
            seeded_frames, seeded_objects = len(shared.acked), sum(len(v) for v in shared.acked.values())

            pool = _descriptor_pool(rng)

            def draw_descriptor(r: random.Random) -> np.ndarray:
                return pool[r.randrange(len(pool))][None, :]

            started = time.monotonic()
            stop_at = started + args.seconds
            threads = [
                threading.Thread(
                    target=client_loop,
                    args=(url, args.api_key, c, scenes, mix, shared, stop_at, args.seed * 7919 + c, draw_descriptor,
                          args.bulk_frames),
                    daemon=True,
                )
                for c in range(args.clients)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            duration = time.monotonic() - started
            checks = verify(db, shared)
        n_ingest = len(shared.latencies["ingest"]) + args.bulk_frames * len(shared.latencies["bulk"])
        n_delete = len(shared.latencies["delete"])
        after = checks["stats"]
        counts_ok = None
        if server is not None:
            expected_frames = before.frames + seeded_frames + n_ingest - n_delete
            expected_objects = before.objects + sum(len(v) for v in shared.acked.values())
            counts_ok = after["frames"] == expected_frames and after["objects"] == expected_objects
        per_op = {}
        for op in OPERATIONS:
            lat = shared.latencies[op]
            per_op[op] = {"count": len(lat), "errors": shared.errors[op],
                          "throughput_per_s": round(len(lat) / duration, 2), **percentiles(lat)}
        all_lat = [x for op in OPERATIONS for x in shared.latencies[op]]
        errors_other = sum(shared.errors.values()) - shared.status_5xx
        report = {
            "config": {"seconds": args.seconds, "clients": args.clients, "mix": mix, "image": [args.width, args.height],
                       "objects_per_frame": args.objects, "seed_frames": args.seed_frames, "quick": args.quick,
                       "bulk_frames": args.bulk_frames,
                       "url": url, "server_started_here": server is not None, "weights": health.weights,
                       "torch_threads": args.torch_threads if server is not None else None,
                       "cpu_count": os.cpu_count()},
            "duration_s": round(duration, 2),
            "operations": per_op,
            "total": {"count": len(all_lat), "throughput_per_s": round(len(all_lat) / duration, 2), **percentiles(all_lat)},
            "status_5xx": shared.status_5xx,
            "errors_other": errors_other,
            "error_samples": shared.error_samples,
            "lost_writes": checks["lost_writes"],
            "lost_frame_ids": checks["lost_frame_ids"],
            "resurrected_deletes": checks["resurrected_deletes"],
            "index_matches_sqlite": checks["index_matches_sqlite"],
            "counts_match_acks": counts_ok,
            "store_before": before.model_dump(),
            "store_after": after,
            "seeded": {"frames": seeded_frames, "objects": seeded_objects},
        }
        report["consistent"] = bool(checks["index_matches_sqlite"] and counts_ok is not False)
        report["ok"] = bool(report["status_5xx"] == 0 and errors_other == 0 and report["lost_writes"] == 0
                            and report["resurrected_deletes"] == 0 and report["consistent"])
        return report
    finally:
        if server is not None:
            server.stop()
        if tmp is not None:
            tmp.cleanup()


def _descriptor_pool(rng: np.random.Generator) -> list[np.ndarray]:
    """Random unit vectors as descriptor-search queries (no encoder pass on the server).

    The API hands out no stored descriptors; a flat index scores every stored vector for
    each query anyway, so a random query costs the same as a stored one.
    """
    pool = rng.normal(size=(64, 2048)).astype(np.float32)
    pool /= np.linalg.norm(pool, axis=1, keepdims=True)
    return list(pool)


def print_report(r: dict) -> None:
    cfg = r["config"]
    print(f"aircode-db load: {cfg['clients']} clients, {r['duration_s']} s, {cfg['image'][0]}x{cfg['image'][1]} frames "
          f"with {cfg['objects_per_frame']} objects, weights {cfg['weights']}, {cfg['cpu_count']} CPUs, {cfg['url']}")
    print(f"{'operation':<11} {'count':>7} {'err':>5} {'ops/s':>8} {'p50 ms':>9} {'p95 ms':>9} {'p99 ms':>9} {'max ms':>9}")
    rows = [*((op, o) for op, o in r["operations"].items() if op in cfg["mix"]), ("total", {**r["total"], "errors": sum(o["errors"] for o in r["operations"].values())})]
    for op, o in rows:
        def f(v):
            return "-" if v is None else f"{v:.1f}"
        print(f"{op:<11} {o['count']:>7} {o['errors']:>5} {o['throughput_per_s']:>8.2f} {f(o['p50_ms']):>9} "
              f"{f(o['p95_ms']):>9} {f(o['p99_ms']):>9} {f(o['max_ms']):>9}")
    s = r["store_after"]
    print(f"5xx: {r['status_5xx']}   other errors: {r['errors_other']}   lost writes: {r['lost_writes']}   "
          f"resurrected deletes: {r['resurrected_deletes']}")
    print(f"store: {s['frames']} frames, {s['objects']} objects, index {s['index_size']} "
          f"({'consistent' if r['consistent'] else 'INCONSISTENT'})   -> {'OK' if r['ok'] else 'FAILED'}")
    for e in r["error_samples"]:
        print("  error:", e)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=None, help="timed phase length (default 60, --quick 5)")
    p.add_argument("--clients", type=int, default=16, help="concurrent client threads")
    p.add_argument("--url", default=None, help="a running server (default: start one on a temporary data dir)")
    p.add_argument("--api-key", default=None, help="bearer key with write rights on map 'default' (--url servers)")
    p.add_argument("--mix", default=DEFAULT_MIX, help=f"operation weights (default {DEFAULT_MIX})")
    p.add_argument("--width", type=int, default=None, help="frame width (default 640, --quick 400)")
    p.add_argument("--height", type=int, default=None, help="frame height (default 480, --quick 240)")
    p.add_argument("--objects", type=int, default=None, help="objects per frame (default 3, --quick 2)")
    p.add_argument("--scenes", type=int, default=None, help="distinct scenes to cycle through (default 24, --quick 6)")
    p.add_argument("--seed-frames", type=int, default=None, help="frames stored before the timed phase (default 32, --quick 6)")
    p.add_argument("--bulk-frames", type=int, default=200, help="frames per 'bulk' descriptor upload (3 rows each)")
    p.add_argument("--torch-threads", type=int, default=1, help="server encoder threads per request (started server)")
    p.add_argument("--allow-untrained", action="store_true", help="start the server with random weights")
    p.add_argument("--data-dir", default=None, help="data dir for the started server (default: a temporary one)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="smoke mode: small frames, few scenes, 5 s")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quick = {"seconds": 5.0, "width": 400, "height": 240, "objects": 2, "scenes": 6, "seed_frames": 6}
    full = {"seconds": 60.0, "width": 640, "height": 480, "objects": 3, "scenes": 24, "seed_frames": 32}
    for key, value in (quick if args.quick else full).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.clients < 1 or args.seconds <= 0:
        raise SystemExit("--clients must be >= 1 and --seconds > 0")
    report = run(args)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report)
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
