"""The perception pipeline: stored frames are fused into the live maps behind the uploads.

An upload answers once its frame is committed (docs/design.md §2); this pipeline then runs MC
dropout on it and fuses it into its area's live map. One thread per area, woken through a queue
of area ids; each wake-up fuses every frame newer than the live map's high-water mark, in frame
id order, in batches of up to ``batch`` frames that share one MC-dropout call.

The database stays the source of truth. What is fused is the live map's high-water mark
(:attr:`AreaMap.last_frame_id`): frames of an area are fused in id order, so "every frame up to
that id is in" is exact, and a fuser never fuses a frame twice. After a restart the live map is
adopted from the newest snapshot of its model (which records its mark) and the frames above the
mark are fused: the areas with a flying mission are picked up at start-up, the others when
someone asks for their maps. Uploads to one area commit in frame id order (the upload holds
the area's row lock), so the mark never passes a frame that is still being committed.

Nobody waits for the pipeline but those who need what it makes: ``next-waypoint`` waits (up to a
bound) until the mission's frames are fused; mission completion and the map pictures fuse what
is left themselves (:meth:`Runtime.refresh_area`), taking turns with the pipeline.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker
from torch import nn

from service.core.models import Environment, Frame, Mission
from service.maps.area import AreaMap, FusedFrames, fuse_next_batch

log = logging.getLogger(__name__)

# What the pipeline needs from the runtime: the live map and the model of an area (both may be
# swapped when a new model version is promoted).
AreaSource = Callable[[Session, Environment], AreaMap]
ModelSource = Callable[[Session, Environment], tuple[int | None, nn.Module]]

_RETRY_AFTER_ERROR_S = 1.0  # a failed batch (e.g. the database is busy) is retried after this


def _lower_priority(nice: int) -> None:
    """Raise this thread's nice value (Linux: per thread; the OpenMP team torch starts from this
    thread inherits it), so request threads preempt perception on a busy machine."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
    except OSError as exc:
        log.warning("perception thread keeps its priority: %s", exc)


@dataclass(frozen=True)
class Backlog:
    """Frames of a mission not fused yet, and when to ask again."""

    frames_pending: int
    retry_after_s: float


@dataclass
class FusionStats:
    """Counters for benchmarks and logs: frames fused, batches, seconds spent fusing."""

    frames: int = 0
    batches: int = 0
    busy_s: float = 0.0
    errors: int = 0
    last_error: str | None = None


@dataclass
class _AreaWorker:
    env_id: int
    wake: queue.SimpleQueue[bool] = field(default_factory=queue.SimpleQueue)
    thread: threading.Thread | None = None


class PerceptionPipeline:
    """Per-area fusion threads fed by a queue; started and stopped with the service."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        area: AreaSource,
        model: ModelSource,
        samples: int,
        *,
        batch: int,
        nice: int = 0,
        fused_frames: FusedFrames | None = None,
    ) -> None:
        self._nice = nice
        self._fused_frames = fused_frames  # told what each batch fused (frame.fused events)
        self._sessions = sessions
        self._area = area
        self._model = model
        self._samples = samples
        self._batch = batch
        self._workers: dict[int, _AreaWorker] = {}
        self._lock = threading.Lock()
        self._fused = threading.Condition()  # notified after every batch
        self._stopping = threading.Event()
        self.stats = FusionStats()

    # -- life cycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Pick up the frames left unfused by the last run: areas with a flying mission."""
        with self._sessions() as session:
            env_ids = session.scalars(
                select(Mission.environment_id).where(Mission.status == "flying").distinct()
            ).all()
        for env_id in env_ids:
            self.submit(env_id)

    def stop(self, timeout_s: float = 30.0) -> None:
        """Stop every area thread after the batch it is fusing; waits for them to end."""
        self._stopping.set()
        with self._lock:
            workers = list(self._workers.values())
        for worker in workers:
            worker.wake.put(False)
        deadline = time.monotonic() + timeout_s
        for worker in workers:
            if worker.thread is not None:
                worker.thread.join(max(0.0, deadline - time.monotonic()))
                if worker.thread.is_alive():
                    log.error("perception thread of area %s did not stop", worker.env_id)
        with self._fused:
            self._fused.notify_all()

    @property
    def running(self) -> bool:
        return not self._stopping.is_set()

    def threads(self) -> list[threading.Thread]:
        with self._lock:
            return [w.thread for w in self._workers.values() if w.thread is not None]

    # -- feeding and waiting -------------------------------------------------------------------

    def submit(self, env_id: int) -> None:
        """Tell the area's thread that frames arrived (starting the thread on first use)."""
        if self._stopping.is_set():
            return
        with self._lock:
            worker = self._workers.get(env_id)
            if worker is None:
                worker = _AreaWorker(env_id)
                worker.thread = threading.Thread(
                    target=self._run, args=(worker,), name=f"perception-area-{env_id}", daemon=True
                )
                self._workers[env_id] = worker
                worker.thread.start()
        worker.wake.put(True)

    def fused_or_backlog(
        self, env: Environment, mission_id: int, frame_id: int, timeout_s: float
    ) -> AreaMap | Backlog:
        """The area's live map once every frame up to ``frame_id`` is fused into it; after
        ``timeout_s``, how many of the mission's frames are still waiting and when to ask
        again (their count times the pipeline's seconds per frame so far, 0.5 to 30 s)."""
        area = self.wait_fused(env, frame_id, timeout_s)
        if area is not None:
            return area
        with self._sessions() as session:
            last = self._area(session, env).last_frame_id
            pending = int(
                session.scalar(
                    select(func.count(Frame.id)).where(
                        Frame.mission_id == mission_id, Frame.id > last
                    )
                )
                or 0
            )
        per_frame = self.stats.busy_s / self.stats.frames if self.stats.frames else 1.0
        return Backlog(pending, round(min(30.0, max(0.5, pending * per_frame)), 1))

    def wait_fused(self, env: Environment, frame_id: int, timeout_s: float) -> AreaMap | None:
        """The area's live map once every frame up to ``frame_id`` is fused into it, or None
        after ``timeout_s`` (or when the pipeline stops)."""
        deadline = time.monotonic() + timeout_s
        self.submit(env.id)
        while True:
            with self._sessions() as session:
                area = self._area(session, env)  # a new model's map replaces the old one here
            if area.last_frame_id >= frame_id:
                return area
            left = deadline - time.monotonic()
            if left <= 0 or self._stopping.is_set():
                return None
            with self._fused:
                self._fused.wait(min(left, 0.5))

    # -- the area thread -----------------------------------------------------------------------

    def _run(self, worker: _AreaWorker) -> None:
        _lower_priority(self._nice)
        while not self._stopping.is_set():
            if not worker.wake.get():
                return
            while not worker.wake.empty():  # frames that arrived together: one pass
                if not worker.wake.get_nowait():
                    return
            try:
                while not self._stopping.is_set() and self._fuse_batch(worker.env_id):
                    pass
            except Exception as exc:  # keep the thread alive; the frames stay in the database
                with self._lock:
                    self.stats.errors += 1
                    self.stats.last_error = f"{type(exc).__name__}: {exc}"
                log.exception("perception of area %s failed; retrying", worker.env_id)
                if self._stopping.wait(_RETRY_AFTER_ERROR_S):
                    return
                worker.wake.put(True)

    def _fuse_batch(self, env_id: int) -> int:
        t0 = time.perf_counter()
        with self._sessions() as session:
            env = session.get(Environment, env_id)
            if env is None:
                return 0
            # End this read before the runtime's lock is taken: on SQLite every transaction
            # holds the write lock, and a request holding the runtime's lock may be waiting
            # for it (a lock-order deadlock that only the busy timeout would break).
            session.commit()
            area = self._area(session, env)
            _version, model = self._model(session, env)
        n = fuse_next_batch(
            self._sessions,
            env,
            area,
            model,
            self._samples,
            batch=self._batch,
            fused_frames=self._fused_frames,
        )
        if n:
            with self._lock:  # several area threads count into one FusionStats
                self.stats.frames += n
                self.stats.batches += 1
                self.stats.busy_s += time.perf_counter() - t0
        with self._fused:
            self._fused.notify_all()
        return n
