"""Pseudo labels from the map for in-between frames (§III-D): render the map over each
frame's footprint, pick α pixels by the strategy (the β lowest uncertainty, random, or every
pixel under Dist-Align's global per-class thresholds, set over the waypoint frames), store
them. The picking itself lives in :mod:`service.labels.selection`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import insert, select
from sqlalchemy.orm import Session, sessionmaker

from service.core.db import read_only
from service.core.images import decode_label_png
from service.core.models import Environment, EvaluationImage, Frame, Mission, PseudoLabel, utcnow
from service.labels.selection import class_frequencies, dist_align_thresholds, select_pseudo_pixels
from service.maps.area import AreaMap
from service.maps.semantic_map import footprint_window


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


def _render(
    env: Environment, area: AreaMap, frame: Any
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
    """The map's argmax and uncertainty over an in-between frame's footprint, at image size
    (``frame``: a row of id, x, y, z, width_px, half_fov_deg)."""
    window = footprint_window(frame.x, frame.y, frame.z, frame.half_fov_deg, env.resolution_m)
    with area.lock:
        labels, uncertainty, _observed = area.map.render(
            window, frame.width_px, real_classes_only=True
        )
    return labels, uncertainty


def _dist_align_thresholds(
    env: Environment, area: AreaMap, frames: Sequence[Any], alpha: int, freq: npt.NDArray[Any]
) -> npt.NDArray[np.float64]:
    """Global per-class thresholds over ``frames``, the area's human-labelled waypoint frames
    (the reference's ``all_train_poses``): the map rendered over each footprint."""
    rendered = (_render(env, area, frame) for frame in frames)
    return dist_align_thresholds(rendered, freq, alpha=alpha, void_id=env.void_id)


def _frames(session: Session, env: Environment, kind: str) -> Sequence[Any]:
    """The area's frames of one kind, oldest first: id, pose, width_px and half FoV."""
    return session.execute(
        select(Frame.id, Frame.x, Frame.y, Frame.z, Frame.width_px, Mission.half_fov_deg)
        .join(Mission, Frame.mission_id == Mission.id)
        .where(Mission.environment_id == env.id, Frame.kind == kind)
        .order_by(Frame.id)
    ).all()


def render_pseudo_labels(
    sessions: sessionmaker[Session], env: Environment, area: AreaMap, spec: PseudoSpec
) -> list[FramePseudo]:
    """For every in-between frame of the area: render the map's argmax and uncertainty over
    its footprint at image resolution, then pick α pixels from the β lowest uncertainty (or,
    for Dist-Align, every pixel below global per-class thresholds set over the waypoint frames;
    without validation labels it falls back to the β lowest uncertainty)."""
    if spec.strategy == "none":
        return []
    with read_only(sessions) as session:
        frames = _frames(session, env, "in_between")
        waypoints = _frames(session, env, "waypoint") if spec.strategy == "dist_align" else []
        freq = validation_class_frequencies(session, env) if spec.strategy == "dist_align" else None
    strategy, thresholds = spec.strategy, None
    if freq is not None:
        if freq.any():
            thresholds = _dist_align_thresholds(env, area, waypoints, spec.alpha, freq)
        else:
            strategy = "uncertainty_random"
    rng = np.random.default_rng(spec.seed)
    out = []
    for frame in frames:
        labels, uncertainty = _render(env, area, frame)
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
        out.append(FramePseudo(frame.id, np.column_stack([pixels, classes])))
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
