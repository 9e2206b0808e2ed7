"""Liveness and store statistics."""

from __future__ import annotations

from fastapi import APIRouter

from aircode_schemas import Health, Stats
from aircode_server.api.deps import Service

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
def healthz(service: Service) -> Health:
    return Health(
        status="ok",
        weights=service.weights_id,
        keypoints=service.keypoints_name,
        objects=service.object_count(),
        model_card=service.model_card,
    )


@router.get("/v1/stats", response_model=Stats)
def stats(service: Service) -> Stats:
    return Stats(**service.stats())
