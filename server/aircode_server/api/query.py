"""Revisit ("have I seen this object before?") and relocalization ("where am I?")."""

from __future__ import annotations

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from aircode_schemas import ErrorBody, QueryObjectsRequest, QueryObjectsResult, RelocalizeRequest, RelocalizeResult
from aircode_server.api.deps import Service, multipart_openapi, parse_metadata, read_multipart, require_part
from aircode_server.auth import CurrentPrincipal

router = APIRouter(prefix="/v1", tags=["query"])

_ERRORS = {413: {"model": ErrorBody}, 415: {"model": ErrorBody}, 422: {"model": ErrorBody}}


@router.post(
    "/query/objects",
    response_model=QueryObjectsResult,
    responses=_ERRORS,
    openapi_extra=multipart_openapi(
        {
            "image": "JPEG or PNG file",
            "metadata": 'JSON: {"regions", "k", "min_score", "map_id", "robot_id", "exclude_frame_ids", "time_min", "time_max"}',
        }
    ),
    summary="Revisit: the best stored matches for each object in the image",
)
async def query_objects(request: Request, service: Service, principal: CurrentPrincipal) -> QueryObjectsResult:
    body = await read_multipart(request)
    meta = parse_metadata(body, QueryObjectsRequest, required=False)
    if meta.map_id is not None:
        principal.require_read(meta.map_id)
    image = await run_in_threadpool(service.decode_image, require_part(body, "image"))
    return await run_in_threadpool(service.query_objects, image, meta, principal.allowed_maps())


@router.post(
    "/relocalize",
    response_model=RelocalizeResult,
    responses=_ERRORS,
    openapi_extra=multipart_openapi(
        {
            "image": "JPEG or PNG file",
            "metadata": 'JSON: {"regions", "top_n", "min_score", "map_id", "robot_id", "exclude_frame_ids", "time_min", "time_max"}',
        }
    ),
    summary="Relocalize: stored frames that show what the image shows, with their poses",
)
async def relocalize(request: Request, service: Service, principal: CurrentPrincipal) -> RelocalizeResult:
    body = await read_multipart(request)
    meta = parse_metadata(body, RelocalizeRequest, required=False)
    if meta.map_id is not None:
        principal.require_read(meta.map_id)
    image = await run_in_threadpool(service.decode_image, require_part(body, "image"))
    return await run_in_threadpool(service.relocalize, image, meta, principal.allowed_maps())
