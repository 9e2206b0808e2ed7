"""Ingest, read and delete frames."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from aircode_schemas import ErrorBody, FrameCreate, FrameCreated, FrameListQuery, FramePage, FramePublic
from aircode_server.api.deps import Service, multipart_openapi, parse_metadata, read_multipart, require_part
from aircode_server.auth import CurrentPrincipal, WritePrincipal
from aircode_server.errors import NotFound

router = APIRouter(prefix="/v1/frames", tags=["frames"])

_ERRORS = {413: {"model": ErrorBody}, 415: {"model": ErrorBody}, 422: {"model": ErrorBody}}

FRAME_PARTS = {
    "image": "JPEG or PNG file",
    "metadata": 'JSON: {"robot_id", "map_id", "timestamp", "pose": {"position": [x,y,z], "orientation": [qx,qy,qz,qw]}, "regions": [{"bbox": [x0,y0,x1,y1]} | {"polygon": [[x,y],...]}, "label", "track_id"]}',
}


@router.post(
    "",
    status_code=201,
    response_model=FrameCreated,
    responses=_ERRORS,
    openapi_extra=multipart_openapi(FRAME_PARTS),
    summary="Ingest a frame: encode its objects and store them",
)
async def add_frame(request: Request, service: Service, principal: WritePrincipal) -> FrameCreated:
    body = await read_multipart(request)
    meta = parse_metadata(body, FrameCreate)
    principal.require_write(meta.map_id)
    image = await run_in_threadpool(service.decode_image, require_part(body, "image"))
    return await run_in_threadpool(service.add_frame, image, meta)


@router.get("", response_model=FramePage, responses={403: {"model": ErrorBody}, 422: {"model": ErrorBody}},
            summary="List frames in id order, a page at a time (next page: after=next_after)")
def list_frames(q: Annotated[FrameListQuery, Query()], service: Service, principal: CurrentPrincipal) -> FramePage:
    if q.map_id is not None:
        principal.require_read(q.map_id)
    return service.list_frames(q, principal.allowed_maps())


@router.get("/{frame_id}", response_model=FramePublic, responses={404: {"model": ErrorBody}})
def get_frame(frame_id: int, service: Service, principal: CurrentPrincipal) -> FramePublic:
    frame = service.get_frame(frame_id)
    if not principal.can_read(frame.map_id):
        # As if it did not exist: frame ids of maps the key cannot read stay hidden.
        raise NotFound(f"frame {frame_id} does not exist")
    return frame


@router.delete("/{frame_id}", status_code=204, responses={404: {"model": ErrorBody}})
def delete_frame(frame_id: int, service: Service, principal: WritePrincipal) -> Response:
    frame = service.get_frame(frame_id)
    if not principal.can_read(frame.map_id):
        raise NotFound(f"frame {frame_id} does not exist")
    principal.require_write(frame.map_id)
    service.delete_frame(frame_id)
    return Response(status_code=204)
