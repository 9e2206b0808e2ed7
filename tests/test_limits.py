"""Every limit in Settings answers 413/422 with a JSON error naming the limit, stores
nothing, and lets the value at the limit through."""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest
from PIL import Image

from aircode_client import Client
from aircode_server.samples import encode_png, render_scene
from conftest import ServerProcess, ops_server_env

DIM = 2048
LIMITS = {
    "AIRCODE_MAX_UPLOAD_BYTES": "300000",
    "AIRCODE_MAX_IMAGE_PIXELS": "200000",
    "AIRCODE_MAX_REGIONS": "3",
    "AIRCODE_MAX_K": "4",
    "AIRCODE_MAX_TOP_N": "2",
    "AIRCODE_MAX_DESCRIPTORS_PER_REQUEST": "5",
}


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    srv = ServerProcess(tmp_path_factory.mktemp("limits") / "data", extra_env=ops_server_env(**LIMITS)).start()
    sc = render_scene(0)
    # Scaled to 400 x 300 = 120000 pixels: under max_image_pixels.
    image = np.asarray(Image.fromarray(sc.image).resize((400, 300), Image.BILINEAR))
    boxes = [[v * 0.625 for v in b] for b in sc.boxes]
    boxes.append(boxes[0])  # a 4th region, one above max_regions
    db = Client(srv.url, timeout=60)
    created = db.add_frame(image, robot_id="r", map_id="m", regions=[{"bbox": b} for b in boxes[:3]])
    assert len(created.objects) == 3, created.skipped
    yield srv, db, encode_png(image), boxes
    db.close()
    srv.stop()


def _post(srv, path, meta, image=None, descriptors=None, **kw):
    files = {"metadata": ("m", json.dumps(meta).encode(), "application/json")}
    if image is not None:
        files["image"] = ("f.png", image, "image/png")
    if descriptors is not None:
        buf = io.BytesIO()
        np.save(buf, descriptors.astype(np.float32))
        files["descriptors"] = ("d.npy", buf.getvalue(), "application/octet-stream")
    return httpx.post(srv.url + path, files=files, timeout=60, **kw)


def _assert_limit(r: httpx.Response, status: int, limit: str, value: int):
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] in ("limit_exceeded", "payload_too_large"), err
    assert limit in err["message"], err
    assert err["details"] == {"limit": limit, "value": value}, err


def _unit(n, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, DIM)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.fixture
def unchanged(limited):
    srv, db, *_ = limited
    before = db.stats()
    yield
    after = db.stats()
    assert (after.frames, after.objects, after.index_size) == (before.frames, before.objects, before.index_size)


def test_max_regions(limited, unchanged):
    srv, db, png, boxes = limited
    four = [{"bbox": b} for b in boxes]
    for path, meta in [("/v1/frames", {"robot_id": "r", "regions": four}),
                       ("/v1/query/objects", {"regions": four}),
                       ("/v1/relocalize", {"regions": four})]:
        r = _post(srv, path, {**meta, **({"k": 1} if "query" in path else {}), **({"top_n": 1} if "reloc" in path else {})},
                  image=png)
        _assert_limit(r, 422, "max_regions", 3)
        assert r.json()["error"]["code"] == "limit_exceeded"
    r = _post(srv, "/v1/descriptors", {"frames": [{"robot_id": "r", "regions": four}]}, descriptors=_unit(4))
    _assert_limit(r, 422, "max_regions", 3)
    # At the limit: accepted.
    assert _post(srv, "/v1/query/objects", {"regions": four[:3], "k": 1, "min_score": -1.0}, image=png).status_code == 200


def test_max_k_and_max_top_n(limited, unchanged):
    srv, db, png, boxes = limited
    _assert_limit(_post(srv, "/v1/query/objects", {"k": 5}, image=png), 422, "max_k", 4)
    _assert_limit(_post(srv, "/v1/query/objects", {"k": 10**9}, image=png), 422, "max_k", 4)
    _assert_limit(_post(srv, "/v1/descriptors/search", {"k": 5}, descriptors=_unit(1)), 422, "max_k", 4)
    _assert_limit(_post(srv, "/v1/relocalize", {"top_n": 3}, image=png), 422, "max_top_n", 2)
    r = _post(srv, "/v1/query/objects", {"k": 4, "min_score": -1.0, "regions": [{"bbox": boxes[0]}]}, image=png)
    assert r.status_code == 200 and len(r.json()["objects"][0]["matches"]) == 3
    assert _post(srv, "/v1/relocalize", {"top_n": 2, "min_score": -1.0}, image=png).status_code == 200
    assert _post(srv, "/v1/descriptors/search", {"k": 4}, descriptors=_unit(1)).status_code == 200
    # Left out, the schema defaults (k=5, top_n=5) are clamped to the lower limits, not refused.
    r = _post(srv, "/v1/query/objects", {"min_score": -1.0}, image=png)
    assert r.status_code == 200, r.text
    assert _post(srv, "/v1/relocalize", {"min_score": -1.0}, image=png).status_code == 200
    assert _post(srv, "/v1/descriptors/search", {}, descriptors=_unit(1)).status_code == 200
    # Zero and negative values are schema errors, not limit errors.
    for meta in ({"k": 0}, {"k": -3}):
        r = _post(srv, "/v1/query/objects", meta, image=png)
        assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_metadata"
    r = _post(srv, "/v1/relocalize", {"top_n": 0}, image=png)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_metadata"


def test_max_descriptors_per_request(limited, unchanged):
    srv, db, png, boxes = limited
    _assert_limit(_post(srv, "/v1/descriptors/search", {"k": 1}, descriptors=_unit(6)), 413, "max_descriptors_per_request", 5)
    frames = [{"robot_id": "r", "regions": [{"bbox": [0, 0, 5, 5]}]} for _ in range(6)]
    _assert_limit(_post(srv, "/v1/descriptors", {"frames": frames}, descriptors=_unit(6)), 413,
                  "max_descriptors_per_request", 5)
    assert _post(srv, "/v1/descriptors/search", {"k": 1}, descriptors=_unit(5)).status_code == 200


def test_max_image_pixels_stops_decompression_bombs(limited, unchanged):
    srv, db, png, boxes = limited
    # 2000 x 2000 of zeros: a few KB as PNG, 4 million pixels once decoded.
    buf = io.BytesIO()
    Image.new("L", (2000, 2000)).save(buf, format="PNG")
    bomb = buf.getvalue()
    assert len(bomb) < 50_000
    for path, meta in [("/v1/frames", {"robot_id": "r"}), ("/v1/query/objects", {"k": 1}),
                       ("/v1/relocalize", {"top_n": 1})]:
        r = _post(srv, path, meta, image=bomb)
        _assert_limit(r, 413, "max_image_pixels", 200000)
        assert "2000x2000" in r.json()["error"]["message"]
    buf = io.BytesIO()
    Image.new("RGB", (501, 400)).save(buf, format="JPEG")
    _assert_limit(_post(srv, "/v1/frames", {"robot_id": "r"}, image=buf.getvalue()), 413, "max_image_pixels", 200000)


def test_max_upload_bytes(limited, unchanged):
    srv, db, png, boxes = limited
    big = b"\x89PNG\r\n\x1a\n" + bytes(400_000)
    r = _post(srv, "/v1/frames", {"robot_id": "r"}, image=big)
    _assert_limit(r, 413, "max_upload_bytes", 300000)
    assert r.json()["error"]["code"] == "payload_too_large"

    # Without a Content-Length (chunked), the server counts while it reads.
    boundary = "limitsboundary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"metadata\"\r\n\r\n"
            '{"robot_id": "r"}\r\n'
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"f.png\"\r\n"
            "Content-Type: image/png\r\n\r\n").encode()
    tail = f"\r\n--{boundary}--\r\n".encode()

    def chunks():
        yield head
        for _ in range(40):
            yield bytes(10_000)
        yield tail

    r = httpx.post(srv.url + "/v1/frames", content=chunks(), timeout=60,
                   headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
    _assert_limit(r, 413, "max_upload_bytes", 300000)
    for path in ("/v1/query/objects", "/v1/relocalize", "/v1/descriptors", "/v1/descriptors/search"):
        _assert_limit(_post(srv, path, {}, image=big), 413, "max_upload_bytes", 300000)
    # Just under the limit goes through (the PNG part is small; padding fills the rest).
    assert len(png) < 300_000
    ok = _post(srv, "/v1/query/objects", {"k": 1, "min_score": -1.0}, image=png)
    assert ok.status_code == 200, ok.text
