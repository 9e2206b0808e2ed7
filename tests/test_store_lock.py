"""One process per data dir (and per training run folder): a second one is refused with a
message naming the holder."""

import subprocess
import sys
import time

import pytest

from aircode_server.store.store import Store, StoreInUseError
from conftest import ROOT

HOLD = """
import sys, time
sys.path[:0] = [{paths}]
from aircode_server.store.store import Store
s = Store(sys.argv[1], dim=8, index_kind="numpy")
print("ready", flush=True)
time.sleep(60)
"""


def test_second_process_is_refused_and_lock_dies_with_the_holder(tmp_path):
    paths = ", ".join(repr(str(ROOT / p)) for p in ("schemas", "server", "client"))
    holder = subprocess.Popen([sys.executable, "-c", HOLD.format(paths=paths), str(tmp_path)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(StoreInUseError, match=rf"in use by another aircode-db process \(pid {holder.pid}\)"):
            Store(tmp_path, dim=8, index_kind="numpy")
    finally:
        holder.kill()
        holder.wait()
    # SIGKILL released the lock: no stale lock file blocks the next open.
    deadline = time.monotonic() + 10
    while True:
        try:
            store = Store(tmp_path, dim=8, index_kind="numpy")
            break
        except StoreInUseError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    store.close()
    again = Store(tmp_path, dim=8, index_kind="numpy")  # the same process may reopen
    again.close()


TRAIN_HOLD = """
import sys, time
sys.path[:0] = [{paths}]
from aircode_server.process_lock import lock_folder
from aircode_server.training.train import RUN_LOCK_FILENAME
held = lock_folder(sys.argv[1], RUN_LOCK_FILENAME)
print("ready", flush=True)
time.sleep(60)
"""


def test_a_second_trainer_is_refused_a_run_folder_in_use(tmp_path, caplog):
    from aircode_server.training.train import train_main

    paths = ", ".join(repr(str(ROOT / p)) for p in ("schemas", "server", "client"))
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", TRAIN_HOLD.format(paths=paths), str(run)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        # Refused before any data is read (the --data path does not even exist).
        assert train_main(["--data", str(tmp_path / "no-such-set"), "--out", str(run)]) == 2
        assert f"run folder {run} is in use by another training process (pid {holder.pid})" in caplog.text
    finally:
        holder.kill()
        holder.wait()
    caplog.clear()
    deadline = time.monotonic() + 10
    while True:  # the holder's death released the lock: this run gets past it, to the missing data
        assert train_main(["--data", str(tmp_path / "no-such-set"), "--out", str(run)]) == 2
        if "in use" not in caplog.text or time.monotonic() > deadline:
            break
        caplog.clear()
        time.sleep(0.1)
    assert "in use" not in caplog.text and "no-such-set does not exist" in caplog.text
