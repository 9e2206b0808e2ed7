"""Index benchmark: 10k / 100k / 1M synthetic descriptors through the real server.

    python bench/index.py                          # sizes 10000,100000,1000000
    python bench/index.py --sizes 10000,100000 --json
    python bench/index.py --quick --json           # CI smoke run (2,000 objects, auto switches)

For each size it starts ``aircode-db serve`` (``python -m aircode_server.cli serve``) on a
fresh data directory and measures:

* bulk insert: descriptors/s through ``POST /v1/descriptors`` with the SDK
  (``Client.add_descriptors``, 2,048 rows per request as an .npy part), timed around the
  requests only (generating the data is not counted);
* the switch of the ``auto`` index (flat -> IVF at ``--threshold``): how long after the
  last insert the IVF answers;
* HTTP query latency, p50/p99 over ``--queries`` one-object queries
  (``Client.search_descriptors``, k=10), without and with a filter (robot + time window),
  and recall@10 of both against exact search;
* after stopping the server (which saves the index): the store opened in-process (load
  time, resident memory it adds, ``index_memory_bytes``), ``Store.search`` latency and
  recall, then the exact baseline: a FAISS flat index (``IndexFlatIP``, what
  ``index_kind=flat`` uses) over the same vectors and ids, same queries, one at a time.

Synthetic descriptors (``Synth``): shaped like ReLU-sparse AirCode features. 1,024 class
centres are sparse non-negative unit vectors (20% non-zeros, half-normal magnitudes). An
object = w * its class centre + sqrt(1 - w^2) * its own sparse pattern (15% non-zeros),
w ~ U(0.3, 0.85) (so classes are loose and overlap). Each object is seen ``views`` = 4
times in consecutive frames: its non-zeros jittered multiplicatively (x (1 + 0.35 e),
e uniform with unit variance, clipped at 0) plus 2% spurious non-zeros, then
L2-normalised. About 33% of the entries
are non-zero; another view of the same object has cosine ~0.9, other objects of the
class 0.3-0.7, other classes ~0.1. Queries are fresh views of random stored objects (a
revisit), so exact top-10 = the other views + the closest class members. Data is made in
chunks of 50k rows (seeded per chunk), so 1M x 2048 never sits in memory at once; the
exact ground truth is kept as a running top-k over the chunks.

Real AirCode descriptors end with a linear layer (W_o x + b), so they are signed, not
ReLU-sparse; ``--calibrate`` encodes rendered sample scenes with the shipped weights (if
present) and prints their non-zero / positive fractions next to the synthetic ones.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for sub in ("schemas", "server", "client"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

from _machine import cpu_model  # bench/ is the script's directory
from _server import LocalServer  # noqa: E402  (bench/ is the script's directory)

DIM = 2048
SHIPPED_WEIGHTS = ROOT / "server" / "aircode_server" / "weights" / "aircode_sift.pt"


# ------------------------------------------------------------------ synthetic data
def _normalise(x: np.ndarray) -> np.ndarray:
    # einsum: several times faster than np.linalg.norm(axis=1) on float32 rows
    norms = np.sqrt(np.einsum("ij,ij->i", x, x))
    x /= np.maximum(norms, 1e-12)[:, None]
    return x


def _sparse_unit(rng: np.random.Generator, n: int, dim: int, density: float) -> np.ndarray:
    u = rng.random((n, dim), dtype=np.float32)
    v = np.abs(rng.standard_normal((n, dim), dtype=np.float32))
    v *= u < density
    return _normalise(v)


class Synth:
    """Deterministic chunked generator of clustered, sparse, non-negative unit descriptors."""

    default_conf = {
        "seed": 0,  # everything below is a function of this
        "dim": DIM,  # descriptor length
        "n_classes": 1024,  # class centres (objects of a class are loosely similar)
        "class_density": 0.20,  # non-zero fraction of a class centre
        "object_density": 0.15,  # non-zero fraction of an object's own pattern
        "views": 4,  # consecutive rows per object (frames that saw it)
        "jitter": 0.35,  # multiplicative noise on a view's non-zeros
        "spurious": 0.02,  # fraction of entries that become non-zero in one view only
        "chunk": 50_000,  # rows per generated chunk (multiple of views)
    }

    def __init__(self, **conf):
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise TypeError(f"unknown Synth options {sorted(unknown)}")
        self.conf = {**self.default_conf, **conf}
        c = self.conf
        self.dim, self.views = int(c["dim"]), int(c["views"])
        self.chunk = int(c["chunk"]) - int(c["chunk"]) % self.views
        rng = np.random.default_rng([c["seed"], 0])
        self.classes = _sparse_unit(rng, int(c["n_classes"]), self.dim, c["class_density"])

    def _objects(self, chunk_index: int) -> np.ndarray:
        c = self.conf
        rng = np.random.default_rng([c["seed"], 1, chunk_index])
        n_obj = self.chunk // self.views
        cls = rng.integers(0, len(self.classes), n_obj)
        w = rng.uniform(0.3, 0.85, (n_obj, 1)).astype(np.float32)
        own = _sparse_unit(rng, n_obj, self.dim, c["object_density"])
        obj = w * self.classes[cls] + np.sqrt(1 - w * w) * own
        return _normalise(obj)

    def _views(self, obj: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        c = self.conf
        n, dim = obj.shape
        # Uniform jitter with std = jitter (one uniform draw is ~3x cheaper than a normal).
        u = rng.random(obj.shape, dtype=np.float32)
        u -= 0.5
        u *= 2 * np.sqrt(3.0) * c["jitter"]
        u += 1.0
        np.maximum(u, 0.0, out=u)
        x = obj * u
        del u
        n_sp = max(1, int(round(c["spurious"] * dim)))
        cols = rng.integers(0, dim, (n, n_sp))
        # a spurious entry gets a typical non-zero magnitude of a unit vector with ~33% non-zeros
        vals = rng.random((n, n_sp), dtype=np.float32) * np.float32(2.0 / np.sqrt(dim * 0.33))
        x[np.arange(n)[:, None], cols] += vals
        _normalise(x)
        return x

    def chunk_rows(self, chunk_index: int) -> np.ndarray:
        obj = self._objects(chunk_index)
        rng = np.random.default_rng([self.conf["seed"], 2, chunk_index])
        return self._views(np.repeat(obj, self.views, axis=0), rng)

    def iter_chunks(self, n: int):
        """Yield (start_row, rows (<= chunk, dim) float32) covering rows [0, n)."""
        for c, start in enumerate(range(0, n, self.chunk)):
            rows = self.chunk_rows(c)
            yield start, rows[: n - start]

    def queries(self, n: int, m: int, seed: int = 99) -> tuple[np.ndarray, np.ndarray]:
        """(m, dim) fresh views of random stored objects among rows [0, n), and their rows."""
        rng = np.random.default_rng([self.conf["seed"], 3, seed])
        rows = np.sort(rng.choice(n, m, replace=False))
        out = np.empty((m, self.dim), np.float32)
        for c in np.unique(rows // self.chunk):
            sel = rows // self.chunk == c
            obj = self._objects(int(c))[(rows[sel] % self.chunk) // self.views]
            out[sel] = self._views(obj, rng)
        perm = rng.permutation(m)
        return out[perm], rows[perm]


class RunningTopK:
    """Exact top-k by inner product over rows that arrive in chunks (ground truth)."""

    def __init__(self, queries: np.ndarray, k: int):
        self.q, self.k = queries, k
        m = queries.shape[0]
        self.scores = np.full((m, k), -np.inf, np.float32)
        self.ids = np.full((m, k), -1, np.int64)

    def update(self, rows: np.ndarray, ids: np.ndarray, mask: np.ndarray | None = None) -> None:
        if mask is not None:
            rows, ids = rows[mask], ids[mask]
        if ids.size == 0:
            return
        sims = self.q @ rows.T
        kk = min(self.k, ids.size)
        part = np.argpartition(-sims, kk - 1, axis=1)[:, :kk]
        s = np.concatenate([self.scores, np.take_along_axis(sims, part, 1)], axis=1)
        i = np.concatenate([self.ids, ids[part]], axis=1)
        order = np.argsort(-s, axis=1, kind="stable")[:, : self.k]
        self.scores = np.take_along_axis(s, order, 1)
        self.ids = np.take_along_axis(i, order, 1)


def _drop_from_page_cache(path: Path) -> None:
    """Write back and drop the benchmark's own scratch file from the page cache.

    At 1M objects the generated vectors are 8 GB, next to the server's 8.7 GB SQLite file on a
    24 GB machine: left cached, they evict the database pages the server re-ranks from, and
    the query tail then measures the benchmark's own disk traffic, not the service.
    """
    os.sync()
    if hasattr(os, "posix_fadvise"):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def _write_rows_uncached(f, offset: int, rows: np.ndarray) -> None:
    """Write ``rows`` at ``offset``, flush them to disk and drop them from the page cache."""
    data = np.ascontiguousarray(rows, dtype=np.float32).tobytes()
    f.seek(offset)
    f.write(data)
    f.flush()
    os.fdatasync(f.fileno())
    if hasattr(os, "posix_fadvise"):
        os.posix_fadvise(f.fileno(), offset, len(data), os.POSIX_FADV_DONTNEED)


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def machine_jitter(target_ms: float, reps: int = 200) -> dict:
    """The tail of a FIXED computation on this machine, in the same run as the queries.

    A numpy mat-vec loop is sized to take about ``target_ms`` (the query p50) and timed
    ``reps`` times. Its work never changes, so its p99 / max measure how the machine (its
    scheduler, the hypervisor, other tenants) stretches a computation of that length: a
    query p99 near this one is the machine's tail, not the service's.
    """
    rng = np.random.default_rng(0)
    a = rng.random((4096, 512), dtype=np.float32)
    x = rng.random(512, dtype=np.float32)

    def unit(n: int) -> float:
        acc = 0.0
        for _ in range(n):
            acc += float((a @ x)[0])
        return acc

    unit(20)  # warm-up
    per = min(_timed(unit, 50) for _ in range(3)) / 50  # the unloaded cost of one mat-vec
    n = max(1, int(round(target_ms / 1000 / max(per, 1e-7))))
    times = []
    for _ in range(reps):
        t1 = time.perf_counter()
        unit(n)
        times.append(time.perf_counter() - t1)
    p50 = pct(times, 50)
    return {"target_ms": target_ms, "p50_ms": p50, "p99_ms": pct(times, 99), "max_ms": max(times) * 1000,
            "over_3x_p50": int(sum(t * 1000 > 3 * p50 for t in times)), "reps": reps}


def recall_at_k(truth: np.ndarray, got: list[list[int]], k: int) -> float:
    vals = []
    for t, g in zip(truth, got):
        t = [int(i) for i in t[:k] if i >= 0]
        if t:
            vals.append(len(set(t) & set(g[:k])) / len(t))
    return float(np.mean(vals)) if vals else float("nan")


def pct(times: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(times) * 1e3, q)) if times else float("nan")


# ------------------------------------------------------------------ machine / process
def machine() -> dict:
    cpu = cpu_model()
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    import faiss

    return {
        "cpu": cpu, "cores": os.cpu_count(), "memory_gb": mem_gb, "python": platform.python_version(),
        "numpy": np.__version__, "faiss": faiss.__version__, "platform": platform.platform(),
    }


def rss_bytes(pid: int | None = None) -> int:
    path = f"/proc/{pid or 'self'}/status"
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("VmRSS"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


# ------------------------------------------------------------------ one size
def frames_for(start_row: int, n_rows: int, per_frame: int, n_robots: int) -> list[dict]:
    """Frame metadata for rows [start_row, start_row + n_rows): per_frame objects per frame."""
    frames = []
    for f0 in range(start_row, start_row + n_rows, per_frame):
        f = f0 // per_frame
        n = min(per_frame, start_row + n_rows - f0)
        frames.append({
            "robot_id": f"r{f % n_robots}", "map_id": "bench", "timestamp": float(f),
            "regions": [{"bbox": [0.0, 0.0, 10.0, 10.0]} for _ in range(n)],
        })
    return frames


def run_size(n: int, args, workdir: Path) -> dict:
    import httpx
    from aircode_client import Client

    from aircode_server.store import SearchFilters, Store
    from aircode_server.store.index import FaissFlatIndex

    synth = Synth(seed=args.seed)
    m = min(args.queries, n)
    queries, _ = synth.queries(n, m)
    per_frame, n_robots = 8, 8
    n_frames = -(-n // per_frame)
    # Filter: one robot (1/8 of the frames) in the middle half of the time line.
    filt = {"robot_id": "r3", "time_min": float(n_frames // 4), "time_max": float(3 * n_frames // 4)}
    truth = RunningTopK(queries, args.k)
    truth_f = RunningTopK(queries, args.k)

    data_dir = workdir / f"n{n}" / "data"
    data_dir.mkdir(parents=True)
    env = {
        "AIRCODE_INDEX_KIND": args.kind,
        "AIRCODE_INDEX_AUTO_THRESHOLD": str(args.threshold),
        "AIRCODE_INDEX_NPROBE": str(args.nprobe),
        "AIRCODE_INDEX_NLIST": str(args.nlist),
        "AIRCODE_INDEX_RERANK": str(args.rerank),
        "AIRCODE_TORCH_THREADS": "1",
        "AIRCODE_LOG_LEVEL": "warning",
    }
    if not SHIPPED_WEIGHTS.exists():
        env["AIRCODE_ALLOW_UNTRAINED"] = "1"  # the encoder is not used: descriptors come precomputed
    server = LocalServer(data_dir, env)
    out: dict = {"size": n, "kind": args.kind, "queries": m, "k": args.k}
    try:
        server.wait_ready()
        rss0 = rss_bytes(server.proc.pid)
        t_build0 = time.perf_counter()
        t_requests = 0.0
        all_ids = np.empty(n, np.int64)
        # The vectors go to disk too, so the flat baseline need not generate them again.
        vectors_path = workdir / f"n{n}" / "vectors.npy"
        # Written chunk by chunk through a plain file and dropped from the page cache as it
        # goes: the benchmark's own 8 GB (at 1M) must not evict the server's database pages.
        header = np.lib.format.open_memmap(vectors_path, mode="w+", dtype=np.float32, shape=(n, DIM))
        vectors_offset = header.offset
        del header
        vectors = open(vectors_path, "r+b")
        with Client(server.url, timeout=600) as db:
            for start, rows in synth.iter_chunks(n):
                _write_rows_uncached(vectors, vectors_offset + start * DIM * 4, rows)
                for b in range(0, rows.shape[0], args.batch):
                    part = rows[b : b + args.batch]
                    frames = frames_for(start + b, part.shape[0], per_frame, n_robots)
                    t0 = time.perf_counter()
                    added = db.add_descriptors(part, frames)
                    t_requests += time.perf_counter() - t0
                    ids = [o.object_id for fr in added.frames for o in fr.objects]
                    all_ids[start + b : start + b + len(ids)] = ids
                ids = all_ids[start : start + rows.shape[0]]
                truth.update(rows, ids)
                frame_no = (np.arange(start, start + rows.shape[0]) // per_frame)
                mask = (frame_no % n_robots == 3) & (frame_no >= filt["time_min"]) & (frame_no <= filt["time_max"])
                truth_f.update(rows, ids, mask)
            out["insert_per_s"] = n / t_requests
            vectors.close()
            _drop_from_page_cache(vectors_path)
            # auto: wait until the IVF answers (the switch runs in the background).
            t_wait0 = time.perf_counter()
            index_type = None
            while True:
                index_type = httpx.get(server.url + "/v1/stats", timeout=60).json()["index_type"]
                if args.kind != "auto" or n < args.threshold or index_type != "auto/flat":
                    break
                if time.perf_counter() - t_wait0 > args.switch_timeout:
                    break
                time.sleep(0.5)
            out["switch_wait_s"] = time.perf_counter() - t_wait0
            out["build_s"] = time.perf_counter() - t_build0
            out["index_type"] = index_type

            def http_bench(filters: dict | None):
                times, got = [], []
                for i in range(-min(5, m), m):  # 5 warm-up queries first
                    q = queries[i % m][None]
                    t0 = time.perf_counter()
                    res = db.search_descriptors(q, k=args.k, min_score=-1.0, **(filters or {}))
                    dt = time.perf_counter() - t0
                    if i >= 0:
                        times.append(dt)
                        got.append([mt.object_id for mt in res.results[0]])
                return times, got

            times, got = http_bench(None)
            out["http"] = {"p50_ms": pct(times, 50), "p99_ms": pct(times, 99), "recall": recall_at_k(truth.ids, got, args.k)}
            times, got = http_bench(filt)
            out["http_filtered"] = {
                "p50_ms": pct(times, 50), "p99_ms": pct(times, 99), "recall": recall_at_k(truth_f.ids, got, args.k),
                "results_per_query": float(np.mean([len(g) for g in got])),
            }
            # Same period, same machine: the tail of a fixed computation as long as a query.
            out["machine_jitter"] = machine_jitter(out["http"]["p50_ms"], reps=m)
        out["server_rss_bytes_per_object"] = (rss_bytes(server.proc.pid) - rss0) / n
    finally:
        server.stop()

    # ---- in-process: the saved store, then the exact baseline
    gc.collect()
    rss_before = rss_bytes()
    t0 = time.perf_counter()
    from aircode_server.config import Settings

    settings = Settings(
        data_dir=data_dir, index_kind=args.kind, index_auto_threshold=args.threshold, index_nprobe=args.nprobe,
        index_nlist=args.nlist, index_rerank=args.rerank,
    )
    store = Store(data_dir, dim=DIM, **settings.store_options())
    out["load_s"] = time.perf_counter() - t0
    out["load_action"] = store.index_status["action"]
    # The store asks the OS to read its SQLite file into the page cache at open (in the
    # background); like a server that has been up a little while, queries start after it.
    store.prewarm_done.wait(600)
    out["prewarm"] = {**(store.prewarm_status or {}), "done_after_s": time.perf_counter() - t0}
    try:
        st = store.stats()
        out["index_active"] = st["index_active"]
        out["index_bytes_per_object"] = st["index_memory_bytes"] / n
        out["filter_bytes_per_object"] = st["filter_memory_bytes"] / n
        out["rss_bytes_per_object"] = (rss_bytes() - rss_before) / n
        times, got, times_idx = [], [], []
        for i in range(-min(5, m), m):
            q = queries[i % m][None]
            t1 = time.perf_counter()
            hits = store.search(q, args.k)
            dt = time.perf_counter() - t1
            t2 = time.perf_counter()
            store.index.search(q, args.k)
            dt_idx = time.perf_counter() - t2
            if i >= 0:
                times.append(dt)
                times_idx.append(dt_idx)
                got.append([h.object_id for h in hits[0]])
        out["inproc"] = {"p50_ms": pct(times, 50), "p99_ms": pct(times, 99), "recall": recall_at_k(truth.ids, got, args.k),
                         "index_only_p50_ms": pct(times_idx, 50), "index_only_p99_ms": pct(times_idx, 99)}
        ivf = getattr(store.index, "_active", store.index)
        if getattr(ivf, "kind", None) == "ivf":
            # nprobe sweep on the loaded index: the recall / latency trade-off.
            saved = ivf.conf["nprobe"]
            sweep = []
            for nprobe in args.sweep:
                ivf.conf["nprobe"] = nprobe
                ts, gs = [], []
                for i in range(m):
                    t1 = time.perf_counter()
                    hits = store.search(queries[i][None], args.k)
                    ts.append(time.perf_counter() - t1)
                    gs.append([h.object_id for h in hits[0]])
                sweep.append({"nprobe": nprobe, "p50_ms": pct(ts, 50), "p99_ms": pct(ts, 99),
                              "recall": recall_at_k(truth.ids, gs, args.k)})
            ivf.conf["nprobe"] = saved
            out["nprobe_sweep"] = sweep
            out["nlist"] = ivf.nlist
        f = SearchFilters(**filt)
        times, got = [], []
        for i in range(m):
            t1 = time.perf_counter()
            hits = store.search(queries[i][None], args.k, f)
            times.append(time.perf_counter() - t1)
            got.append([h.object_id for h in hits[0]])
        out["inproc_filtered"] = {"p50_ms": pct(times, 50), "p99_ms": pct(times, 99), "recall": recall_at_k(truth_f.ids, got, args.k)}
    finally:
        store.close()
        del store
        gc.collect()

    # Exact baseline: FAISS flat over the same vectors and ids.
    flat = FaissFlatIndex(DIM)
    vectors = np.load(vectors_path, mmap_mode="r")
    for start in range(0, n, synth.chunk):
        flat.add(all_ids[start : start + synth.chunk], np.asarray(vectors[start : start + synth.chunk]))
    del vectors
    vectors_path.unlink()
    m_flat = min(m, args.flat_queries)
    times, got = [], []
    for i in range(-min(2, m_flat), m_flat):
        t1 = time.perf_counter()
        _, ids = flat.search(queries[i % m][None], args.k)
        if i >= 0:
            times.append(time.perf_counter() - t1)
            got.append(ids[0].tolist())
    out["flat"] = {"p50_ms": pct(times, 50), "p99_ms": pct(times, 99), "queries": m_flat,
                   "recall": recall_at_k(truth.ids[:m_flat], got, args.k)}
    del flat
    gc.collect()
    out["speedup_inproc"] = out["flat"]["p50_ms"] / out["inproc"]["p50_ms"]
    out["speedup_http"] = out["flat"]["p50_ms"] / out["http"]["p50_ms"]
    return out


# ------------------------------------------------------------------ calibration
def calibrate(synth: Synth, n_scenes: int = 12) -> dict:
    """Non-zero / positive fractions of real descriptors (shipped weights) vs synthetic."""
    rows = synth.chunk_rows(0)[:2000]
    syn = {"nonzero": float((rows > 1e-6).mean()), "positive": float((rows > 0).mean())}
    result: dict = {"synthetic": syn}
    if not SHIPPED_WEIGHTS.exists():
        result["real"] = None
        result["note"] = f"no shipped weights at {SHIPPED_WEIGHTS}; not calibrated"
        return result
    from aircode_server.encoder.pipeline import EncoderPipeline
    from aircode_server.samples import render_scene

    pipe = EncoderPipeline(keypoints="sift", num_threads=1)
    descs = []
    for i in range(n_scenes):
        scene = render_scene(seed=i)
        image, regions = scene[0], scene[1]
        enc = pipe.encode(image, regions)
        descs.extend(o.descriptor for o in enc.objects)
    real = np.stack(descs) if descs else np.zeros((0, DIM))
    result["real"] = {
        "n": int(real.shape[0]),
        "nonzero": float((np.abs(real) > 1e-6).mean()) if real.size else None,
        "positive": float((real > 0).mean()) if real.size else None,
    }
    return result


# ------------------------------------------------------------------ report
COLUMNS = [
    ("size", "objects", "{:,}"),
    ("index_type", "index", "{}"),
    ("build_s", "build s", "{:.1f}"),
    ("insert_per_s", "insert/s", "{:,.0f}"),
    ("index_bytes_per_object", "index B/obj", "{:,.0f}"),
    ("rss_bytes_per_object", "RSS B/obj", "{:,.0f}"),
    ("inproc.p50_ms", "in-proc p50", "{:.2f}"),
    ("inproc.p99_ms", "in-proc p99", "{:.2f}"),
    ("http.p50_ms", "HTTP p50", "{:.2f}"),
    ("http.p99_ms", "HTTP p99", "{:.2f}"),
    ("http.recall", "recall@10", "{:.3f}"),
    ("http_filtered.p50_ms", "HTTP filt p50", "{:.2f}"),
    ("http_filtered.recall", "filt recall", "{:.3f}"),
    ("flat.p50_ms", "flat p50", "{:.2f}"),
    ("flat.p99_ms", "flat p99", "{:.2f}"),
    ("speedup_inproc", "speedup", "{:.1f}x"),
]


def _get(row: dict, key: str):
    for part in key.split("."):
        row = row.get(part) if isinstance(row, dict) else None
    return row


def table(results: list[dict]) -> str:
    head = "| " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|" + "|".join("---:" for _ in COLUMNS) + "|"
    lines = [head, sep]
    for r in results:
        cells = []
        for key, _, fmt in COLUMNS:
            v = _get(r, key)
            cells.append("-" if v is None else fmt.format(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="10000,100000,1000000", help="comma-separated object counts")
    p.add_argument("--quick", action="store_true", help="smoke run: 2,000 objects, threshold 1,000, 10 queries")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    p.add_argument("--queries", type=int, default=200, help="one-object queries per measurement")
    p.add_argument("--flat-queries", type=int, default=50, help="queries for the (slow) flat baseline")
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--kind", default="auto", help="server index_kind (auto, ivf, flat)")
    p.add_argument("--threshold", type=int, default=100_000, help="auto: flat -> IVF at this many objects")
    p.add_argument("--nprobe", type=int, default=16)
    p.add_argument("--nlist", type=int, default=0, help="0 = auto (~sqrt of 10x the size at the switch)")
    p.add_argument("--rerank", type=int, default=3)
    p.add_argument("--sweep", default="4,8,16,32", help="nprobe values timed in-process on the loaded IVF")
    p.add_argument("--batch", type=int, default=2048, help="descriptors per POST /v1/descriptors (2,048 x 8 KB fits max_upload_bytes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--switch-timeout", type=float, default=900.0, help="longest wait for the auto switch (s)")
    p.add_argument("--workdir", default=None, help="where the data directories go (default: a temp dir, removed)")
    p.add_argument("--calibrate", action="store_true", help="also compare synthetic vs real descriptor sparsity")
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.threshold, args.queries, args.flat_queries, args.batch = "2000", 1000, 10, 10, 500
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    args.sweep = [int(s) for s in args.sweep.split(",") if s.strip()]

    import shutil

    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="aircode-bench-index-"))
    work.mkdir(parents=True, exist_ok=True)
    report = {
        "machine": machine(),
        "command": "python bench/index.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "config": {k: getattr(args, k) for k in ("kind", "threshold", "nprobe", "nlist", "rerank", "k", "queries", "batch", "seed")},
        "results": [],
    }
    try:
        if args.calibrate:
            report["calibration"] = calibrate(Synth(seed=args.seed))
        for n in sizes:
            t0 = time.perf_counter()
            row = run_size(n, args, work)
            row["total_s"] = time.perf_counter() - t0
            report["results"].append(row)
            if not args.json:
                print(f"size {n:,} done in {row['total_s']:.0f} s", file=sys.stderr, flush=True)
            shutil.rmtree(work / f"n{n}", ignore_errors=True)
    finally:
        if not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        mach = report["machine"]
        print(f"machine: {mach['cpu']}, {mach['cores']} cores, {mach['memory_gb']} GB RAM, "
              f"python {mach['python']}, faiss {mach['faiss']}")
        print(f"command: {report['command']}")
        print(f"config: {report['config']}")
        if "calibration" in report:
            print(f"calibration: {report['calibration']}")
        print(table(report["results"]))
        for r in report["results"]:
            if r.get("nprobe_sweep"):
                cells = ", ".join(f"nprobe {e['nprobe']}: p50 {e['p50_ms']:.2f} ms, recall {e['recall']:.3f}" for e in r["nprobe_sweep"])
                print(f"{r['size']:,} objects, {r.get('nlist')} lists, in-process: {cells}")
        for r in report["results"]:
            if r.get("machine_jitter"):
                j = r["machine_jitter"]
                print(f"{r['size']:,} objects, machine tail (fixed {j['target_ms']:.1f} ms computation, {j['reps']} runs "
                      f"right after the HTTP queries): p50 {j['p50_ms']:.1f}, p99 {j['p99_ms']:.1f}, max {j['max_ms']:.1f} ms, "
                      f"{j['over_3x_p50']} runs over 3x p50")
        print("latencies in ms (one-object queries, k=10); speedup = flat p50 / in-process p50")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
