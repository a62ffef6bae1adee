"""Who a token belongs to: ``GET /me`` (any role), so that a page can refuse a token of the
wrong role at sign-in and say which role it needs."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter
from pydantic import BaseModel

from service.api.deps import AnyRole
from service.core.errors import ERROR_RESPONSES

router = APIRouter(tags=["meta"], responses=ERROR_RESPONSES)


class Me(BaseModel):
    id: int
    name: str
    role: Literal["operator", "vehicle", "annotator"]


@router.get("/me")
def me(who: AnyRole) -> Me:
    """The token's principal: its id, name and role (never the token)."""
    return Me(id=who.id, name=who.name, role=who.role)
