"""Bearer tokens: a random secret shown once, only its SHA-256 stored (the token itself
has 256 bits of entropy, so a fast hash is enough; no password stretching needed)."""

from __future__ import annotations

import hashlib
import secrets
from enum import StrEnum

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core.errors import Unauthorized
from service.core.models import Principal


class Role(StrEnum):
    operator = "operator"
    vehicle = "vehicle"
    annotator = "annotator"


TOKEN_PREFIX = "ipp_"


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def create_token(*, session: Session, role: Role, name: str) -> tuple[Principal, str]:
    """Store a new principal and return it with its token (which is never stored)."""
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    principal = Principal(name=name, role=role.value, token_hash=hash_token(token))
    session.add(principal)
    session.flush()
    return principal, token


def authenticate(*, session: Session, authorization: str | None) -> Principal:
    if not authorization:
        raise Unauthorized("Missing 'Authorization: Bearer <token>' header.")
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise Unauthorized(f"Authorization scheme {scheme!r} is not 'Bearer <token>'.")
    principal = session.scalar(
        select(Principal).where(Principal.token_hash == hash_token(token.strip()))
    )
    if principal is None:
        raise Unauthorized("The bearer token is not known.")
    return principal
