"""What one service process holds besides the database: loaded models and live maps."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from functools import cached_property
from typing import TypeVar

from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker
from torch import nn

from service.core.db import read_sessions, retry_conflicts, unit_of_work
from service.core.events import record_event
from service.core.lifecycle import MissionStatus
from service.core.models import Environment, Frame, MapSnapshot, Mission
from service.core.settings import Settings
from service.maps.area import (
    FLIGHT_END,
    INITIAL_MODEL_SEED,
    AreaMap,
    area_from_snapshot,
    fuse_stored_frames,
    latest_snapshot,
    load_area_model,
    new_area_map,
    snapshot,
    stored_up_to,
)
from service.maps.cache import LruBytes, map_bytes
from service.maps.pipeline import Backlog, PerceptionPipeline
from service.perception.registry import CheckpointError, LoadedModel, ModelRegistry, initial_model
from service.profiles import Profile

T = TypeVar("T")
# How long ending a flight waits for the pipeline to fuse the mission's last frames before it
# snapshots the live maps (Runtime.flight_map): the completion job fuses what is still left.
FLIGHT_MAP_WAIT_S = 5.0
log = logging.getLogger(__name__)


def area_bytes(area: AreaMap) -> int:
    return map_bytes(area.map.height, area.map.width, area.map.num_classes)


@dataclass
class Runtime:
    settings: Settings
    profile: Profile
    sessions: sessionmaker[Session]
    models: ModelRegistry = field(default_factory=ModelRegistry)
    areas: LruBytes[int, AreaMap] = field(init=False)
    model_errors: dict[int, str] = field(default_factory=dict)
    pipeline: PerceptionPipeline | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start_pipeline(self) -> None:
        """Start the perception pipeline (``settings.perception == 'pipeline'``)."""
        if self.settings.perception != "pipeline" or self.pipeline is not None:
            return
        self.pipeline = PerceptionPipeline(
            self.readers,  # it only reads: never queues an upload's write
            self.area,
            self.model,
            self.profile.mc_samples,
            batch=self.settings.perception_batch,
            nice=self.settings.perception_nice,
            fused_frames=self.frames_fused,
        )
        self.pipeline.start()

    def stop_pipeline(self) -> None:
        if self.pipeline is not None:
            self.pipeline.stop()

    def frame_stored(self, env: Environment) -> None:
        """A frame of ``env`` was committed: fuse it now (inline) or behind the answer."""
        if self.pipeline is not None:
            self.pipeline.submit(env.id)
        elif self.settings.perception == "inline":
            self.refresh_area(env)

    def __post_init__(self) -> None:
        self.areas = LruBytes(self.settings.map_cache_bytes, area_bytes)

    @cached_property
    def readers(self) -> sessionmaker[Session]:
        """Sessions that only read (read_sessions): on SQLite they never take the write lock."""
        return read_sessions(self.sessions)

    def unit_of_work(self) -> AbstractContextManager[Session]:
        return unit_of_work(self.sessions)

    def transaction(self, work: Callable[[Session], T]) -> T:
        """``work`` in one unit of work, retried when PostgreSQL rolls it back for a deadlock
        or a serialisation failure (db.retry_conflicts)."""
        return retry_conflicts(self.sessions, work)

    def model(self, session: Session, env: Environment) -> tuple[int | None, nn.Module]:
        """The loaded model for ``env``, swapped when a new version was promoted. A checkpoint
        that can't be loaded leaves the previous model in place and is reported."""
        try:
            loaded: LoadedModel | None = self.models.get(str(env.id))
        except KeyError:
            loaded = None
        if loaded is not None and loaded.version == env.current_model_id:
            self.model_errors.pop(env.id, None)  # the current version is the one held
            return loaded.version, loaded.model
        try:
            version, model = load_area_model(
                session, env, self.profile.model_width, self.profile.dropout_p
            )
        except CheckpointError as exc:
            # Reported until a model loads (the stand-in below is no loaded version).
            self.model_errors[env.id] = str(exc)
            log.error("area %s keeps its previous model: %s", env.id, exc)
            if loaded is None:
                model = initial_model(
                    self.profile.model_width,
                    len(env.classes),
                    self.profile.dropout_p,
                    seed=INITIAL_MODEL_SEED,
                )
                self.models.set(str(env.id), None, model)
                return None, model
            return loaded.version, loaded.model
        self.models.set(str(env.id), version, model)
        self.model_errors.pop(env.id, None)
        return version, model

    def area(self, session: Session, env: Environment) -> AreaMap:
        """The live maps of ``env``, made with its current model: adopted from the newest
        snapshot of that model where there is one (bring them up to date with
        :meth:`refresh_area`)."""
        with self._lock:
            area = self.areas.get(env.id)
            version, _model = self.model(session, env)
            if area is None or area.model_id != version:
                snap = latest_snapshot(session, env.id, version)
                area = (
                    area_from_snapshot(env, snap)
                    if snap is not None
                    else new_area_map(env, version)
                )
                self.areas[env.id] = area
        return area

    def fused_area(self, env: Environment, mission_id: int, frame_id: int) -> AreaMap | Backlog:
        """The live maps of ``env`` with every frame up to ``frame_id`` fused: fused here
        without a pipeline; with one, waited for up to ``waypoint_wait_s``, else the mission's
        backlog (what a vehicle is told to wait)."""
        if self.pipeline is None:
            return self.refresh_area(env)
        return self.pipeline.fused_or_backlog(
            env, mission_id, frame_id, self.settings.waypoint_wait_s
        )

    def refresh_area(self, env: Environment) -> AreaMap:
        """The live maps of ``env`` with every stored frame fused (reads in short sessions):
        what the pipeline has not fused yet is fused here, taking turns with it."""
        with self.readers() as session:
            area = self.area(session, env)
            _version, model = self.model(session, env)
        fuse_stored_frames(
            self.readers,
            env,
            area,
            model,
            self.profile.mc_samples,
            fused_frames=self.frames_fused,
        )
        return area

    def flight_map(self, mission_id: int) -> MapSnapshot | None:
        """The live maps of a flying mission's area as a ``flight_end`` snapshot, for the
        completion job to adopt: the job runs in a process of its own, which holds no maps, and
        would otherwise run MC inference over every frame of the mission a second time. None
        where this process holds no maps of the area newer than its stored snapshot of the same
        model (a map loaded only to be stored adds nothing). With a pipeline, waits up to
        ``FLIGHT_MAP_WAIT_S`` for it to fuse the mission's frames; the job fuses what is left.
        Call outside any transaction: compressing the maps takes about 0.3 s at 1200² cells."""
        with self.readers() as session:
            mission = session.get(Mission, mission_id)
            if mission is None or mission.status != MissionStatus.FLYING:
                return None
            env = session.get(Environment, mission.environment_id)
            last = session.scalar(select(func.max(Frame.id)).where(Frame.mission_id == mission_id))
        if env is None or last is None:
            return None
        if self.pipeline is not None:
            self.pipeline.wait_fused(env, last, FLIGHT_MAP_WAIT_S)
        with self._lock:
            area = self.areas.get(env.id)
        if area is None:
            return None
        with self.readers() as session:
            stored = stored_up_to(session, env.id, area.model_id)
        if area.last_frame_id <= stored:
            return None
        return snapshot(area, mission_id=mission_id, kind=FLIGHT_END)

    def frames_fused(self, area: AreaMap, frames: list[tuple[int, int]]) -> None:
        """Record ``frame.fused`` (one event per mission) for frames just fused into the live
        map of an area, in a short transaction of its own (the map is memory, not a row). A
        busy database loses the event, never the fusion."""
        by_mission: dict[int, list[int]] = {}
        for mission_id, frame_id in frames:
            by_mission.setdefault(mission_id, []).append(frame_id)
        try:
            with self.unit_of_work() as session:
                for mission_id, frame_ids in by_mission.items():
                    record_event(
                        session,
                        kind="frame.fused",
                        environment_id=area.env_id,
                        mission_id=mission_id,
                        frame_ids=frame_ids,
                        map_version=area.model_id,
                    )
        except OperationalError as exc:
            log.warning("frame.fused of area %s not recorded: %s", area.env_id, exc)
