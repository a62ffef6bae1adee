"""After a flight: human pixel queries per waypoint frame (Eq. 4) and pseudo labels from the
map for in-between frames (§III-D). The algorithms live in :mod:`service.labels.selection`; this
module reads frames, runs them, and stores tasks and labels."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import insert, select
from sqlalchemy.orm import Session, sessionmaker
from torch import nn

from service.core.errors import Conflict
from service.core.images import decode_label_png, decode_rgb_png
from service.core.models import (
    Environment,
    EvaluationImage,
    Frame,
    LabelTask,
    Mission,
    PixelQuery,
    PseudoLabel,
    utcnow,
)
from service.jobs.queue import mission_labels_done
from service.labels.selection import (
    DIST_ALIGN_BINS,
    class_frequencies,
    dist_align_thresholds,
    select_human_pixels,
    select_pseudo_pixels,
    uncertainty_histograms,
)
from service.maps.area import AreaMap, snapshot
from service.maps.semantic_map import footprint_window
from service.missions.flights import get_environment, get_mission
from service.perception.mc_dropout import predict_image
from service.runtime import Runtime


@dataclass(frozen=True)
class PseudoSpec:
    strategy: str
    alpha: int
    beta: float
    seed: int


@dataclass(frozen=True)
class FramePseudo:
    frame_id: int
    pixels: npt.NDArray[np.int64]  # (n, 3): row, col, class id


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


def validation_class_frequencies(session: Session, env: Environment) -> npt.NDArray[np.float64]:
    """Class frequencies of the area's dense validation labels (Dist-Align's target), void 0."""
    masks = session.scalars(
        select(EvaluationImage.labels_png).where(
            EvaluationImage.environment_id == env.id, EvaluationImage.split == "val"
        )
    ).all()
    return class_frequencies(
        [decode_label_png(m) for m in masks], len(env.classes), void_id=env.void_id
    )


def _dist_align_thresholds(
    env: Environment, area: AreaMap, frames: Sequence[Any], alpha: int, freq: npt.NDArray[Any]
) -> npt.NDArray[np.float64]:
    """Global per-class thresholds over every pseudo-label image (a first rendering pass)."""
    k = len(env.classes)
    u_max = math.log(k)  # mutual information in nats is at most log K
    hist = np.zeros((k, DIST_ALIGN_BINS), np.int64)
    for _frame_id, x, y, z, width_px, half_fov in frames:
        window = footprint_window(x, y, z, half_fov, env.resolution_m)
        with area.lock:
            labels, uncertainty, _observed = area.map.render(
                window, width_px, real_classes_only=True
            )
        hist += uncertainty_histograms(labels, uncertainty, k, u_max, void_id=env.void_id)
    return dist_align_thresholds(hist, u_max, freq, n_images=len(frames), alpha=alpha)


def render_pseudo_labels(
    sessions: sessionmaker[Session], env: Environment, area: AreaMap, spec: PseudoSpec
) -> list[FramePseudo]:
    """For every in-between frame of the area: render the map's argmax and uncertainty over
    its footprint at image resolution, then pick α pixels from the β lowest uncertainty (or,
    for Dist-Align, those below global per-class thresholds; without validation labels it
    falls back to the β lowest uncertainty)."""
    if spec.strategy == "none":
        return []
    with sessions() as session:
        frames = session.execute(
            select(Frame.id, Frame.x, Frame.y, Frame.z, Frame.width_px, Mission.half_fov_deg)
            .join(Mission, Frame.mission_id == Mission.id)
            .where(Mission.environment_id == env.id, Frame.kind == "in_between")
            .order_by(Frame.id)
        ).all()
        freq = validation_class_frequencies(session, env) if spec.strategy == "dist_align" else None
    strategy, thresholds = spec.strategy, None
    if freq is not None:
        if freq.any():
            thresholds = _dist_align_thresholds(env, area, frames, spec.alpha, freq)
        else:
            strategy = "uncertainty_random"
    rng = np.random.default_rng(spec.seed)
    out = []
    for frame_id, x, y, z, width_px, half_fov in frames:
        window = footprint_window(x, y, z, half_fov, env.resolution_m)
        with area.lock:
            labels, uncertainty, _observed = area.map.render(
                window, width_px, real_classes_only=True
            )
        pixels = select_pseudo_pixels(
            strategy,
            labels,
            uncertainty,
            spec.alpha,
            spec.beta,
            rng,
            thresholds,
            void_id=env.void_id,
        )
        classes = labels[pixels[:, 0], pixels[:, 1]].astype(np.int64)
        out.append(FramePseudo(frame_id, np.column_stack([pixels, classes])))
    return out


def store_pseudo_labels(
    session: Session,
    labels: list[FramePseudo],
    *,
    model_version_id: int | None,
    after_mission_id: int,
    strategy: str,
) -> int:
    if not labels:
        return 0
    session.execute(
        insert(PseudoLabel),
        [
            {
                "frame_id": p.frame_id,
                "model_version_id": model_version_id,
                "after_mission_id": after_mission_id,
                "strategy": strategy,
                "pixels": p.pixels.tolist(),
                "count": len(p.pixels),
                "created_at": utcnow(),
            }
            for p in labels
        ],
    )
    return sum(len(p.pixels) for p in labels)


def pseudo_spec(mission: Mission) -> PseudoSpec:
    return PseudoSpec(
        mission.pseudo_strategy,
        mission.pseudo_alpha,
        mission.pseudo_beta,
        seed=mission.seed * 7919 + mission.id,
    )


def complete_mission(*, runtime: Runtime, mission_id: int) -> None:
    """End a flight. Heavy work (inference, rendering) runs before the one write transaction,
    which re-checks the mission is still flying, so a refused or failed call stores nothing."""
    with runtime.sessions() as session:
        mission = get_mission(session, mission_id)
        env = get_environment(session, mission.environment_id)
        _check_flying(mission)
    area = runtime.refresh_area(env)
    with runtime.sessions() as session:
        version, model = runtime.model(session, env)
        waypoint_frames = session.execute(
            select(Frame.id, Frame.image_png)
            .where(Frame.mission_id == mission.id, Frame.kind == "waypoint")
            .order_by(Frame.seq)
        ).all()
    rng = np.random.default_rng([mission.seed, mission.id])
    queries = [
        (
            frame_id,
            human_queries(
                model,
                png,
                strategy=mission.human_strategy,
                alpha=mission.human_alpha,
                beta=mission.human_beta,
                samples=runtime.profile.mc_samples,
                rng=rng,
                void_id=env.void_id,
                seed=frame_id,
            ),
        )
        for frame_id, png in waypoint_frames
    ]
    pseudo = render_pseudo_labels(runtime.sessions, env, area, pseudo_spec(mission))
    snap = snapshot(area, mission_id=mission.id, kind="mission_end")
    with runtime.unit_of_work() as session:
        mission = get_mission(session, mission_id, for_update=True)
        _check_flying(mission)
        for frame_id, pixels in queries:
            task = LabelTask(
                mission_id=mission.id,
                frame_id=frame_id,
                status="open",
                kind="dense" if pixels is None else "sparse",
                query_count=0 if pixels is None else len(pixels),  # progress counter (h11)
            )
            session.add(task)
            session.flush()
            if pixels is not None and len(pixels):
                session.execute(
                    insert(PixelQuery),
                    [
                        {"task_id": task.id, "row": int(r), "col": int(c), "answered": False}
                        for r, c in pixels
                    ],
                )
            elif pixels is not None:
                task.status, task.completed_at = "done", utcnow()
        store_pseudo_labels(
            session,
            pseudo,
            model_version_id=version,
            after_mission_id=mission.id,
            strategy=mission.pseudo_strategy,
        )
        session.add(snap)
        mission.status, mission.completed_at = "labelling", utcnow()
        session.flush()
        mission_labels_done(session, mission, max_attempts=runtime.settings.job_max_attempts)


def _check_flying(mission: Mission) -> None:
    if mission.status != "flying":
        raise Conflict(
            f"Mission {mission.id} is {mission.status!r}; only a flying mission can be completed."
        )
