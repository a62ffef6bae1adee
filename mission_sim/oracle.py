"""The oracle annotator: answers labelling tasks from the world's ground truth over REST.

A person would look at the frame; the oracle looks the frame's pose up instead
(``GET /frames/{id}``, camera from ``GET /missions/{id}``), re-renders the ground-truth
labels of that footprint with the same camera model the vehicle used, and reads the
queried pixels. Several annotators run as threads, each with its own token and client,
and each with its own noise rate (one noisy annotator among clean ones, say).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import dataclass, field

import httpx
import numpy as np
import numpy.typing as npt

from mission_sim.camera import Camera
from mission_sim.client import GroundStation, Lease, Pose, ServiceError
from mission_sim.vehicle import encode_png
from mission_sim.world import REAL_CLASSES, World

__all__ = ["OracleStats", "answer_labels", "noise_rates", "run_oracle"]

U8 = npt.NDArray[np.uint8]


@dataclass
class OracleStats:
    tasks: int = 0  # tasks finished by the oracle (sparse or dense)
    shares: int = 0  # tasks answered in part: their repeated queries went on to others
    answers: int = 0  # pixel answers sent, unsure included
    unsure: int = 0  # ground-truth void pixels, answered null
    noisy: int = 0  # answers deliberately wrong (label noise)
    masks: int = 0  # dense masks sent
    lost_leases: int = 0  # tasks whose lease ran out under us (another annotator took it)
    per_annotator: dict[int, int] = field(default_factory=dict)  # annotator -> tasks

    def add(self, other: OracleStats, annotator: int) -> None:
        self.tasks += other.tasks
        self.shares += other.shares
        self.answers += other.answers
        self.unsure += other.unsure
        self.noisy += other.noisy
        self.masks += other.masks
        self.lost_leases += other.lost_leases
        self.per_annotator[annotator] = self.per_annotator.get(annotator, 0) + other.tasks


def answer_labels(
    truth: U8,
    *,
    noise_rate: float,
    rng: np.random.Generator,
    real_classes: Sequence[int] = REAL_CLASSES,
    void_id: int = 0,
) -> tuple[U8, npt.NDArray[np.bool_]]:
    """The labels an annotator gives for ground-truth ``truth`` (any shape).

    Void stays void (the caller sends it as unsure). Each other pixel is, with probability
    ``noise_rate``, replaced by a uniformly drawn *different* real class. Returns the labels
    and the mask of pixels that were made wrong."""
    real = np.asarray(sorted(set(real_classes) - {void_id}), dtype=np.int64)
    answered = truth.astype(np.uint8, copy=True)
    if noise_rate <= 0 or real.size < 2:
        return answered, np.zeros(truth.shape, dtype=bool)
    # Position of each pixel's class among the real classes (-1 where void or unknown).
    lookup = np.full(256, -1, dtype=np.int64)
    lookup[real] = np.arange(real.size)
    index = lookup[truth]
    flip = (index >= 0) & (rng.random(truth.shape) < noise_rate)
    # A shift of 1..K-1 places along the class list lands on every other class equally often.
    shift = rng.integers(1, real.size, size=truth.shape)
    answered[flip] = real[(index[flip] + shift[flip]) % real.size].astype(np.uint8)
    return answered, flip


class _Annotator:
    def __init__(
        self,
        number: int,
        client: GroundStation,
        world: World,
        *,
        noise_rate: float,
        rng: np.random.Generator,
        batch_size: int,
        stop: threading.Event,
        on_task: Callable[[OracleStats], None],
        token_lock: threading.Lock,
    ) -> None:
        self.number, self.client, self.world = number, client, world
        self.noise_rate, self.rng, self.batch_size = noise_rate, rng, batch_size
        self.stop, self.on_task, self.token_lock = stop, on_task, token_lock
        self.stats = OracleStats()
        self._cameras: dict[int, tuple[int, float]] = {}  # mission id -> (px, half fov)

    def run(
        self,
        *,
        stop_when_idle: bool,
        idle_poll_s: float,
        expired: Callable[[], bool],
        finished: Callable[[], bool],
    ) -> None:
        while not self.stop.is_set() and not expired():
            # The service hands a token the task it already holds, so threads sharing a
            # token would label the same task twice; they take turns instead.
            with self.token_lock:
                lease = self.client.lease_task()
                if lease is not None:
                    try:
                        done = self.label(lease)
                    except BaseException:
                        self._release_quietly(lease.task_id)
                        raise
            if lease is None:
                if stop_when_idle or finished():
                    return
                self.stop.wait(idle_poll_s)
                continue
            self.stats.add(done, self.number)
            self.on_task(done)

    def label(self, lease: Lease) -> OracleStats:
        """Answer one leased task completely; the counts of what was sent."""
        truth = self._ground_truth(lease)
        real = [c for c in lease.class_ids if c != lease.void_id] or list(REAL_CLASSES)
        try:
            if lease.kind == "dense":
                return self._dense(lease, truth, real)
            return self._sparse(lease, truth, real)
        except ServiceError as exc:
            # 404/409 mean the task is no longer ours: the lease ran out and someone else
            # finished it, or the task was closed. Normal between annotators; move on.
            if exc.status not in (404, 409):
                raise
            return OracleStats(lost_leases=1)

    def _sparse(self, lease: Lease, truth: U8, real: list[int]) -> OracleStats:
        if not lease.queries:
            # The service completes a task when its last query is answered, so an open task
            # without open queries would come back from every lease: refuse to spin on it.
            raise RuntimeError(
                f"label task {lease.task_id} is open but was leased without open queries"
            )
        rows = np.array([q.row for q in lease.queries], dtype=np.int64)
        cols = np.array([q.col for q in lease.queries], dtype=np.int64)
        height, width = truth.shape
        if rows.min() < 0 or cols.min() < 0 or rows.max() >= height or cols.max() >= width:
            raise ValueError(
                f"label task {lease.task_id}: a query lies outside the {width}x{height} px "
                f"frame {lease.frame_id}"
            )
        true_ids = truth[rows, cols]
        given, flipped = self._noisy(true_ids, lease, real)
        # Void is never an answer: a person could not tell, so the oracle says unsure.
        answers: list[tuple[int, int | None]] = [
            (q.id, None if t == lease.void_id else g)
            for q, t, g in zip(lease.queries, true_ids.tolist(), given.tolist(), strict=True)
        ]
        result: dict[str, object] = {}
        for start in range(0, len(answers), self.batch_size):
            if self.stop.is_set():
                raise _Stopped
            result = self.client.answer(lease.task_id, answers[start : start + self.batch_size])
        # Not done after all its open queries: the rest waits for other annotators (repeats).
        finished = bool(result.get("done", True))
        return OracleStats(
            tasks=int(finished),
            shares=int(not finished),
            answers=len(answers),
            unsure=int(np.count_nonzero(true_ids == lease.void_id)),
            noisy=int(np.count_nonzero(flipped)),
        )

    def _noisy(self, truth: U8, lease: Lease, real: list[int]) -> tuple[U8, npt.NDArray[np.bool_]]:
        """The true classes, each wrong with probability ``noise_rate``; void stays void."""
        return answer_labels(
            truth,
            noise_rate=self.noise_rate,
            rng=self.rng,
            real_classes=real,
            void_id=lease.void_id,
        )

    def _dense(self, lease: Lease, truth: U8, real: list[int]) -> OracleStats:
        # Void stays void in the mask: the service treats it as "not labelled".
        given, flipped = self._noisy(truth, lease, real)
        self.client.put_mask(lease.task_id, encode_png(given))
        return OracleStats(tasks=1, masks=1, noisy=int(np.count_nonzero(flipped)))

    def _ground_truth(self, lease: Lease) -> U8:
        pose, camera_px, half_fov = self._frame_view(lease)
        camera = Camera(camera_px, half_fov)
        _rgb, labels = camera.capture(self.world, pose.x, pose.y, pose.z)
        return np.asarray(labels, dtype=np.uint8)

    def _frame_view(self, lease: Lease) -> tuple[Pose, int, float]:
        """The frame's pose and camera: from the lease when it carries them, else from the
        frame's and the mission's records (both readable with an annotator token)."""
        task = lease.raw.get("task", lease.raw)
        mission_id = lease.mission_id
        if task.get("pose"):
            pose = Pose.from_json(task["pose"])
        else:
            frame = self.client.get_frame(lease.frame_id)
            pose = Pose.from_json(frame["pose"])
            mission_id = int(frame["mission_id"])
        if task.get("camera_px") and task.get("half_fov_deg"):
            return pose, int(task["camera_px"]), float(task["half_fov_deg"])
        if mission_id is None:
            raise ValueError(f"label task {lease.task_id} names no mission to read the camera of")
        if mission_id not in self._cameras:
            mission = self.client.get_mission(mission_id)
            self._cameras[mission_id] = (int(mission["camera_px"]), float(mission["half_fov_deg"]))
        camera_px, half_fov = self._cameras[mission_id]
        return pose, camera_px, half_fov

    def _release_quietly(self, task_id: int) -> None:
        # Hand an unfinished task back at once instead of making others wait out the lease.
        with contextlib.suppress(ServiceError, httpx.HTTPError):
            self.client.release(task_id)


class _Stopped(Exception):
    """Another annotator failed; this one stops mid-task (its task is released)."""


class _MissionWatch:
    """Idle annotators ask whether the mission is through: one client of its own, shared
    under a lock, so no annotator's client is used from two threads at once."""

    def __init__(self, client: GroundStation, mission_id: int | None) -> None:
        self.client, self.mission_id, self.lock = client, mission_id, threading.Lock()

    def finished(self) -> bool:
        if self.mission_id is None:
            return False
        with self.lock:
            mission = self.client.get_mission(self.mission_id)
        return bool(
            mission.get("status") != "labelling"
            or mission.get("tasks_done") == mission.get("tasks")
        )

    def close(self) -> None:
        self.client.close()


def noise_rates(noise_rate: float | Sequence[float], annotators: int) -> list[float]:
    """One noise rate per annotator: ``noise_rate`` for all, or one each (as many as there
    are annotators). ValueError naming the bad value otherwise."""
    if annotators < 1:
        raise ValueError(f"annotators must be at least 1, got {annotators}")
    rates = [float(noise_rate)] if isinstance(noise_rate, int | float) else list(noise_rate)
    if len(rates) == 1:
        rates = rates * annotators
    if len(rates) != annotators:
        raise ValueError(
            f"{len(rates)} noise rates {rates} for {annotators} annotators: give one for "
            "all, or one per annotator"
        )
    for rate in rates:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"noise_rate must be in [0, 1], got {rate}")
    return rates


def _checked_tokens(
    tokens: str | Sequence[str],
    noise_rate: float | Sequence[float],
    annotators: int,
    batch_size: int,
) -> list[str]:
    noise_rates(noise_rate, annotators)
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    token_list = [tokens] if isinstance(tokens, str) else list(tokens)
    if not token_list:
        raise ValueError("run_oracle needs at least one annotator token")
    return token_list


def _run_annotators(
    workers: list[_Annotator],
    stop: threading.Event,
    *,
    stop_when_idle: bool,
    idle_poll_s: float,
    expired: Callable[[], bool],
    finished: Callable[[], bool],
) -> None:
    """One thread per annotator; the first error stops the others and is raised."""
    with ThreadPoolExecutor(max_workers=len(workers), thread_name_prefix="oracle") as pool:
        futures = [
            pool.submit(
                w.run,
                stop_when_idle=stop_when_idle,
                idle_poll_s=idle_poll_s,
                expired=expired,
                finished=finished,
            )
            for w in workers
        ]
        wait(futures, return_when=FIRST_EXCEPTION)
        stop.set()  # the others finish their current request and return
        errors = [
            exc
            for exc in (f.exception() for f in futures)
            if exc is not None and not isinstance(exc, _Stopped)
        ]
        if errors:
            raise errors[0]


def run_oracle(
    base_url: str,
    tokens: str | Sequence[str],
    world: World,
    *,
    noise_rate: float | Sequence[float] = 0.0,
    annotators: int = 1,
    rng_seed: int = 0,
    stop_when_idle: bool = True,
    mission_id: int | None = None,
    batch_size: int = 50,
    idle_poll_s: float = 1.0,
    timeout_s: float | None = None,
    progress: Callable[[OracleStats], None] | None = None,
    transport: httpx.BaseTransport | None = None,
) -> OracleStats:
    """Answer labelling tasks until none is open (``stop_when_idle``), or, when
    ``mission_id`` is given and not ``stop_when_idle``, until that mission has no open task.

    ``tokens``: one annotator token used by every thread, or one per thread (reused round
    robin when there are fewer than ``annotators``); threads sharing a token take turns, so
    real parallelism needs one token per annotator. ``progress`` is called after each
    finished task with that task's counts (from the annotator's thread). Raises the first
    error any annotator hit; the others stop at their next request. ``noise_rate``: one
    rate for every annotator, or one per annotator (thread i uses rate i).

    With repeated queries (a mission's ``repeat_share``) an annotator finds nothing to do
    while another holds the task it must answer next: give ``mission_id`` and
    ``stop_when_idle=False`` then, so idle annotators wait for the mission, not quit."""
    token_list = _checked_tokens(tokens, noise_rate, annotators, batch_size)
    rates = noise_rates(noise_rate, annotators)

    stop = threading.Event()
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    lock = threading.Lock()

    def on_task(delta: OracleStats) -> None:
        if progress is not None:
            with lock:  # progress displays are not thread-safe
                progress(delta)

    def expired() -> bool:
        return deadline is not None and time.monotonic() > deadline

    watcher = _MissionWatch(GroundStation(base_url, token_list[0], transport=transport), mission_id)

    seeds = np.random.SeedSequence(rng_seed).spawn(annotators)
    token_locks = {t: threading.Lock() for t in token_list}

    def annotator(i: int) -> _Annotator:
        token = token_list[i % len(token_list)]
        return _Annotator(
            number=i,
            client=GroundStation(base_url, token, transport=transport),
            world=world,
            noise_rate=rates[i],
            rng=np.random.default_rng(seeds[i]),
            batch_size=batch_size,
            stop=stop,
            on_task=on_task,
            token_lock=token_locks[token],
        )

    workers = [annotator(i) for i in range(annotators)]
    total = OracleStats()
    try:
        _run_annotators(
            workers,
            stop,
            stop_when_idle=stop_when_idle,
            idle_poll_s=idle_poll_s,
            expired=expired,
            finished=watcher.finished,
        )
    finally:
        for w in workers:
            total.add(w.stats, w.number)
            w.client.close()
        watcher.close()
    return total
