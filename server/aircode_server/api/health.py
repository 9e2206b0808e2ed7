"""Liveness and store statistics."""

from __future__ import annotations

from fastapi import APIRouter

from aircode_schemas import Health, Stats
from aircode_server.api.deps import Service
from aircode_server.auth import CurrentPrincipal

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
def healthz(service: Service) -> Health:
    stats = service.stats()
    return Health(
        status="ok",
        weights=service.weights_id,
        frame_encoder=service.frame_encoder_version,
        object_encoder=service.object_encoder_version,
        min_score=service.default_min_score,
        frame_min_score=service.settings.frame_min_score,
        keypoints=service.keypoints_name,
        objects=int(stats["objects"]),
        model_card=service.model_card,
        objects_other_encoders=sum(service.objects_of_other_encoders(stats).values()),
    )


@router.get("/v1/stats", response_model=Stats)
def stats(service: Service, principal: CurrentPrincipal) -> Stats:
    raw = service.stats()
    if principal.restricted:
        # A restricted key sees only its own maps' counts; the index size stays global.
        per_map = {m: c for m, c in raw.get("per_map", {}).items() if principal.can_read(m)}
        raw = {
            **raw,
            "per_map": per_map,
            "maps": len(per_map),
            "frames": sum(c["frames"] for c in per_map.values()),
            "objects": sum(c["objects"] for c in per_map.values()),
        }
    return Stats(**raw)
