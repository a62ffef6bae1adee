"""Small builders shared by the API tests: an area and a mission that fit the tiny profile,
a frame's image and metadata, and every row of the database (to check a refusal changed
nothing)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core.images import encode_png
from service.core.models import Base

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
