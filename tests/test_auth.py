"""API keys: hashes only, 401/403 with bodies, map isolation inside the search, keys CLI,
and the refusal to serve a non-loopback address without keys."""

from __future__ import annotations

import json
import sqlite3

import httpx
import numpy as np
import pytest

from aircode_client import AirCodeAPIError, Client
from aircode_server.auth import ALL, KeyStore, Principal
from aircode_server.samples import encode_png, render_scene
from conftest import ServerProcess, ops_server_env, run_cli

DIM = 2048


def _unit(rng, n=1, dim=DIM):
    v = rng.normal(size=(n, dim)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# ---- key store and principal (no server) ------------------------------------------------------
def test_key_store_keeps_only_hashes(tmp_path):
    keys = KeyStore(tmp_path)
    plain, row = keys.create("lab", "write", note="robot 7")
    assert plain.startswith(f"acd_{row.key_id}_")
    found = keys.principal_for(plain)
    assert found == Principal(row.key_id, frozenset({"lab"}), frozenset({"lab"}))
    stored = keys._conn().execute("SELECT key_hash FROM api_keys").fetchone()[0]
    secret = plain.split("_", 2)[2]
    assert secret not in stored and stored.startswith("sha256$")
    keys.close()
    # Neither the whole key nor its secret part is anywhere in the database files.
    for f in tmp_path.iterdir():
        data = f.read_bytes()
        assert secret.encode() not in data, f.name
    # A wrong secret with the right id, a truncated key and garbage are all unknown.
    keys = KeyStore(tmp_path)
    assert keys.principal_for(plain[:-1] + ("A" if plain[-1] != "A" else "B")) is None
    assert keys.principal_for(plain[:-3]) is None
    assert keys.principal_for("hello") is None
    assert keys.revoke(row.key_id) and not keys.revoke(row.key_id)
    assert keys.principal_for(plain) is None and not keys.any_active()
    keys.close()


def test_principal_rights():
    reader = Principal("k1", frozenset({"a"}), frozenset())
    writer = Principal("k2", frozenset({"a"}), frozenset({"a"}))
    admin = Principal("k3", ALL, ALL)
    assert reader.can_read("a") and not reader.can_read("b") and not reader.can_write("a")
    assert writer.can_read("a") and writer.can_write("a") and not writer.can_write("b")
    assert admin.can_read("anything") and admin.can_write("new-map") and admin.allowed_maps() is None
    assert reader.allowed_maps() == ("a",) and reader.restricted and not admin.restricted
    assert not reader.can_write_any and writer.can_write_any


def test_keys_reject_bad_map_and_scope(tmp_path):
    keys = KeyStore(tmp_path)
    with pytest.raises(ValueError, match="map id"):
        keys.create("../etc", "read")
    # A key's map is a map id as the API takes one: whole (no trailing newline, which "$" would let
    # through) and at most as long as the wire models allow.
    with pytest.raises(ValueError, match="map id"):
        keys.create("lab\n", "read")
    with pytest.raises(ValueError, match="map id"):
        keys.create("m" * 129, "read")
    assert keys.create("m" * 128, "read")[1].map_id == "m" * 128
    with pytest.raises(ValueError, match="scope"):
        keys.create("lab", "admin")
    keys.close()


def test_store_map_ids_filter_is_applied_inside_the_search(tmp_path):
    """The store returns k results from the allowed maps even when other maps score higher."""
    from aircode_server.store import FrameRecord, ObjectRecord, SearchFilters, Store

    rng = np.random.default_rng(0)
    query = _unit(rng)[0]
    with Store(tmp_path, dim=DIM) as store:
        # Map b holds the query itself (score 1) and near copies; map a only random vectors.
        for _ in range(5):
            near = query + 0.05 * _unit(rng)[0]
            store.add_frame(FrameRecord(robot_id="r", map_id="b"),
                            [ObjectRecord(0, (0, 0, 1, 1), near / np.linalg.norm(near))])
        a_ids = [store.add_frame(FrameRecord(robot_id="r", map_id="a"), [ObjectRecord(0, (0, 0, 1, 1), v)])[1][0]
                 for v in _unit(rng, 4)]
        store.add_frame(FrameRecord(robot_id="r", map_id="c"), [ObjectRecord(0, (0, 0, 1, 1), query)])
        hits = store.search(query[None], 3, SearchFilters(map_ids=("a",)))[0]
        assert len(hits) == 3 and {h.object_id for h in hits} <= set(a_ids)
        hits = store.search(query[None], 10, SearchFilters(map_ids=("a", "c")))[0]
        assert len(hits) == 5 and hits[0].score > 0.99
        assert store.search(query[None], 3, SearchFilters(map_ids=()))[0] == []
        # An explicit map_id outside the allowed maps gives nothing, never map b's objects.
        assert store.search(query[None], 3, SearchFilters(map_id="b", map_ids=("a",)))[0] == []


# ---- a real server with keys -------------------------------------------------------------------
@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("keyed") / "data"
    made = {}
    for name, map_id, scope in [("read_a", "a", "read"), ("write_a", "a", "write"), ("write_b", "b", "write"),
                                ("admin", "*", "write"), ("doomed", "a", "read")]:
        out = run_cli("keys", "create", "--map", map_id, "--scope", scope, "--data-dir", str(data_dir),
                      "--note", name, "--json")
        assert out.returncode == 0, out.stderr
        made[name] = json.loads(out.stdout)
    srv = ServerProcess(data_dir, extra_env=ops_server_env()).start()
    clients = {name: Client(srv.url, api_key=k["key"], timeout=60) for name, k in made.items()}
    scenes = [render_scene(s) for s in (0, 1)]
    # Map b gets scene 0; map a gets scene 1. Queries with scene 0 score map b highest.
    frames = {
        "b": clients["write_b"].add_frame(encode_png(scenes[0].image), robot_id="rb", map_id="b", pose=scenes[0].pose,
                                          regions=[{"bbox": b} for b in scenes[0].boxes]),
        "a": clients["write_a"].add_frame(encode_png(scenes[1].image), robot_id="ra", map_id="a", pose=scenes[1].pose,
                                          regions=[{"bbox": b} for b in scenes[1].boxes]),
    }
    yield srv, made, clients, scenes, frames
    for c in clients.values():
        c.close()
    srv.stop()


def _assert_error(r: httpx.Response, status: int, code: str):
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"]["code"] == code, body
    assert body["error"]["message"]
    return body


def test_missing_malformed_and_unknown_keys_get_401(keyed):
    srv, made, clients, scenes, frames = keyed
    png = encode_png(scenes[0].image)
    files = {"image": ("f.png", png, "image/png"), "metadata": ("m", b'{"robot_id": "r", "map_id": "a"}', "application/json")}
    before = clients["admin"].stats()
    r = httpx.post(srv.url + "/v1/frames", files=files)
    _assert_error(r, 401, "unauthorized")
    assert r.headers["www-authenticate"].startswith("Bearer")
    for header in ["Basic dXNlcjpwYXNz", "Bearer", "Bearer not-a-key",
                   "Bearer " + made["admin"]["key"][:-2] + "xx", made["admin"]["key"]]:
        r = httpx.post(srv.url + "/v1/frames", files=files, headers={"Authorization": header})
        _assert_error(r, 401, "unauthorized")
        assert "Bearer" in r.headers["www-authenticate"]
    for method, path in [("GET", f"/v1/frames/{frames['a'].frame_id}"), ("GET", "/v1/stats"),
                         ("DELETE", f"/v1/frames/{frames['a'].frame_id}"), ("POST", "/v1/query/objects"),
                         ("POST", "/v1/relocalize"), ("POST", "/v1/descriptors/search"), ("POST", "/v1/descriptors")]:
        _assert_error(httpx.request(method, srv.url + path), 401, "unauthorized")
    after = clients["admin"].stats()
    assert (after.frames, after.objects) == (before.frames, before.objects)
    # Liveness, readiness and metrics stay open for probes and scrapers.
    assert httpx.get(srv.url + "/healthz").status_code == 200
    assert httpx.get(srv.url + "/readyz").status_code == 200
    assert httpx.get(srv.url + "/metrics").status_code == 200


def test_sdk_error_for_401(keyed):
    srv, *_ = keyed
    with Client(srv.url, timeout=30) as anon, pytest.raises(AirCodeAPIError) as info:
        anon.stats()
    assert info.value.status == 401 and info.value.code == "unauthorized"


def test_rights_and_maps_get_403(keyed):
    srv, made, clients, scenes, frames = keyed
    admin = clients["admin"]
    before = admin.stats()
    img = encode_png(scenes[0].image)
    cases = [
        ("read key writes", lambda: clients["read_a"].add_frame(img, robot_id="r", map_id="a")),
        ("write key, other map", lambda: clients["write_a"].add_frame(img, robot_id="r", map_id="b")),
        ("read key, other map query", lambda: clients["read_a"].query_objects(img, map_id="b")),
        ("read key, other map relocalize", lambda: clients["read_a"].relocalize(img, map_id="b")),
        ("read key, other map descriptors", lambda: clients["read_a"].search_descriptors(np.ones(DIM, np.float32), map_id="b")),
        ("read key, other map listing", lambda: clients["read_a"].list_frames(map_id="b")),
        ("read key deletes a map", lambda: clients["read_a"].delete_map("a")),
        ("read key deletes", lambda: clients["read_a"].delete_frame(frames["a"].frame_id)),
        ("write descriptors, other map", lambda: clients["write_a"].add_descriptors(
            _unit(np.random.default_rng(1)), [{"robot_id": "r", "map_id": "b", "regions": [{"bbox": [0, 0, 5, 5]}]}])),
    ]
    for name, call in cases:
        with pytest.raises(AirCodeAPIError) as info:
            call()
        assert info.value.status == 403, (name, info.value)
        assert info.value.code == "forbidden", name
        assert info.value.message, name
    r = httpx.post(srv.url + "/v1/frames", headers={"Authorization": f"Bearer {made['write_a']['key']}"},
                   files={"image": ("f.png", img, "image/png"),
                          "metadata": ("m", b'{"robot_id": "r", "map_id": "b"}', "application/json")})
    body = _assert_error(r, 403, "forbidden")
    assert "'b'" in body["error"]["message"] and body["error"]["details"]["needed"] == "write"
    after = admin.stats()
    assert (after.frames, after.objects, after.index_size) == (before.frames, before.objects, before.index_size)


def test_frames_of_unreadable_maps_look_missing(keyed):
    srv, made, clients, scenes, frames = keyed
    b_id = frames["b"].frame_id
    for call in (lambda: clients["read_a"].get_frame(b_id), lambda: clients["write_a"].delete_frame(b_id),
                 lambda: clients["write_a"].delete_map("b")):
        with pytest.raises(AirCodeAPIError) as info:
            call()
        assert info.value.status == 404 and info.value.code == "not_found"
    assert clients["write_b"].get_frame(b_id).map_id == "b"
    assert clients["read_a"].get_frame(frames["a"].frame_id).map_id == "a"


def test_a_restricted_key_lists_only_its_maps(keyed):
    srv, made, clients, scenes, frames = keyed
    assert [f.frame_id for f in clients["read_a"].list_frames().frames] == [frames["a"].frame_id]
    assert [f.map_id for f in clients["write_b"].list_frames().frames] == ["b"]
    assert {frames["a"].frame_id, frames["b"].frame_id} <= {f.frame_id for f in clients["admin"].list_frames().frames}
    with Client(srv.url, timeout=30) as anon, pytest.raises(AirCodeAPIError) as info:
        anon.list_frames()
    assert info.value.status == 401


def test_read_key_never_sees_other_maps_even_when_they_score_higher(keyed):
    srv, made, clients, scenes, frames = keyed
    sc = scenes[0]  # stored in map b
    q = dict(regions=[{"bbox": b} for b in sc.boxes], min_score=-1.0)
    b_objects = {o.object_id for o in frames["b"].objects}
    # The admin key proves map b's objects are the best matches...
    full = clients["admin"].query_objects(sc.image, k=3, **q)
    assert all(o.matches[0].object_id in b_objects and o.matches[0].score > 0.99 for o in full.objects)
    # ...and the read key on map a gets k results, all from map a.
    for name in ("read_a", "write_a"):
        res = clients[name].query_objects(sc.image, k=3, **q)
        assert len(res.objects) == 3
        for obj in res.objects:
            assert len(obj.matches) == 3, "filter must apply inside the search, not shrink k"
            assert {m.map_id for m in obj.matches} == {"a"}
        reloc = clients[name].relocalize(sc.image, top_n=3, **q)
        assert reloc.candidates and {c.map_id for c in reloc.candidates} == {"a"}
        assert all(p.object_id not in b_objects for c in reloc.candidates for p in c.pairs)
    assert clients["admin"].relocalize(sc.image, top_n=1, **q).candidates[0].frame_id == frames["b"].frame_id
    # The same on the descriptor API, with a stored descriptor of map b as the query.
    rng = np.random.default_rng(3)
    vec = _unit(rng)
    clients["write_b"].add_descriptors(vec, [{"robot_id": "rb", "map_id": "b", "regions": [{"bbox": [0, 0, 9, 9]}]}])
    top = clients["admin"].search_descriptors(vec, k=1, min_score=-1.0).results[0][0]
    assert top.map_id == "b" and top.score > 0.999
    res = clients["read_a"].search_descriptors(vec, k=3, min_score=-1.0).results[0]
    assert len(res) == 3 and {m.map_id for m in res} == {"a"}


def test_restricted_stats_show_only_own_maps(keyed):
    srv, made, clients, scenes, frames = keyed
    full = clients["admin"].stats()
    assert {"a", "b"} <= set(full.per_map)
    mine = clients["read_a"].stats()
    assert set(mine.per_map) == {"a"}
    assert mine.frames == full.per_map["a"]["frames"] and mine.objects == full.per_map["a"]["objects"]


def test_keys_cli_list_and_revoke_on_a_running_server(keyed):
    srv, made, clients, scenes, frames = keyed
    data_dir = str(srv.data_dir)
    listed = run_cli("keys", "list", "--data-dir", data_dir, "--json")
    assert listed.returncode == 0, listed.stderr
    rows = {r["key_id"]: r for r in json.loads(listed.stdout)}
    assert set(rows) == {k["key_id"] for k in made.values()}
    assert rows[made["read_a"]["key_id"]]["scope"] == "read" and rows[made["admin"]["key_id"]]["map_id"] == "*"
    assert all(k["key"] not in listed.stdout for k in made.values())
    text = run_cli("keys", "list", "--data-dir", data_dir)
    assert "doomed" in text.stdout and made["doomed"]["key_id"] in text.stdout
    # Works before revoking, 401 right after: no restart needed.
    assert clients["doomed"].stats().frames >= 1
    out = run_cli("keys", "revoke", made["doomed"]["key_id"], "--data-dir", data_dir)
    assert out.returncode == 0, out.stderr
    with pytest.raises(AirCodeAPIError) as info:
        clients["doomed"].stats()
    assert info.value.status == 401
    again = run_cli("keys", "revoke", made["doomed"]["key_id"], "--data-dir", data_dir)
    assert again.returncode == 1 and "no active key" in again.stderr
    rows = {r["key_id"]: r for r in json.loads(run_cli("keys", "list", "--data-dir", data_dir, "--json").stdout)}
    assert rows[made["doomed"]["key_id"]]["revoked_at"] is not None
    active = json.loads(run_cli("keys", "list", "--data-dir", data_dir, "--json", "--active").stdout)
    assert made["doomed"]["key_id"] not in {r["key_id"] for r in active}


def test_plaintext_keys_are_not_in_the_database_file(keyed):
    srv, made, clients, scenes, frames = keyed
    blobs = b"".join(p.read_bytes() for p in srv.data_dir.iterdir() if p.name.startswith("aircode.sqlite3"))
    assert b"api_keys" in blobs
    for k in made.values():
        secret = k["key"].split("_", 2)[2]
        assert secret.encode() not in blobs
    conn = sqlite3.connect(f"{(srv.data_dir / 'aircode.sqlite3').as_uri()}?mode=ro", uri=True)
    hashes = [r[0] for r in conn.execute("SELECT key_hash FROM api_keys")]
    conn.close()
    assert len(hashes) == len(made) and all(h.startswith("sha256$") for h in hashes)


def test_keys_cli_rejects_bad_input(tmp_path):
    out = run_cli("keys", "create", "--map", "bad map!", "--scope", "read", "--data-dir", str(tmp_path / "d"))
    assert out.returncode == 2 and "map id" in out.stderr
    out = run_cli("keys", "create", "--map", "m", "--scope", "admin", "--data-dir", str(tmp_path / "d"))
    assert out.returncode == 2 and "invalid choice" in out.stderr


# ---- binding non-loopback addresses ---------------------------------------------------------
def test_non_loopback_without_keys_is_refused(tmp_path):
    out = run_cli("serve", "--host", "0.0.0.0", "--port", "1", "--data-dir", str(tmp_path / "d"),
                  env=ops_server_env())
    assert out.returncode == 2
    assert "refusing to serve 0.0.0.0 with no API keys" in out.stderr and "--insecure" in out.stderr


def test_loopback_helper():
    from aircode_server.ops_cli import is_loopback_host

    assert all(is_loopback_host(h) for h in ("127.0.0.1", "127.3.2.1", "::1", "[::1]", "localhost"))
    assert not any(is_loopback_host(h) for h in ("0.0.0.0", "::", "10.0.0.1", "192.168.1.20", "no-such-host.invalid"))


def test_non_loopback_with_insecure_or_with_keys_starts(tmp_path):
    data_dir = tmp_path / "data"
    srv = ServerProcess(data_dir, extra_env=ops_server_env(), args=["--host", "0.0.0.0", "--insecure"])
    try:
        srv.start()
        assert httpx.get(srv.url + "/readyz").status_code == 200
        log = srv.log.read_text()
        assert "--insecure" in log
    finally:
        srv.stop()
    # Once a key exists the same bind is allowed without --insecure, and requests need the key.
    made = json.loads(run_cli("keys", "create", "--map", "*", "--scope", "read", "--data-dir", str(data_dir),
                              "--json").stdout)
    srv = ServerProcess(data_dir, extra_env=ops_server_env(), args=["--host", "0.0.0.0"])
    try:
        srv.start()
        assert httpx.get(srv.url + "/v1/stats").status_code == 401
        r = httpx.get(srv.url + "/v1/stats", headers={"Authorization": f"Bearer {made['key']}"})
        assert r.status_code == 200 and r.json()["frames"] == 0
    finally:
        srv.stop()
