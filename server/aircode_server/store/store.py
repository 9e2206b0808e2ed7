"""The object store: SQLite rows (source of truth) + an in-memory vector index (derived).

Durability: SQLite in WAL mode with ``synchronous=FULL``, so a frame acknowledged by
``add_frame`` survives a crash or power loss. The index file (``data_dir/index.faiss``)
is only a cache that makes start-up fast; at open it is checked against SQLite and
repaired or rebuilt from the descriptor BLOBs when missing, unreadable, from another
database, or out of step.

Concurrency (the HTTP layer calls from a threadpool):
* one writer at a time (``_write_lock``), held across the SQLite transaction *and* the
  index mutation that follows, so the index changes in the same order as SQLite;
* readers use one SQLite connection per thread; WAL lets them read while a write runs;
* the index is guarded by a readers-writer lock, so searches run in parallel and a
  frame's objects appear in (or vanish from) the index all at once;
* a search result whose object id is not in SQLite (any more) is dropped, which covers
  the short window between a delete's commit and its index removal.

Ingest order: validate everything -> one SQLite transaction for the frame(s) and all
objects -> commit -> add all vectors to the index in one call. If the index add fails,
the committed rows are deleted again so the caller's error means "nothing stored".
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sqlite3
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..process_lock import FolderInUseError, lock_folder
from .columns import FilterColumns
from .index import INDEX_KINDS, BaseIndex, atomic_write_bytes, load_index, make_index
from .locks import RWLock
from .records import (
    FrameRecord,
    FrameRow,
    Hit,
    ObjectRecord,
    ObjectRow,
    PoseRecord,
    SearchFilters,
    StoreError,
    StoreSchemaError,
    StoreValidationError,
    validate_descriptors,
    validate_frame,
    validate_object,
)
from .schema import SCHEMA_VERSION, migrate, read_meta

logger = logging.getLogger(__name__)

DB_FILENAME = "aircode.sqlite3"

default_conf = {
    "dim": 2048,  # descriptor length; fixed for the life of a database (checked at open)
    "index_kind": "flat",  # a key of index.INDEX_KINDS: "flat" (exact faiss), "numpy", "ivf" (IVF-SQ8), "auto" (flat, IVF past a threshold)
    "index_options": None,  # dict for the kind's default_conf (ivf: nlist, nprobe, ...; auto: threshold, ivf)
    "rerank": 3,  # approximate kinds: fetch k * this candidates, re-score them with the float32 BLOBs (0 = off)
    "save_every": 1000,  # save the index file after this many write calls (0 = only on close/save_index)
    "unit_norm_tol": 1e-3,  # reject descriptors with |norm - 1| above this; None = no check
    "busy_timeout_s": 30.0,  # how long SQLite waits for a lock held by another connection
    "verify_sample": 16,  # at open, compare this many vectors of a loaded index with SQLite
    "rebuild_batch": 8192,  # descriptor BLOBs read per step when (re)building the index
    "index_threads": None,  # OpenMP threads for faiss (process-wide); None = leave faiss' default
    "prewarm": True,  # at open, have the OS read the database file into its page cache (if it fits; see prewarm_file)
}


def _mem_available_bytes() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def prewarm_file(path: str | Path, fd: int | None, *, max_fraction: float = 0.5, available: int | None = None) -> dict:
    """Ask the OS to read ``path`` into its page cache (POSIX_FADV_WILLNEED), if it fits.

    Re-ranking reads ~30 descriptor BLOBs per query; each 8 KB BLOB is a leaf cell plus two
    overflow pages that SQLite reads one after another, so on a cold cache a query can wait
    for ~90 dependent disk reads (see bench/RESULTS_index.md for what it did at 1M objects).
    The advice is only given when the file is at most ``max_fraction`` of the available
    memory, so a large database does not push everything else out of the cache. Returns
    {"action": "advised" | "skipped" | "unsupported", "bytes": size, "reason": ...}.

    ``fd``: an open descriptor of ``path`` to advise through (None only where the platform has
    no posix_fadvise); it is left open. The caller owns it on purpose: closing ANY descriptor
    of a file drops the process's POSIX locks on it, SQLite's included, so a database file
    must not be opened and closed here.
    """
    path = Path(path)
    size = path.stat().st_size if path.exists() else 0
    if not hasattr(os, "posix_fadvise"):
        return {"action": "unsupported", "bytes": size, "reason": "no posix_fadvise on this platform"}
    available = _mem_available_bytes() if available is None else available
    if available is None:
        return {"action": "skipped", "bytes": size, "reason": "available memory unknown"}
    if size > max_fraction * available:
        return {"action": "skipped", "bytes": size,
                "reason": f"file is {size} bytes, above {max_fraction:.0%} of the {available} bytes available"}
    os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
    return {"action": "advised", "bytes": size, "reason": None}


_OBJECT_COLUMNS = (
    "o.object_id, o.frame_id, o.region_index, o.x0, o.y0, o.x1, o.y1, o.label, o.track_id, "
    "o.num_keypoints, o.encoder_version, "
    "f.robot_id, f.map_id, f.timestamp, f.px, f.py, f.pz, f.qx, f.qy, f.qz, f.qw"
)


def _pose_from(cols: Sequence) -> PoseRecord | None:
    if any(c is None for c in cols):
        return None
    return PoseRecord(position=tuple(cols[:3]), orientation=tuple(cols[3:]))


def _object_row(r: Sequence) -> ObjectRow:
    return ObjectRow(
        object_id=r[0],
        frame_id=r[1],
        region_index=r[2],
        bbox=(r[3], r[4], r[5], r[6]),
        label=r[7],
        track_id=r[8],
        num_keypoints=r[9],
        encoder_version=r[10],
        robot_id=r[11],
        map_id=r[12],
        timestamp=r[13],
        pose=_pose_from(r[14:21]),
    )


_FRAME_COLUMNS = (
    "f.frame_id, f.robot_id, f.map_id, f.timestamp, f.px, f.py, f.pz, f.qx, f.qy, f.qz, f.qw, f.width, f.height, f.created_at"
)


def _frame_row(r, objects: list[ObjectRow]) -> FrameRow:
    """A FrameRow from a row whose first columns are ``_FRAME_COLUMNS``."""
    return FrameRow(frame_id=r[0], robot_id=r[1], map_id=r[2], timestamp=r[3], pose=_pose_from(r[4:11]),
                    width=r[11], height=r[12], created_at=r[13], objects=objects)


def _delete_frames_where(conn: sqlite3.Connection, where: str, args: tuple) -> tuple[int, np.ndarray]:
    """Inside the caller's write transaction: delete the frames matching ``where`` (their objects
    cascade); returns (frames deleted, the ids of their objects)."""
    object_ids = np.fromiter(
        (r[0] for r in conn.execute(f"SELECT object_id FROM objects WHERE frame_id IN (SELECT frame_id FROM frames WHERE {where})", args)),
        dtype=np.int64,
    )
    return conn.execute(f"DELETE FROM frames WHERE {where}", args).rowcount, object_ids


def _json_ids(ids: Iterable[int]) -> str:
    # Id lists go to SQLite as one JSON parameter (json_each) instead of one "?" per id,
    # so there is no limit on their length and the statement text is constant.
    return json.dumps([int(i) for i in ids])


LOCK_FILENAME = "aircode.lock"


class StoreInUseError(StoreError):
    """Another process has the data directory open."""


def _lock_data_dir(data_dir: Path):
    """Hold an exclusive lock on the data dir for this process (process_lock.lock_folder).

    Each process keeps its own in-memory index, so two servers on one data dir would
    silently diverge. The lock is per process (a second Store in the same process, e.g. a
    test reopening, is allowed) and vanishes when the process dies.
    """
    try:
        return lock_folder(data_dir, LOCK_FILENAME)
    except FolderInUseError as exc:
        raise StoreInUseError(
            f"data dir {data_dir} is in use by another aircode-db process (pid {exc.holder}); "
            "only one process may open a data dir (each holds its own copy of the index)"
        ) from None


class Store:
    """SQLite + vector index. See the module docstring for the guarantees.

    ``Store(data_dir, dim=2048, index_kind="flat", ...)``; keys as in ``default_conf``.
    Use as a context manager or call ``close()`` (which saves the index).
    """

    default_conf = default_conf

    def __init__(self, data_dir: str | Path, **conf):
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise TypeError(f"unknown Store options {sorted(unknown)}; known: {sorted(default_conf)}")
        self.conf = {**default_conf, **conf}
        self.dim = int(self.conf["dim"])
        self.index_kind = str(self.conf["index_kind"])
        if self.index_kind not in INDEX_KINDS:
            raise ValueError(f"unknown index kind {self.index_kind!r}; known: {sorted(INDEX_KINDS)}")
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._dir_lock = _lock_data_dir(self.data_dir)
        self.db_path = self.data_dir / DB_FILENAME
        self.index_path = self.data_dir / ("index" + INDEX_KINDS[self.index_kind].file_suffix)
        self.index_meta_path = self.index_path.with_name(self.index_path.name + ".json")

        self._write_lock = threading.Lock()
        self._index_lock = RWLock()
        self._conns_lock = threading.Lock()
        self._local = threading.local()
        self._reader_conns: dict[int, tuple[threading.Thread, sqlite3.Connection]] = {}
        self._closed = False
        self._writes_since_save = 0

        if self.conf["index_threads"] is not None and self.index_kind != "numpy":
            import faiss

            faiss.omp_set_num_threads(int(self.conf["index_threads"]))

        self._writer = self._connect()
        try:
            self._writer.execute("PRAGMA journal_mode=WAL")
            migrate(self._writer, self.dim)
            meta = read_meta(self._writer)
            stored_dim = int(meta["descriptor_dim"])
            if stored_dim != self.dim:
                raise StoreSchemaError(
                    f"database {self.db_path} holds {stored_dim}-d descriptors, store opened with dim={self.dim}"
                )
            self.store_uuid = meta["store_uuid"]
            #: What the page-cache prewarm did (see prewarm_file); None until it finished.
            self.prewarm_status: dict | None = None
            self.prewarm_done = threading.Event()
            # The prewarm advises through a descriptor the store keeps until its SQLite
            # connections are closed (see prewarm_file: closing one would drop SQLite's locks).
            self._prewarm_fd: int | None = None
            if self.conf["prewarm"]:
                if hasattr(os, "posix_fadvise"):
                    self._prewarm_fd = os.open(self.db_path, os.O_RDONLY)
                # In the background: it overlaps with loading the index file, and the OS
                # does the reading; queries never wait for it.
                threading.Thread(target=self._prewarm, name="aircode-prewarm", daemon=True).start()
            else:
                self.prewarm_done.set()
            self.index: BaseIndex
            #: What happened to the index file at open: {"action": "created" | "loaded" |
            #: "repaired" | "rebuilt", "reason": str | None, "added": n, "removed": n}.
            self.index_status: dict = {}
            self._columns = FilterColumns()
            self._columns.load(self._writer)
            self._open_index()
        except BaseException:
            self._writer.close()
            self._release_prewarm_fd()
            self._dir_lock.close()
            raise

    def _prewarm(self) -> None:
        try:
            self.prewarm_status = prewarm_file(self.db_path, self._prewarm_fd)
            logger.info("page-cache prewarm of %s: %s", self.db_path.name, self.prewarm_status)
        except OSError as exc:  # advice only: never fail the store for it
            self.prewarm_status = {"action": "failed", "bytes": None, "reason": str(exc)}
            logger.warning("page-cache prewarm of %s failed: %s", self.db_path, exc)
        finally:
            self.prewarm_done.set()

    # ------------------------------------------------------------------ connections
    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(
            self.db_path,
            timeout=float(self.conf["busy_timeout_s"]),
            isolation_level=None,  # autocommit; transactions are explicit BEGIN/COMMIT
            check_same_thread=False,  # close() runs on another thread than the readers
        )
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        return conn

    def _reader(self) -> sqlite3.Connection:
        self._check_open()
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._connect()
            with self._conns_lock:
                # Drop connections of threads that ended, so short-lived threads don't leak.
                for ident, (thread, old) in list(self._reader_conns.items()):
                    if not thread.is_alive():
                        old.close()
                        del self._reader_conns[ident]
                self._reader_conns[threading.get_ident()] = (threading.current_thread(), conn)
            self._local.conn = conn
        return conn

    @contextmanager
    def _read_txn(self):
        """A consistent snapshot across several SELECTs on this thread's connection."""
        conn = self._reader()
        conn.execute("BEGIN")
        try:
            yield conn
        finally:
            # SQLite may already have rolled back after an error; COMMIT would then
            # raise and hide the original exception.
            if conn.in_transaction:
                conn.execute("COMMIT")

    @contextmanager
    def _write_txn(self):
        conn = self._writer
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def _check_open(self) -> None:
        if self._closed:
            raise StoreError("store is closed")

    # ------------------------------------------------------------------ index open / repair
    def _all_object_ids(self, conn: sqlite3.Connection) -> np.ndarray:
        cur = conn.execute("SELECT object_id FROM objects ORDER BY object_id")
        return np.fromiter((r[0] for r in cur), dtype=np.int64)

    def _decode(self, object_id: int, blob: bytes) -> np.ndarray:
        vec = np.frombuffer(blob, dtype="<f4")
        if vec.shape != (self.dim,):
            raise StoreError(
                f"object {object_id}: stored descriptor has {vec.shape[0]} values, expected {self.dim}"
            )
        return vec

    def _load_descriptors(self, conn: sqlite3.Connection, ids: np.ndarray) -> np.ndarray:
        out = np.empty((ids.size, self.dim), dtype=np.float32)
        pos = {int(i): p for p, i in enumerate(ids)}
        step = int(self.conf["rebuild_batch"])
        for start in range(0, ids.size, step):
            chunk = ids[start : start + step]
            cur = conn.execute(
                "SELECT object_id, descriptor FROM objects WHERE object_id IN (SELECT value FROM json_each(?))",
                (_json_ids(chunk),),
            )
            for oid, blob in cur:
                out[pos[oid]] = self._decode(oid, blob)
        return out

    def _index_options(self) -> dict:
        return dict(self.conf["index_options"] or {})

    def _new_index(self) -> BaseIndex:
        return make_index(self.index_kind, self.dim, **self._index_options())

    def _add_from_sqlite(self, index: BaseIndex, conn: sqlite3.Connection, ids: np.ndarray) -> None:
        step = int(self.conf["rebuild_batch"])
        wants = getattr(index, "wants_training", None)
        if wants is not None and wants(int(ids.size)):
            # Train an approximate index on a sample of everything it will hold, before
            # adding (training on the first batch would fit the lists to that batch).
            rng = np.random.default_rng(0)
            n_sample = min(int(ids.size), 131072)
            sample_ids = np.sort(rng.choice(ids, n_sample, replace=False))
            index.train(self._load_descriptors(conn, sample_ids), n_expected=int(ids.size))
        for start in range(0, ids.size, step):
            chunk = ids[start : start + step]
            index.add(chunk, self._load_descriptors(conn, chunk))

    def _read_index_file(self) -> tuple[BaseIndex | None, str | None]:
        if not self.index_path.exists():
            return None, "index file missing"
        try:
            side = json.loads(self.index_meta_path.read_text())
        except (OSError, ValueError) as exc:
            return None, f"index metadata unreadable ({exc})"
        if side.get("store_uuid") != self.store_uuid:
            return None, "index file belongs to another database"
        if side.get("kind") != self.index_kind or side.get("dim") != self.dim:
            return None, f"index file is {side.get('kind')}/{side.get('dim')}, want {self.index_kind}/{self.dim}"
        try:
            return load_index(self.index_kind, self.index_path, self.dim, **self._index_options()), None
        except Exception as exc:  # faiss raises RuntimeError on a truncated file
            return None, f"index file unreadable ({type(exc).__name__}: {exc})"

    def _open_index(self) -> None:
        conn = self._writer
        sqlite_ids = self._all_object_ids(conn)
        index, reason = self._read_index_file()
        status = {"action": "loaded", "reason": None, "added": 0, "removed": 0}
        if index is not None:
            index_ids = np.sort(index.ids())
            extra = np.setdiff1d(index_ids, sqlite_ids, assume_unique=True)
            missing = np.setdiff1d(sqlite_ids, index_ids, assume_unique=True)
            common = np.intersect1d(index_ids, sqlite_ids, assume_unique=True)
            n_check = min(int(self.conf["verify_sample"]), common.size)
            if n_check:
                sample = np.random.default_rng().choice(common, size=n_check, replace=False)
                got, want = index.reconstruct(sample), self._load_descriptors(conn, sample)
                min_cos = getattr(index, "reconstruct_min_cos", None)
                if min_cos is None:
                    same = np.allclose(got, want, atol=1e-6)
                else:
                    # Quantised codes: the code must still point where the vector does.
                    cos = (got * want).sum(1) / np.maximum(
                        np.linalg.norm(got, axis=1) * np.linalg.norm(want, axis=1), 1e-12
                    )
                    same = bool((cos >= min_cos).all())
                if not same:
                    index, reason = None, "index vectors differ from SQLite descriptors"
            if index is not None and (extra.size or missing.size):
                index.remove(extra)
                self._add_from_sqlite(index, conn, missing)
                status = {
                    "action": "repaired",
                    "reason": f"index out of step: {missing.size} missing, {extra.size} extra",
                    "added": int(missing.size),
                    "removed": int(extra.size),
                }
                logger.warning(
                    "index %s repaired: added %d missing ids, removed %d extra ids",
                    self.index_path, missing.size, extra.size,
                )
        if index is None:
            index = self._new_index()
            self._add_from_sqlite(index, conn, sqlite_ids)
            if sqlite_ids.size == 0 and not self.index_path.exists():
                status = {"action": "created", "reason": None, "added": 0, "removed": 0}
                logger.info("new empty index %s", self.index_path)
            else:
                status = {"action": "rebuilt", "reason": reason, "added": int(sqlite_ids.size), "removed": 0}
                logger.warning(
                    "index %s rebuilt from SQLite (%s): %d vectors", self.index_path, reason, sqlite_ids.size
                )
        else:
            logger.info("index %s loaded: %d vectors", self.index_path, len(index))
        self.index = index
        self.index_status = status
        if status["action"] != "loaded":
            self._save_index_locked()
        maybe_switch = getattr(index, "maybe_switch", None)
        if maybe_switch is not None:
            maybe_switch()  # auto: a flat loaded above the threshold starts its switch

    # ------------------------------------------------------------------ writes
    def add_frame(self, frame: FrameRecord, objects: Sequence[ObjectRecord]) -> tuple[int, list[int]]:
        """Insert one frame and its objects atomically; returns (frame_id, object_ids)."""
        return self.add_frames([(frame, objects)])[0]

    def add_frames(
        self, items: Sequence[tuple[FrameRecord, Sequence[ObjectRecord]]]
    ) -> list[tuple[int, list[int]]]:
        """Insert many frames in ONE transaction (all or nothing), then index them at once.

        Returns ``[(frame_id, [object_id, ...]), ...]`` in input order.
        """
        tol = self.conf["unit_norm_tol"]
        prepared = []
        for n, item in enumerate(items):
            try:
                frame, objects = item
            except (TypeError, ValueError):
                raise StoreValidationError(f"item {n} must be a (FrameRecord, [ObjectRecord]) pair") from None
            validate_frame(frame)
            objects = list(objects)
            descs = [validate_object(o, self.dim, tol, check_values=False) for o in objects]
            prepared.append((frame, objects, descs))
        if not prepared:
            return []
        all_objects = [o for _, objects, _ in prepared for o in objects]
        vectors = (
            np.stack([d for _, _, descs in prepared for d in descs])
            if all_objects else np.zeros((0, self.dim), np.float32)
        )
        validate_descriptors(all_objects, vectors, tol)

        with self._write_lock:
            self._check_open()
            now = time.time()
            results: list[tuple[int, list[int]]] = []
            with self._write_txn() as conn:
                for frame, objects, descs in prepared:
                    results.append(self._insert_frame(conn, frame, objects, descs, now))
            timestamps = [float(f.timestamp) if f.timestamp is not None else now for f, _, _ in prepared]
            all_ids = np.asarray([i for _, ids in results for i in ids], dtype=np.int64)
            if all_ids.size:
                try:
                    with self._index_lock.write():
                        self.index.add(all_ids, vectors)
                        for (frame_id, ids), (frame, objects, _), ts in zip(results, prepared, timestamps):
                            self._columns.add(
                                ids, frame_id, frame.map_id, frame.robot_id, ts,
                                [o.encoder_version for o in objects],
                            )
                except BaseException:
                    logger.exception("index add failed; removing the frames just committed")
                    self._columns.remove(all_ids)
                    with self._write_txn() as conn:
                        conn.execute(
                            "DELETE FROM frames WHERE frame_id IN (SELECT value FROM json_each(?))",
                            (_json_ids(f for f, _ in results),),
                        )
                    raise
            self._after_write()
        return results

    def _insert_frame(self, conn, frame: FrameRecord, objects, descs, now: float):
        conn.execute("INSERT OR IGNORE INTO maps(map_id, created_at) VALUES (?, ?)", (frame.map_id, now))
        pose = frame.pose.as_columns() if frame.pose is not None else (None,) * 7
        ts = float(frame.timestamp) if frame.timestamp is not None else now
        cur = conn.execute(
            "INSERT INTO frames(robot_id, map_id, timestamp, px, py, pz, qx, qy, qz, qw, width, height, created_at)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (frame.robot_id, frame.map_id, ts, *pose, int(frame.width), int(frame.height), now),
        )
        frame_id = int(cur.lastrowid)
        return frame_id, self._insert_objects(conn, frame_id, objects, descs)

    def _insert_objects(self, conn, frame_id: int, objects, descs) -> list[int]:
        if not objects:
            return []
        rows = []
        for obj, desc in zip(objects, descs):
            x0, y0, x1, y1 = (float(v) for v in obj.bbox)
            rows.append((
                frame_id,
                int(obj.region_index),
                x0, y0, x1, y1,
                obj.label,
                None if obj.track_id is None else int(obj.track_id),
                int(obj.num_keypoints),
                desc.astype("<f4", copy=False).tobytes(),
                obj.encoder_version,
            ))
        conn.executemany(
            "INSERT INTO objects(frame_id, region_index, x0, y0, x1, y1, label, track_id, num_keypoints,"
            " descriptor, encoder_version) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            rows,
        )
        # One writer inside an IMMEDIATE transaction: AUTOINCREMENT hands out consecutive
        # ids, so the frame's objects are the last len(rows) ids.
        last = int(conn.execute("SELECT last_insert_rowid()").fetchone()[0])
        return list(range(last - len(rows) + 1, last + 1))

    def delete_frame(self, frame_id: int) -> bool:
        """Delete a frame and its objects; False when no such frame."""
        return self.delete_frames([frame_id]) == 1

    def delete_frames(self, frame_ids: Iterable[int]) -> int:
        """Delete frames (and their objects) in one transaction; returns frames deleted."""
        with self._write_lock:
            self._check_open()
            with self._write_txn() as conn:
                n, object_ids = _delete_frames_where(conn, "frame_id IN (SELECT value FROM json_each(?))", (_json_ids(frame_ids),))
            self._forget(object_ids, n)
        return int(n)

    def delete_map(self, map_id: str) -> tuple[int, int] | None:
        """Delete a map with all its frames and objects in one transaction: (frames, objects)
        deleted, or None when there is no such map."""
        with self._write_lock:
            self._check_open()
            with self._write_txn() as conn:
                if conn.execute("SELECT 1 FROM maps WHERE map_id = ?", (map_id,)).fetchone() is None:
                    return None
                n, object_ids = _delete_frames_where(conn, "map_id = ?", (map_id,))
                conn.execute("DELETE FROM maps WHERE map_id = ?", (map_id,))
            self._forget(object_ids, n + 1)
        return int(n), int(object_ids.size)

    def _forget(self, object_ids: np.ndarray, changed: int) -> None:
        """After a committed delete (caller holds ``_write_lock``): drop the objects from the
        filter columns and the index; ``changed`` rows deleted counts as a write."""
        if object_ids.size:
            with self._index_lock.write():
                self._columns.remove(object_ids)
                self.index.remove(object_ids)
        if changed:
            self._after_write()

    def _after_write(self) -> None:
        self._writes_since_save += 1
        every = int(self.conf["save_every"])
        if every > 0 and self._writes_since_save >= every:
            try:
                self._save_index_locked()
            except OSError:
                # The index file is a cache; failing to refresh it must not fail the write.
                logger.exception("periodic index save failed")

    # ------------------------------------------------------------------ index persistence
    def _save_index_locked(self) -> None:
        """Save the index; caller holds ``_write_lock`` (so index and SQLite agree)."""
        with self._index_lock.read():
            self.index.save(self.index_path)
            count = len(self.index)
        side = {
            "store_uuid": self.store_uuid,
            "kind": self.index_kind,
            "dim": self.dim,
            "count": count,
            "schema_version": SCHEMA_VERSION,
            "saved_at": time.time(),
        }
        atomic_write_bytes(self.index_meta_path, json.dumps(side).encode())
        self._writes_since_save = 0

    def rebuild_index(self) -> dict:
        """Rebuild the index from the SQLite descriptors, swap it in, save it.

        Searches keep using the old index while the new one is built; writes wait.
        Returns ``index_status`` of the rebuild.
        """
        with self._write_lock:
            self._check_open()
            ids = self._all_object_ids(self._writer)
            fresh = self._new_index()
            self._add_from_sqlite(fresh, self._writer, ids)
            with self._index_lock.write():
                self.index = fresh
            self.index_status = {"action": "rebuilt", "reason": "requested", "added": int(ids.size), "removed": 0}
            logger.info("index %s rebuilt on request: %d vectors", self.index_path, ids.size)
            self._save_index_locked()
            return dict(self.index_status)

    def save_index(self) -> None:
        with self._write_lock:
            self._check_open()
            self._save_index_locked()

    def close(self) -> None:
        """Save the index and close all connections. Idempotent."""
        with self._write_lock:
            if self._closed:
                return
            try:
                self._save_index_locked()
            finally:
                self._closed = True
                with self._conns_lock:
                    for _, conn in self._reader_conns.values():
                        conn.close()
                    self._reader_conns.clear()
                self._writer.close()
                self._release_prewarm_fd()
                self._dir_lock.close()

    def _release_prewarm_fd(self) -> None:
        """Close the prewarm descriptor; only after every SQLite connection here is closed."""
        fd = getattr(self, "_prewarm_fd", None)
        if fd is None:
            return
        done = getattr(self, "prewarm_done", None)
        if done is not None and not done.wait(60):
            logger.warning("page-cache prewarm still running at close; leaving its descriptor open")
            return
        self._prewarm_fd = None
        os.close(fd)

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ reads
    def get_frame(self, frame_id: int) -> FrameRow | None:
        with self._read_txn() as conn:
            r = conn.execute(
                f"SELECT {_FRAME_COLUMNS} FROM frames f WHERE f.frame_id = ?",
                (int(frame_id),),
            ).fetchone()
            if r is None:
                return None
            objs = conn.execute(
                f"SELECT {_OBJECT_COLUMNS} FROM objects o JOIN frames f ON f.frame_id = o.frame_id"
                " WHERE o.frame_id = ? ORDER BY o.region_index, o.object_id",
                (int(frame_id),),
            ).fetchall()
        return _frame_row(r, [_object_row(o) for o in objs])

    def list_frames(
        self,
        *,
        after: int = 0,
        limit: int = 100,
        map_id: str | None = None,
        robot_id: str | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
        map_ids: tuple[str, ...] | None = None,
    ) -> list[tuple[FrameRow, int]]:
        """Frames with ids above ``after`` in id order, at most ``limit``, each with its object
        count (``FrameRow.objects`` left empty). ``map_ids``: the maps that may be listed (an API
        key's scope; None = all)."""
        where, args = ["f.frame_id > ?"], [int(after)]
        for column, value in (("f.map_id = ?", map_id), ("f.robot_id = ?", robot_id),
                              ("f.timestamp >= ?", time_min), ("f.timestamp <= ?", time_max)):
            if value is not None:
                where.append(column)
                args.append(value)
        if map_ids is not None:
            where.append("f.map_id IN (SELECT value FROM json_each(?))")
            args.append(json.dumps(list(map_ids)))
        rows = self._reader().execute(
            f"SELECT {_FRAME_COLUMNS}, (SELECT COUNT(*) FROM objects o WHERE o.frame_id = f.frame_id)"
            f" FROM frames f WHERE {' AND '.join(where)} ORDER BY f.frame_id LIMIT ?",
            (*args, int(limit)),
        ).fetchall()
        return [(_frame_row(r, []), int(r[14])) for r in rows]

    def objects_by_id(self, ids: Iterable[int]) -> dict[int, ObjectRow]:
        """Rows (with their frame's fields) for the ids that exist; unknown ids are absent."""
        ids = [int(i) for i in ids]
        if not ids:
            return {}
        conn = self._reader()
        rows = conn.execute(
            f"SELECT {_OBJECT_COLUMNS} FROM objects o JOIN frames f ON f.frame_id = o.frame_id"
            " WHERE o.object_id IN (SELECT value FROM json_each(?))",
            (_json_ids(ids),),
        ).fetchall()
        return {r[0]: _object_row(r) for r in rows}

    def descriptors_by_id(self, ids: Iterable[int]) -> dict[int, np.ndarray]:
        """Stored descriptors (dim,) float32 for the ids that exist."""
        ids = [int(i) for i in ids]
        if not ids:
            return {}
        conn = self._reader()
        rows = conn.execute(
            "SELECT object_id, descriptor FROM objects WHERE object_id IN (SELECT value FROM json_each(?))",
            (_json_ids(ids),),
        ).fetchall()
        return {oid: self._decode(oid, blob).copy() for oid, blob in rows}

    def _excluded_objects(self, frame_ids) -> np.ndarray:
        # The objects of a few frames: one indexed lookup (objects_frame_id).
        cur = self._reader().execute(
            "SELECT object_id FROM objects WHERE frame_id IN (SELECT value FROM json_each(?))",
            (_json_ids(frame_ids),),
        )
        return np.fromiter((r[0] for r in cur), dtype=np.int64)

    def _filter_mask(self, filters: SearchFilters | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(allowed_mask over object ids, excluded_ids) for the index search; None = no restriction.

        Map / robot / time / encoder conditions come from the in-memory columns (no SQL,
        no id lists); excluded frames are looked up through SQLite's frame_id index. An
        encoder condition that every stored object passes is dropped.
        """
        if (
            filters is not None and filters.encoder_versions is not None
            and self._columns.all_of_encoders(filters.encoder_versions)
        ):
            filters = dataclasses.replace(filters, encoder_versions=None)
        if filters is None or filters.is_empty():
            return None, None
        excluded = self._excluded_objects(filters.exclude_frame_ids) if filters.exclude_frame_ids else None
        only_exclusions = (
            filters.map_id is None and filters.map_ids is None and filters.robot_id is None
            and filters.time_min is None and filters.time_max is None and filters.encoder_versions is None
        )
        if only_exclusions:
            return None, excluded
        return self._columns.mask(filters, excluded), None

    def search(self, queries, k: int, filters: SearchFilters | None = None) -> list[list[Hit]]:
        """Top-``k`` stored objects per query row, best first, filters applied in the index.

        ``queries``: (m, dim) float32. Returns m lists of ``Hit(object_id, score)``; a list
        is shorter than k only when fewer than k stored objects pass the filters.

        With an approximate index the index proposes ``k * rerank`` candidates from its
        codes and they are re-scored here with the float32 descriptors from SQLite, so
        scores are exact cosines and the final order is exact within the candidates.
        """
        q = np.asarray(queries)
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise StoreValidationError(f"queries must have shape (m, {self.dim}), got {q.shape}")
        if int(k) < 1:
            raise StoreValidationError(f"k must be >= 1, got {k}")
        k = int(k)
        self._check_open()
        allowed_mask, excluded = self._filter_mask(filters)
        with self._index_lock.read():
            index = self.index
            rerank = int(self.conf["rerank"]) if not index.exact else 0
            k_fetch = k * rerank if rerank > 1 else k
            scores, ids = index.search(q, k_fetch, excluded_ids=excluded, allowed_mask=allowed_mask)
        found = np.unique(ids[ids >= 0])
        if rerank:
            return self._rerank(np.ascontiguousarray(q, dtype=np.float32), ids, found, k)
        if found.size:
            cur = self._reader().execute(
                "SELECT object_id FROM objects WHERE object_id IN (SELECT value FROM json_each(?))",
                (_json_ids(found),),
            )
            alive = {r[0] for r in cur}
        else:
            alive = set()
        return [
            [Hit(int(i), float(s)) for s, i in zip(srow, irow) if i >= 0 and int(i) in alive]
            for srow, irow in zip(scores, ids)
        ]

    def _rerank(self, q: np.ndarray, ids: np.ndarray, found: np.ndarray, k: int) -> list[list[Hit]]:
        vectors = self.descriptors_by_id(found) if found.size else {}  # absent = deleted meanwhile
        out = []
        for r in range(q.shape[0]):
            cand = [int(i) for i in ids[r] if i >= 0 and int(i) in vectors]
            if not cand:
                out.append([])
                continue
            mat = np.stack([vectors[i] for i in cand])
            exact = mat @ q[r]
            cand_ids = np.asarray(cand, dtype=np.int64)
            order = np.lexsort((cand_ids, -exact))[:k]  # score desc, then id asc
            out.append([Hit(int(cand_ids[j]), float(exact[j])) for j in order])
        return out

    def stats(self) -> dict:
        with self._read_txn() as conn:
            n_maps = conn.execute("SELECT COUNT(*) FROM maps").fetchone()[0]
            n_frames = conn.execute("SELECT COUNT(*) FROM frames").fetchone()[0]
            n_objects = conn.execute("SELECT COUNT(*) FROM objects").fetchone()[0]
            per_map = {m: {"frames": 0, "objects": 0} for (m,) in conn.execute("SELECT map_id FROM maps")}
            for m, nf in conn.execute("SELECT map_id, COUNT(*) FROM frames GROUP BY map_id"):
                per_map.setdefault(m, {"frames": 0, "objects": 0})["frames"] = nf
            for m, no in conn.execute(
                "SELECT f.map_id, COUNT(*) FROM objects o JOIN frames f ON f.frame_id = o.frame_id GROUP BY f.map_id"
            ):
                per_map.setdefault(m, {"frames": 0, "objects": 0})["objects"] = no
            per_encoder = dict(conn.execute("SELECT encoder_version, COUNT(*) FROM objects GROUP BY encoder_version"))
        with self._index_lock.read():
            index_size = len(self.index)
            active = getattr(self.index, "active_kind", self.index.kind)
            memory = getattr(self.index, "memory_bytes", None)
            memory = int(memory()) if memory is not None else index_size * (self.dim * 4 + 8)
            switching = bool(self.index.switching)
            tombstones = int(self.index.tombstones)
        return {
            "maps": n_maps,
            "frames": n_frames,
            "objects": n_objects,
            "index_size": index_size,
            # auto shows which index answers now: "auto/flat", then "auto/ivf"
            "index_type": self.index_kind if active == self.index_kind else f"{self.index_kind}/{active}",
            "index_active": active,
            "index_memory_bytes": memory,
            "filter_memory_bytes": self._columns.nbytes,
            "index_switching": switching,
            "index_tombstones": tombstones,
            "index_status": dict(self.index_status) if self.index_status else None,
            "per_map": per_map,
            # objects per encoder (weights id) that made their descriptors: those of other
            # weights than the server's cannot be compared with its queries
            "per_encoder": per_encoder,
        }

    def __len__(self) -> int:
        with self._index_lock.read():
            return len(self.index)
