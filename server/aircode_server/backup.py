"""Online backup and restore of a data dir (SQLite file + index file).

Backup, safe while a server writes to the data dir:

1. SQLite's online backup API copies the database into a temp file in ONE step
   (``pages=-1``): that is a single read transaction, i.e. one consistent snapshot. (Copying
   in several steps would restart whenever another process writes, and under steady
   ingest might never finish.) WAL mode lets the server keep writing meanwhile.
2. The copy is checked (``PRAGMA integrity_check``) and counted.
3. The index file and its side-car JSON are copied as they are. They may be older than
   the snapshot (the server saves the index every N writes and at shutdown), which is
   fine: the store checks the index against SQLite at open and repairs it (ids are never
   reused, so adding the missing ids and dropping the extra ones gives the right index),
   or rebuilds it from the descriptor BLOBs.
4. ``manifest.json`` records the files, their sha256, and the snapshot's counts.

``out`` ending in ``.tar`` / ``.tar.gz`` / ``.tgz`` gives one archive (uncompressed ``.tar``
is the sensible choice: float descriptors do not compress); any other name a directory.
The result appears under its final name only when complete (temp name + rename).

Restore copies the backup into a data dir that is empty or missing (``force=True``
replaces the database and index files of a non-empty one; stop its server first), after
verifying the checksums. The API keys travel with the database (hashes only).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sqlite3
import tarfile
import tempfile
import time
from pathlib import Path

from aircode_server import __version__
from aircode_server.auth import DB_FILENAME

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
_ARCHIVE_SUFFIXES = (".tar", ".tar.gz", ".tgz")


class BackupError(Exception):
    """A backup or restore could not be made; nothing was left half-written."""


def _index_files(data_dir: Path) -> list[Path]:
    # Every index kind saves "index<suffix>" plus "index<suffix>.json"; temp files of an
    # in-progress save end in ".tmp" and are skipped.
    return sorted(
        p for p in data_dir.glob("index*") if p.is_file() and not p.name.endswith(".tmp")
    )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _is_archive(path: Path) -> bool:
    return path.name.endswith(_ARCHIVE_SUFFIXES)


def _db_facts(db: Path) -> dict:
    conn = sqlite3.connect(db)
    try:
        check = conn.execute("PRAGMA integrity_check").fetchone()[0]
        if check != "ok":
            raise BackupError(f"database copy failed its integrity check: {check}")
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        facts = {"schema_version": conn.execute("PRAGMA user_version").fetchone()[0]}
        for t in ("frames", "objects", "maps"):
            if t in tables:
                facts[t] = conn.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
        if "api_keys" in tables:
            facts["api_keys"] = conn.execute("SELECT COUNT(*) FROM api_keys WHERE revoked_at IS NULL").fetchone()[0]
        if "meta" in tables:
            facts["store_uuid"] = dict(conn.execute("SELECT key, value FROM meta").fetchall()).get("store_uuid")
        return facts
    finally:
        conn.close()


def _snapshot_db(src: Path, dst: Path) -> None:
    # Read-only URI: the backup never creates or changes the live database.
    source = sqlite3.connect(f"{src.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
    target = sqlite3.connect(dst)
    try:
        source.backup(target, pages=-1)
        # The copy would otherwise inherit WAL mode and need -wal/-shm files next to it.
        target.execute("PRAGMA journal_mode=DELETE")
    finally:
        target.close()
        source.close()


def backup(data_dir: str | Path, out: str | Path) -> dict:
    """Make a consistent copy of ``data_dir`` at ``out``; returns the manifest."""
    data_dir, out = Path(data_dir), Path(out)
    db = data_dir / DB_FILENAME
    if not db.is_file():
        raise BackupError(f"no database at {db}: is {data_dir} an aircode-db data dir?")
    if out.exists():
        raise BackupError(f"{out} already exists; choose a new name")
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _snapshot_db(db, work / DB_FILENAME)
        facts = _db_facts(work / DB_FILENAME)
        for f in _index_files(data_dir):
            try:
                shutil.copy2(f, work / f.name)
            except FileNotFoundError:
                continue  # replaced by a concurrent save; the store rebuilds it at restore
        files = {p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in sorted(work.iterdir())}
        manifest = {
            "format": FORMAT_VERSION,
            "created_at": time.time(),
            "aircode_version": __version__,
            "source": str(data_dir.resolve()),
            "database": facts,
            "files": files,
        }
        (work / MANIFEST).write_text(json.dumps(manifest, indent=2))
        if _is_archive(out):
            mode = "w:gz" if out.name.endswith((".tar.gz", ".tgz")) else "w"
            tmp_archive = work.with_name(work.name + ".part")
            with tarfile.open(tmp_archive, mode) as tar:
                for p in sorted(work.iterdir()):
                    tar.add(p, arcname=p.name)
            os.replace(tmp_archive, out)
        else:
            os.replace(work, out)
        return manifest
    finally:
        shutil.rmtree(work, ignore_errors=True)
        part = work.with_name(work.name + ".part")
        if part.exists():
            part.unlink()


def _extract(source: Path, into: Path) -> None:
    with tarfile.open(source, "r:*") as tar:
        for member in tar.getmembers():
            # Only flat regular files: a crafted archive cannot write outside ``into``.
            if not member.isfile() or "/" in member.name or member.name in ("", ".", ".."):
                raise BackupError(f"unexpected entry {member.name!r} in {source}")
            with tar.extractfile(member) as src, open(into / member.name, "wb") as dst:
                shutil.copyfileobj(src, dst)


def read_manifest(folder: Path) -> dict:
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise BackupError(f"no readable {MANIFEST} in the backup: {exc}") from exc
    if manifest.get("format") != FORMAT_VERSION:
        raise BackupError(f"backup format {manifest.get('format')} is not supported (want {FORMAT_VERSION})")
    for name, info in manifest.get("files", {}).items():
        path = folder / name
        if not path.is_file():
            raise BackupError(f"backup is missing {name}")
        if _sha256(path) != info["sha256"]:
            raise BackupError(f"backup file {name} does not match its checksum (corrupt copy?)")
    if DB_FILENAME not in manifest.get("files", {}):
        raise BackupError(f"backup has no {DB_FILENAME}")
    return manifest


def restore(source: str | Path, data_dir: str | Path, *, force: bool = False) -> dict:
    """Bring a backup made by :func:`backup` into ``data_dir``; returns its manifest."""
    source, data_dir = Path(source), Path(data_dir)
    if not source.exists():
        raise BackupError(f"no backup at {source}")
    if data_dir.exists() and any(data_dir.iterdir()) and not force:
        raise BackupError(f"{data_dir} is not empty; restore into a new folder or pass --force to replace it")
    data_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".restore.", dir=data_dir))
    try:
        if source.is_dir():
            for p in source.iterdir():
                if p.is_file():
                    shutil.copy2(p, staging / p.name)
        else:
            _extract(source, staging)
        manifest = read_manifest(staging)
        _db_facts(staging / DB_FILENAME)  # integrity check before anything is replaced
        # Old database, its WAL/SHM and every index file go: a stale WAL next to the
        # restored database would be replayed into it.
        for old in [data_dir / DB_FILENAME, data_dir / f"{DB_FILENAME}-wal", data_dir / f"{DB_FILENAME}-shm",
                    *_index_files(data_dir)]:
            if old.exists():
                old.unlink()
        for name in manifest["files"]:
            os.replace(staging / name, data_dir / name)
        return manifest
    finally:
        shutil.rmtree(staging, ignore_errors=True)
