"""Request building and response parsing shared by :class:`Client` and :class:`AsyncClient`.

Nothing here does I/O; the two clients only differ in how they send a prepared request.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence, TypeVar

import httpx
import numpy as np
from pydantic import BaseModel

from aircode_client.errors import AirCodeAPIError, AirCodeConnectionError, AirCodeError, AirCodeTimeout

ImageInput = "str | os.PathLike[str] | bytes | np.ndarray"
M = TypeVar("M", bound=BaseModel)

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass
class PreparedRequest:
    method: str
    path: str
    files: dict[str, tuple[str, bytes, str]] | None = None
    json_body: Any = None
    params: dict[str, Any] | None = None
    expected: type[BaseModel] | None = None
    extras: dict[str, Any] = field(default_factory=dict)


def encode_image(image: Any) -> tuple[str, bytes, str]:
    """Turn a path, encoded bytes or a numpy image into a multipart file tuple.

    Numpy arrays (H x W x 3 RGB uint8, or H x W gray uint8) are sent as lossless PNG,
    written by a tiny encoder here so the SDK needs neither OpenCV nor Pillow.
    """
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        data = path.read_bytes()
        return (path.name, data, _guess_type(data))
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        return ("image", data, _guess_type(data))
    if isinstance(image, np.ndarray):
        return ("image.png", _png_bytes(image), "image/png")
    raise TypeError(f"image must be a path, encoded bytes or a numpy array, got {type(image).__name__}")


def _guess_type(data: bytes) -> str:
    if data.startswith(_PNG_MAGIC):
        return "image/png"
    if data.startswith(b"\xff\xd8"):
        return "image/jpeg"
    return "application/octet-stream"


def _png_bytes(array: np.ndarray) -> bytes:
    import struct
    import zlib

    if array.dtype != np.uint8:
        raise ValueError(f"numpy images must be uint8, got {array.dtype}")
    if array.ndim == 2:
        color_type, channels = 0, 1
    elif array.ndim == 3 and array.shape[2] == 3:
        color_type, channels = 2, 3
    else:
        raise ValueError(f"numpy images must be H x W (gray) or H x W x 3 (RGB), got shape {array.shape}")
    h, w = array.shape[:2]
    if h == 0 or w == 0:
        raise ValueError(f"numpy image is empty: shape {array.shape}")
    rows = np.ascontiguousarray(array).reshape(h, w * channels)
    raw = b"".join(b"\x00" + rows[y].tobytes() for y in range(h))

    def chunk(tag: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload))

    header = struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0)
    return _PNG_MAGIC + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def _dump(value: Any) -> Any:
    # Plain values and dicts first: bulk uploads dump thousands of region dicts, and an
    # isinstance check against typing.Mapping is ~20x slower than against dict.
    if value is None or isinstance(value, (str, int, float)):
        return value
    if isinstance(value, dict):
        return {k: _dump(v) for k, v in value.items() if v is not None}
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json", exclude_none=True)
    if isinstance(value, Mapping):
        return {k: _dump(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_dump(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def metadata_part(meta: Mapping[str, Any]) -> tuple[str, bytes, str]:
    body = {k: _dump(v) for k, v in meta.items() if v is not None}
    return ("metadata.json", json.dumps(body, allow_nan=False).encode(), "application/json")


def npy_part(array: np.ndarray) -> tuple[str, bytes, str]:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array, dtype=np.float32), allow_pickle=False)
    return ("descriptors.npy", buf.getvalue(), "application/octet-stream")


def image_request(path: str, image: Any, meta: Mapping[str, Any], expected: type[BaseModel]) -> PreparedRequest:
    return PreparedRequest(
        "POST", path, files={"image": encode_image(image), "metadata": metadata_part(meta)}, expected=expected
    )


def parse_response(response: httpx.Response, expected: type[M] | None) -> M | None:
    if response.status_code >= 400:
        raise api_error(response)
    if expected is None:
        return None
    try:
        return expected.model_validate(response.json())
    except ValueError as exc:
        raise AirCodeError(f"unexpected response from {response.request.url}: {exc}") from exc


def api_error(response: httpx.Response) -> AirCodeAPIError:
    code, message, details = "http_error", response.reason_phrase or "error", None
    try:
        body = response.json()
        err = body.get("error", {}) if isinstance(body, dict) else {}
        code = err.get("code", code)
        message = err.get("message", message)
        details = err.get("details")
    except ValueError:
        message = response.text[:500] or message
    return AirCodeAPIError(response.status_code, code, message, body=response.text, details=details)


def transport_error(exc: httpx.HTTPError, base_url: str) -> AirCodeError:
    """The one place where httpx transport errors become SDK errors."""
    if isinstance(exc, httpx.TimeoutException):
        return AirCodeTimeout(f"request to {base_url} timed out: {exc}")
    return AirCodeConnectionError(f"could not reach aircode-db at {base_url}: {exc}")


def headers(api_key: str | None) -> dict[str, str]:
    h = {"User-Agent": "aircode-client/0.1"}
    if api_key:
        h["Authorization"] = f"Bearer {api_key}"
    return h


def ids_list(ids: Iterable[int] | None) -> list[int] | None:
    return None if ids is None else [int(i) for i in ids]


def regions_list(regions: Sequence[Any] | None) -> list[Any] | None:
    return None if regions is None else [_dump(r) for r in regions]
