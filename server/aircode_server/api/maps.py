"""Delete a whole map."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from aircode_schemas import ErrorBody, MapDeleted
from aircode_schemas.models import IDENTIFIER_MAX_LENGTH, IDENTIFIER_PATTERN
from aircode_server.api.deps import Service
from aircode_server.auth import WritePrincipal
from aircode_server.errors import NotFound

router = APIRouter(prefix="/v1/maps", tags=["maps"])

# A map id as the wire models take it (aircode_schemas Identifier), here as a path parameter.
MapId = Annotated[str, Path(min_length=1, max_length=IDENTIFIER_MAX_LENGTH, pattern=IDENTIFIER_PATTERN)]


@router.delete(
    "/{map_id}",
    response_model=MapDeleted,
    responses={403: {"model": ErrorBody}, 404: {"model": ErrorBody}, 422: {"model": ErrorBody}},
    summary="Delete a map with all its frames and objects, in one transaction",
)
def delete_map(map_id: MapId, service: Service, principal: WritePrincipal) -> MapDeleted:
    if not principal.can_read(map_id):
        raise NotFound(f"map '{map_id}' does not exist")  # as if it did not: maps a key cannot read stay hidden
    principal.require_write(map_id)
    return service.delete_map(map_id)
