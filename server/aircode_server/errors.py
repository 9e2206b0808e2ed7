"""Domain errors and their HTTP mapping, in one place.

Every client mistake becomes a 4xx with ``{"error": {"code", "message", "details"?}}``.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("aircode_server")


class AirCodeServerError(Exception):
    status = 400
    code = "bad_request"

    def __init__(self, message: str, *, details=None, code: str | None = None, status: int | None = None):
        super().__init__(message)
        self.message = message
        self.details = details
        if code is not None:
            self.code = code
        if status is not None:
            self.status = status


class BadImage(AirCodeServerError):
    status, code = 422, "invalid_image"


class BadMetadata(AirCodeServerError):
    status, code = 422, "invalid_metadata"


class MissingPart(AirCodeServerError):
    status, code = 422, "missing_part"


class PayloadTooLarge(AirCodeServerError):
    status, code = 413, "payload_too_large"


class LimitExceeded(AirCodeServerError):
    status, code = 422, "limit_exceeded"


class NotFound(AirCodeServerError):
    status, code = 404, "not_found"


class Conflict(AirCodeServerError):
    status, code = 409, "conflict"


def error_body(code: str, message: str, details=None) -> dict:
    err = {"code": code, "message": message}
    if details is not None:
        err["details"] = details
    return {"error": err}


def _validation_details(errors) -> list[dict]:
    out = []
    for e in errors:
        out.append({"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": e.get("type")})
    return out


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(AirCodeServerError)
    async def _domain(request: Request, exc: AirCodeServerError):
        return JSONResponse(error_body(exc.code, exc.message, exc.details), status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        details = _validation_details(exc.errors())
        first = details[0] if details else {"loc": [], "msg": "invalid request"}
        msg = f"{'.'.join(first['loc'])}: {first['msg']}" if first["loc"] else first["msg"]
        return JSONResponse(error_body("invalid_request", msg, details), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed", 401: "unauthorized", 403: "forbidden"}.get(
            exc.status_code, "http_error"
        )
        return JSONResponse(error_body(code, str(exc.detail)), status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(error_body("internal_error", "internal server error"), status_code=500)
