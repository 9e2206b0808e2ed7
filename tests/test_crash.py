"""Crash safety: SIGKILL the real server while clients stream writes, restart, check the store.

Each trial, on the same data directory (so crashes pile up the way they would in the field):

1. start ``aircode-db serve``; two client threads stream ingests (and a few deletes) and
   record every acknowledged frame id with its object ids;
2. SIGKILL the server at a seeded random moment (mid-encode, mid-commit or mid-index-add);
3. restart it and check

   * every acknowledged frame is there with exactly the objects its ack listed, and every
     acknowledged delete stayed deleted;
   * no half-written frame: a frame whose ack was lost (the kill came between commit and
     response) is allowed only if it is complete, i.e. it has as many objects as the
     encoder makes for its image and regions; no frame comes from anywhere else;
   * the index agrees with SQLite (``/v1/stats`` index_size == objects == rows), each
     stored descriptor finds its own object first, and a revisit query with a stored
     frame's own image finds each of its objects with score ~1.

Every image is unique (rendered from the request's sequence number), so a descriptor's own
object is the only exact match and "finds itself first" is a real check. The short test
runs in CI; the ``slow`` one repeats the trial 24 times with other kill points.
"""

from __future__ import annotations

import random
import signal
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from aircode_client import Client
from aircode_client.errors import AirCodeAPIError, AirCodeConnectionError
from aircode_server.samples import encode_jpeg, render_scene
from aircode_server.store.store import DB_FILENAME
from conftest import ServerProcess, ops_server_env

pytestmark = pytest.mark.integration

WIDTH, HEIGHT, N_OBJECTS = 400, 240, 2  # small frames (~0.1 s an ingest on one thread); 2 objects of <=170 px fit
ROBOT = "crash-bot"


def scene(seq: int) -> tuple[bytes, list[dict], dict]:
    """(jpeg, regions, pose) of request ``seq``; the same seq always gives the same bytes."""
    s = render_scene(10_000 + seq, WIDTH, HEIGHT, N_OBJECTS)
    return encode_jpeg(s.image), [{"bbox": b} for b in s.boxes], s.pose


@dataclass
class Ledger:
    """What the clients know: acknowledged writes, and requests whose outcome is unknown."""

    acked: dict[int, tuple[int, dict[int, int]]] = field(default_factory=dict)  # frame_id -> (seq, {region_index: object_id})
    deleted: set[int] = field(default_factory=set)  # acknowledged deletes
    maybe_deleted: set[int] = field(default_factory=set)  # delete sent, no answer (kill)
    unknown_seqs: set[int] = field(default_factory=set)  # ingest sent, no answer (kill)
    errors: list[str] = field(default_factory=list)  # anything but success or a dropped connection
    lock: threading.Lock = field(default_factory=threading.Lock)
    next_seq: int = 0

    def take_seq(self) -> int:
        with self.lock:
            self.next_seq += 1
            return self.next_seq


def stream(url: str, ledger: Ledger, stop: threading.Event, rng: random.Random) -> None:
    """Ingest (and now and then delete) until the server goes away or ``stop`` is set."""
    try:
        _stream(url, ledger, stop, rng)
    except Exception as exc:  # a thread's exception would otherwise only be a warning
        ledger.errors.append(f"client thread crashed: {type(exc).__name__}: {exc}")


def _stream(url: str, ledger: Ledger, stop: threading.Event, rng: random.Random) -> None:
    with Client(url, timeout=60) as db:
        while not stop.is_set():
            with ledger.lock:
                deletable = sorted(ledger.acked)
            if deletable and rng.random() < 0.15:
                fid = rng.choice(deletable)
                with ledger.lock:
                    if fid not in ledger.acked:
                        continue
                    ledger.maybe_deleted.add(fid)
                try:
                    db.delete_frame(fid)
                except AirCodeConnectionError:
                    return
                except AirCodeAPIError as exc:
                    if exc.status != 404:  # the other thread may have deleted it first
                        ledger.errors.append(f"delete {fid}: {exc}")
                    continue
                with ledger.lock:
                    ledger.maybe_deleted.discard(fid)
                    ledger.acked.pop(fid, None)
                    ledger.deleted.add(fid)
                continue
            seq = ledger.take_seq()
            jpeg, regions, pose = scene(seq)
            with ledger.lock:
                ledger.unknown_seqs.add(seq)
            try:
                created = db.add_frame(jpeg, robot_id=ROBOT, pose=pose, timestamp=float(seq), regions=regions)
            except AirCodeConnectionError:
                return
            except AirCodeAPIError as exc:
                ledger.errors.append(f"ingest seq {seq}: {exc}")
                return
            with ledger.lock:
                ledger.unknown_seqs.discard(seq)
                ledger.acked[created.frame_id] = (seq, {o.region_index: o.object_id for o in created.objects})


def read_sqlite(data_dir: Path) -> tuple[dict[int, float], dict[int, list[int]], dict[int, np.ndarray]]:
    """(frame_id -> timestamp, frame_id -> object ids, object_id -> descriptor) straight from the file."""
    conn = sqlite3.connect(f"file:{data_dir / DB_FILENAME}?mode=ro", uri=True)
    try:
        frames = dict(conn.execute("SELECT frame_id, timestamp FROM frames"))
        objects: dict[int, list[int]] = {fid: [] for fid in frames}
        descriptors = {}
        for oid, fid, blob in conn.execute("SELECT object_id, frame_id, descriptor FROM objects ORDER BY object_id"):
            assert fid in objects, f"object {oid} belongs to frame {fid}, which does not exist"
            objects[fid].append(oid)
            descriptors[oid] = np.frombuffer(blob, dtype="<f4").copy()
    finally:
        conn.close()
    return frames, objects, descriptors


def check_store(srv: ServerProcess, ledger: Ledger, rng: random.Random, n_image_queries: int) -> int:
    """All the post-restart checks; returns the number of frames whose ack was lost but that landed."""
    frames, objects, descriptors = read_sqlite(srv.data_dir)
    with Client(srv.url, timeout=60) as db:
        trained = "untrained" not in db.health().weights
        # Acknowledged frames are all there, each with exactly the acknowledged objects.
        for fid, (seq, by_region) in ledger.acked.items():
            if fid in ledger.maybe_deleted:
                continue
            frame = db.get_frame(fid)
            assert frame.timestamp == float(seq)
            assert {o.region_index: o.object_id for o in frame.objects} == by_region, f"frame {fid} objects changed"
            assert sorted(objects[fid]) == sorted(by_region.values())
        for fid in ledger.deleted:
            assert fid not in frames, f"acknowledged delete of frame {fid} was lost"
            with pytest.raises(AirCodeAPIError) as err:
                db.get_frame(fid)
            assert err.value.status == 404
        # Frames nobody acknowledged: only from requests cut off by the kill, and complete.
        known = set(ledger.acked) | ledger.maybe_deleted
        by_seq = {}
        for fid, ts in frames.items():
            if fid in known:
                continue
            seq = int(ts)
            assert seq in ledger.unknown_seqs, f"frame {fid} (seq {seq}) was never sent or was answered as failed"
            assert seq not in by_seq, f"request seq {seq} was stored twice (frames {by_seq[seq]} and {fid})"
            by_seq[seq] = fid
            jpeg, regions, _ = scene(seq)
            encodable = db.query_objects(jpeg, regions=regions, k=1, min_score=-1.0)
            assert len(objects[fid]) == len(encodable.objects), (
                f"half-written frame {fid}: {len(objects[fid])} objects stored, "
                f"{len(encodable.objects)} regions encodable"
            )
        # Adopt them: later trials check them like acknowledged frames.
        for seq, fid in by_seq.items():
            frame = db.get_frame(fid)
            ledger.acked[fid] = (seq, {o.region_index: o.object_id for o in frame.objects})
        ledger.unknown_seqs.clear()
        for fid in list(ledger.maybe_deleted):
            ledger.maybe_deleted.discard(fid)
            if fid in frames:
                continue
            ledger.acked.pop(fid, None)
            ledger.deleted.add(fid)

        # The index agrees with SQLite.
        stats = db.stats()
        assert stats.objects == len(descriptors) == stats.index_size, (stats, len(descriptors))
        assert stats.frames == len(frames)
        # Each stored descriptor finds its own object in the index. The search is narrowed
        # to the object's frame (timestamp == seq, a filter applied inside the index
        # search): untrained weights give nearly parallel descriptors, so across the whole
        # store "itself first" only holds for trained ones (checked below when shipped).
        for fid, oids in objects.items():
            if not oids:
                continue
            ts = frames[fid]
            found = db.search_descriptors(np.stack([descriptors[o] for o in oids]), k=5, min_score=-1.0,
                                          time_min=ts, time_max=ts)
            for oid, matches in zip(oids, found.results):
                own = [m for m in matches if m.object_id == oid]
                assert own and own[0].score > 0.999, (
                    f"object {oid} of frame {fid} is not in the index: {[(m.object_id, m.score) for m in matches]}"
                )
        if trained and descriptors:
            ids = np.fromiter(descriptors, dtype=np.int64)
            found = db.search_descriptors(np.stack([descriptors[i] for i in ids]), k=3, min_score=-1.0)
            for oid, matches in zip(ids, found.results):
                own = [m for m in matches if m.object_id == oid]
                assert own and own[0].score >= matches[0].score - 1e-5, (
                    f"object {oid} does not find itself first: {[(m.object_id, round(m.score, 6)) for m in matches]}"
                )
        # Revisit queries with a stored frame's own image find its objects (in that frame).
        sample = rng.sample(sorted(ledger.acked), min(n_image_queries, len(ledger.acked)))
        for fid in sample:
            seq, by_region = ledger.acked[fid]
            jpeg, regions, _ = scene(seq)
            window = {} if trained else {"time_min": float(seq), "time_max": float(seq)}
            result = db.query_objects(jpeg, regions=regions, k=5, min_score=-1.0, **window)
            got = {o.region_index: o.matches for o in result.objects}
            for region_index, oid in by_region.items():
                hit = [m for m in got.get(region_index, []) if m.object_id == oid]
                assert hit and hit[0].score > 0.999, f"frame {fid} region {region_index}: object {oid} not found"
    return len(by_seq)


def run_trials(tmp_path: Path, n_trials: int, seed: int, n_image_queries: int = 3) -> dict:
    rng = random.Random(seed)
    data_dir = tmp_path / "data"
    env = ops_server_env()
    ledger = Ledger()
    # cut_off: requests in flight at a kill (no answer); lost_ack_landed: those of them that
    # had committed (complete) before the kill; the rest left nothing behind.
    summary = {"trials": 0, "acked": 0, "deleted": 0, "cut_off": 0, "lost_ack_landed": 0, "kill_after_s": []}
    for trial in range(n_trials):
        srv = ServerProcess(data_dir, extra_env=env).start()
        try:
            if trial:  # the previous kill's aftermath
                summary["lost_ack_landed"] += check_store(srv, ledger, rng, n_image_queries)
            stop = threading.Event()
            threads = [
                threading.Thread(target=stream, args=(srv.url, ledger, stop, random.Random(rng.random())), daemon=True)
                for _ in range(2)
            ]
            for t in threads:
                t.start()
            # Kill points spread over the stream: mid-encode, mid-commit, mid-index-add, between.
            delay = rng.uniform(0.15, 2.0)
            time.sleep(delay)
            srv.proc.send_signal(signal.SIGKILL)
            srv.proc.wait(timeout=30)
            stop.set()
            for t in threads:
                t.join(timeout=60)
                assert not t.is_alive(), "a client thread hung after the kill"
            assert not ledger.errors, ledger.errors
            summary["kill_after_s"].append(round(delay, 3))
            summary["cut_off"] += len(ledger.unknown_seqs) + len(ledger.maybe_deleted)
        finally:
            srv.stop()
        summary["trials"] += 1
    srv = ServerProcess(data_dir, extra_env=env).start()
    try:
        summary["lost_ack_landed"] += check_store(srv, ledger, rng, n_image_queries)
    finally:
        srv.stop()
    summary["acked"] = len(ledger.acked)
    summary["deleted"] = len(ledger.deleted)
    print(f"crash trials survived: {summary}")
    return summary


def test_sigkill_during_ingest_loses_nothing_acknowledged(tmp_path):
    summary = run_trials(tmp_path, n_trials=3, seed=5)
    assert summary["trials"] == 3
    assert summary["acked"] > 0


@pytest.mark.slow
def test_sigkill_during_ingest_24_trials(tmp_path):
    summary = run_trials(tmp_path, n_trials=24, seed=2024, n_image_queries=5)
    assert summary["trials"] == 24
    assert summary["acked"] > 0
