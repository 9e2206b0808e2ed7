"""Request ids, one JSON log line per request, Prometheus metrics, readiness.

* :class:`RequestContextMiddleware` (pure ASGI, so streamed multipart bodies pass through
  untouched): takes ``X-Request-ID`` from the request when it is a sane token, else makes
  one; echoes it on the response; logs ``{"event": "request", "request_id", "method",
  "path", "route", "status", "duration_ms", "key_id"}`` on logger ``aircode_server.access``;
  counts and times the request by *route template* (``/v1/frames/{frame_id}``, never the
  raw path, so metric cardinality stays bounded).
* :class:`Metrics`: one ``CollectorRegistry`` per app (two apps in one process, as in
  tests, do not clash). Store gauges are read at scrape time from the service, so they
  cannot drift from the store.
* ``GET /metrics`` (Prometheus text format) and ``GET /readyz`` (200 once the store and
  encoder are loaded, 503 while starting or stopping). Both are unauthenticated, like
  ``/healthz``: probes and scrapers run inside the deployment and carry no map data.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time
import uuid
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

access_log = logging.getLogger("aircode_server.access")

_REQUEST_ID_RE = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
REQUEST_ID_HEADER = "x-request-id"

# Seconds; spans a /healthz hit (sub-ms) up to a large frame encoded on a busy CPU.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
ENCODER_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    """The server's Prometheus metrics, on a registry of its own."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "aircode_http_requests", "HTTP requests by method, route template and status",
            ["method", "route", "status"], registry=r,
        )
        self.latency = Histogram(
            "aircode_http_request_duration_seconds", "HTTP request latency by method, route template and status",
            ["method", "route", "status"], buckets=LATENCY_BUCKETS, registry=r,
        )
        self.in_progress = Gauge("aircode_http_requests_in_progress", "HTTP requests being served", registry=r)
        self.encoder_seconds = Histogram(
            "aircode_encoder_seconds", "Time of one encoder pass over a frame's regions (key-points + AirCode)",
            buckets=ENCODER_BUCKETS, registry=r,
        )
        self.ready = Gauge("aircode_ready", "1 when the store and encoder are loaded", registry=r)
        self.objects = Gauge("aircode_objects_stored", "Objects (descriptors) stored in SQLite", registry=r)
        self.frames = Gauge("aircode_frames_stored", "Frames stored in SQLite", registry=r)
        self.index_size = Gauge("aircode_index_size", "Vectors in the in-memory index", registry=r)
        self._service: Any = None
        self._store_cache: tuple[float, dict] = (0.0, {})
        self.objects.set_function(lambda: self._store_stat("objects"))
        self.frames.set_function(lambda: self._store_stat("frames"))
        self.index_size.set_function(lambda: self._store_stat("index_size"))

    def bind_service(self, service: Any) -> None:
        self._service = service
        self.ready.set(1 if service is not None else 0)
        self._store_cache = (0.0, {})

    def _store_stat(self, name: str) -> float:
        # The three gauges are read in one scrape; one stats() call serves them all.
        stamp, cached = self._store_cache
        if self._service is None:
            return 0.0
        if time.monotonic() - stamp > 1.0:
            try:
                cached = self._service.stats()
            except Exception:  # a scrape during shutdown must not 500
                return float("nan")
            self._store_cache = (time.monotonic(), cached)
        return float(cached.get(name, 0))

    def render(self) -> bytes:
        return generate_latest(self.registry)


def _route_template(scope: dict) -> str:
    route = scope.get("route")
    path = getattr(route, "path", None)
    # Unmatched paths (404s, scanners) share one label instead of one series each.
    return path if isinstance(path, str) else "<unmatched>"


class RequestContextMiddleware:
    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = None
        for name, value in scope.get("headers", ()):
            if name == b"x-request-id":
                candidate = value.decode("latin-1").strip()
                if _REQUEST_ID_RE.match(candidate):
                    request_id = candidate
                break
        request_id = request_id or uuid.uuid4().hex
        state = scope.setdefault("state", {})
        state["request_id"] = request_id
        status = {"code": 500}
        rid_header = (b"x-request-id", request_id.encode("latin-1"))

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                message = {**message, "headers": [*message.get("headers", ()), rid_header]}
            await send(message)

        started = time.perf_counter()
        self.metrics.in_progress.inc()
        try:
            await self.app(scope, receive, send_with_id)
        finally:
            self.metrics.in_progress.dec()
            elapsed = time.perf_counter() - started
            route = _route_template(scope)
            code = str(status["code"])
            method = scope.get("method", "")
            self.metrics.requests.labels(method, route, code).inc()
            self.metrics.latency.labels(method, route, code).observe(elapsed)
            access_log.info(
                "request",
                extra={
                    "fields": {
                        "event": "request",
                        "request_id": request_id,
                        "method": method,
                        "path": scope.get("path", ""),
                        "route": route,
                        "status": status["code"],
                        "duration_ms": round(elapsed * 1000.0, 3),
                        "key_id": state.get("key_id"),
                        "client": (scope.get("client") or (None,))[0],
                    }
                },
            )


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, msg, plus a record's ``fields``."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            out.update(fields)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(level: str = "info", *, json_logs: bool = True) -> None:
    """Root logging for ``aircode-db serve``: JSON lines on stderr (or plain text)."""
    handler = logging.StreamHandler(sys.stderr)
    if json_logs:
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    # faiss logs each CPU-variant probe at INFO; one line per start-up is noise, not news.
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)


router = APIRouter(tags=["health"])


@router.get("/readyz", responses={503: {"description": "starting or stopping"}})
def readyz(request: Request):
    """200 when the store and encoder are loaded and the server is not shutting down."""
    state = request.app.state
    service = getattr(state, "service", None)
    if service is None or not getattr(state, "ready", False):
        phase = "stopping" if getattr(state, "stopping", False) else "starting"
        return JSONResponse(
            {"error": {"code": "not_ready", "message": f"server is {phase}"}, "status": phase}, status_code=503
        )
    return {"status": "ready", "weights": service.weights_id, "keypoints": service.keypoints_name}


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request) -> Response:
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)


def install_observability(app: FastAPI) -> Metrics:
    """Add the middleware and the /readyz and /metrics routes; returns the Metrics."""
    m = Metrics()
    app.state.metrics = m
    app.state.ready = False
    app.state.stopping = False
    app.add_middleware(RequestContextMiddleware, metrics=m)
    app.include_router(router)
    return m


def mark_ready(app: FastAPI, service: Any) -> None:
    """Called by the lifespan once the service is loaded."""
    m: Metrics | None = getattr(app.state, "metrics", None)
    if m is not None:
        m.bind_service(service)
        if hasattr(service, "on_encode") and service.on_encode is None:
            service.on_encode = m.encoder_seconds.observe
    app.state.stopping = False
    app.state.ready = True


def mark_stopping(app: FastAPI) -> None:
    """Called by the lifespan before the service closes: /readyz answers 503 from now."""
    app.state.ready = False
    app.state.stopping = True
    m: Metrics | None = getattr(app.state, "metrics", None)
    if m is not None:
        m.ready.set(0)
