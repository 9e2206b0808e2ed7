"""FastAPI application factory.

``create_app(settings)`` builds the app; its lifespan loads the encoder and opens the
store, so importing this module is cheap and tests can pass their own settings.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from aircode_server import __version__
from aircode_server.config import Settings, get_settings
from aircode_server.errors import install_error_handlers

log = logging.getLogger("aircode_server")


def create_app(settings: Settings | None = None, *, service=None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        from aircode_server.service import AirCodeService

        svc = service or AirCodeService.open(settings)
        app.state.service = svc
        # ops (auth.py / observability.py): API keys live in the store's SQLite file.
        from aircode_server.auth import KeyStore
        from aircode_server.observability import mark_ready, mark_stopping

        app.state.keys = KeyStore(settings.data_dir)
        mark_ready(app, svc)
        stats = svc.stats()
        log.info(
            "aircode-db ready: weights=%s keypoints=%s objects=%d data_dir=%s",
            svc.weights_id, svc.keypoints_name, stats["objects"], settings.data_dir,
        )
        other = svc.objects_of_other_encoders(stats)
        if other:
            log.warning(
                "%d stored objects were encoded by other encoders (%s), not %s: their scores against "
                "this server's queries mean nothing; re-ingest their frames, or serve the weights and "
                "frame and object settings that made them (AIRCODE_WEIGHTS_PATH, AIRCODE_FRAME_SCALES, AIRCODE_FRAME_POOLING, "
                "AIRCODE_OBJECT_SCALES, AIRCODE_OBJECT_KEYPOINT_CONF, AIRCODE_OBJECT_MAX_KEYPOINTS, AIRCODE_BOX_KEYPOINT_OWNERSHIP, "
                "AIRCODE_OBJECT_COLOUR, AIRCODE_OBJECT_COLOUR_GREY_WORLD)",
                sum(other.values()), ", ".join(f"{v}: {n}" for v, n in sorted(other.items())),
                " or ".join(svc.encoder_versions),
            )
        if settings.object_colour_grey_world and not settings.object_colour:
            log.warning("AIRCODE_OBJECT_COLOUR_GREY_WORLD is set but AIRCODE_OBJECT_COLOUR is 0: objects carry no colour")
        plain = tuple(svc.pipeline.object_scales) == (1.0,) and not svc.pipeline.object_keypoint_conf
        if settings.min_score is None and not svc.object_cap_validated:
            log.warning(
                "objects are cut at %d key-points (AIRCODE_OBJECT_MAX_KEYPOINTS), but the weights' model card "
                "validated its match thresholds at %d: the default min_score %.4g was not chosen for these "
                "objects; set AIRCODE_MIN_SCORE to choose one",
                svc.pipeline.object_max_keypoints, svc.object_validation_cap, svc.default_min_score,
            )
        elif settings.min_score is None and not plain and svc.object_scales_threshold is None:
            from aircode_server.encoder.regions import object_encoding_key

            log.warning(
                "the weights' model card has no validated match threshold for objects described as %s "
                "(image scales;key-point conf: AIRCODE_OBJECT_SCALES, AIRCODE_OBJECT_KEYPOINT_CONF; 'aircode-db "
                "object-scales' records one): the default min_score is the card's scale-1 threshold %.4g; set "
                "AIRCODE_MIN_SCORE to choose another",
                object_encoding_key(svc.pipeline.object_scales, svc.pipeline.object_keypoint_conf), svc.default_min_score,
            )
        try:
            yield
        finally:
            mark_stopping(app)
            app.state.keys.close()
            if service is None:
                svc.close()
            log.info("aircode-db stopped; index saved")

    app = FastAPI(
        title="aircode-db",
        version=__version__,
        description=(
            "Object-descriptor database for robots: post frames with pose and object regions, "
            "ask whether an object was seen before (revisit) and which stored frames show what "
            "the robot sees now (relocalization). Poses are world-from-camera, position [x, y, z] "
            "in metres, orientation quaternion [qx, qy, qz, qw]."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    install_error_handlers(app)

    from aircode_server.api import descriptors, frames, health, maps, query
    from aircode_server.auth import get_principal
    from aircode_server.observability import install_observability

    install_observability(app)  # request ids, JSON access log, /metrics, /readyz
    # Every /v1 route needs a valid key once keys exist (handlers check maps and rights).
    v1_auth = [Depends(get_principal)]
    app.include_router(health.router)
    app.include_router(frames.router, dependencies=v1_auth)
    app.include_router(query.router, dependencies=v1_auth)
    app.include_router(descriptors.router, dependencies=v1_auth)
    app.include_router(maps.router, dependencies=v1_auth)
    return app
