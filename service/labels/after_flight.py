"""After a flight: human pixel queries per waypoint frame (Eq. 4) and pseudo labels from the
map for in-between frames (§III-D). The algorithms live in :mod:`service.labels.selection`; this
module reads frames, runs them, and stores tasks and labels."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from sqlalchemy import delete, func, insert, select, update
from sqlalchemy.orm import Session, sessionmaker
from torch import nn

from service.core.db import read_only, unit_of_work
from service.core.errors import Conflict
from service.core.events import record_event
from service.core.images import decode_rgb_png
from service.core.lifecycle import MissionStatus, TaskStatus, move_mission
from service.core.lookup import get_environment, get_mission
from service.core.models import (
    Environment,
    Frame,
    LabelTask,
    MapSnapshot,
    Mission,
    PixelQuery,
    PseudoLabel,
    utcnow,
)
from service.labels.pseudo import (
    FramePseudo,
    pseudo_spec,
    render_pseudo_labels,
    store_pseudo_labels,
)
from service.labels.selection import select_human_pixels
from service.maps.area import FLIGHT_END, MISSION_END, AreaMap, snapshot
from service.perception.mc_dropout import predict_image

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CompletionDeps:
    """What completing a mission needs: sessions, the area's live maps (brought up to date
    with every stored frame), the area's current model, the MC samples of the profile;
    ``hold``, called inside each write transaction, checks that this completion still holds
    the mission (the job attempt is still running: not taken over) and says it is alive, and
    raises otherwise; ``then`` runs in the transaction that opens the tasks (the mission moves
    on to training at once where none is open)."""

    sessions: sessionmaker[Session]
    live_area: Callable[[Environment], AreaMap]
    model: Callable[[Session, Environment], tuple[int | None, nn.Module]]
    mc_samples: int
    hold: Callable[[Session], None]
    then: Callable[[Session, Mission], object]


def human_queries(
    model: nn.Module,
    png: bytes,
    *,
    strategy: str,
    alpha: int,
    beta: float,
    samples: int,
    rng: np.random.Generator,
    void_id: int,
    seed: int,
) -> npt.NDArray[np.int64] | None:
    """The pixels to ask a human about in one waypoint frame; None for a dense task."""
    if strategy == "dense":
        return None
    probs, uncertainty = predict_image(model, decode_rgb_png(png), samples, seed=seed)
    return select_human_pixels(strategy, probs, uncertainty, alpha, beta, rng, void_id=void_id)


# Rows per write transaction while a flight is completed: bounded, so no transaction holds
# SQLite's single write lock for long (about 20-50 ms each) and other writers interleave.
WRITE_CHUNK_ROWS = 20_000
# The completion says it is alive at least this often while its selection runs.
_HOLD_S = 5.0


def complete_mission(*, deps: CompletionDeps, mission_id: int) -> None:
    """Make the labelling tasks of a ``completing`` mission (the ``complete`` job's work): what
    an interrupted attempt stored goes, the selection (MC inference, region impurity,
    pseudo-label rendering) runs outside any transaction, the tasks, queries and pseudo labels
    are inserted in bounded chunks, and one short transaction opens the tasks and moves the
    mission to ``labelling``. A failure removes what this attempt stored and raises (the job
    queue retries it; after its last attempt the mission flies again)."""
    with deps.sessions() as session:
        mission = get_mission(session, mission_id)
        env = get_environment(session, mission.environment_id)
    if mission.status != MissionStatus.COMPLETING:
        raise Conflict(
            f"Mission {mission_id} is {mission.status!r}; only a completing mission gets tasks."
        )
    claim = _Hold(mission_id, deps.hold)
    try:
        _discard_partial(deps, claim)
        queries, pseudo, snap, version = _select(deps, env, mission, claim)
        _insert_tasks(deps, claim, queries, repeat_draws(mission, queries))
        for chunk in pseudo_chunks(pseudo):
            with unit_of_work(deps.sessions) as session:
                claim.renew(session)
                store_pseudo_labels(
                    session,
                    chunk,
                    model_version_id=version,
                    after_mission_id=mission_id,
                    strategy=mission.pseudo_strategy,
                )
    except BaseException:
        _discard_after_failure(deps, claim)
        raise
    with unit_of_work(deps.sessions) as session:
        mission = get_mission(session, mission_id, for_update=True)
        claim.renew(session)
        session.execute(
            update(LabelTask)
            .where(LabelTask.mission_id == mission_id, LabelTask.status == TaskStatus.PENDING)
            .values(status=TaskStatus.OPEN)
        )
        session.add(snap)
        # It holds the maps the flight's snapshot held (and what the job fused after it).
        session.execute(
            delete(MapSnapshot).where(
                MapSnapshot.mission_id == mission_id, MapSnapshot.kind == FLIGHT_END
            )
        )
        move_mission(
            session,
            mission,
            MissionStatus.LABELLING,
            completed_at=utcnow(),
            # The planner's reason where it said done; else the vehicle or an operator did.
            end_reason=mission.end_reason or COMPLETED_EARLY,
        )
        n_tasks, n_queries = session.execute(
            select(
                func.count(LabelTask.id), func.coalesce(func.sum(LabelTask.query_count), 0)
            ).where(LabelTask.mission_id == mission_id)
        ).one()
        record_event(
            session,
            kind="tasks.created",
            environment_id=mission.environment_id,
            mission_id=mission_id,
            tasks=int(n_tasks),
            queries=int(n_queries),
        )
        deps.then(session, mission)  # to training at once where no task is open (all empty)


@dataclass
class _Hold:
    """This attempt's hold on the mission it completes, checked (and told alive) inside each
    write transaction, and at least every ``_HOLD_S`` while the selection runs."""

    mission_id: int
    check: Callable[[Session], None]
    renewed: float = field(default_factory=time.monotonic)

    def renew(self, session: Session) -> None:
        self.check(session)
        self.renewed = time.monotonic()


def _select(
    deps: CompletionDeps, env: Environment, mission: Mission, claim: _Hold
) -> tuple[
    list[tuple[int, npt.NDArray[np.int64] | None]], list[FramePseudo], MapSnapshot, int | None
]:
    """The selection work, outside any write transaction (frames read one at a time)."""
    area = deps.live_area(env)
    with read_only(deps.sessions) as session:
        version, model = deps.model(session, env)
    with read_only(deps.sessions) as session:
        frame_ids = session.scalars(
            select(Frame.id)
            .where(Frame.mission_id == mission.id, Frame.kind == "waypoint")
            .order_by(Frame.seq)
        ).all()
    rng = np.random.default_rng([mission.seed, mission.id])
    queries: list[tuple[int, npt.NDArray[np.int64] | None]] = []
    for frame_id in frame_ids:
        with read_only(deps.sessions) as session:
            png = session.scalar(select(Frame.image_png).where(Frame.id == frame_id))
        assert png is not None
        queries.append(
            (
                frame_id,
                human_queries(
                    model,
                    png,
                    strategy=mission.human_strategy,
                    alpha=mission.human_alpha,
                    beta=mission.human_beta,
                    samples=deps.mc_samples,
                    rng=rng,
                    void_id=env.void_id,
                    seed=frame_id,
                ),
            )
        )
        if time.monotonic() - claim.renewed > _HOLD_S:
            with unit_of_work(deps.sessions) as session:
                claim.renew(session)
    pseudo = render_pseudo_labels(deps.sessions, env, area, pseudo_spec(mission))
    snap = snapshot(area, mission_id=mission.id, kind=MISSION_END)
    return queries, pseudo, snap, version


def repeat_draws(
    mission: Mission, queries: list[tuple[int, npt.NDArray[np.int64] | None]]
) -> list[npt.NDArray[np.bool_] | None]:
    """Per task, which of its queries are asked of two annotators: each with probability
    ``mission.repeat_share``, drawn from the mission's seed (its own stream, so the pixel
    selection draws stay as they were). None where nothing is repeated (share 0, dense)."""
    if mission.repeat_share <= 0:
        return [None] * len(queries)
    rng = np.random.default_rng([mission.seed, mission.id, 0x52455054])  # "REPT"
    return [
        None if pixels is None else rng.random(len(pixels)) < mission.repeat_share
        for _frame_id, pixels in queries
    ]


def _insert_tasks(
    deps: CompletionDeps,
    claim: _Hold,
    queries: list[tuple[int, npt.NDArray[np.int64] | None]],
    repeats: list[npt.NDArray[np.bool_] | None],
) -> None:
    """One ``pending`` task per waypoint frame (not leasable until the mission opens them),
    its queries inserted ``WRITE_CHUNK_ROWS`` at a time, one executemany per chunk; the
    queries ``repeats`` marks take two answers (``votes_needed`` 2)."""
    for (frame_id, pixels), repeat in zip(queries, repeats, strict=True):
        with unit_of_work(deps.sessions) as session:
            claim.renew(session)
            empty = pixels is not None and len(pixels) == 0
            task = LabelTask(
                mission_id=claim.mission_id,
                frame_id=frame_id,
                status=TaskStatus.DONE if empty else TaskStatus.PENDING,
                kind="dense" if pixels is None else "sparse",
                completed_at=utcnow() if empty else None,
                query_count=0 if pixels is None else len(pixels),  # the progress counter
                repeat_count=0 if repeat is None else int(np.count_nonzero(repeat)),
            )
            session.add(task)
            session.flush()
            task_id = task.id
        if pixels is None or empty:
            continue
        for start in range(0, len(pixels), WRITE_CHUNK_ROWS):
            rows = pixels[start : start + WRITE_CHUNK_ROWS]
            values = [
                {"task_id": task_id, "row": int(r), "col": int(c), "answered": False}
                for r, c in rows.tolist()
            ]
            if repeat is not None:
                chunk = repeat[start : start + WRITE_CHUNK_ROWS].tolist()
                for value, repeated in zip(values, chunk, strict=True):
                    value["votes_needed"] = 2 if repeated else 1
            with unit_of_work(deps.sessions) as session:
                claim.renew(session)
                session.execute(insert(PixelQuery), values)


def pseudo_chunks(pseudo: list[FramePseudo]) -> list[list[FramePseudo]]:
    """Consecutive groups of frames' pseudo labels of at most ``WRITE_CHUNK_ROWS`` pixels
    (a frame with more is a group of its own), one write transaction each."""
    chunks: list[list[FramePseudo]] = [[]]
    size = 0
    for label in pseudo:
        if chunks[-1] and size + len(label.pixels) > WRITE_CHUNK_ROWS:
            chunks.append([])
            size = 0
        chunks[-1].append(label)
        size += len(label.pixels)
    return [c for c in chunks if c]


def _discard_partial(deps: CompletionDeps, claim: _Hold) -> None:
    """Remove what an interrupted completion of the mission stored (a completing mission has
    no rows of its own yet): queries in bounded chunks, then tasks and pseudo labels."""
    mission_id = claim.mission_id
    tasks = select(LabelTask.id).where(LabelTask.mission_id == mission_id)
    while True:
        with unit_of_work(deps.sessions) as session:
            claim.renew(session)
            chunk = (
                select(PixelQuery.id)
                .where(PixelQuery.task_id.in_(tasks))
                .limit(WRITE_CHUNK_ROWS)
                .scalar_subquery()
            )
            deleted = session.execute(delete(PixelQuery).where(PixelQuery.id.in_(chunk)))
            if deleted.rowcount == 0:  # type: ignore[attr-defined]
                session.execute(delete(LabelTask).where(LabelTask.mission_id == mission_id))
                session.execute(
                    delete(PseudoLabel).where(PseudoLabel.after_mission_id == mission_id)
                )
                return


def _discard_after_failure(deps: CompletionDeps, claim: _Hold) -> None:
    """A failed attempt: what it stored goes (the next attempt would remove it too)."""
    try:
        _discard_partial(deps, claim)
    except Exception:  # taken over, or the database is gone: the next attempt removes it
        log.exception("mission %s: could not remove a failed completion's rows", claim.mission_id)


COMPLETED_EARLY = "completed on request before the planner was done"
