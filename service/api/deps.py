"""FastAPI dependency aliases: the session (one unit of work per request) and the caller."""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Iterator
from typing import Annotated

from fastapi import Depends, Header, Path, Request
from sqlalchemy.orm import Session

from service.core.auth import Role, authenticate
from service.core.db import unit_of_work
from service.core.errors import Forbidden
from service.core.models import Principal
from service.runtime import Runtime


def _runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


async def get_runtime(request: Request) -> Runtime:
    # async (it does no I/O): FastAPI runs a plain def dependency on a worker thread, a
    # thread hop per request for an attribute read.
    return _runtime(request)


def get_session(request: Request) -> Iterator[Session]:
    # Commits when the endpoint returns and before the response is sent (scope="function"),
    # so a client never sees a 2xx for something that was not stored.
    with unit_of_work(_runtime(request).sessions) as session:
        yield session


def get_read_session(request: Request) -> Iterator[Session]:
    # For the GET endpoints, which only read: on SQLite a snapshot that takes neither the
    # process's writer queue nor the write lock, so reads never wait for the uploads and
    # answers being written (rolled back at the end; a write in it is a bug).
    with _runtime(request).readers() as session:
        yield session


# Every id in a path or query is checked here, at the edge: the id columns are 32-bit
# integers on PostgreSQL, and SQLite can't bind an integer of 2^63 or more (a 500 before).
MAX_ID = 2**31 - 1
IdPath = Annotated[int, Path(ge=1, le=MAX_ID, description=f"an id, 1..{MAX_ID}")]

RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
ReadSessionDep = Annotated[Session, Depends(get_read_session, scope="function")]


def current_principal(
    runtime: RuntimeDep,
    authorization: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> Principal:
    # A session of its own that only reads, closed at once: on SQLite it takes no write lock,
    # so checking the caller never queues behind (or holds up) another request's writes.
    with runtime.readers() as session:
        return authenticate(session=session, authorization=authorization)


def require(*roles: Role) -> Callable[[Principal], Awaitable[Principal]]:
    allowed = {r.value for r in roles}

    async def check(principal: Annotated[Principal, Depends(current_principal)]) -> Principal:
        # async: no I/O here (current_principal read the token on a worker thread).
        if principal.role not in allowed:
            raise Forbidden(
                f"Role {principal.role!r} may not do this; needs one of {sorted(allowed)}."
            )
        return principal

    return check


Operator = Annotated[Principal, Depends(require(Role.operator))]
OperatorOrVehicle = Annotated[Principal, Depends(require(Role.operator, Role.vehicle))]
Annotator = Annotated[Principal, Depends(require(Role.annotator))]
AnyRole = Annotated[Principal, Depends(current_principal)]
