"""SQLite layout of the store and its migrations.

The schema version lives in ``PRAGMA user_version``. ``MIGRATIONS[v]`` upgrades a
database from version ``v`` to ``v + 1``; version 0 is an empty file. To change the
layout: bump ``SCHEMA_VERSION`` and add one function, never edit an old one (files in
the field were created by it).
"""

from __future__ import annotations

import logging
import sqlite3
import uuid
from typing import Callable

from .records import StoreSchemaError

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 2

_V1 = """
CREATE TABLE maps (
    map_id      TEXT PRIMARY KEY,
    created_at  REAL NOT NULL
);
CREATE TABLE frames (
    frame_id    INTEGER PRIMARY KEY AUTOINCREMENT,
    robot_id    TEXT NOT NULL,
    map_id      TEXT NOT NULL REFERENCES maps(map_id),
    timestamp   REAL NOT NULL,
    px REAL, py REAL, pz REAL,
    qx REAL, qy REAL, qz REAL, qw REAL,
    width       INTEGER NOT NULL DEFAULT 0,
    height      INTEGER NOT NULL DEFAULT 0,
    created_at  REAL NOT NULL
);
CREATE INDEX frames_map_id ON frames(map_id);
CREATE INDEX frames_robot_id ON frames(robot_id);
CREATE INDEX frames_timestamp ON frames(timestamp);
CREATE TABLE objects (
    object_id       INTEGER PRIMARY KEY AUTOINCREMENT,
    frame_id        INTEGER NOT NULL REFERENCES frames(frame_id) ON DELETE CASCADE,
    region_index    INTEGER NOT NULL,
    x0 REAL NOT NULL, y0 REAL NOT NULL, x1 REAL NOT NULL, y1 REAL NOT NULL,
    label           TEXT,
    track_id        INTEGER,
    num_keypoints   INTEGER NOT NULL DEFAULT 0,
    descriptor      BLOB NOT NULL,
    encoder_version TEXT NOT NULL DEFAULT ''
);
CREATE INDEX objects_frame_id ON objects(frame_id);
-- Store-wide facts: descriptor_dim (a file must never mix dims) and store_uuid (ties a
-- saved index file to this database, so an index left over from another database with
-- the same id range is not trusted).
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
"""


def _split_sql(script: str) -> list[str]:
    lines = [ln for ln in script.splitlines() if not ln.strip().startswith("--")]
    return [s.strip() for s in "\n".join(lines).split(";") if s.strip()]


def _migrate_0_to_1(conn: sqlite3.Connection, dim: int) -> None:
    for stmt in _split_sql(_V1):
        conn.execute(stmt)
    conn.executemany(
        "INSERT INTO meta(key, value) VALUES (?, ?)",
        [("descriptor_dim", str(dim)), ("store_uuid", uuid.uuid4().hex)],
    )


def _migrate_1_to_2(conn: sqlite3.Connection, dim: int) -> None:
    # Objects per encoder (Store.stats "per_encoder", /healthz) from the index alone: the
    # column sits after the descriptor blob, so a table scan would read every descriptor.
    conn.execute("CREATE INDEX objects_encoder_version ON objects(encoder_version)")


MIGRATIONS: dict[int, Callable[[sqlite3.Connection, int], None]] = {
    0: _migrate_0_to_1,
    1: _migrate_1_to_2,
}


def _user_version(conn: sqlite3.Connection) -> int:
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    if version > SCHEMA_VERSION:
        raise StoreSchemaError(
            f"database schema version {version} is newer than this server's {SCHEMA_VERSION}; "
            "upgrade the server"
        )
    return version


def migrate(conn: sqlite3.Connection, dim: int) -> int:
    """Bring ``conn``'s database (autocommit connection) to ``SCHEMA_VERSION``.

    Returns the version found before migrating.
    """
    found = _user_version(conn)
    while True:
        # A step runs inside one transaction together with its version bump (SQLite DDL
        # is transactional), so a crash mid-migration leaves the old version intact.
        # Steps must therefore use conn.execute only: executescript would COMMIT early.
        # The version is re-read under the write lock in case another process migrated.
        conn.execute("BEGIN IMMEDIATE")
        try:
            version = _user_version(conn)
            if version >= SCHEMA_VERSION:
                conn.execute("COMMIT")
                return found
            MIGRATIONS[version](conn, dim)
            conn.execute(f"PRAGMA user_version = {version + 1}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        logger.info("store schema migrated from version %d to %d", version, version + 1)


def read_meta(conn: sqlite3.Connection) -> dict[str, str]:
    return dict(conn.execute("SELECT key, value FROM meta").fetchall())
