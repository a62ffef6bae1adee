"""The application factory: ``create_app(settings)``; the engine is made in the lifespan.

The service's own routers plus those of installed plugins (``ipp.routers`` entry points,
e.g. the annotators' ``/labeling`` API), so the packages above the service compose into it
without the service importing them."""

from __future__ import annotations

import json
import logging
import socket
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib.metadata import entry_points

import uvicorn
from fastapi import APIRouter, FastAPI
from sqlalchemy.orm import Session, sessionmaker
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.event_hub import EventStreams
from service.core.db import WalCheckpointer, engine_from_settings, make_sessionmaker
from service.core.errors import error_body, install_error_handlers
from service.core.migrate import upgrade
from service.core.settings import Settings
from service.profiles import settings_profile
from service.runtime import Runtime

log = logging.getLogger(__name__)


class UploadLimit:
    """Refuse bodies over ``limit`` bytes with 413, by Content-Length and while streaming."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers", []))
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await self._refuse(send, int(length))
            return
        seen, over, refused = 0, False, False

        async def limited() -> Message:
            nonlocal seen, over
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    over = True
                    raise _TooLarge(seen)
            return message

        async def guarded(message: Message) -> None:
            # A body parser may catch the overflow and answer for itself (the multipart
            # parser says 400): once the body is over the limit the answer is 413.
            nonlocal refused
            if not over:
                await send(message)
            elif not refused and message["type"] == "http.response.start":
                refused = True
                await self._refuse(send, seen)

        try:
            await self.app(scope, limited, guarded)
        except _TooLarge as exc:
            if not refused:
                await self._refuse(send, exc.seen)

    async def _refuse(self, send: Send, size: int) -> None:
        body = json.dumps(
            error_body(
                "PayloadTooLarge",
                f"request body of {size} bytes is over the {self.limit}-byte limit",
            )
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


# Every response: the pages load their own scripts, styles and images only (the console's
# map tiles are blob: URLs), and no other site may frame them (clickjacking).
SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (
        b"content-security-policy",
        b"default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
        b"connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
        b"frame-ancestors 'none'",
    ),
    (b"x-frame-options", b"DENY"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
)


class SecurityHeaders:
    """Add :data:`SECURITY_HEADERS` to every HTTP response that does not set them itself."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers += [(k, v) for k, v in SECURITY_HEADERS if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


class _TooLarge(Exception):
    def __init__(self, seen: int) -> None:
        super().__init__(seen)
        self.seen = seen


class Server(uvicorn.Server):
    """uvicorn's server that ends the app's open event streams as its shutdown begins:
    uvicorn waits for open connections before the lifespan ends, so an endless stream would
    otherwise hold a SIGTERM'd server forever. Serve :func:`create_app`'s apps with it."""

    def __init__(self, config: uvicorn.Config, streams: EventStreams) -> None:
        super().__init__(config)
        self.streams = streams

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        self.streams.close()
        await super().shutdown(sockets)


def plugin_routers() -> list[APIRouter]:
    """Routers other packages contribute through the ``ipp.routers`` entry-point group (the
    annotators' ``/labeling`` API): they import the service, the service names none of them.
    A plugin that is installed but does not load is an error, never a missing route."""
    routers = []
    for entry in entry_points(group="ipp.routers"):
        router = entry.load()
        if not isinstance(router, APIRouter):
            raise TypeError(
                f"entry point {entry.name!r} ({entry.value}) of group ipp.routers is a "
                f"{type(router).__name__}, not a fastapi.APIRouter"
            )
        routers.append(router)
    return routers


def create_app(
    settings: Settings | None = None, *, sessions: sessionmaker[Session] | None = None
) -> FastAPI:
    """The service. Pass ``sessions`` to run on a session factory you own (tests do, to
    roll each test back); otherwise the engine is made, and migrated, at startup."""
    settings = settings or Settings()
    profile = settings_profile(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine = None
        checkpointer = None
        factory = sessions
        if factory is None:
            settings.data_dir.mkdir(parents=True, exist_ok=True)
            upgrade(settings.effective_database_url)
            engine = engine_from_settings(settings)
            factory = make_sessionmaker(engine)
            checkpointer = WalCheckpointer.for_url(
                settings.effective_database_url,
                interval_s=settings.sqlite_checkpoint_interval_s,
            )
        runtime = Runtime(settings=settings, profile=profile, sessions=factory)
        app.state.runtime = runtime
        try:
            if checkpointer is not None:
                checkpointer.start()
            runtime.start_pipeline()
            yield
        finally:
            app.state.event_streams.close()
            runtime.stop_pipeline()  # joins the perception threads before the engine goes
            if checkpointer is not None:
                checkpointer.stop()
            if engine is not None:
                engine.dispose()

    app = FastAPI(
        title="IPP ground station",
        description="Semi-supervised active learning of semantic segmentation for UAV "
        "missions: frames in, sparse labelling tasks out, re-training after each mission. "
        'Every error is `{"error": "<Kind>", "detail": "..."}`.',
        version="0.1.0",
        lifespan=lifespan,
    )
    install_error_handlers(app)
    app.state.event_streams = EventStreams(
        per_token=settings.event_streams_per_token, total=settings.event_streams_max
    )
    from service.api import (
        console,
        environments,
        events,
        jobs,
        me,
        missions,
        models,
        pretraining,
    )

    app.include_router(environments.router)
    app.include_router(events.router)
    app.include_router(missions.router)
    app.include_router(jobs.router)
    app.include_router(pretraining.router)
    app.include_router(models.router)
    app.include_router(console.router)
    app.include_router(me.router)
    for router in plugin_routers():
        app.include_router(router)

    @app.get("/health", tags=["meta"])
    def health() -> dict[str, str]:
        return {"status": "ok"}

    app.add_middleware(UploadLimit, limit=settings.max_upload_bytes)
    app.add_middleware(SecurityHeaders)  # outermost: the upload limit's 413 gets them too
    return app
