"""Bulk descriptor API for robots that run the encoder on board."""

from __future__ import annotations

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from aircode_schemas import (
    DESCRIPTOR_DIM,
    DescriptorBatchMeta,
    DescriptorsAdded,
    DescriptorSearchRequest,
    DescriptorSearchResult,
    ErrorBody,
)
from aircode_server.api.deps import Service, multipart_openapi, parse_metadata, parse_npy, read_multipart, require_part
from aircode_server.auth import CurrentPrincipal, WritePrincipal

router = APIRouter(prefix="/v1/descriptors", tags=["descriptors"])

_ERRORS = {409: {"model": ErrorBody}, 413: {"model": ErrorBody}, 422: {"model": ErrorBody}}
_NPY = f".npy file, float32, shape (n, {DESCRIPTOR_DIM}), rows L2-normalised AirCode descriptors"


@router.post(
    "",
    status_code=201,
    response_model=DescriptorsAdded,
    responses=_ERRORS,
    openapi_extra=multipart_openapi(
        {"descriptors": _NPY, "metadata": 'JSON: {"frames": [{"robot_id", "map_id", "timestamp", "pose", "width", "height", "regions"}], "encoder_version"}'},
        binary=("descriptors",),
    ),
    summary="Store precomputed descriptors, frame by frame, in one transaction",
)
async def add_descriptors(request: Request, service: Service, principal: WritePrincipal) -> DescriptorsAdded:
    body = await read_multipart(request)
    meta = parse_metadata(body, DescriptorBatchMeta)
    for frame in meta.frames:
        principal.require_write(frame.map_id)
    settings = request.app.state.settings
    array = parse_npy(require_part(body, "descriptors"), dim=DESCRIPTOR_DIM, max_rows=settings.max_descriptors_per_request)
    return await run_in_threadpool(service.add_descriptors, array, meta)


@router.post(
    "/search",
    response_model=DescriptorSearchResult,
    responses=_ERRORS,
    openapi_extra=multipart_openapi(
        {"descriptors": _NPY, "metadata": 'JSON: {"k", "min_score", "map_id", "robot_id", "exclude_frame_ids", "time_min", "time_max"}'},
        binary=("descriptors",),
    ),
    summary="Search precomputed descriptors; returns the same match records as revisit queries",
)
async def search_descriptors(request: Request, service: Service, principal: CurrentPrincipal) -> DescriptorSearchResult:
    body = await read_multipart(request)
    meta = parse_metadata(body, DescriptorSearchRequest, required=False)
    if meta.map_id is not None:
        principal.require_read(meta.map_id)
    settings = request.app.state.settings
    array = parse_npy(require_part(body, "descriptors"), dim=DESCRIPTOR_DIM, max_rows=settings.max_descriptors_per_request)
    return await run_in_threadpool(service.search_descriptors, array, meta, principal.allowed_maps())
