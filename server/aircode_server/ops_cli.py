"""Operations commands of ``aircode-db``: ``keys create|list|revoke``, ``backup``, ``restore``,
and the bind check of ``serve`` (no keys + non-loopback host -> refuse unless --insecure).

They work on the data dir directly (no running server needed, none disturbed): keys go to
the ``api_keys`` table of the SQLite file, which a running server reads on every request.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import socket
import sys
import time
from pathlib import Path


def is_loopback_host(host: str) -> bool:
    """True when every address ``host`` stands for is a loopback address."""
    name = host.strip("[]")
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        pass
    if name.lower() == "localhost":
        return True
    try:
        infos = socket.getaddrinfo(name, None)
    except socket.gaierror:
        return False
    addrs = {info[4][0] for info in infos}
    return bool(addrs) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs)


def check_bind_allowed(host: str, data_dir: Path, *, insecure: bool, err=None) -> bool:
    """May ``serve`` bind ``host``? Prints why not to ``err`` (stderr) and returns False."""
    from aircode_server.auth import KeyStore

    err = err or sys.stderr
    if is_loopback_host(host):
        return True
    keys = KeyStore(data_dir)
    try:
        has_keys = keys.any_active()
    finally:
        keys.close()
    if has_keys:
        return True
    if insecure:
        print(f"WARNING: serving {host} with no API keys (--insecure): anyone who can reach it can read "
              "and write every map", file=err)
        return True
    print(
        f"refusing to serve {host} with no API keys: anyone on the network could read and write every map.\n"
        f"Create a key first:  aircode-db keys create --data-dir {data_dir} --map '*' --scope write\n"
        "or bind 127.0.0.1, or pass --insecure on a trusted network.",
        file=err,
    )
    return False


def _fmt_time(t: float | None) -> str:
    return "-" if t is None else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _keys_create(args: argparse.Namespace) -> int:
    from aircode_server.auth import KeyStore

    keys = KeyStore(Path(args.data_dir))
    try:
        key, row = keys.create(args.map, args.scope, note=args.note)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        keys.close()
    if args.json:
        print(json.dumps({"key": key, "key_id": row.key_id, "map_id": row.map_id, "scope": row.scope}))
    else:
        print(key)
        print(f"key_id {row.key_id}: {row.scope} on map '{row.map_id}'. This is the only time the key is "
              "shown; only its hash is stored.", file=sys.stderr)
    return 0


def _keys_list(args: argparse.Namespace) -> int:
    from aircode_server.auth import KeyStore

    keys = KeyStore(Path(args.data_dir))
    try:
        rows = keys.list(include_revoked=not args.active)
    finally:
        keys.close()
    if args.json:
        print(json.dumps([row.__dict__ for row in rows]))
        return 0
    print(f"{'key_id':<14}{'map':<24}{'scope':<7}{'created':<21}{'revoked':<21}note")
    for r in rows:
        print(f"{r.key_id:<14}{r.map_id:<24}{r.scope:<7}{_fmt_time(r.created_at):<21}"
              f"{_fmt_time(r.revoked_at):<21}{r.note or ''}")
    return 0


def _keys_revoke(args: argparse.Namespace) -> int:
    from aircode_server.auth import KeyStore

    keys = KeyStore(Path(args.data_dir))
    try:
        done = keys.revoke(args.key_id)
    finally:
        keys.close()
    if not done:
        print(f"error: no active key with id {args.key_id}", file=sys.stderr)
        return 1
    print(f"revoked {args.key_id}", file=sys.stderr)
    return 0


def _backup(args: argparse.Namespace) -> int:
    from aircode_server.backup import BackupError, backup

    try:
        manifest = backup(Path(args.data_dir), Path(args.out))
    except BackupError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    db = manifest["database"]
    print(f"backup written to {args.out}: {db.get('frames', 0)} frames, {db.get('objects', 0)} objects, "
          f"files {', '.join(manifest['files'])}")
    return 0


def _restore(args: argparse.Namespace) -> int:
    from aircode_server.backup import BackupError, restore

    try:
        manifest = restore(Path(args.source), Path(args.data_dir), force=args.force)
    except BackupError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    db = manifest["database"]
    print(f"restored {db.get('frames', 0)} frames, {db.get('objects', 0)} objects into {args.data_dir}")
    return 0


def add_ops_commands(sub) -> None:
    k = sub.add_parser("keys", help="manage API keys (stored as hashes in the data dir)")
    ksub = k.add_subparsers(dest="keys_command", required=True)
    c = ksub.add_parser("create", help="create a key and print it (once)")
    c.add_argument("--map", required=True, help="map id the key is for, or '*' for every map")
    c.add_argument("--scope", required=True, choices=["read", "write"], help="write implies read")
    c.add_argument("--data-dir", default="./aircode-data")
    c.add_argument("--note", default=None, help="free text shown by 'keys list' (who holds the key)")
    c.add_argument("--json", action="store_true", help="print the key and its id as JSON")
    c.set_defaults(func=_keys_create)
    ls = ksub.add_parser("list", help="list keys (ids, maps, scopes; never the keys)")
    ls.add_argument("--data-dir", default="./aircode-data")
    ls.add_argument("--active", action="store_true", help="hide revoked keys")
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=_keys_list)
    r = ksub.add_parser("revoke", help="revoke a key; a running server refuses it from the next request")
    r.add_argument("key_id")
    r.add_argument("--data-dir", default="./aircode-data")
    r.set_defaults(func=_keys_revoke)

    b = sub.add_parser("backup", help="consistent online copy of a data dir (safe while the server runs)")
    b.add_argument("--data-dir", default="./aircode-data")
    b.add_argument("--out", required=True, help="new directory, or a .tar / .tar.gz file")
    b.set_defaults(func=_backup)

    rs = sub.add_parser("restore", help="restore a backup into a data dir (stop its server first)")
    rs.add_argument("--from", dest="source", required=True, help="backup directory or archive")
    rs.add_argument("--data-dir", default="./aircode-data")
    rs.add_argument("--force", action="store_true", help="replace the database and index of a non-empty data dir")
    rs.set_defaults(func=_restore)
