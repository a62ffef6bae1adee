"""The ``complete`` job: make a flown mission's labelling tasks (Eq. 4 per waypoint frame) and
pseudo labels, in the worker's job process, heart-beaten and retried like any job."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.core import queue
from service.core.db import read_only, read_sessions
from service.core.lookup import get_environment, get_mission
from service.core.models import LabelTask
from service.jobs.versions import JobCancelled, JobRun
from service.labels.after_flight import CompletionDeps, complete_mission
from service.maps.area import load_area_model, up_to_date_area
from service.missions.lifecycle import labels_done


def run_complete(run: JobRun) -> dict[str, Any]:
    """Bring the area's maps up to date in this process (the service's live maps are its
    own; it stored them as the flight ended, so this fuses only what they lacked), then
    select, store and open the mission's tasks; the mission moves to labelling (or straight on
    to training where no query was asked)."""
    job, profile = run.job, run.profile
    assert job.mission_id is not None and job.worker is not None
    worker = job.worker

    def hold(session: Session) -> None:
        """Still this attempt's job (not cancelled, not taken over): say so, in ``session``."""
        if not queue.heartbeat(session, job.id, worker):
            raise JobCancelled(f"job {job.id} is no longer this attempt's")

    # Reads (the checkpoint, the snapshot, every frame) never hold SQLite's write lock.
    with read_only(run.sessions) as session:
        env = get_environment(session, job.environment_id)
        model = load_area_model(session, env, profile.model_width, profile.dropout_p)
    fused = [0]  # frames this job ran MC inference on to catch up (none after a flight map)

    def progress(n: int) -> None:
        fused[0] = n
        run.progress({"frames_fused": n})

    deps = CompletionDeps(
        sessions=run.sessions,
        live_area=lambda env: up_to_date_area(
            read_sessions(run.sessions), env, model, profile.mc_samples, progress=progress
        ),
        model=lambda _session, _env: model,
        mc_samples=profile.mc_samples,
        hold=hold,
        then=labels_done,
    )
    complete_mission(deps=deps, mission_id=job.mission_id)
    with read_only(run.sessions) as session:
        mission = get_mission(session, job.mission_id)
        tasks, queries = session.execute(
            select(
                func.count(LabelTask.id), func.coalesce(func.sum(LabelTask.query_count), 0)
            ).where(LabelTask.mission_id == mission.id)
        ).one()
        return {
            "mission_status": mission.status,
            "tasks": int(tasks),
            "queries": int(queries),
            "frames_fused": fused[0],
        }
