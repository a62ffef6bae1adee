"""``GET /events``: the event table as server-sent events (or one JSON page).

Rows are the truth, so events recorded by any process (the workers' job processes included)
arrive. A stream first reads what it missed itself (from ``Last-Event-ID`` or ``after``), then
takes new events from the process's one poller (:mod:`service.api.event_hub`), and sends each
as ``id: <id>`` / ``event: <kind>`` / ``data: <json>``, with a ``: keepalive`` comment when
idle: a client resuming from the last id it saw gets exactly what followed.

A stream ends, with a last ``event: token.ended`` (no id, so resuming skips nothing), within
seconds of its caller's token being revoked or expiring, and the reconnection gets 401. A token
may hold a few streams at once and the server a bounded number: past either, 429 with
``Retry-After``. Open streams would hold a server's shutdown forever (uvicorn waits for open
connections before the lifespan ends): they end when :class:`EventStreams` is closed, which
``service.app.Server`` does as its shutdown begins.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from service.api.deps import MAX_ID, AnyRole, RuntimeDep
from service.api.event_hub import (
    POLL_S,
    STREAM_BATCH,
    EventStreams,
    KeepAlive,
    StreamEnd,
    read_page,
)
from service.core import lookup
from service.core.db import read_only
from service.core.errors import ERROR_RESPONSES, TooManyRequests, Unprocessable, error_response

router = APIRouter(tags=["events"], responses=ERROR_RESPONSES)

RETRY_MS = 2000  # the reconnection delay the stream asks EventSource clients to use


def sse_message(event: dict[str, Any]) -> str:
    return f"id: {event['id']}\nevent: {event['kind']}\ndata: {json.dumps(event)}\n\n"


def _check_environment(sessions: sessionmaker[Session], environment_id: int | None) -> None:
    if environment_id is not None:
        with read_only(sessions) as session:
            lookup.get_environment(session, environment_id)


def _resume_from(after: int | None, last_event_id: str | None) -> int:
    if last_event_id is not None and last_event_id.strip():
        value = last_event_id.strip()
        # ASCII digits only (str.isdigit takes '²', which int() refuses), and few of them (a
        # 4301-digit number is past int()'s conversion limit).
        if not (len(value) <= 10 and value.isascii() and value.isdigit()) or int(value) > MAX_ID:
            raise Unprocessable(
                f"Last-Event-ID {last_event_id[:40]!r} is not an event id (an integer 0..{MAX_ID})."
            )
        return int(value)
    return after or 0


async def _stream(
    streams: EventStreams,
    sessions: sessionmaker[Session],
    principal_id: int,
    environment_id: int | None,
    after: int,
    limit: int | None,
) -> AsyncIterator[str]:
    """One stream: subscribed here (so a response that never starts holds no place), its
    backlog from ``after`` up to ``handed_out`` (the poller's position when it subscribed)
    read here, then what the poller hands it."""
    try:
        sub, handed_out = await streams.subscribe(sessions, principal_id, environment_id)
    except TooManyRequests as exc:  # a race past the endpoint's check: end at once
        yield f"retry: {RETRY_MS}\n: {exc.detail}\n\n"
        return
    try:
        yield f"retry: {RETRY_MS}\n: connected after {after}\n\n"
        cursor, sent = after, 0
        while cursor < handed_out:  # the backlog, in pages, up to where the queue starts
            batch = STREAM_BATCH if limit is None else min(STREAM_BATCH, limit - sent)
            page, events = await run_in_threadpool(
                read_page, sessions, cursor, sub.environment_id, batch
            )
            for event in events:
                if event["id"] > handed_out:
                    break  # the queue has it
                yield sse_message(event)
                sent += 1
                if limit is not None and sent >= limit:
                    return
            if page.last_id <= cursor:
                await asyncio.sleep(POLL_S)  # stopped before a gap that may still fill
            cursor = max(cursor, min(page.last_id, handed_out))
        while True:
            item = await sub.queue.get()
            if isinstance(item, KeepAlive):
                yield ": keepalive\n\n"
                continue
            if isinstance(item, StreamEnd):
                if item.reason in ("revoked", "expired"):
                    end = {"reason": item.reason, "detail": item.detail}
                    yield f"event: token.ended\ndata: {json.dumps(end)}\n\n"
                elif item.reason == "lagging":
                    yield f": {item.detail}\n\n"
                return
            if item["id"] <= cursor:
                continue  # already read with the backlog
            cursor = item["id"]
            yield sse_message(item)
            sent += 1
            if limit is not None and sent >= limit:
                return
    finally:
        streams.unsubscribe(sub)


@router.get(
    "/events",
    responses={
        200: {
            "description": "Server-sent events (`text/event-stream`), or with `format=json` "
            '(or `Accept: application/json`) one page: `{"events": [...], "last_id": N}`.',
            "content": {"text/event-stream": {}, "application/json": {}},
        },
        429: error_response(TooManyRequests),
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
            read_page, runtime.sessions, start, environment_id, limit or 100
        )
        return JSONResponse({"events": items, "last_id": page.last_id})
    streams: EventStreams = request.app.state.event_streams
    streams.check_capacity(who.id)  # 429 before the response starts
    return StreamingResponse(
        _stream(streams, runtime.sessions, who.id, environment_id, start, limit),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )
