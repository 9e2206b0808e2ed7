"""API keys: stored as salted hashes in the data dir's SQLite file, scoped per map.

A key reads ``acd_<key_id>_<secret>``: ``key_id`` (12 hex digits) is public and names the
row, ``secret`` is 32 random bytes (url-safe base64). Only ``sha256(salt || secret)`` is
stored. Because the secret is full-entropy, a fast hash is enough: guessing it is as hard
as guessing 256 random bits, so a slow KDF (scrypt) would only cost every request time.

Rights: each key is scoped to one map id (or ``*`` = every map) with ``read`` or ``write``;
``write`` implies ``read``. While no unrevoked key exists the server is open (every
request acts as :data:`OPEN_PRINCIPAL`); ``aircode-db serve`` refuses to bind a
non-loopback address in that state unless ``--insecure`` is given.

Keys are looked up in SQLite on every request (a primary-key read, microseconds in WAL
mode), so ``aircode-db keys revoke`` takes effect at once on a running server without a
restart or a cache to invalidate.

Status codes: no / malformed / unknown / revoked key -> 401 ``unauthorized`` with
``WWW-Authenticate: Bearer``; a valid key without the right or the map -> 403
``forbidden``. Reading a frame of a map the key cannot read answers 404, as if the frame
did not exist, so frame ids of other fleets are not disclosed.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from aircode_schemas.models import IDENTIFIER_MAX_LENGTH, IDENTIFIER_PATTERN
from fastapi import Depends, Request
from starlette.exceptions import HTTPException

from aircode_server.errors import AirCodeServerError

# The store's file name; the keys live in their own table of the same database so a
# backup of the data dir carries them along.
DB_FILENAME = "aircode.sqlite3"
ALL_MAPS = "*"
KEY_PREFIX = "acd"
_KEY_RE = re.compile(r"^acd_([0-9a-f]{12})_([A-Za-z0-9_\-]{43})$")
# A key's map is a map id as the wire models take it (their pattern and length), whole: fullmatch, so
# that a trailing newline, which "$" lets through, is refused too.
_MAP_RE = re.compile(IDENTIFIER_PATTERN)
Scope = Literal["read", "write"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS api_keys (
    key_id      TEXT PRIMARY KEY,
    key_hash    TEXT NOT NULL,
    map_id      TEXT NOT NULL,
    scope       TEXT NOT NULL CHECK (scope IN ('read', 'write')),
    created_at  REAL NOT NULL,
    revoked_at  REAL,
    note        TEXT
)
"""


class Forbidden(AirCodeServerError):
    status, code = 403, "forbidden"


class _AllMaps:
    """Stands for "every map, including those created later"."""

    def __contains__(self, map_id: object) -> bool:
        return True

    def __repr__(self) -> str:
        return "ALL"


ALL = _AllMaps()


@dataclass(frozen=True)
class Principal:
    """Who sent the request and which maps they may read and write."""

    key_id: str | None
    read_maps: frozenset[str] | _AllMaps
    write_maps: frozenset[str] | _AllMaps

    @property
    def readable_maps(self) -> frozenset[str] | _AllMaps:
        return self.read_maps

    @property
    def restricted(self) -> bool:
        """True when the key cannot read every map (queries must then filter by map)."""
        return self.read_maps is not ALL

    def can_read(self, map_id: str) -> bool:
        return map_id in self.read_maps

    def can_write(self, map_id: str) -> bool:
        return map_id in self.write_maps

    @property
    def can_write_any(self) -> bool:
        return self.write_maps is ALL or bool(self.write_maps)

    def allowed_maps(self) -> tuple[str, ...] | None:
        """Maps a search may return objects from; None = no restriction."""
        return None if self.read_maps is ALL else tuple(sorted(self.read_maps))

    def require_read(self, map_id: str) -> None:
        if not self.can_read(map_id):
            raise Forbidden(
                f"API key {self.key_id} may not read map '{map_id}'",
                details={"map_id": map_id, "needed": "read"},
            )

    def require_write(self, map_id: str) -> None:
        if not self.can_write(map_id):
            raise Forbidden(
                f"API key {self.key_id} may not write map '{map_id}'",
                details={"map_id": map_id, "needed": "write"},
            )


OPEN_PRINCIPAL = Principal(key_id=None, read_maps=ALL, write_maps=ALL)


@dataclass(frozen=True)
class KeyRow:
    key_id: str
    map_id: str
    scope: str
    created_at: float
    revoked_at: float | None
    note: str | None


def _hash_secret(secret: str, salt: bytes) -> str:
    digest = hashlib.sha256(salt + secret.encode("ascii")).hexdigest()
    return f"sha256${salt.hex()}${digest}"


def _verify_secret(secret: str, stored: str) -> bool:
    try:
        algo, salt_hex, digest = stored.split("$")
        salt = bytes.fromhex(salt_hex)
    except ValueError:
        return False
    if algo != "sha256":
        return False
    return hmac.compare_digest(_hash_secret(secret, salt), stored)


class KeyStore:
    """The ``api_keys`` table, through connections of its own (one per thread)."""

    def __init__(self, data_dir: str | Path, *, busy_timeout_s: float = 30.0):
        self.data_dir = Path(data_dir)
        self.db_path = self.data_dir / DB_FILENAME
        self.busy_timeout_s = busy_timeout_s
        self._local = threading.local()
        self._lock = threading.Lock()
        self._conns: list[sqlite3.Connection] = []
        self._ready = False

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            self.data_dir.mkdir(parents=True, exist_ok=True)
            conn = sqlite3.connect(
                self.db_path, timeout=self.busy_timeout_s, isolation_level=None, check_same_thread=False
            )
            conn.execute("PRAGMA synchronous=FULL")
            with self._lock:
                if not self._ready:
                    # WAL is the store's mode too (persistent in the file); setting it here
                    # means a key created before the first serve does not leave the file
                    # in rollback-journal mode for a moment.
                    conn.execute("PRAGMA journal_mode=WAL")
                    conn.execute(_SCHEMA)
                    self._ready = True
                self._conns.append(conn)
            self._local.conn = conn
        return conn

    def close(self) -> None:
        with self._lock:
            for conn in self._conns:
                conn.close()
            self._conns.clear()
        self._local = threading.local()

    # ---- management ------------------------------------------------------------------
    def create(self, map_id: str, scope: Scope, note: str | None = None) -> tuple[str, KeyRow]:
        """Create a key; returns (plaintext key, row). The plaintext is not kept anywhere."""
        if map_id != ALL_MAPS and not (len(map_id) <= IDENTIFIER_MAX_LENGTH and _MAP_RE.fullmatch(map_id)):
            raise ValueError(f"map id must match {_MAP_RE.pattern} (at most {IDENTIFIER_MAX_LENGTH} characters) or be '*',"
                             f" got {map_id!r}")
        if scope not in ("read", "write"):
            raise ValueError(f"scope must be 'read' or 'write', got {scope!r}")
        key_id = secrets.token_hex(6)
        secret = base64.urlsafe_b64encode(secrets.token_bytes(32)).decode("ascii").rstrip("=")
        row = KeyRow(key_id, map_id, scope, time.time(), None, note)
        self._conn().execute(
            "INSERT INTO api_keys(key_id, key_hash, map_id, scope, created_at, revoked_at, note)"
            " VALUES (?, ?, ?, ?, ?, NULL, ?)",
            (key_id, _hash_secret(secret, secrets.token_bytes(16)), map_id, scope, row.created_at, note),
        )
        return f"{KEY_PREFIX}_{key_id}_{secret}", row

    def list(self, include_revoked: bool = True) -> list[KeyRow]:
        sql = "SELECT key_id, map_id, scope, created_at, revoked_at, note FROM api_keys"
        if not include_revoked:
            sql += " WHERE revoked_at IS NULL"
        return [KeyRow(*r) for r in self._conn().execute(sql + " ORDER BY created_at, key_id")]

    def revoke(self, key_id: str) -> bool:
        """Revoke a key; False when no such key or already revoked."""
        cur = self._conn().execute(
            "UPDATE api_keys SET revoked_at = ? WHERE key_id = ? AND revoked_at IS NULL", (time.time(), key_id)
        )
        return cur.rowcount == 1

    # ---- request path ----------------------------------------------------------------
    def any_active(self) -> bool:
        row = self._conn().execute("SELECT EXISTS (SELECT 1 FROM api_keys WHERE revoked_at IS NULL)").fetchone()
        return bool(row[0])

    def principal_for(self, key: str) -> Principal | None:
        """The principal of a presented key, or None when it is malformed, unknown or revoked."""
        m = _KEY_RE.fullmatch(key)
        if m is None:
            return None
        key_id, secret = m.groups()
        row = self._conn().execute(
            "SELECT key_hash, map_id, scope FROM api_keys WHERE key_id = ? AND revoked_at IS NULL", (key_id,)
        ).fetchone()
        if row is None or not _verify_secret(secret, row[0]):
            return None
        _, map_id, scope = row
        maps: frozenset[str] | _AllMaps = ALL if map_id == ALL_MAPS else frozenset([map_id])
        return Principal(key_id=key_id, read_maps=maps, write_maps=maps if scope == "write" else frozenset())


def _unauthorized(message: str, error: str | None = None) -> HTTPException:
    challenge = 'Bearer realm="aircode-db"'
    if error:
        challenge += f', error="{error}"'
    return HTTPException(status_code=401, detail=message, headers={"WWW-Authenticate": challenge})


def get_principal(request: Request) -> Principal:
    """FastAPI dependency: the request's principal, or 401 when keys exist and none is valid.

    A sync function on purpose: FastAPI runs it in the threadpool, so the SQLite read
    never blocks the event loop.
    """
    keys: KeyStore | None = getattr(request.app.state, "keys", None)
    if keys is None or not keys.any_active():
        principal = OPEN_PRINCIPAL
    else:
        header = request.headers.get("authorization")
        if not header:
            raise _unauthorized("this server needs an API key: send 'Authorization: Bearer <key>'")
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise _unauthorized("the Authorization header must be 'Bearer <key>'", "invalid_request")
        found = keys.principal_for(token.strip())
        if found is None:
            raise _unauthorized("the API key is unknown or revoked", "invalid_token")
        principal = found
    # The access log names the key (never the secret).
    request.scope.setdefault("state", {})["key_id"] = principal.key_id
    return principal


CurrentPrincipal = Annotated[Principal, Depends(get_principal)]


def require_any_write(principal: CurrentPrincipal) -> Principal:
    """Dependency for write endpoints: refuse read-only keys before reading the body."""
    if not principal.can_write_any:
        raise Forbidden(f"API key {principal.key_id} is read-only", details={"needed": "write"})
    return principal


WritePrincipal = Annotated[Principal, Depends(require_any_write)]
