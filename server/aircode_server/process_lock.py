"""An exclusive per-process lock on a folder, released when the process dies.

A server's data dir and a training run folder each belong to one process: two servers
on one data dir would hold diverging copies of the index, two trainers in one run folder
would write over each other's checkpoints. POSIX record locks are per process (a second
holder in the same process, e.g. a test reopening a store, is allowed) and vanish with
the process, so a crash never leaves a stale lock behind.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO


class FolderInUseError(RuntimeError):
    """Another process holds the folder's lock; ``holder`` is its pid as it wrote it."""

    def __init__(self, path: Path, holder: str):
        super().__init__(f"{path} is locked by process {holder}")
        self.path = path
        self.holder = holder


def lock_folder(folder: str | Path, filename: str) -> IO[str]:
    """Take the exclusive lock of ``folder/filename`` for this process and write our pid
    into it. Keep the returned file open for as long as the lock should hold (closing it
    releases the lock). Raises FolderInUseError when another process holds it. Without
    fcntl (not POSIX) there is no cross-process protection and the file is returned as is."""
    path = Path(folder) / filename
    f = open(path, "a+")
    try:
        import fcntl
    except ImportError:
        return f
    try:
        fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise FolderInUseError(path, holder) from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f
