"""Page-cache prewarm at open: advice given when the file fits, skipped when it does not."""

from __future__ import annotations

import os

import numpy as np

from aircode_server.store.records import FrameRecord, ObjectRecord
from aircode_server.store.store import Store, prewarm_file


def _unit(seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).random(2048, dtype=np.float32)
    return v / np.linalg.norm(v)


def test_prewarm_advises_a_file_that_fits_and_skips_one_that_does_not(tmp_path):
    path = tmp_path / "f.bin"
    path.write_bytes(b"\0" * 100_000)
    fd = os.open(path, os.O_RDONLY)  # the caller owns the descriptor (see prewarm_file)
    try:
        assert prewarm_file(path, fd, available=10**9) == {"action": "advised", "bytes": 100_000, "reason": None}
        skipped = prewarm_file(path, fd, available=150_000)  # 100 kB > 50 % of 150 kB
        assert skipped["action"] == "skipped" and "above 50%" in skipped["reason"]
        assert prewarm_file(path, fd, available=150_000, max_fraction=0.9)["action"] == "advised"
    finally:
        os.close(fd)


def test_store_prewarms_in_the_background_and_can_be_turned_off(tmp_path):
    with Store(tmp_path / "a", dim=2048) as store:
        store.add_frame(FrameRecord(robot_id="r", map_id="m", timestamp=1.0),
                        [ObjectRecord(region_index=0, bbox=(0, 0, 1, 1), descriptor=_unit(0))])
    with Store(tmp_path / "a", dim=2048) as store:
        assert store.prewarm_done.wait(30)
        assert store.prewarm_status["action"] in ("advised", "skipped", "unsupported")
        assert store.prewarm_status["bytes"] == (tmp_path / "a" / "aircode.sqlite3").stat().st_size
        assert len(store.search(_unit(0)[None], 1)[0]) == 1
    with Store(tmp_path / "a", dim=2048, prewarm=False) as store:
        assert store.prewarm_done.is_set() and store.prewarm_status is None


def test_prewarm_keeps_sqlites_locks_so_another_process_does_not_checkpoint_the_wal_away(tmp_path):
    # Closing any descriptor of the database file drops this process's POSIX locks on it,
    # SQLite's shared lock included; another process closing its connection would then think
    # it is the last one, checkpoint and delete the WAL under the open store.
    import subprocess
    import sys

    with Store(tmp_path / "a", dim=2048) as store:
        store.add_frame(FrameRecord(robot_id="r", map_id="m", timestamp=1.0),
                        [ObjectRecord(region_index=0, bbox=(0, 0, 1, 1), descriptor=_unit(0))])
        assert store.prewarm_done.wait(30)
        db = tmp_path / "a" / "aircode.sqlite3"
        code = (
            "import sqlite3, sys; c = sqlite3.connect(sys.argv[1], isolation_level=None); "
            "c.execute(\"INSERT INTO meta(key, value) VALUES ('other_process', '1')\"); c.close()"
        )
        subprocess.run([sys.executable, "-c", code, str(db)], check=True, timeout=60)
        assert db.with_name(db.name + "-wal").exists()  # the store's connections still hold it
        row = store._reader().execute("SELECT value FROM meta WHERE key = 'other_process'").fetchone()
        assert row == ("1",)
