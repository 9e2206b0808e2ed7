"""Dependencies shared by the routers: the service, and multipart parsing with limits."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

import numpy as np
from fastapi import Depends, Request
from pydantic import BaseModel, ValidationError
from starlette.datastructures import UploadFile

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
    request._body = b"".join(chunks)
    try:
        form = await request.form(max_files=8, max_fields=8, max_part_size=limit)
    except Exception as exc:  # starlette raises MultiPartException / ValueError on garbage
        raise BadMetadata(f"malformed multipart body: {exc}", code="invalid_multipart") from exc
    parts: dict[str, bytes] = {}
    try:
        for key, value in form.multi_items():
            if key in parts:
                raise BadMetadata(f"part '{key}' was sent more than once", code="invalid_multipart")
            if isinstance(value, UploadFile):
                parts[key] = await value.read()
            else:
                parts[key] = value.encode("utf-8")
    finally:
        await form.close()
    return MultipartBody(parts)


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
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadMetadata(f"the 'metadata' part is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise BadMetadata(f"the 'metadata' part must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        details = [
            {"loc": [str(p) for p in e["loc"]], "msg": e["msg"], "type": e["type"]} for e in exc.errors()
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
