"""``GET /events``: the event table as server-sent events (or one JSON page).

A stream polls the table in short read-only transactions (rows are the truth, so events
recorded by any process, the workers' job processes included, arrive), sends each event as
``id: <id>`` / ``event: <kind>`` / ``data: <json>``, and a ``: keepalive`` comment when idle.
A client resumes with ``Last-Event-ID`` (or ``after``) and gets exactly what followed.
The caller's token is checked again every :data:`TOKEN_CHECK_S` while the stream is open: once
it is revoked or expired the stream sends ``event: token.ended`` (no id, so resuming skips
nothing) and ends, and the client's reconnection gets 401.

Open streams would hold a server's shutdown forever (uvicorn waits for open connections
before the lifespan ends): they end when :class:`EventStreams` is closed, which
``service.app.Server`` does as its shutdown begins.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from service.api.deps import MAX_ID, AnyRole, RuntimeDep
from service.core import lookup
from service.core.auth import token_state
from service.core.db import read_only
from service.core.errors import ERROR_RESPONSES, Unprocessable
from service.core.events import EventPage, event_json, events_after
from service.core.models import Principal, utcnow

router = APIRouter(tags=["events"], responses=ERROR_RESPONSES)

POLL_S = 0.25  # how often an open stream looks for new rows
KEEPALIVE_S = 15.0  # a comment line this often when nothing happens
STREAM_BATCH = 200  # events read per poll of a stream
RETRY_MS = 2000  # the reconnection delay the stream asks EventSource clients to use
TOKEN_CHECK_S = 2.0  # how often an open stream checks that its caller's token still holds


class EventStreams:
    """The open streams' shared stop flag (set from any thread)."""

    def __init__(self) -> None:
        self._closing = threading.Event()

    def close(self) -> None:
        self._closing.set()

    @property
    def closing(self) -> bool:
        return self._closing.is_set()


def sse_message(event: dict[str, Any]) -> str:
    return f"id: {event['id']}\nevent: {event['kind']}\ndata: {json.dumps(event)}\n\n"


def _page(
    sessions: sessionmaker[Session], after: int, environment_id: int | None, limit: int
) -> tuple[EventPage, list[dict[str, Any]]]:
    with read_only(sessions) as session:
        page = events_after(session, after, environment_id, limit)
        return page, [event_json(e) for e in page.events]


def _token_ended(sessions: sessionmaker[Session], principal_id: int) -> dict[str, str] | None:
    """None while the caller's token holds; else why it ended (``revoked`` or ``expired``)."""
    with read_only(sessions) as session:
        principal = session.get(Principal, principal_id)
        state = token_state(principal, utcnow()) if principal is not None else "revoked"
        name = principal.name if principal is not None else f"principal {principal_id}"
    if state == "active":
        return None
    return {"reason": state, "detail": f"The bearer token of {name!r} was {state}."}


def _check_environment(sessions: sessionmaker[Session], environment_id: int | None) -> None:
    if environment_id is not None:
        with read_only(sessions) as session:
            lookup.get_environment(session, environment_id)


def _resume_from(after: int | None, last_event_id: str | None) -> int:
    if last_event_id is not None and last_event_id.strip():
        value = last_event_id.strip()
        if not value.isdigit() or int(value) > MAX_ID:
            raise Unprocessable(
                f"Last-Event-ID {last_event_id[:40]!r} is not an event id (an integer 0..{MAX_ID})."
            )
        return int(value)
    return after or 0


async def _stream(
    request: Request,
    streams: EventStreams,
    sessions: sessionmaker[Session],
    after: int,
    environment_id: int | None,
    limit: int | None,
    principal_id: int,
) -> AsyncIterator[str]:
    yield f"retry: {RETRY_MS}\n: connected after {after}\n\n"
    cursor, sent, quiet_since = after, 0, time.monotonic()
    checked = time.monotonic()
    while not streams.closing:
        if time.monotonic() - checked >= TOKEN_CHECK_S:
            ended = await run_in_threadpool(_token_ended, sessions, principal_id)
            if ended is not None:
                yield f"event: token.ended\ndata: {json.dumps(ended)}\n\n"
                return
            checked = time.monotonic()
        batch = STREAM_BATCH if limit is None else min(STREAM_BATCH, limit - sent)
        page, events = await run_in_threadpool(_page, sessions, cursor, environment_id, batch)
        cursor = page.last_id
        for event in events:
            yield sse_message(event)
        sent += len(events)
        if limit is not None and sent >= limit:
            return
        if events:
            quiet_since = time.monotonic()
            if len(events) == batch:
                continue  # more may be waiting
        elif time.monotonic() - quiet_since >= KEEPALIVE_S:
            yield ": keepalive\n\n"
            quiet_since = time.monotonic()
        if await request.is_disconnected():
            return
        await asyncio.sleep(POLL_S)


@router.get(
    "/events",
    responses={
        200: {
            "description": "Server-sent events (`text/event-stream`), or with `format=json` "
            '(or `Accept: application/json`) one page: `{"events": [...], "last_id": N}`.',
            "content": {"text/event-stream": {}, "application/json": {}},
        }
    },
)
async def events(
    request: Request,
    runtime: RuntimeDep,
    who: AnyRole,
    environment_id: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="only this area's events")
    ] = None,
    after: Annotated[
        int | None,
        Query(ge=0, le=MAX_ID, description="events with a larger id (Last-Event-ID wins)"),
    ] = None,
    limit: Annotated[
        int | None,
        Query(
            ge=1,
            le=1000,
            description="JSON: page size (default 100); stream: end after this many events",
        ),
    ] = None,
    format: Annotated[Literal["sse", "json"] | None, Query()] = None,
    last_event_id: Annotated[
        str | None, Header(alias="Last-Event-ID", include_in_schema=False)
    ] = None,
    accept: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> Response:
    """What changed: frames stored and fused, waypoints, mission status, labelling tasks and
    progress, jobs (queued, started, each epoch with its val mIoU, finished, failed,
    cancelled), model promotions and map rebuilds, as server-sent events in id order.
    Resume with `Last-Event-ID` (or `after`): nothing is lost or repeated. Any role."""
    start = _resume_from(after, last_event_id)
    await run_in_threadpool(_check_environment, runtime.sessions, environment_id)
    wants_json = format == "json" or (
        format is None
        and accept is not None
        and "application/json" in accept
        and "text/event-stream" not in accept
    )
    if wants_json:
        page, items = await run_in_threadpool(
            _page, runtime.sessions, start, environment_id, limit or 100
        )
        return JSONResponse({"events": items, "last_id": page.last_id})
    streams: EventStreams = request.app.state.event_streams
    return StreamingResponse(
        _stream(request, streams, runtime.sessions, start, environment_id, limit, who.id),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )
