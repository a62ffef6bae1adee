"""The per-area maps as the service holds them: built from stored frames with one model.

Maps are derived state (docs/design.md §2): they can always be rebuilt from the frames and a
model version. The web server keeps one live :class:`AreaMap` per area and fuses frames
as they arrive; the worker rebuilds maps after a re-training and stores a snapshot that
the server adopts, so the server never has to run inference over every frame itself.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from sqlalchemy import ColumnElement, and_, func, select
from sqlalchemy.orm import Session, sessionmaker
from torch import nn

from service.core.images import decode_rgb_png
from service.core.models import Environment, Frame, MapSnapshot, Mission, ModelVersion
from service.maps.score_tables import ScoreTables
from service.maps.semantic_map import SemanticMap, Window, footprint_window
from service.perception.erfnet import Width
from service.perception.mc_dropout import predict_images
from service.perception.registry import initial_model, load_checkpoint


def area_shape(env: Environment) -> tuple[int, int]:
    """Map size in cells (rows, cols)."""
    return round(env.height_m / env.resolution_m), round(env.width_m / env.resolution_m)


@dataclass
class AreaMap:
    """One area's live maps, the model version they were made with, and what they hold."""

    env_id: int
    model_id: int | None
    map: SemanticMap
    last_frame_id: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    # Held while frames are fetched and fused, so concurrent uploads fuse in id order and
    # none is skipped (a later frame fused first would move last_frame_id past an earlier one).
    ingest: threading.Lock = field(default_factory=threading.Lock)
    # The planner's Eq. 2 tables per c_u, and the tile rows each one has yet to catch up on;
    # the observed mask (map.observed) kept in step with fusion instead of recomputed per step.
    _tables: dict[float, tuple[ScoreTables, set[int]]] = field(default_factory=dict)
    _known: npt.NDArray[np.bool_] | None = None

    def fuse(
        self,
        window: Window,
        probs: npt.NDArray[np.float32],
        uncertainty: npt.NDArray[np.float32],
        *,
        training: bool,
        frame_id: int,
    ) -> bool:
        """Fuse one frame's prediction; False when the frame was in already."""
        with self.lock:
            if frame_id <= self.last_frame_id:
                return False  # already in (a retried upload, or a rebuild that got there first)
            self.map.fuse(window, probs, uncertainty, training=training)
            self.last_frame_id = frame_id
            if self._known is not None:
                r0, c0 = max(window.row0, 0), max(window.col0, 0)
                r1, c1 = window.row0 + window.rows, window.col0 + window.cols
                self._known[r0:r1, c0:c1] = self.map.hits[r0:r1, c0:c1] > 0
            for tables, dirty in self._tables.values():
                dirty.update(tables.tile_rows(window.row0, window.row0 + window.rows))
            return True

    def observed(self) -> npt.NDArray[np.bool_]:
        """``map.observed``, kept up to date as frames are fused (call with ``lock`` held; the
        caller must not write to it)."""
        if self._known is None:
            self._known = self.map.observed
        return self._known

    def refresh_tables(self) -> None:
        """Bring every kept Eq. 2 table up to date (the pipeline calls this after a batch, so
        the planner finds them ready). Call with ``lock`` held."""
        for c_u in list(self._tables):
            self.score_tables(c_u, self.observed())

    def score_tables(self, c_u: float, known: npt.NDArray[np.bool_]) -> ScoreTables:
        """The planner's Eq. 2 tables of this map for ``c_u``, brought up to date with the
        frames fused since they were last asked for (only the tile rows those touched are
        rebuilt). ``known`` is :meth:`observed`; call with ``lock`` held."""
        held = self._tables.get(c_u)
        m = self.map
        if held is None:
            tables = ScoreTables(known, m.uncertainty, m.train_hits, c_u)
            self._tables[c_u] = (tables, set())
            return tables
        tables, dirty = held
        tables.update(known, m.uncertainty, m.train_hits, dirty)
        dirty.clear()
        return tables


# Told (mission id, frame id) of the frames one batch fused into an area's map.
FusedFrames = Callable[["AreaMap", list[tuple[int, int]]], None]


# A fresh model from a fixed seed stands in until an area has a model version.
INITIAL_MODEL_SEED = 0


def load_area_model(
    session: Session, env: Environment, width: Width, dropout_p: float
) -> tuple[int | None, nn.Module]:
    """The model the area's live maps are made with: its current version, or the fixed-seed
    initial model of ``width`` when it has none."""
    if env.current_model_id is not None:
        version = session.get(ModelVersion, env.current_model_id)
        assert version is not None
        return version.id, load_checkpoint(version.checkpoint_path)
    return None, initial_model(width, len(env.classes), dropout_p, seed=INITIAL_MODEL_SEED)


def up_to_date_area(
    sessions: sessionmaker[Session],
    env: Environment,
    model: tuple[int | None, nn.Module],
    samples: int,
    progress: Callable[[int], None] | None = None,
) -> AreaMap:
    """The live maps of ``env`` made afresh in a process that holds none (a job's): the newest
    snapshot of its model (or empty maps) with every stored frame after it fused (``progress``
    is told how many so far, batch by batch)."""
    version, net = model
    with sessions() as session:
        snap = latest_snapshot(session, env.id, version)
        area = area_from_snapshot(env, snap) if snap is not None else new_area_map(env, version)
    fuse_stored_frames(sessions, env, area, net, samples, progress=progress)
    return area


def new_area_map(env: Environment, model_id: int | None) -> AreaMap:
    rows, cols = area_shape(env)
    return AreaMap(env.id, model_id, SemanticMap(rows, cols, len(env.classes)))


# Frames are read in batches in short transactions, so inference never holds a database lock;
# a batch is also one MC-dropout call (frames that arrived together share the forward passes).
BATCH = 4


def fuse_stored_frames(
    sessions: sessionmaker[Session],
    env: Environment,
    area: AreaMap,
    model: nn.Module,
    samples: int,
    *,
    progress: Callable[[int], None] | None = None,
    batch: int = BATCH,
    fused_frames: FusedFrames | None = None,
) -> int:
    """Fuse every stored frame of the area newer than ``area.last_frame_id``, in arrival
    order (the paper's informed prior after re-training). Returns how many were fused."""
    fused = 0
    while True:
        n = fuse_next_batch(
            sessions, env, area, model, samples, batch=batch, fused_frames=fused_frames
        )
        if n == 0:
            return fused
        fused += n
        if progress is not None:
            progress(fused)


def fuse_next_batch(
    sessions: sessionmaker[Session],
    env: Environment,
    area: AreaMap,
    model: nn.Module,
    samples: int,
    *,
    batch: int = BATCH,
    fused_frames: FusedFrames | None = None,
) -> int:
    """Fuse the next (up to) ``batch`` stored frames after ``area.last_frame_id`` with one
    MC-dropout call, in frame id order; returns how many (0: the area is up to date).
    ``fused_frames`` is told (mission id, frame id) of the frames this call fused, after
    ``area.ingest`` is released (the live service records ``frame.fused`` events with it).

    Holds ``area.ingest`` throughout, so concurrent fusers (the perception pipeline, a request
    that fuses what is left itself) take turns and none skips a frame."""
    fused: list[tuple[int, int]] = []
    n = _fuse_next_batch(sessions, env, area, model, samples, batch, fused)
    if fused and fused_frames is not None:
        fused_frames(area, fused)
    return n


def _fuse_next_batch(
    sessions: sessionmaker[Session],
    env: Environment,
    area: AreaMap,
    model: nn.Module,
    samples: int,
    batch: int,
    fused: list[tuple[int, int]],
) -> int:
    with area.ingest:
        with sessions() as session:
            rows = session.execute(
                select(
                    Frame.id,
                    Frame.mission_id,
                    Frame.kind,
                    Frame.x,
                    Frame.y,
                    Frame.z,
                    Frame.image_png,
                    Mission.half_fov_deg,
                )
                .join(Mission, Frame.mission_id == Mission.id)
                .where(Mission.environment_id == env.id, Frame.id > area.last_frame_id)
                .order_by(Frame.id)
                .limit(batch)
            ).all()
        if not rows:
            return 0
        # Seeded by frame id: a rebuild with the same model reproduces the live map, batched
        # or not (each image draws its own masks), to the float rounding of the kernels a
        # batch and a single frame take (one unit of the fixed-point evidence at most).
        predictions = predict_images(
            model, [decode_rgb_png(row.image_png) for row in rows], samples, [r.id for r in rows]
        )
        for (frame_id, mission_id, kind, x, y, z, _png, half_fov), (probs, unc) in zip(
            rows, predictions, strict=True
        ):
            window = footprint_window(x, y, z, half_fov, env.resolution_m)
            if area.fuse(window, probs, unc, training=kind == "waypoint", frame_id=frame_id):
                fused.append((mission_id, frame_id))
        with area.lock:
            area.refresh_tables()  # the planner's tables follow the map, off the request path
        return len(rows)


# Snapshot kinds: the maps as a completion left them (history and pictures), as the rebuild
# after a re-training made them, and as the service held them when a flight ended (for the
# completion job to adopt instead of running MC inference over the mission's frames again).
MISSION_END, REBUILD, FLIGHT_END = "mission_end", "rebuild", "flight_end"


def snapshot(area: AreaMap, *, mission_id: int, kind: str) -> MapSnapshot:
    with area.lock:
        data = area.map.to_npz_bytes()
        last = area.last_frame_id
    return MapSnapshot(
        environment_id=area.env_id,
        mission_id=mission_id,
        model_version_id=area.model_id,
        kind=kind,
        last_frame_id=last,
        data_npz=data,
    )


def _of_model(env_id: int, model_id: int | None) -> ColumnElement[bool]:
    """The snapshots of ``env_id``'s maps made with ``model_id`` (None: the initial model)."""
    model = (
        MapSnapshot.model_version_id.is_(None)
        if model_id is None
        else MapSnapshot.model_version_id == model_id
    )
    return and_(MapSnapshot.environment_id == env_id, model)


def latest_snapshot(session: Session, env_id: int, model_id: int | None) -> MapSnapshot | None:
    query = select(MapSnapshot).where(_of_model(env_id, model_id))
    return session.scalar(query.order_by(MapSnapshot.last_frame_id.desc(), MapSnapshot.id.desc()))


def stored_up_to(session: Session, env_id: int, model_id: int | None) -> int:
    """The newest frame id a stored snapshot of ``env_id``'s maps with ``model_id`` holds
    (0: none is stored), without loading one."""
    query = select(func.max(MapSnapshot.last_frame_id)).where(_of_model(env_id, model_id))
    return session.scalar(query) or 0


def area_from_snapshot(env: Environment, snap: MapSnapshot) -> AreaMap:
    return AreaMap(
        env.id,
        snap.model_version_id,
        SemanticMap.from_npz_bytes(snap.data_npz),
        last_frame_id=snap.last_frame_id,
    )
