"""`/labeling/progress` at millions of pixel queries: the counters against the full scan.

Seeds ``--queries`` pixel queries (default 5 M) in ``--tasks`` tasks of 8 missions, half of
them answered by 16 annotators (one history row each, some unsure), at the revision before
the counters; then migrates to head (which backfills the counters, timed) and times the
progress aggregation (median of ``--repeats``) beside the old scan over every query, in the
same run. Target: progress under 50 ms at 5 M queries.

    PYTHONPATH=. .venv/bin/python -m benchmarks.progress [--queries 5000000] [--tasks 5000]
        [--database-url postgresql+psycopg://...]   (default: a fresh SQLite file)
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from sqlalchemy import Engine, func, insert, select, text
from sqlalchemy.orm import Session

from labeling_api.progress import progress
from service.core.db import make_engine
from service.core.migrate import upgrade
from service.core.models import Base, LabelTask, PixelAnswer, PixelQuery
from service.perception.mc_dropout import bf16_supported

TARGET_S = 0.050
T0 = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
_CHUNK = 100_000


def machine() -> str:
    a = np.random.default_rng(0).standard_normal((1024, 1024), dtype=np.float32)
    start = time.perf_counter()
    for _ in range(10):
        a @ a
    gflops = 10 * 2 * 1024**3 / (time.perf_counter() - start) / 1e9
    return f"numpy fp32 matmul {gflops:.0f} GFLOP/s; torch {torch.__version__}; bf16 {bf16_supported('cpu')}"


def seed(engine: Engine, n_queries: int, n_tasks: int) -> None:
    per_task = n_queries // n_tasks
    rng = np.random.default_rng(0)
    t = Base.metadata.tables
    with engine.begin() as conn:
        conn.execute(insert(t["principal"]), [
            {"id": i, "name": f"a{i}", "role": "annotator", "token_hash": f"{i:064d}",
             "created_at": T0} for i in range(1, 17)
        ])
        conn.execute(text(
            "INSERT INTO environment (id, name, width_m, height_m, resolution_m, classes, "
            "void_id, created_at) VALUES (1, 'e', 10, 10, 1, '[]', 0, :t)"), {"t": T0})
        for m in range(1, 9):
            conn.execute(text(
                "INSERT INTO mission (id, environment_id, \"index\", status, planner, budget_s, "
                "budget_used_s, altitude_m, camera_px, half_fov_deg, v_max, a_max, "
                "capture_spacing_m, step_px, c_u, human_strategy, human_alpha, human_beta, "
                "pseudo_strategy, pseudo_alpha, pseudo_beta, seed, start_x, start_y, pose_x, "
                "pose_y, waypoints, created_at) VALUES (:m, 1, :m, 'labelling', 'frontier', 1, "
                "0, 1, 400, 45, 1, 1, 1, 1, 0.2, 'random', 1, 0.1, 'none', 1, 0.1, 0, 0, 0, 0, "
                "0, '[]', :t)"), {"m": m, "t": T0})
        conn.execute(insert(t["frame"]), [
            {"id": k, "mission_id": 1 + k % 8, "seq": k, "kind": "waypoint", "x": 0.0,
             "y": 0.0, "z": 1.0, "width_px": 400, "height_px": 400, "image_png": b"",
             "sha256": "s", "captured_at": T0} for k in range(1, n_tasks + 1)
        ])
        conn.execute(  # the table as it was before the counters
            text("INSERT INTO label_task (id, mission_id, frame_id, kind, status, created_at) "
                 "VALUES (:id, :mission_id, :frame_id, 'sparse', 'open', :t)"),
            [{"id": k, "mission_id": 1 + k % 8, "frame_id": k, "t": T0}
             for k in range(1, n_tasks + 1)],
        )
    query_id = 0
    for first in range(1, n_tasks + 1, max(1, _CHUNK // per_task)):
        tasks = range(first, min(n_tasks + 1, first + max(1, _CHUNK // per_task)))
        rows, answers = [], []
        for task in tasks:
            answered = rng.random(per_task) < 0.5
            who = rng.integers(1, 17, per_task)
            unsure = rng.random(per_task) < 0.05
            for i in range(per_task):
                query_id += 1
                done = bool(answered[i])
                cls = None if not done or unsure[i] else 1 + i % 6
                rows.append({"id": query_id, "task_id": task, "row": i // 400, "col": i % 400,
                             "answered": done, "class_id": cls,
                             "answered_by_id": int(who[i]) if done else None,
                             "answered_at": T0 if done else None})
                if done:
                    answers.append({"query_id": query_id, "class_id": cls,
                                    "principal_id": int(who[i]), "answered_at": T0})
        with engine.begin() as conn:
            conn.execute(insert(t["pixel_query"]), rows)
            if answers:
                conn.execute(insert(t["pixel_answer"]), answers)


def old_scan(session: Session) -> object:
    """The aggregation progress used to run: every query and every answer, per request."""
    per_mission = session.execute(
        select(LabelTask.mission_id, func.count(PixelQuery.id),
               func.count(PixelQuery.id).filter(PixelQuery.answered),
               func.count(PixelQuery.id).filter(PixelQuery.answered, PixelQuery.class_id.is_(None)))
        .join(LabelTask, LabelTask.id == PixelQuery.task_id).group_by(LabelTask.mission_id)
    ).all()
    per_annotator = session.execute(
        select(PixelQuery.answered_by_id, func.count(PixelQuery.id))
        .where(PixelQuery.answered).group_by(PixelQuery.answered_by_id)
    ).all()
    given = session.execute(
        select(PixelAnswer.principal_id, func.count(PixelAnswer.id))
        .group_by(PixelAnswer.principal_id)
    ).all()
    return per_mission, per_annotator, given


def median_s(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=5_000_000)
    parser.add_argument("--tasks", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--database-url", default=None)
    parser.add_argument("--keep", type=Path, default=None,
                        help="seed this SQLite file once and time it again on later runs")
    args = parser.parse_args()
    print(machine())
    with tempfile.TemporaryDirectory() as tmp:
        url = args.database_url or f"sqlite:///{args.keep or Path(tmp) / 'progress.sqlite3'}"
        if args.keep is not None and args.keep.exists():
            print(f"timing the queries seeded in {args.keep} before")
        elif args.database_url:
            with make_engine(url).begin() as conn:
                conn.execute(text("DROP SCHEMA public CASCADE"))
                conn.execute(text("CREATE SCHEMA public"))
        if args.keep is None or not args.keep.exists():
            upgrade(url, "h11_mission_vehicle")  # the revision before the counters
            engine = make_engine(url)
            start = time.perf_counter()
            seed(engine, args.queries, args.tasks)
            print(f"seeded {args.queries} queries in {args.tasks} tasks in "
                  f"{time.perf_counter() - start:.1f} s")
            engine.dispose()
            start = time.perf_counter()
            upgrade(url)  # backfills the counters
            print(f"migration with backfill: {time.perf_counter() - start:.1f} s")
        engine = make_engine(url)
        with Session(engine) as session:
            session.execute(text("SELECT 1"))
            new = median_s(lambda: progress(session=session), args.repeats)
            one = median_s(lambda: progress(session=session, mission_id=3), args.repeats)
            old = median_s(lambda: old_scan(session), max(3, args.repeats // 5))
        engine.dispose()
    verdict = "met" if new <= TARGET_S else "MISSED"
    print(f"progress (counters): {new * 1000:.1f} ms median; one mission {one * 1000:.1f} ms")
    print(f"old full scan:       {old * 1000:.1f} ms median ({old / new:.0f}x the counters)")
    print(f"target <= {TARGET_S * 1000:.0f} ms: {verdict}")


if __name__ == "__main__":
    main()
