"""Dependencies shared by the routers: the service, and multipart parsing with limits."""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

import numpy as np
from fastapi import Depends, Request
from pydantic import BaseModel, ValidationError
from python_multipart.multipart import MultipartParseError, MultipartParser, parse_options_header

from aircode_server.errors import BadMetadata, LimitExceeded, MissingPart, PayloadTooLarge

M = TypeVar("M", bound=BaseModel)


def get_service(request: Request):
    return request.app.state.service


def get_settings_dep(request: Request):
    return request.app.state.settings


Service = Annotated[Any, Depends(get_service)]


@dataclass
class MultipartBody:
    parts: dict[str, bytes]


async def read_multipart(request: Request) -> MultipartBody:
    """Read a multipart body up to ``max_upload_bytes`` and return its parts as bytes."""
    settings = request.app.state.settings
    limit = settings.max_upload_bytes
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise BadMetadata(
            f"expected a multipart/form-data body with 'image' and 'metadata' parts, got content-type '{ctype or 'none'}'",
            code="unsupported_media_type",
            status=415,
        )
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(
            f"request body is {declared} bytes, above the limit max_upload_bytes={limit}",
            details={"limit": "max_upload_bytes", "value": limit},
        )
    size = 0
    chunks = []
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(
                f"request body is larger than the limit max_upload_bytes={limit}",
                details={"limit": "max_upload_bytes", "value": limit},
            )
        chunks.append(chunk)
    return MultipartBody(parse_multipart(b"".join(chunks), ctype))


MAX_PARTS = 16


def parse_multipart(body: bytes, content_type: str, *, max_parts: int = MAX_PARTS) -> dict[str, bytes]:
    """The parts of a multipart/form-data ``body`` by name, as bytes.

    Parses the buffered body in one pass with python-multipart and slices each part out of
    it: no per-part temporary files (starlette's form parser spools parts above 1 MB to
    disk, and a 16 MB descriptor batch went to disk and back for every request).
    """
    _, options = parse_options_header(content_type)
    boundary = options.get(b"boundary")
    if not boundary:
        raise BadMetadata("malformed multipart body: the content-type has no boundary", code="invalid_multipart")
    parts: dict[str, bytes] = {}
    state: dict[str, Any] = {"field": b"", "value": b"", "headers": {}, "chunks": [], "ended": False}

    def on_part_begin() -> None:
        state["headers"] = {}
        state["chunks"] = []

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["field"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["value"] += data[start:end]

    def on_header_end() -> None:
        state["headers"][state["field"].lower()] = state["value"]
        state["field"], state["value"] = b"", b""

    def on_part_data(data: bytes, start: int, end: int) -> None:
        state["chunks"].append(data[start:end])

    def on_part_end() -> None:
        disposition = state["headers"].get(b"content-disposition")
        if disposition is None:
            raise BadMetadata("malformed multipart body: a part has no Content-Disposition header", code="invalid_multipart")
        _, params = parse_options_header(disposition)
        raw_name = params.get(b"name")
        if raw_name is None:
            raise BadMetadata("malformed multipart body: a part has no name", code="invalid_multipart")
        name = raw_name.decode("utf-8", "replace")
        if name in parts:
            raise BadMetadata(f"part '{name}' was sent more than once", code="invalid_multipart")
        if len(parts) >= max_parts:
            raise BadMetadata(f"the multipart body has more than {max_parts} parts", code="invalid_multipart")
        chunks = state["chunks"]
        parts[name] = chunks[0] if len(chunks) == 1 else b"".join(chunks)

    def on_end() -> None:
        state["ended"] = True

    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": on_part_begin,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_part_data": on_part_data,
            "on_part_end": on_part_end,
            "on_end": on_end,
        },
    )
    try:
        parser.write(body)
        parser.finalize()
    except MultipartParseError as exc:
        raise BadMetadata(f"malformed multipart body: {exc}", code="invalid_multipart") from exc
    if not state["ended"]:
        raise BadMetadata("malformed multipart body: it ends before the closing boundary", code="invalid_multipart")
    return parts


def require_part(body: MultipartBody, name: str) -> bytes:
    if name not in body.parts:
        sent = ", ".join(sorted(body.parts)) or "none"
        raise MissingPart(f"the multipart body needs a '{name}' part (parts sent: {sent})")
    return body.parts[name]


def parse_metadata(body: MultipartBody, model: type[M], *, required: bool = True) -> M:
    raw = body.parts.get("metadata")
    if raw is None:
        if required:
            raise MissingPart("the multipart body needs a 'metadata' part with a JSON object")
        raw = b"{}"
    # pydantic parses and validates the JSON in one pass (a 2,048-row descriptor batch carries
    # ~90 kB of frame metadata); its JSON errors map to the same messages as before.
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        errors = exc.errors()
        first_error = errors[0]
        if first_error["type"] == "json_invalid":
            raise BadMetadata(f"the 'metadata' part is not valid JSON: {first_error['msg']}") from exc
        if first_error["type"] == "model_type" and not first_error["loc"]:
            raise BadMetadata("the 'metadata' part must be a JSON object") from exc
        details = [
            {"loc": [str(p) for p in e["loc"]], "msg": e["msg"], "type": e["type"]} for e in errors
        ]
        first = details[0]
        where = ".".join(first["loc"]) or "metadata"
        raise BadMetadata(f"metadata.{where}: {first['msg']}", details=details) from exc


def parse_npy(raw: bytes, *, dim: int, max_rows: int) -> np.ndarray:
    try:
        array = np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception as exc:
        raise BadMetadata(f"the 'descriptors' part is not a valid .npy array: {exc}", code="invalid_descriptors") from exc
    if array.ndim == 1:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != dim:
        raise BadMetadata(
            f"descriptors must have shape (n, {dim}), got {tuple(array.shape)}", code="invalid_descriptors"
        )
    if array.dtype != np.float32:
        raise BadMetadata(f"descriptors must be float32, got {array.dtype}", code="invalid_descriptors")
    if array.shape[0] == 0:
        raise BadMetadata("descriptors array has no rows", code="invalid_descriptors")
    if array.shape[0] > max_rows:
        raise LimitExceeded(
            f"{array.shape[0]} descriptors is above the limit max_descriptors_per_request={max_rows}",
            details={"limit": "max_descriptors_per_request", "value": max_rows},
            status=413,
        )
    if not np.isfinite(array).all():
        raise BadMetadata("descriptors contain NaN or infinite values", code="invalid_descriptors")
    return np.ascontiguousarray(array)


def multipart_openapi(parts: dict[str, str], binary: tuple[str, ...] = ("image",)) -> dict:
    """OpenAPI requestBody for our manually parsed multipart endpoints (shown at /docs)."""
    props = {}
    for name, desc in parts.items():
        if name in binary:
            props[name] = {"type": "string", "format": "binary", "description": desc}
        else:
            props[name] = {"type": "string", "description": desc}
    return {
        "requestBody": {
            "required": True,
            "content": {"multipart/form-data": {"schema": {"type": "object", "properties": props, "required": list(parts)}}},
        }
    }
