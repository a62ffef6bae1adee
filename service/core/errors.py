"""Errors that carry their HTTP status, and the one handler that renders them.

    AppError (500)
    ├── BadRequest (400)
    ├── Unauthorized (401)      missing or unknown bearer token
    ├── Forbidden (403)         the token's role may not do this
    ├── NotFound (404)
    ├── Conflict (409)          the request contradicts stored state
    ├── PayloadTooLarge (413)
    ├── Unprocessable (422)     the request is well-formed but its values are not acceptable
    └── TooManyRequests (429)   past a limit for now; ``Retry-After`` says when to try again

Every error body is ``{"error": "<Kind>", "detail": "<what and why, naming the bad value>"}``.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import Scope

log = logging.getLogger(__name__)


class AppError(Exception):
    """An error with its HTTP status; a subclass names its status (``status=``) and its
    kind is its class name."""

    status_code = 500
    kind = "InternalError"

    def __init_subclass__(cls, *, status: int, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.status_code = status
        cls.kind = cls.__name__

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail
        self.headers: dict[str, str] = {}


class BadRequest(AppError, status=400):
    """The request could not be parsed."""


class Unauthorized(AppError, status=401):
    """Missing or unknown bearer token."""


class Forbidden(AppError, status=403):
    """The token's role may not do this."""


class NotFound(AppError, status=404):
    """No such resource."""


class Conflict(AppError, status=409):
    """The request contradicts stored state."""


class PayloadTooLarge(AppError, status=413):
    """The body is over its size limit."""


class Unprocessable(AppError, status=422):
    """The request is well-formed but its values are not acceptable."""


class TooManyRequests(AppError, status=429):
    """Past a limit for now (open event streams, queued jobs); ``Retry-After`` gives the
    seconds to wait. Documented only on the endpoints that can answer it."""

    def __init__(self, detail: str, *, retry_after_s: int) -> None:
        super().__init__(detail)
        self.headers = {"Retry-After": str(retry_after_s)}


_APP_ERRORS: tuple[type[AppError], ...] = tuple(AppError.__subclasses__())
# Kinds of the errors Starlette raises itself: ours, and two only it raises.
_HTTP_KINDS = {err.status_code: err.kind for err in _APP_ERRORS} | {
    405: "MethodNotAllowed",
    415: "UnsupportedMediaType",
}


def error_body(kind: str, detail: str) -> dict[str, str]:
    return {"error": kind, "detail": detail}


def error_response(err: type[AppError]) -> dict[str, Any]:
    """The OpenAPI response of one error kind."""
    return {
        "description": err.kind,
        "content": {"application/json": {"example": error_body(err.kind, "what and why")}},
    }


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    err.status_code: error_response(err) for err in _APP_ERRORS if err is not TooManyRequests
}
ERROR_RESPONSES[400]["description"] = "BadRequest: the body could not be parsed (multipart)"
# The endpoints that queue a job: past the area's bound on queued jobs (queued_jobs_per_area).
QUEUE_FULL: dict[int | str, dict[str, Any]] = {429: error_response(TooManyRequests)}


def _describe_validation(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
        value = err.get("input")
        shown = repr(value) if not isinstance(value, dict | list) else type(value).__name__
        if len(shown) > 80:
            shown = shown[:77] + "..."
        parts.append(f"{where}: {err.get('msg', 'invalid')} (got {shown})")
    return "; ".join(parts) or "invalid request"


_METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")


def _allowed_methods(app: FastAPI, scope: Scope) -> list[str]:
    """The methods some route of ``app`` answers in full at the scope's path."""
    return [
        method
        for method in _METHODS
        if any(
            route.matches({**scope, "method": method})[0] is Match.FULL
            for route in app.router.routes
        )
    ]


BUSY_RETRY_AFTER_S = 1  # what a write refused for a busy database is told to wait


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(AppError)
    async def _app_error(_request: Request, exc: AppError) -> JSONResponse:
        if exc.status_code >= 500:
            log.error("internal error: %s", exc.detail)
        return JSONResponse(
            error_body(exc.kind, exc.detail), status_code=exc.status_code, headers=exc.headers
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(error_body("ValidationError", _describe_validation(exc)), 422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = _HTTP_KINDS.get(exc.status_code, "HTTPError")
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            # Starlette names the methods of the first route that matched the path; FastAPI
            # makes one route per method, so name every route's (RFC 9110 section 15.5.6).
            headers["Allow"] = ", ".join(_allowed_methods(app, request.scope))
        return JSONResponse(
            error_body(kind, str(exc.detail)), status_code=exc.status_code, headers=headers
        )

    @app.exception_handler(OperationalError)
    async def _busy(_request: Request, exc: OperationalError) -> JSONResponse:
        # SQLite's write lock held past the busy timeout (another process writing for long):
        # nothing was stored, and the same request later succeeds.
        if "database is locked" not in str(exc.orig):
            return await _unexpected(_request, exc)
        log.warning("a write waited past the busy timeout: %s", exc.orig)
        return JSONResponse(
            error_body(
                "DatabaseBusy",
                "the database is busy with another writer; nothing was stored, try again",
            ),
            status_code=503,
            headers={"Retry-After": str(BUSY_RETRY_AFTER_S)},
        )

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return JSONResponse(error_body("InternalError", type(exc).__name__), status_code=500)
