"""Searches and reads from several threads while another thread writes and deletes."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from aircode_server.store import FrameRecord, ObjectRecord, SearchFilters, Store

DIM = 32
PER_FRAME = 4


def unit(rng, n, dim=DIM):
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("kind", ["flat", "numpy"])
def test_concurrent_reads_during_writes(tmp_path, kind):
    store = Store(tmp_path / "d", dim=DIM, index_kind=kind, save_every=7)
    rng = np.random.default_rng(0)
    for _ in range(5):
        store.add_frame(FrameRecord("r0", "m0"), [ObjectRecord(i, [0, 0, 1, 1], v) for i, v in enumerate(unit(rng, PER_FRAME))])
    errors: list[BaseException] = []
    stop = threading.Event()
    queries = unit(rng, 3)

    def writer():
        wrng = np.random.default_rng(1)
        try:
            for n in range(40):
                fid, _ = store.add_frame(
                    FrameRecord(f"r{n % 2}", f"m{n % 2}", timestamp=float(n)),
                    [ObjectRecord(i, [0, 0, 1, 1], v) for i, v in enumerate(unit(wrng, PER_FRAME))],
                )
                if n % 3 == 0:
                    store.delete_frame(fid)
        except BaseException as exc:  # noqa: BLE001 - surfaced by the assert below
            errors.append(exc)
        finally:
            stop.set()

    def reader(seed):
        r = np.random.default_rng(seed)
        try:
            while not stop.is_set():
                filters = SearchFilters(map_id="m1") if r.random() < 0.5 else None
                for hits in store.search(queries, 5, filters):
                    ids = [h.object_id for h in hits]
                    assert len(ids) == len(set(ids))
                    rows = store.objects_by_id(ids)
                    if filters is not None:
                        assert all(row.map_id == "m1" for row in rows.values())
                    frames = {row.frame_id for row in rows.values()}
                    for fid in frames:
                        row = store.get_frame(fid)
                        # A frame's objects are added all at once: never a partial frame.
                        assert row is None or len(row.objects) == PER_FRAME
                st = store.stats()
                assert st["objects"] >= 0 and st["index_size"] >= 0
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=writer)] + [threading.Thread(target=reader, args=(s,)) for s in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads)
    assert not errors, errors
    st = store.stats()
    assert st["objects"] == st["index_size"] == (5 + 40 - 14) * PER_FRAME
    store.close()
    with Store(tmp_path / "d", dim=DIM, index_kind=kind) as again:
        assert again.index_status["action"] == "loaded"
        assert len(again) == st["objects"]
