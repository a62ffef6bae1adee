"""Seed a small labelled area straight into the database (for job and training tests)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import insert
from sqlalchemy.orm import Session

from mission_sim.world import generate_world
from service.core.images import encode_png
from service.core.models import (
    Environment,
    EvaluationImage,
    Frame,
    LabelTask,
    Mission,
    PixelQuery,
    Principal,
)
from service.core.schemas import POTSDAM_CLASSES

PX = 48
RES = 0.6


@dataclass(frozen=True)
class Seeded:
    env_id: int
    mission_id: int


def seed_labelled_area(session: Session, *, frames: int = 4, queries: int = 300,
                       status: str = "training") -> Seeded:
    """An area with one mission whose waypoint frames are fully answered from ground truth,
    plus dense test and val images; the mission is left in ``status``."""
    world = generate_world(size=192, seed=3, style="target", resolution_m=RES)
    env = Environment(name="seeded", width_m=192 * RES, height_m=192 * RES, resolution_m=RES,
                      classes=POTSDAM_CLASSES, void_id=0)
    annotator = Principal(name="oracle", role="annotator", token_hash="x" * 64)
    session.add_all([env, annotator])
    session.flush()
    mission = Mission(
        environment_id=env.id, index=1, status=status, planner="frontier", budget_s=100,
        altitude_m=14.4, camera_px=PX, half_fov_deg=45, v_max=2, a_max=2,
        capture_spacing_m=12, human_strategy="random", human_alpha=queries, human_beta=0.05,
        pseudo_strategy="none", pseudo_alpha=queries, pseudo_beta=0.05, start_x=14.4,
        start_y=14.4, pose_x=14.4, pose_y=14.4, waypoints=[],
    )
    session.add(mission)
    session.flush()
    rng = np.random.default_rng(0)
    for seq in range(frames):
        r, c = (int(v) for v in rng.integers(0, 192 - PX, 2))
        rgb, labels = world.rgb[r:r + PX, c:c + PX], world.labels[r:r + PX, c:c + PX]
        data = encode_png(np.ascontiguousarray(rgb))
        frame = Frame(mission_id=mission.id, seq=seq, kind="waypoint", x=(c + PX / 2) * RES,
                      y=(r + PX / 2) * RES, z=14.4, width_px=PX, height_px=PX, image_png=data,
                      sha256=f"{seq:064d}")
        session.add(frame)
        session.flush()
        task = LabelTask(mission_id=mission.id, frame_id=frame.id, kind="sparse", status="done")
        session.add(task)
        session.flush()
        flat = rng.choice(PX * PX, queries, replace=False)
        rows, cols = flat // PX, flat % PX
        if not queries:
            continue
        session.execute(insert(PixelQuery), [
            {"task_id": task.id, "row": int(a), "col": int(b), "answered": True,
             "class_id": int(labels[a, b]) or None, "answered_by_id": annotator.id}
            for a, b in zip(rows, cols, strict=True)
        ])
    for split, count in (("test", 2), ("val", 1)):
        for _ in range(count):
            r, c = (int(v) for v in rng.integers(0, 192 - PX, 2))
            session.add(EvaluationImage(
                environment_id=env.id, split=split, width_px=PX, height_px=PX,
                image_png=encode_png(np.ascontiguousarray(world.rgb[r:r + PX, c:c + PX])),
                labels_png=encode_png(np.ascontiguousarray(world.labels[r:r + PX, c:c + PX]),
                                      rgb=False),
                sha256="e" * 64,
            ))
    session.flush()
    return Seeded(env.id, mission.id)
