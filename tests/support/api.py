"""Small builders and checks shared by the API tests: an area and a mission that fit the tiny
profile, a frame's image and metadata, every row of the database (to check a refusal changed
nothing), the documented error shape, and the principal behind a token."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.core.auth import hash_token
from service.core.images import encode_png
from service.core.models import Base, Principal

TINY_ENV = {"name": "field", "width_m": 115.2, "height_m": 115.2, "resolution_m": 0.6}
TINY_MISSION = {"budget_s": 150.0, "altitude_m": 14.4, "camera_px": 48,
                "capture_spacing_m": 12.0, "step_px": 24}


def png(size: int = 48, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    return encode_png(rng.integers(0, 256, (size, size, 3), dtype=np.uint8))


def meta(seq: int, x: float = 14.4, y: float = 14.4, z: float = 14.4,
         kind: str = "waypoint") -> str:
    import json

    return json.dumps({"seq": seq, "kind": kind, "pose": {"x": x, "y": y, "z": z}})


def db_state(session: Session) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table, to check a refused request changed nothing."""
    session.expire_all()
    state = {}
    for table in Base.metadata.sorted_tables:
        rows = session.execute(select(table)).all()
        state[table.name] = sorted((tuple(r) for r in rows), key=repr)
    return state


def error_of(response: Any, status: int | tuple[int, ...]) -> str:
    """The ``detail`` of a refusal, once its status is ``status`` (or one of them) and its
    body has the documented shape, ``{"error", "detail"}``."""
    statuses = (status,) if isinstance(status, int) else status
    assert response.status_code in statuses, response.text
    body = response.json()
    assert set(body) == {"error", "detail"}
    detail: str = body["detail"]
    return detail


def assert_error(response: Any, status: int | tuple[int, ...], *needles: str) -> None:
    """A refusal in the documented shape whose detail names every one of ``needles``."""
    detail = error_of(response, status)
    for needle in needles:
        assert needle in detail, detail


def principal_id(sessions: sessionmaker[Session], headers: dict[str, str]) -> int:
    """The id of the principal whose bearer token is in ``headers``."""
    token = headers["Authorization"].removeprefix("Bearer ")
    with sessions() as session:
        pid = session.scalar(select(Principal.id).where(Principal.token_hash == hash_token(token)))
    assert pid is not None
    return pid
