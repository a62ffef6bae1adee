"""Seeders that write straight into the database, for tests and benchmarks (never shipped).

- :func:`seed_labelled_area`: an area with one mission whose frames are fully answered from
  a synthetic world's ground truth, plus dense test and val images (job and training tests).
- :func:`seed_labelling_mission`: a mission waiting for labels, its frames painted from a
  known class map (:func:`truth_class`) so an oracle can answer any query from (frame seq,
  row, col) alone and a person sees plausible regions (labelling tests, the labelling
  benchmark, trying the annotator page by hand)::

      python -m tests.support.seed --database-url sqlite:///data/ipp.sqlite3 --tasks 3
"""

from __future__ import annotations

import argparse
import hashlib
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import insert, select
from sqlalchemy.orm import Session, sessionmaker

from mission_sim.world import generate_world
from service.core.images import encode_png, sha256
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
# Class regions of a labelling mission's frames are blocks of this many pixels, shifted per frame.
BLOCK_PX = 8


def new_mission(session: Session, env_id: int, **fields: Any) -> Mission:
    """A mission row with plausible defaults; ``fields`` override any column. Flushed."""
    values: dict[str, Any] = dict(
        environment_id=env_id, index=1, status="training", planner="frontier", budget_s=100.0,
        altitude_m=14.4, camera_px=PX, half_fov_deg=45.0, v_max=2.0, a_max=2.0,
        capture_spacing_m=12.0, human_strategy="random", human_alpha=300, human_beta=0.05,
        pseudo_strategy="none", pseudo_alpha=300, pseudo_beta=0.05, start_x=14.4,
        start_y=14.4, pose_x=14.4, pose_y=14.4, waypoints=[],
    )
    values.update(fields)
    mission = Mission(**values)
    session.add(mission)
    session.flush()
    return mission


@dataclass(frozen=True)
class Seeded:
    env_id: int
    mission_id: int


def seed_labelled_area(session: Session, *, frames: int = 4, queries: int = 300,
                       status: str = "training", name: str = "seeded") -> Seeded:
    """An area with one mission whose waypoint frames are fully answered from ground truth,
    plus dense test and val images; the mission is left in ``status``. ``name``: the area's
    (another name seeds a second area in the same database)."""
    world = generate_world(size=192, seed=3, style="target", resolution_m=RES)
    env = Environment(name=name, width_m=192 * RES, height_m=192 * RES, resolution_m=RES,
                      classes=POTSDAM_CLASSES, void_id=0)
    default = name == "seeded"
    annotator = Principal(name="oracle" if default else f"oracle of {name}", role="annotator",
                          token_hash="x" * 64 if default
                          else hashlib.sha256(name.encode()).hexdigest())
    session.add_all([env, annotator])
    session.flush()
    mission = new_mission(session, env.id, status=status, human_alpha=queries,
                          pseudo_alpha=queries)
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


@dataclass(frozen=True)
class SeededMission:
    environment_id: int
    mission_id: int
    task_ids: list[int]
    frame_ids: list[int]
    void_id: int


def truth_map(seq: int, size: int) -> npt.NDArray[np.uint8]:
    """The class id (1..6, never void) of every pixel of frame ``seq``."""
    rows, cols = np.mgrid[0:size, 0:size]
    classes: npt.NDArray[np.uint8] = (1 + (rows // BLOCK_PX + cols // BLOCK_PX + seq) % 6).astype(
        np.uint8
    )
    return classes


def truth_class(seq: int, row: int, col: int) -> int:
    return 1 + (row // BLOCK_PX + col // BLOCK_PX + seq) % 6


def _frame_png(seq: int, size: int, rng: np.random.Generator) -> bytes:
    palette = np.array([c["color"] for c in POTSDAM_CLASSES], dtype=np.int16)
    image = palette[truth_map(seq, size)] + rng.integers(-30, 31, (size, size, 3))
    return encode_png(np.clip(image, 0, 255).astype(np.uint8))


def seed_labelling_mission(
    session: Session,
    *,
    tasks: int = 1,
    queries_per_task: int = 10,
    size: int = 64,
    kind: str = "sparse",
    rng_seed: int = 0,
    repeated: int = 0,
) -> SeededMission:
    """A new environment with one mission in 'labelling' and ``tasks`` open tasks, each on
    its own ``size``² waypoint frame with ``queries_per_task`` distinct pixel queries
    (none for dense tasks), the first ``repeated`` of each asked of two annotators.
    Flushed, not committed."""
    if kind not in ("sparse", "dense"):
        raise ValueError(f"kind must be 'sparse' or 'dense', got {kind!r}")
    if queries_per_task > size * size:
        raise ValueError(f"{queries_per_task} queries do not fit a {size}x{size} frame")
    rng = np.random.default_rng(rng_seed)
    env = Environment(
        name=f"labelling-{uuid.uuid4().hex[:10]}",
        width_m=100.0,
        height_m=100.0,
        resolution_m=0.5,
        classes=POTSDAM_CLASSES,
        void_id=0,
    )
    session.add(env)
    session.flush()
    mission = new_mission(
        session, env.id, index=0, status="labelling", planner="lawnmower", budget_s=600.0,
        altitude_m=30.0, camera_px=size, half_fov_deg=30.0, v_max=5.0, capture_spacing_m=10.0,
        human_strategy="impurity_random", human_alpha=queries_per_task, human_beta=0.5,
        pseudo_alpha=0, pseudo_beta=0.0, start_x=50.0, start_y=50.0, pose_x=50.0, pose_y=50.0,
    )
    frame_ids, task_ids = [], []
    for seq in range(tasks):
        png = _frame_png(seq, size, rng)
        frame = Frame(
            mission_id=mission.id,
            seq=seq,
            kind="waypoint",
            x=50.0,
            y=50.0,
            z=30.0,
            width_px=size,
            height_px=size,
            image_png=png,
            sha256=sha256(png),
        )
        session.add(frame)
        session.flush()
        task = LabelTask(
            mission_id=mission.id,
            frame_id=frame.id,
            kind=kind,
            status="open",
            query_count=queries_per_task if kind == "sparse" else 0,
            repeat_count=min(repeated, queries_per_task) if kind == "sparse" else 0,
        )
        session.add(task)
        session.flush()
        frame_ids.append(frame.id)
        task_ids.append(task.id)
        if kind == "sparse" and queries_per_task:
            cells = rng.choice(size * size, queries_per_task, replace=False)
            session.execute(
                insert(PixelQuery),
                [{"task_id": task.id, "row": int(c) // size, "col": int(c) % size,
                  "votes_needed": 2 if i < repeated else 1} for i, c in enumerate(cells)],
            )
    session.flush()
    return SeededMission(
        environment_id=env.id,
        mission_id=mission.id,
        task_ids=task_ids,
        frame_ids=frame_ids,
        void_id=env.void_id,
    )


def oracle_answers(session: Session, task_id: int) -> dict[int, int]:
    """The true class of every query of a seeded task (query id -> class id)."""
    rows = session.execute(
        select(PixelQuery.id, PixelQuery.row, PixelQuery.col, Frame.seq)
        .join(LabelTask, LabelTask.id == PixelQuery.task_id)
        .join(Frame, Frame.id == LabelTask.frame_id)
        .where(PixelQuery.task_id == task_id)
    )
    return {qid: truth_class(seq, row, col) for qid, row, col, seq in rows}


def true_answers(task: dict[str, Any], seqs: dict[int, int]) -> list[dict[str, int]]:
    """The oracle's answer to every query of a leased task (its JSON), as the answers POST
    takes them; ``seqs`` maps each seeded frame's id to its seq."""
    seq = seqs[task["frame_id"]]
    return [
        {"query_id": q["id"], "class_id": truth_class(seq, q["row"], q["col"])}
        for q in task["queries"]
    ]


def truth(sessions: sessionmaker[Session], task_id: int) -> dict[int, int]:
    """:func:`oracle_answers` in a session of its own."""
    with sessions() as session:
        return oracle_answers(session, task_id)


def main(argv: list[str] | None = None) -> None:
    from service.core.auth import Role, create_token
    from service.core.db import make_engine, make_sessionmaker, unit_of_work
    from service.core.migrate import upgrade

    parser = argparse.ArgumentParser(description="Seed a mission waiting for labels.")
    parser.add_argument("--database-url", required=True)
    parser.add_argument("--tasks", type=int, default=3)
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--size", type=int, default=128)
    args = parser.parse_args(argv)
    upgrade(args.database_url)
    engine = make_engine(args.database_url)
    with unit_of_work(make_sessionmaker(engine)) as session:
        seeded = seed_labelling_mission(
            session, tasks=args.tasks, queries_per_task=args.queries, size=args.size
        )
        _principal, token = create_token(
            session=session, role=Role.annotator, name=f"demo-annotator-{seeded.mission_id}"
        )
    engine.dispose()
    print(f"mission {seeded.mission_id}: tasks {seeded.task_ids}")
    print(f"annotator token: {token}")


if __name__ == "__main__":
    main()
