"""One process per data dir: a second one is refused with a message naming the holder."""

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
