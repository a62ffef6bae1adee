"""One reader of the event table per process, fanning each new event out to the open streams.

A stream used to poll the table itself every 0.25 s, so idle streams alone could take a core
(200 of them: 87 %). Now :class:`EventStreams` runs one poller while any stream is open: it
reads the new rows once, hands each to the streams whose filter it passes (an asyncio queue
each), and checks the streams' tokens in one query every ``TOKEN_CHECK_S``; an idle stream
only waits on its queue. It also caps the open streams, per token and in all, and ends them
all when the server stops (``close`` may be called from any thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from service.core.auth import token_state
from service.core.db import read_only
from service.core.errors import TooManyRequests
from service.core.events import EventPage, event_json, events_after
from service.core.models import Event, Principal, utcnow

log = logging.getLogger(__name__)

POLL_S = 0.25  # how often the poller looks for new rows while a stream is open
STREAM_BATCH = 200  # events read per poll
TOKEN_CHECK_S = 2.0  # how often the open streams' tokens are checked
MAX_BACKLOG = 2000  # events waiting for one stream before it is ended (it resumes by id)
RETRY_AFTER_S = 5  # what a refused stream is told to wait
KEEPALIVE_S = 15.0  # a keepalive to every stream this often (proxies drop silent connections)


@dataclass(frozen=True)
class StreamEnd:
    """The last item of a stream's queue: why it ends (``revoked``, ``expired``, ``lagging``,
    ``shutdown``) and a sentence for the client."""

    reason: str
    detail: str


@dataclass(frozen=True)
class KeepAlive:
    """Nothing happened for a while: the stream sends a comment line."""


KEEPALIVE = KeepAlive()
Item = dict[str, Any] | StreamEnd | KeepAlive


@dataclass(eq=False)
class Subscription:
    principal_id: int
    environment_id: int | None
    queue: asyncio.Queue[Item] = field(default_factory=asyncio.Queue)
    ended: bool = False


def read_page(
    sessions: sessionmaker[Session], after: int, environment_id: int | None, limit: int
) -> tuple[EventPage, list[dict[str, Any]]]:
    with read_only(sessions) as session:
        page = events_after(session, after, environment_id, limit)
        return page, [event_json(e) for e in page.events]


def ended_tokens(sessions: sessionmaker[Session], principal_ids: set[int]) -> dict[int, StreamEnd]:
    """The principals among ``principal_ids`` whose token no longer holds, and why."""
    with read_only(sessions) as session:
        rows = {
            p.id: p
            for p in session.scalars(select(Principal).where(Principal.id.in_(principal_ids)))
        }
    now, out = utcnow(), {}
    for pid in principal_ids:
        principal = rows.get(pid)
        state = token_state(principal, now) if principal is not None else "revoked"
        if state != "active":
            name = principal.name if principal is not None else f"principal {pid}"
            out[pid] = StreamEnd(state, f"The bearer token of {name!r} was {state}.")
    return out


class EventStreams:
    """The process's open event streams and the one poller that feeds them."""

    def __init__(self, *, per_token: int, total: int) -> None:
        self.per_token, self.total = per_token, total
        self._closing = threading.Event()
        self._subs: set[Subscription] = set()
        self._cursor = 0  # the last event id handed out
        self._task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sessions: sessionmaker[Session] | None = None
        self._wake: asyncio.Event | None = None
        self._ready: asyncio.Event | None = None

    @property
    def closing(self) -> bool:
        return self._closing.is_set()

    @property
    def open_streams(self) -> int:
        return len(self._subs)

    def close(self) -> None:
        """End every stream (from any thread) and refuse new ones."""
        self._closing.set()
        if self._loop is not None and not self._loop.is_closed():
            # RuntimeError: the loop stopped meanwhile, and nothing waits on it any more
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._end_all)

    def _end_all(self) -> None:
        for sub in list(self._subs):
            self._end(sub, StreamEnd("shutdown", "The server is stopping."))

    def _end(self, sub: Subscription, end: StreamEnd) -> None:
        if not sub.ended:
            sub.ended = True
            sub.queue.put_nowait(end)
        self._subs.discard(sub)

    def check_capacity(self, principal_id: int) -> None:
        """429 when the server stops, or when another stream of this token (or at all) would
        be past its cap."""
        if self.closing:
            raise TooManyRequests("The server is stopping.", retry_after_s=RETRY_AFTER_S)
        mine = sum(1 for s in self._subs if s.principal_id == principal_id)
        if mine >= self.per_token:
            raise TooManyRequests(
                f"This token has {mine} event streams open, the most one token may open "
                f"(IPP_EVENT_STREAMS_PER_TOKEN={self.per_token}); close one first.",
                retry_after_s=RETRY_AFTER_S,
            )
        if len(self._subs) >= self.total:
            raise TooManyRequests(
                f"The server has {len(self._subs)} event streams open, its limit "
                f"(IPP_EVENT_STREAMS_MAX={self.total}).",
                retry_after_s=RETRY_AFTER_S,
            )

    async def subscribe(
        self, sessions: sessionmaker[Session], principal_id: int, environment_id: int | None
    ) -> tuple[Subscription, int]:
        """A new stream's subscription and the id up to which the poller has handed events
        out: the stream reads what lies between its own start and that id itself, everything
        after it arrives in its queue. 429 past a cap. Call it from the stream's own
        generator, which unsubscribes when it ends: a response that never starts (its client
        gone first) then holds no place."""
        self.check_capacity(principal_id)
        loop = asyncio.get_running_loop()
        if self._task is None or self._task.done():  # no await before the task exists: one
            self._loop, self._sessions = loop, sessions
            self._wake, self._ready = asyncio.Event(), asyncio.Event()
            self._task = loop.create_task(self._run(), name="event-streams")
        assert self._wake is not None and self._ready is not None
        await self._ready.wait()  # the poller knows where it starts
        if self.closing:
            raise TooManyRequests("The server is stopping.", retry_after_s=RETRY_AFTER_S)
        sub = Subscription(principal_id, environment_id)
        self._subs.add(sub)
        self._wake.set()
        return sub, self._cursor

    def unsubscribe(self, sub: Subscription) -> None:
        sub.ended = True
        self._subs.discard(sub)

    async def _run(self) -> None:
        assert self._sessions is not None and self._wake is not None and self._ready is not None
        sessions = self._sessions
        while not self.closing:  # where to start: the last id a reader may pass now
            try:
                self._cursor = await run_in_threadpool(_newest_settled, sessions)
                break
            except Exception:  # a database hiccup must not strand the streams waiting here
                log.exception("finding the newest event failed; trying again")
                await asyncio.sleep(4 * POLL_S)
        self._ready.set()
        checked = kept = time.monotonic()
        while not self.closing:
            if not self._subs:
                self._wake.clear()
                await self._wake.wait()  # nobody listens: read nothing
                continue
            try:
                checked, kept = await self._poll(sessions, checked, kept)
            except Exception:  # nor may it end the open streams' only reader
                log.exception("reading new events failed; trying again")
                await asyncio.sleep(4 * POLL_S)

    async def _poll(
        self, sessions: sessionmaker[Session], checked: float, kept: float
    ) -> tuple[float, float]:
        """One round: hand out the new events, check the tokens and send the keepalives when
        due; returns when the tokens were last checked and the keepalives last sent."""
        page, events = await run_in_threadpool(
            read_page, sessions, self._cursor, None, STREAM_BATCH
        )
        self._cursor = page.last_id
        for event in events:
            for sub in list(self._subs):
                if sub.environment_id in (None, event["environment_id"]):
                    if sub.queue.qsize() >= MAX_BACKLOG:
                        self._end(sub, StreamEnd("lagging", "Reconnect with Last-Event-ID."))
                    else:
                        sub.queue.put_nowait(event)
        if time.monotonic() - checked >= TOKEN_CHECK_S and self._subs:
            checked = time.monotonic()
            ended = await run_in_threadpool(
                ended_tokens, sessions, {s.principal_id for s in self._subs}
            )
            for sub in list(self._subs):
                if sub.principal_id in ended:
                    self._end(sub, ended[sub.principal_id])
        if time.monotonic() - kept >= KEEPALIVE_S:  # one timer for every stream
            kept = time.monotonic()
            for sub in self._subs:
                sub.queue.put_nowait(KEEPALIVE)
        if len(events) < STREAM_BATCH:
            await asyncio.sleep(POLL_S)
        return checked, kept


def _newest_settled(sessions: sessionmaker[Session]) -> int:
    """Where the poller starts: the last id a reader may pass now (never beyond a gap that
    may still fill), found by reading forward from the newest ids."""
    with read_only(sessions) as session:
        newest = int(session.scalar(select(func.max(Event.id))) or 0)
        start = max(0, newest - STREAM_BATCH)
        while True:
            page = events_after(session, start, None, STREAM_BATCH)
            if page.last_id == start:
                return start
            start = page.last_id
