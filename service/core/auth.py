"""Bearer tokens: a random secret shown once, only its SHA-256 stored (the token itself
has 256 bits of entropy, so a fast hash is enough; no password stretching needed).

A token may expire (``expires_at``) and may be revoked (``revoked_at``). Neither deletes
the principal: its answers, masks and leases keep their author. No message ever repeats
what the caller sent in the ``Authorization`` header.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import re
import secrets
from enum import StrEnum

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core.errors import NotFound, Unauthorized
from service.core.models import Principal, utcnow


class Role(StrEnum):
    operator = "operator"
    vehicle = "vehicle"
    annotator = "annotator"


TOKEN_PREFIX = "ipp_"
_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhdw])\s*$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86_400, "w": 604_800}


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def parse_expiry(value: str, *, now: dt.datetime | None = None) -> dt.datetime:
    """``7d`` / ``12h`` / ``30m`` / ``90s`` / ``2w`` from now, or an ISO date or datetime
    (a date means its midnight UTC; a naive datetime is UTC). Must lie in the future."""
    now = now or utcnow()
    match = _DURATION.match(value)
    if match:
        when = now + dt.timedelta(seconds=float(match[1]) * _UNIT_S[match[2]])
    else:
        try:
            when = dt.datetime.fromisoformat(value.strip())
        except ValueError:
            raise ValueError(
                f"expiry {value!r} is neither a duration like '7d', '12h', '30m' "
                "nor an ISO date such as '2027-01-31' or '2027-01-31T12:00:00+00:00'"
            ) from None
        when = when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when.astimezone(dt.UTC)
    if when <= now:
        raise ValueError(f"expiry {value!r} ({when.isoformat()}) is not in the future")
    return when


def create_token(
    *, session: Session, role: Role, name: str, expires_at: dt.datetime | None = None
) -> tuple[Principal, str]:
    """Store a new principal and return it with its token (which is never stored)."""
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    principal = Principal(
        name=name, role=role.value, token_hash=hash_token(token), expires_at=expires_at
    )
    session.add(principal)
    session.flush()
    return principal, token


def list_tokens(*, session: Session, include_inactive: bool = False) -> list[Principal]:
    """Every principal (oldest first); without ``include_inactive`` only usable ones."""
    principals = session.scalars(select(Principal).order_by(Principal.id)).all()
    now = utcnow()
    return [p for p in principals if include_inactive or token_state(p, now) == "active"]


def token_state(principal: Principal, now: dt.datetime | None = None) -> str:
    """``active``, ``expired`` or ``revoked``."""
    if principal.revoked_at is not None:
        return "revoked"
    if principal.expires_at is not None and principal.expires_at <= (now or utcnow()):
        return "expired"
    return "active"


def revoke_token(*, session: Session, who: str) -> list[Principal]:
    """Revoke by id (digits) or by name (every unrevoked token of that name). The rows
    stay, so everything they did keeps its author; revoked tokens are refused at once."""
    query = select(Principal).where(Principal.revoked_at.is_(None))
    if who.isdigit():
        query = query.where(Principal.id == int(who))
    else:
        query = query.where(Principal.name == who)
    principals = list(session.scalars(query.order_by(Principal.id).with_for_update()).all())
    if not principals:
        raise NotFound(f"No unrevoked token has the id or name {who!r}.")
    now = utcnow()
    for principal in principals:
        principal.revoked_at = now
    session.flush()
    return principals


def authenticate(*, session: Session, authorization: str | None) -> Principal:
    if not authorization:
        raise Unauthorized("Missing 'Authorization: Bearer <token>' header.")
    scheme, _, token = authorization.strip().partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        # Never repeat the header: a bare token would be echoed back (and logged).
        raise Unauthorized("The Authorization header is not of the form 'Bearer <token>'.")
    principal = session.scalar(
        select(Principal).where(Principal.token_hash == hash_token(token.strip()))
    )
    if principal is None:
        raise Unauthorized("The bearer token is not known.")
    state = token_state(principal)
    if state == "revoked":
        raise Unauthorized(f"The bearer token of {principal.name!r} was revoked.")
    if state == "expired":
        assert principal.expires_at is not None
        raise Unauthorized(
            f"The bearer token of {principal.name!r} expired at {principal.expires_at.isoformat()}."
        )
    return principal
