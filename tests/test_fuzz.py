"""Property-based fuzzing of the real server: malformed requests never get a 5xx.

Hypothesis builds requests for every operation in ``/openapi.json`` (plus random methods
and paths): random bytes, truncated/corrupt/bomb/wrong-format images, JSON metadata that is
near-valid with fields swapped for random structures (NaN/inf, huge and negative numbers,
wrong types), malformed ``.npy`` descriptor arrays (wrong shapes and dtypes, NaN, a header
that claims terabytes), broken multipart bodies (missing, duplicated or extra parts, bad
boundaries, truncated), wrong content types, odd frame ids. Each response must be < 500,
and an error must carry the JSON error body. Requests that legitimately succeed (a 201
ingest, a 204 delete) are tracked, and at the end the store's counts must equal the seeded
counts plus exactly those changes, with the index still agreeing with SQLite.

CI runs ~250 cases (< ~60 s); the ``slow`` test sends 3000.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from urllib.parse import unquote

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from aircode_server.samples import encode_jpeg, encode_png, render_scene
from conftest import ServerProcess, ops_server_env

pytestmark = pytest.mark.integration

DIM = 2048

# ---------------------------------------------------------------- fixed test material
_SCENE = render_scene(77, 400, 240, 2)
VALID_JPEG = encode_jpeg(_SCENE.image)
VALID_PNG = encode_png(_SCENE.image[:96, :128])
VALID_BOXES = _SCENE.boxes


def _pil_bytes(mode: str, size: tuple[int, int], fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    Image.new(mode, size, 128).save(buf, format=fmt, **kw)
    return buf.getvalue()


def _png_chunk(tag: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload))


def png_bomb(width: int, height: int) -> bytes:
    """A tiny PNG whose header claims width x height pixels (a decompression bomb)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def npy_header_only(shape: tuple, dtype: str = "<f4") -> bytes:
    """An .npy header claiming ``shape`` followed by a few bytes (an allocation attack)."""
    header = {"descr": dtype, "fortran_order": False, "shape": shape}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + b"\x00" * 64


def npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


FIXED_IMAGES = [
    b"",
    VALID_JPEG,
    VALID_PNG,
    VALID_JPEG[: len(VALID_JPEG) // 2],  # truncated
    VALID_PNG[:40],
    png_bomb(60_000, 60_000),
    png_bomb(0, 10),
    png_bomb(2**31 - 1, 1),
    _pil_bytes("RGB", (1, 1), "PNG"),
    _pil_bytes("L", (64, 48), "PNG"),
    _pil_bytes("RGBA", (64, 48), "PNG"),
    _pil_bytes("I;16", (64, 48), "PNG"),
    _pil_bytes("P", (64, 48), "PNG"),
    _pil_bytes("CMYK", (64, 48), "JPEG"),
    _pil_bytes("L", (64, 48), "JPEG"),
    _pil_bytes("RGB", (64, 48), "GIF"),
    _pil_bytes("RGB", (64, 48), "BMP"),
    _pil_bytes("RGB", (64, 48), "TIFF"),
    _pil_bytes("RGB", (64, 48), "WEBP"),
    b"\xff\xd8\xff" + b"\x00" * 100,  # JPEG magic, no image
    b"\x89PNG\r\n\x1a\n" + b"\xff" * 50,
    b"GIF89a",
    b"<svg xmlns='http://www.w3.org/2000/svg'/>",
]

_rng = np.random.default_rng(0)
_unit = _rng.normal(size=(3, DIM)).astype(np.float32)
_unit /= np.linalg.norm(_unit, axis=1, keepdims=True)
FIXED_DESCRIPTORS = [
    b"",
    b"\x93NUMPY garbage",
    npy(_unit[:1]),
    npy(_unit),
    npy(_unit[0]),  # 1-d: one row
    npy(np.zeros((2, DIM), np.float32)),
    npy(np.full((1, DIM), np.nan, np.float32)),
    npy(np.full((1, DIM), np.inf, np.float32)),
    npy(np.full((1, DIM), 3e38, np.float32)),
    npy(_unit.astype(np.float64)),
    npy(_unit.astype(np.float16)),
    npy(np.ones((1, DIM), np.int32)),
    npy(np.ones((1, DIM), bool)),
    npy(np.ones((1, DIM), np.complex64)),
    npy(np.zeros((0, DIM), np.float32)),
    npy(np.zeros((1, DIM - 1), np.float32)),
    npy(np.zeros((2, 2, DIM), np.float32)),
    npy(np.float32(1.0)),
    npy(np.array([{"a": 1}], dtype=object)),  # needs pickle: must be refused
    npy(np.array(["x" * 10], dtype="<U10")),
    npy_header_only((10**12, DIM)),
    npy_header_only((2**62, 2**62)),
    npy_header_only((5, DIM), ">f4"),
    npy_header_only((1, DIM), "|V8"),
]

# ---------------------------------------------------------------- strategies
huge_ints = st.integers(min_value=-(2**70), max_value=2**70)
json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    huge_ints,
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=16),
    st.sampled_from(["", "default", "r1", "../../etc/passwd", "\x00", "m\u00e4p", "1e400"]),
    st.integers(129, 5000).map(lambda n: "a" * n),  # over every length limit (mapped: keeps reprs short)
)
json_any = st.recursive(
    json_leaf, lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=8), ch, max_size=4), max_leaves=12
)


def maybe(valid: st.SearchStrategy) -> st.SearchStrategy:
    """Mostly a well-typed value, sometimes any JSON at all."""
    return st.one_of(valid, valid, json_any)


coord = st.one_of(st.floats(-50, 450), st.sampled_from([float("nan"), float("inf"), -1e308, 1e308, 0.0]))
identifiers = st.one_of(st.sampled_from(["default", "fuzz", "r1", "m-2"]), st.text(max_size=140))
bbox = st.one_of(
    st.sampled_from(VALID_BOXES), st.lists(coord, min_size=0, max_size=6), st.just([0.0, 0.0, 1e9, 1e9])
)
polygon = st.lists(st.lists(coord, min_size=1, max_size=3), min_size=0, max_size=6)
region = st.fixed_dictionaries(
    {},
    optional={
        "bbox": maybe(bbox),
        "polygon": maybe(polygon),
        "label": maybe(st.text(max_size=200)),
        "track_id": maybe(huge_ints),
    },
)
regions = st.one_of(st.none(), st.lists(region, max_size=4), st.just([{"bbox": b} for b in VALID_BOXES]), json_any)
pose = st.fixed_dictionaries(
    {
        "position": maybe(st.lists(coord, min_size=3, max_size=3)),
        "orientation": maybe(st.sampled_from([[0, 0, 0, 1], [0, 0, 0, 0], [1, 1, 1, 1], [0, 0, 0.7071, 0.7071]])),
    }
)
extra_key = st.dictionaries(st.sampled_from(["extra", "frame_id", "__proto__", "k "]), json_any, max_size=1)
common_filters = {
    "map_id": maybe(identifiers),
    "robot_id": maybe(identifiers),
    "exclude_frame_ids": maybe(st.lists(huge_ints, max_size=5)),
    "time_min": maybe(coord),
    "time_max": maybe(coord),
    "min_score": maybe(st.floats(-2, 2) | st.just(float("nan"))),
}


def _meta(required: dict, optional: dict) -> st.SearchStrategy:
    return st.builds(lambda d, x: {**d, **x}, st.fixed_dictionaries(required, optional=optional), extra_key)


frame_meta = _meta(
    {"robot_id": maybe(identifiers)},
    {"map_id": maybe(identifiers), "timestamp": maybe(coord), "pose": maybe(pose), "regions": regions},
)
query_meta = _meta({}, {**common_filters, "regions": regions, "k": maybe(huge_ints | st.integers(-2, 120))})
reloc_meta = _meta({}, {**common_filters, "regions": regions, "top_n": maybe(huge_ints | st.integers(-2, 120))})
search_meta = _meta({}, {**common_filters, "k": maybe(huge_ints | st.integers(-2, 120))})
desc_frame = st.fixed_dictionaries(
    {"robot_id": maybe(identifiers), "regions": maybe(st.lists(region, min_size=0, max_size=3))},
    optional={
        "map_id": maybe(identifiers),
        "width": maybe(huge_ints),
        "height": maybe(huge_ints),
        "timestamp": maybe(coord),
        "pose": maybe(pose),
        "num_keypoints": maybe(st.lists(huge_ints, max_size=3)),
    },
)
desc_meta = _meta(
    {"frames": maybe(st.lists(desc_frame, min_size=0, max_size=3))},
    {"encoder_version": maybe(st.sampled_from(["untrained", "aircode-sift", ""]) | st.text(max_size=10))},
)


_VALID_REGIONS = [{"bbox": b} for b in VALID_BOXES]
VALID_META = {
    "POST /v1/frames": st.fixed_dictionaries(
        {"robot_id": st.just("fuzz")},
        optional={"regions": st.sampled_from([_VALID_REGIONS, _VALID_REGIONS[:1], None]),
                  "pose": st.just(_SCENE.pose), "timestamp": st.floats(0, 2e9), "map_id": st.sampled_from(["default", "m2"])},
    ),
    "POST /v1/query/objects": st.fixed_dictionaries(
        {}, optional={"regions": st.just(_VALID_REGIONS), "k": st.integers(1, 100), "min_score": st.floats(-1, 1)}
    ),
    "POST /v1/relocalize": st.fixed_dictionaries(
        {}, optional={"regions": st.just(_VALID_REGIONS), "top_n": st.integers(1, 100), "min_score": st.floats(-1, 1)}
    ),
    "POST /v1/descriptors": st.just({"frames": [{"robot_id": "fuzz", "regions": [{"bbox": [0, 0, 10, 10]}]}]}),
    "POST /v1/descriptors/search": st.fixed_dictionaries({}, optional={"k": st.integers(1, 100)}),
}


metadata_part = lambda meta, valid: st.one_of(  # noqa: E731 - a strategy factory reads best inline
    valid.map(lambda v: json.dumps(v).encode()),  # well-formed, so some requests legitimately succeed
    meta.map(lambda v: json.dumps(v).encode()),
    meta.map(lambda v: json.dumps(v).encode()),
    json_any.map(lambda v: json.dumps(v).encode()),
    st.binary(max_size=64),
    st.sampled_from([b"", b"{", b"null", b"[]", b'{"robot_id": "r1"', b"\xff\xfe{}", b'"text"', b"1e999"]),
)
image_part = st.one_of(st.sampled_from(FIXED_IMAGES), st.binary(max_size=512), st.sampled_from([VALID_JPEG]))
descriptors_part = st.one_of(st.sampled_from(FIXED_DESCRIPTORS), st.binary(max_size=256))


@dataclass
class Part:
    name: str
    data: bytes
    filename: str | None = None
    ctype: str | None = None


@dataclass
class Case:
    method: str
    path: str
    operation: str  # "METHOD /template" from the OpenAPI schema, or "random"
    headers: dict[str, str] = field(default_factory=dict)
    body: bytes = b""

    def describe(self) -> str:
        return f"{self.method} {self.path} headers={self.headers} body[:300]={self.body[:300]!r}"


def build_multipart(parts: list[Part], boundary: str) -> bytes:
    out = []
    for p in parts:
        disp = f'form-data; name="{p.name}"'
        if p.filename is not None:
            disp += f'; filename="{p.filename}"'
        head = f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
        if p.ctype:
            head += f"Content-Type: {p.ctype}\r\n"
        out.append(head.encode() + b"\r\n" + p.data + b"\r\n")
    out.append(f"--{boundary}--\r\n".encode())
    return b"".join(out)


VALID_BINARY = {"image": VALID_JPEG, "descriptors": npy(_unit[:1])}
ASPECTS = ("metadata", "binary", "layout", "filenames", "mutation", "content_type")


@st.composite
def multipart_case(draw, method: str, path: str, operation: str, binary_name: str, binary, meta) -> Case:
    """A multipart request that is valid, broken in one aspect, or broken in all of them.

    Valid and one-aspect-broken requests get past the outer checks, so the deeper code
    (image decoding, schema validation, the encoder, the store) is exercised too.
    """
    mode = draw(st.sampled_from(["valid", "one", "one", "all"]))
    broken = set(ASPECTS) if mode == "all" else {draw(st.sampled_from(ASPECTS))} if mode == "one" else set()
    valid_meta = VALID_META[operation]
    if binary_name == "descriptors":
        # descriptor rows must match the regions listed: pair the valid metadata with its array
        n = draw(st.integers(1, 3))
        valid_meta = st.just({"frames": [{"robot_id": "fuzz", "regions": [{"bbox": [0, 0, 10, 10]}] * n}]}) \
            if operation == "POST /v1/descriptors" else valid_meta
        valid_binary = npy(_unit[:n])
    else:
        valid_binary = VALID_BINARY[binary_name]
    metadata = draw(metadata_part(meta, valid_meta)) if "metadata" in broken else json.dumps(draw(valid_meta)).encode()
    chosen = {binary_name: draw(binary) if "binary" in broken else valid_binary, "metadata": metadata}
    names = [binary_name, "metadata"]
    if "layout" in broken:
        names = draw(st.lists(st.sampled_from([binary_name, "metadata", "extra", "image", ""]), min_size=0, max_size=4))
    parts = []
    for name in names:
        data = chosen.get(name, draw(st.binary(max_size=32)))
        filename, ctype = (f"{name}.bin", "application/octet-stream") if name != "metadata" else (None, None)
        if "filenames" in broken:
            filename = draw(st.sampled_from([None, "f.bin", "x.jpg", '"; evil="', "", "\u00e9.jpg"]))
            ctype = draw(st.sampled_from([None, "application/octet-stream", "image/jpeg", "text/plain", "multipart/mixed"]))
        parts.append(Part(name, data, filename, ctype))
    boundary = draw(st.sampled_from(["aircodeFUZZ", "a" * 70, "b"]))
    body = build_multipart(parts, boundary)
    if "mutation" in broken:
        mutation = draw(st.sampled_from(["truncate", "flip", "raw", "append"]))
        if mutation == "truncate" and body:
            body = body[: draw(st.integers(0, len(body) - 1))]
        elif mutation == "flip" and body:
            i = draw(st.integers(0, len(body) - 1))
            body = body[:i] + bytes([body[i] ^ 0xFF]) + body[i + 1 :]
        elif mutation == "raw":
            body = draw(st.binary(max_size=256))
        else:
            body = body + draw(st.binary(min_size=1, max_size=64))
    ctype = f"multipart/form-data; boundary={boundary}"
    if "content_type" in broken:
        ctype = draw(
            st.sampled_from(
                [
                    "multipart/form-data",
                    "multipart/form-data; boundary=other",
                    'multipart/form-data; boundary=""',
                    f"multipart/form-data; boundary={boundary}; charset=utf-16",
                    "application/json",
                    "application/x-www-form-urlencoded",
                    "text/plain",
                    None,
                ]
            )
        )
    headers = {} if ctype is None else {"content-type": ctype}
    return Case(method, path, operation, headers, body)


frame_ids = st.one_of(
    st.integers(1, 12).map(str),
    huge_ints.map(str),
    st.sampled_from(["0", "-1", "1.5", "nan", "inf", "1e3", "0x10", "%00", "%20", "abc", "9" * 40, "null", "..%2F"]),
)


def frame_id_case(method: str) -> st.SearchStrategy:
    return frame_ids.map(lambda fid: Case(method, f"/v1/frames/{fid}", f"{method} /v1/frames/{{frame_id}}"))


def plain_case(method: str, path: str) -> st.SearchStrategy:
    return st.builds(
        lambda q: Case(method, path + q, f"{method} {path}"), st.sampled_from(["", "?x=1", "?k=%00", "?" + "a" * 500])
    )


def list_case() -> st.SearchStrategy:
    """GET /v1/frames with valid, odd and unknown query parameters."""
    value = st.one_of(st.sampled_from(["", "0", "-1", "1", "1000", "1001", "1.5", "nan", "inf", "%00", "a b", "lab",
                                       "9" * 40, "default"]), st.text(max_size=12))
    params = st.dictionaries(st.sampled_from(["map_id", "robot_id", "time_min", "time_max", "after", "limit", "k"]),
                             value, max_size=4)
    return params.map(lambda q: Case("GET", "/v1/frames?" + str(httpx.QueryParams(q)), "GET /v1/frames"))


map_ids = st.sampled_from(["m2", "nope", "default2", "a b", "%00", "..", "%2F", "x" * 200, "\u00e9", "m2%20", "-", "_"])


def map_case() -> st.SearchStrategy:
    """DELETE /v1/maps/{map_id}: absent and malformed ids, and "m2", where valid POSTs put frames
    ("default", which holds the seeded frames, is left alone)."""
    return map_ids.map(lambda m: Case("DELETE", f"/v1/maps/{m}", "DELETE /v1/maps/{map_id}"))


OPERATIONS = {
    "GET /healthz": plain_case("GET", "/healthz"),
    "GET /readyz": plain_case("GET", "/readyz"),
    "GET /v1/stats": plain_case("GET", "/v1/stats"),
    "POST /v1/frames": multipart_case("POST", "/v1/frames", "POST /v1/frames", "image", image_part, frame_meta),
    "GET /v1/frames": list_case(),
    "GET /v1/frames/{frame_id}": frame_id_case("GET"),
    "DELETE /v1/frames/{frame_id}": frame_id_case("DELETE"),
    "DELETE /v1/maps/{map_id}": map_case(),
    "POST /v1/query/objects": multipart_case(
        "POST", "/v1/query/objects", "POST /v1/query/objects", "image", image_part, query_meta
    ),
    "POST /v1/relocalize": multipart_case("POST", "/v1/relocalize", "POST /v1/relocalize", "image", image_part, reloc_meta),
    "POST /v1/descriptors": multipart_case(
        "POST", "/v1/descriptors", "POST /v1/descriptors", "descriptors", descriptors_part, desc_meta
    ),
    "POST /v1/descriptors/search": multipart_case(
        "POST", "/v1/descriptors/search", "POST /v1/descriptors/search", "descriptors", descriptors_part, search_meta
    ),
}

random_case = st.builds(
    lambda m, p, b, h: Case(m, p, "random", h, b),
    st.sampled_from(["GET", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "HEAD"]),
    st.one_of(
        st.sampled_from(["/", "/v1", "/v1/frames", "/v1/frames/1/objects", "/docs", "/openapi.json", "/metrics",
                         "/v1/query", "/v1//frames", "/v1/descriptors/1", "/healthz/x"]),
        st.text(st.characters(min_codepoint=33, max_codepoint=126, exclude_characters="#?%"), max_size=40).map(lambda s: "/" + s),
    ),
    st.binary(max_size=128),
    st.fixed_dictionaries(
        {},
        optional={
            "content-type": st.sampled_from(["application/json", "multipart/form-data", "text/plain"]),
            "authorization": st.sampled_from(["Bearer", "Bearer x", "Basic Zm9vOmJhcg==", "bearer  x y", "Bearer \u00e9"])
            | st.integers(500, 9000).map(lambda n: "Bearer " + "a" * n),
            "x-request-id": st.sampled_from(["", "ok-1", "bad id with spaces", "\u00e9" .encode().decode("latin-1")]),
        },
    ),
)
any_case = st.one_of(*OPERATIONS.values(), random_case)


# ---------------------------------------------------------------- the run
@dataclass
class Tally:
    frames: dict[int, int]  # frame_id -> objects, for every frame the store should hold
    sent: int = 0
    by_operation: dict[str, int] = field(default_factory=dict)
    by_status: dict[int, int] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    last: str = ""  # the previous request (a dropped keep-alive connection is its doing)


def seed_store(http: httpx.Client) -> dict[int, int]:
    frames = {}
    for seed in range(3):
        s = render_scene(300 + seed, 400, 240, 2)
        meta = {"robot_id": "seed", "regions": [{"bbox": b} for b in s.boxes], "pose": s.pose}
        r = http.post("/v1/frames", files={"image": ("s.jpg", encode_jpeg(s.image), "image/jpeg"),
                                           "metadata": (None, json.dumps(meta))})
        assert r.status_code == 201, r.text
        body = r.json()
        frames[body["frame_id"]] = len(body["objects"])
    return frames


def send(http: httpx.Client, case: Case, tally: Tally) -> None:
    held = None  # a map's frames before deleting it, from the listing
    if case.operation == "DELETE /v1/maps/{map_id}":
        listed = http.get("/v1/frames", params={"map_id": unquote(case.path.rsplit("/", 1)[1]), "limit": 1000})
        held = [f["frame_id"] for f in listed.json()["frames"]] if listed.status_code == 200 else []
    try:
        # Header values as latin-1 bytes: non-ASCII ones go on the wire as they are.
        headers = {k: v.encode("latin-1", "replace") for k, v in case.headers.items()}
        response = http.request(case.method, case.path, content=case.body, headers=headers)
    except httpx.TransportError as exc:
        tally.failures.append(f"transport error {exc!r} for {case.describe()} after {tally.last}")
        return
    tally.last = case.describe()
    tally.sent += 1
    tally.by_operation[case.operation] = tally.by_operation.get(case.operation, 0) + 1
    status = response.status_code
    tally.by_status[status] = tally.by_status.get(status, 0) + 1
    if status >= 500:
        tally.failures.append(f"{status} for {case.describe()}: {response.text[:300]}")
        return
    if status >= 400 and case.method != "HEAD":
        try:
            error = response.json()["error"]
            assert isinstance(error["code"], str) and isinstance(error["message"], str)
        except (ValueError, KeyError, TypeError, AssertionError):
            tally.failures.append(f"{status} without a JSON error body for {case.describe()}: {response.text[:200]}")
    # Legitimate writes: the store must change by exactly these.
    if case.method == "POST" and case.path == "/v1/frames" and status == 201:
        body = response.json()
        tally.frames[body["frame_id"]] = len(body["objects"])
    elif case.method == "POST" and case.path == "/v1/descriptors" and status == 201:
        for f in response.json()["frames"]:
            tally.frames[f["frame_id"]] = len(f["objects"])
    elif case.method == "DELETE" and case.path.startswith("/v1/frames/") and status == 204:
        fid = int(case.path.rsplit("/", 1)[1])
        if fid not in tally.frames:
            tally.failures.append(f"204 deleting frame {fid}, which the store should not hold: {case.describe()}")
        tally.frames.pop(fid, None)
    elif held is not None and status == 200:
        body = response.json()
        if body["frames_deleted"] != len(held) or not set(held) <= set(tally.frames):
            tally.failures.append(f"deleting map {body['map_id']} removed {body['frames_deleted']} frames, "
                                  f"the listing held {held}: {case.describe()}")
        if body["objects_deleted"] != sum(tally.frames.get(fid, 0) for fid in held):
            tally.failures.append(f"deleting map {body['map_id']} removed {body['objects_deleted']} objects: {case.describe()}")
        for fid in held:
            tally.frames.pop(fid, None)
    elif 200 <= status < 300 and case.method in ("POST", "PUT", "PATCH", "DELETE") and case.operation == "random":
        tally.failures.append(f"{status} for a random write request {case.describe()}")


def run_fuzz(srv: ServerProcess, n_examples: int, derandomize: bool = True) -> Tally:
    with httpx.Client(base_url=srv.url, timeout=60) as http:
        schema = http.get("/openapi.json").json()
        documented = {f"{m.upper()} {p}" for p, ops in schema["paths"].items() for m in ops}
        assert documented == set(OPERATIONS), f"fuzzer operations differ from the API: {documented ^ set(OPERATIONS)}"
        tally = Tally(frames=seed_store(http))
        seeded = http.get("/v1/stats").json()
        assert seeded["frames"] == 3 and seeded["objects"] == sum(tally.frames.values()), seeded

        @settings(
            max_examples=n_examples,
            deadline=None,
            database=None,
            derandomize=derandomize,
            suppress_health_check=list(HealthCheck),
        )
        @given(case=any_case)
        def one(case: Case) -> None:
            send(http, case, tally)

        one()
        after = http.get("/v1/stats").json()
        assert not tally.failures, "\n".join(tally.failures[:20])
        assert after["frames"] == len(tally.frames), (after, len(tally.frames))
        assert after["objects"] == sum(tally.frames.values()), after
        assert after["index_size"] == after["objects"], after
        for fid, n in tally.frames.items():
            r = http.get(f"/v1/frames/{fid}")
            assert r.status_code == 200 and len(r.json()["objects"]) == n, (fid, r.text[:200])
    missing = set(OPERATIONS) - set(tally.by_operation)
    assert not missing, f"operations never fuzzed: {missing}"
    print(
        f"fuzz cases sent: {tally.sent}; by status {dict(sorted(tally.by_status.items()))}; "
        f"by operation {dict(sorted(tally.by_operation.items()))}"
    )
    return tally


def fuzz_server(server_factory) -> ServerProcess:
    return server_factory(extra_env=ops_server_env())


def test_fuzz_every_endpoint_no_5xx_and_counts_unchanged(server_factory):
    tally = run_fuzz(fuzz_server(server_factory), n_examples=300)
    assert tally.sent >= 300


@pytest.mark.slow
def test_fuzz_every_endpoint_thousands(server_factory):
    tally = run_fuzz(fuzz_server(server_factory), n_examples=3000, derandomize=False)
    assert tally.sent >= 3000


def test_png_headers_claiming_billions_of_pixels_get_413_naming_the_limit(server_factory):
    # Found by this fuzzer: Pillow's own bomb check fired first and the answer was a 422
    # "corrupt image" that did not name the limit.
    srv = fuzz_server(server_factory)
    with httpx.Client(base_url=srv.url, timeout=60) as http:
        for width, height in [(60_000, 60_000), (2**31 - 1, 1), (8_000, 8_000)]:
            r = http.post("/v1/frames", files={"image": ("b.png", png_bomb(width, height), "image/png"),
                                               "metadata": (None, json.dumps({"robot_id": "r"}))})
            assert r.status_code == 413, r.text
            assert r.json()["error"]["details"]["limit"] == "max_image_pixels"
        assert http.get("/v1/stats").json()["frames"] == 0


def test_images_below_the_encoder_minimum_get_422(server_factory):
    # Found by this fuzzer: a 1x1 PNG reached the key-point extractor, whose ValueError was a 500.
    srv = fuzz_server(server_factory)
    with httpx.Client(base_url=srv.url, timeout=60) as http:
        for size in [(1, 1), (7, 64), (64, 7)]:
            image = _pil_bytes("RGB", size, "PNG")
            for path, meta in [("/v1/frames", {"robot_id": "r"}), ("/v1/query/objects", {}), ("/v1/relocalize", {})]:
                r = http.post(path, files={"image": ("i.png", image, "image/png"), "metadata": (None, json.dumps(meta))})
                assert r.status_code == 422, (size, path, r.text)
                assert r.json()["error"]["code"] == "invalid_image"
                assert r.json()["error"]["details"] == {"limit": "min_image_side", "value": 8}
        ok = http.post("/v1/frames", files={"image": ("i.png", _pil_bytes("RGB", (8, 8), "PNG"), "image/png"),
                                            "metadata": (None, json.dumps({"robot_id": "r"}))})
        assert ok.status_code == 201, ok.text
        assert http.get("/v1/stats").json()["frames"] == 1
