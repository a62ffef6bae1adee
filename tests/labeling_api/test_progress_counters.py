"""Progress reads counters kept with the answers (issue 11, item 6): after any sequence of
answers, changes, unsure answers and masks by several annotators, the counters equal a
recount of the queries and the answer history; and the migration backfills them."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import func, insert, select, text
from sqlalchemy.orm import Session, sessionmaker

from labeling_api.progress import progress
from service.core.db import make_engine
from service.core.images import encode_png
from service.core.migrate import upgrade
from service.core.models import LabelTask, PixelAnswer, PixelQuery, Principal
from tests.support.seed import seed_labelling_mission

Headers = dict[str, str]
T0 = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)


def recount(session: Session) -> dict[str, Any]:
    """What progress says, counted from the rows themselves (the old full scan)."""
    missions: dict[int, tuple[int, int, int]] = {}
    for mid, n, answered, unsure in session.execute(
        select(
            LabelTask.mission_id,
            func.count(PixelQuery.id),
            func.count(PixelQuery.id).filter(PixelQuery.answered),
            func.count(PixelQuery.id).filter(PixelQuery.answered, PixelQuery.class_id.is_(None)),
        )
        .join(LabelTask, LabelTask.id == PixelQuery.task_id)
        .group_by(LabelTask.mission_id)
    ):
        missions[mid] = (n, answered, unsure)
    current: dict[int, tuple[int, int, int, int]] = {}
    for who, n, unsure, tasks, done in session.execute(
        select(
            PixelQuery.answered_by_id,
            func.count(PixelQuery.id),
            func.count(PixelQuery.id).filter(PixelQuery.class_id.is_(None)),
            func.count(PixelQuery.task_id.distinct()),
            func.count(PixelQuery.task_id.distinct()).filter(LabelTask.status == "done"),
        )
        .join(LabelTask, LabelTask.id == PixelQuery.task_id)
        .where(PixelQuery.answered)
        .group_by(PixelQuery.answered_by_id)
    ):
        current[who] = (n, unsure, tasks, done)
    given = dict(
        session.execute(
            select(PixelAnswer.principal_id, func.count(PixelAnswer.id)).group_by(
                PixelAnswer.principal_id
            )
        ).all()
    )
    masks = dict(
        session.execute(
            select(LabelTask.mask_by_id, func.count(LabelTask.id))
            .where(LabelTask.mask_by_id.is_not(None))
            .group_by(LabelTask.mask_by_id)
        ).all()
    )
    annotators = {}
    for who in set(current) | set(given) | set(masks):
        n, unsure, tasks, done = current.get(who, (0, 0, 0, 0))
        annotators[who] = (n, unsure, given.get(who, 0), tasks + masks.get(who, 0),
                           done + masks.get(who, 0), masks.get(who, 0))
    return {"missions": missions, "annotators": annotators}


def from_progress(session: Session) -> dict[str, Any]:
    p = progress(session=session)
    return {
        "missions": {m.mission_id: (m.queries, m.answered, m.unsure) for m in p.missions
                     if m.queries},
        "annotators": {a.principal_id: (a.answered, a.unsure, a.answers_given, a.tasks,
                                        a.tasks_done, a.masks) for a in p.annotators},
    }


# Each step: (annotator 0..2, how many of the task's queries, class or None for unsure).
steps = st.lists(
    st.tuples(st.integers(0, 2), st.integers(1, 6), st.one_of(st.none(), st.integers(1, 3))),
    min_size=1,
    max_size=12,
)


@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(plan=steps, seed=st.integers(0, 1000))
def test_counters_equal_a_recount(
    client: TestClient, make_token: Callable[[str], str], db_sessions: sessionmaker[Session],
    plan: list[tuple[int, int, int | None]], seed: int,
) -> None:
    with db_sessions() as session:
        seeded = seed_labelling_mission(session, tasks=2, queries_per_task=6, size=16,
                                        rng_seed=seed)
        seed_labelling_mission(session, tasks=1, size=16, kind="dense", rng_seed=seed + 1)
        session.commit()
    people = [{"Authorization": f"Bearer {make_token('annotator')}"} for _ in range(3)]
    rng = np.random.default_rng(seed)
    for who, n, class_id in plan:
        task = client.post("/labeling/tasks/lease", headers=people[who])
        if task.status_code == 204:
            break
        body = task.json()
        if body["kind"] == "dense":
            mask = encode_png(np.ones((body["height_px"], body["width_px"]), np.uint8), rgb=False)
            r = client.put(f"/labeling/tasks/{body['id']}/mask", content=mask,
                           headers={**people[who], "Content-Type": "image/png"})
            assert r.status_code == 200, r.text
            continue
        with db_sessions() as session:  # any queries of the task, answered or not
            ids = session.scalars(select(PixelQuery.id).where(PixelQuery.task_id == body["id"])
                                  ).all()
        chosen = rng.choice(ids, min(n, len(ids)), replace=False)
        r = client.post(f"/labeling/tasks/{body['id']}/answers", headers=people[who],
                        json=[{"query_id": int(q), "class_id": class_id} for q in chosen])
        assert r.status_code == 200, r.text
        if not r.json()["done"]:
            client.post(f"/labeling/tasks/{body['id']}/release", headers=people[who])
    with db_sessions() as session:
        assert from_progress(session) == recount(session)
        mine = [m for m in progress(session=session, mission_id=seeded.mission_id).missions]
        assert [m.mission_id for m in mine] == [seeded.mission_id]
    with db_sessions() as session:  # the next example's annotators lease only its tasks
        someone = session.scalar(select(func.min(Principal.id)))
        session.execute(LabelTask.__table__.update().where(LabelTask.status == "open").values(
            lease_holder_id=someone, lease_expires_at=T0.replace(year=2100)))
        session.commit()


def test_the_migration_backfills_the_counters(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'old.sqlite3'}"
    upgrade(url, "h11_mission_vehicle")
    engine = make_engine(url)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO principal (id, name, role, token_hash, created_at) VALUES "
                          "(1, 'a', 'annotator', 'x', '2026-01-01'), "
                          "(2, 'b', 'annotator', 'y', '2026-01-01')"))
        conn.execute(text(
            "INSERT INTO environment (id, name, width_m, height_m, resolution_m, classes, "
            "void_id, created_at) VALUES (1, 'e', 10, 10, 1, '[]', 0, '2026-01-01')"))
        conn.execute(text(
            "INSERT INTO mission (id, environment_id, \"index\", status, planner, budget_s, "
            "budget_used_s, altitude_m, camera_px, half_fov_deg, v_max, a_max, "
            "capture_spacing_m, step_px, c_u, human_strategy, human_alpha, human_beta, "
            "pseudo_strategy, pseudo_alpha, pseudo_beta, seed, start_x, start_y, pose_x, "
            "pose_y, waypoints, created_at) VALUES (1, 1, 1, 'labelling', 'frontier', 1, 0, 1, "
            "4, 45, 1, 1, 1, 1, 0.2, 'random', 1, 0.1, 'none', 1, 0.1, 0, 0, 0, 0, 0, '[]', "
            "'2026-01-01')"))
        conn.execute(text(
            "INSERT INTO frame (id, mission_id, seq, kind, x, y, z, width_px, height_px, "
            "image_png, sha256, captured_at) VALUES (1, 1, 0, 'waypoint', 0, 0, 1, 4, 4, x'00', "
            "'s', '2026-01-01')"))
        conn.execute(text("INSERT INTO label_task (id, mission_id, frame_id, kind, status, "
                          "created_at) VALUES (1, 1, 1, 'sparse', 'open', '2026-01-01')"))
        conn.execute(insert(PixelQuery.__table__), [
            {"id": 1, "task_id": 1, "row": 0, "col": 0, "answered": True, "class_id": 1,
             "answered_by_id": 1},
            {"id": 2, "task_id": 1, "row": 0, "col": 1, "answered": True, "class_id": None,
             "answered_by_id": 2},
            {"id": 3, "task_id": 1, "row": 0, "col": 2, "answered": False, "class_id": None,
             "answered_by_id": None},
        ])
        conn.execute(insert(PixelAnswer.__table__), [
            {"query_id": 1, "class_id": 2, "principal_id": 2, "answered_at": T0},
            {"query_id": 1, "class_id": 1, "principal_id": 1, "answered_at": T0},
            {"query_id": 2, "class_id": None, "principal_id": 2, "answered_at": T0},
        ])
    engine.dispose()
    upgrade(url)
    engine = make_engine(url)
    with Session(engine) as session:
        task = session.get(LabelTask, 1)
        assert task is not None
        assert (task.query_count, task.answered_count, task.unsure_count) == (3, 2, 1)
        assert from_progress(session) == recount(session)
        assert recount(session)["annotators"][2] == (1, 1, 2, 1, 0, 0)
    engine.dispose()
