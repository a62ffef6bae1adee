"""The oracle annotator against a real server: it answers exactly the ground truth (void as
unsure), with noise 1.0 never the ground truth, and dense tasks with the whole mask."""

from __future__ import annotations

import math
from collections.abc import Iterator

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select

from mission_sim.client import GroundStation
from mission_sim.oracle import answer_labels, noise_rates, run_oracle
from mission_sim.vehicle import FlightLog, MissionSpec, fly_mission
from mission_sim.world import REAL_CLASSES, VOID, World, generate_world
from service.core.models import Frame, Job, LabelTask, PixelAnswer, PixelQuery, QueryVote
from tests.support.servers import LiveServer, live_server

RES = 0.6
CAMERA_PX = 48
ALTITUDE = CAMERA_PX * RES / (2 * math.tan(math.radians(45)))  # one image px = one cell
SPEC = MissionSpec(
    budget_s=60.0,
    altitude_m=ALTITUDE,
    camera_px=CAMERA_PX,
    capture_spacing_m=10.0,
    step_px=24,
    human_alpha=40,
    seed=11,
)


@pytest.fixture(scope="module")
def world() -> World:
    """The tiny world with its class boundaries marked void, as in the Potsdam ground truth
    (the synthetic generator draws none), so 'unsure' answers are exercised."""
    made = generate_world(size=192, seed=3, resolution_m=RES)
    labels = made.labels
    boundary = np.zeros(labels.shape, dtype=bool)
    boundary[:-1, :] |= labels[:-1, :] != labels[1:, :]
    boundary[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    voided = np.where(boundary, np.uint8(VOID), labels).astype(np.uint8)
    assert 0.01 < (voided == VOID).mean() < 0.3
    return World(rgb=made.rgb, labels=voided, resolution_m=RES, style=made.style, seed=made.seed)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("oracle")) as live:
        yield live


def flown(server: LiveServer, world: World, name: str, spec: MissionSpec = SPEC) -> FlightLog:
    with GroundStation(server.base_url, server.token("operator")) as operator:
        env = operator.create_environment(
            name=name, width_m=world.width_m, height_m=world.height_m, resolution_m=RES
        )
    with GroundStation(server.base_url, server.token("vehicle")) as vehicle:
        log = fly_mission(vehicle, int(env["id"]), world, spec)
    assert log.mission["status"] == "labelling", log.mission
    return log


def truth_under(world: World, frame: Frame) -> np.ndarray:
    """Ground-truth labels of a frame by the README's Conventions (not via mission_sim's camera)."""
    side = round(2 * frame.z * math.tan(math.radians(45)) / RES)
    col0, row0 = round(frame.x / RES - side / 2), round(frame.y / RES - side / 2)
    return world.labels[row0 : row0 + side, col0 : col0 + side]


def answered_queries(server: LiveServer, mission_id: int) -> list[tuple[PixelQuery, Frame]]:
    with server.session() as session:
        rows = session.execute(
            select(PixelQuery, Frame)
            .join(LabelTask, PixelQuery.task_id == LabelTask.id)
            .join(Frame, LabelTask.frame_id == Frame.id)
            .where(LabelTask.mission_id == mission_id)
        ).all()
        return [(q, f) for q, f in rows]


def test_oracle_answers_the_ground_truth(server: LiveServer, world: World) -> None:
    log = flown(server, world, "exact")
    tokens = [server.token("annotator") for _ in range(3)]
    stats = run_oracle(server.base_url, tokens, world, annotators=3, rng_seed=1)

    rows = answered_queries(server, log.mission_id)
    assert rows and len(rows) == stats.answers
    truth = np.array([truth_under(world, f)[q.row, q.col] for q, f in rows])
    given = [q.class_id for q, _f in rows]
    assert all(q.answered for q, _f in rows)
    # Exactly the ground truth; ground-truth void answered as unsure (null).
    assert given == [None if t == VOID else int(t) for t in truth]
    assert stats.unsure == int((truth == VOID).sum())
    assert stats.noisy == 0
    assert stats.tasks == log.waypoint_frames
    with server.session() as session:
        # Each query answered once: no annotator answered another one's task.
        answers = session.scalars(
            select(PixelAnswer.query_id).where(PixelAnswer.query_id.in_([q.id for q, _ in rows]))
        ).all()
        assert sorted(answers) == sorted(q.id for q, _ in rows)
    with GroundStation(server.base_url, server.token("operator")) as operator:
        mission = operator.get_mission(log.mission_id)
    assert mission["tasks_done"] == mission["tasks"] == log.waypoint_frames
    assert mission["status"] == "training"  # the last answer queued the re-training


def test_noise_one_never_answers_the_ground_truth(server: LiveServer, world: World) -> None:
    log = flown(server, world, "noisy")
    stats = run_oracle(
        server.base_url, server.token("annotator"), world, noise_rate=1.0, rng_seed=2, batch_size=7
    )

    rows = answered_queries(server, log.mission_id)
    truth = np.array([truth_under(world, f)[q.row, q.col] for q, f in rows])
    given = np.array([-1 if q.class_id is None else q.class_id for q, _f in rows])
    real = truth != VOID
    assert real.any()
    assert np.all(given[real] != truth[real])
    assert np.isin(given[real], REAL_CLASSES).all()
    assert np.all(given[~real] == -1)  # void stays unsure, noise or not
    assert stats.noisy == int(real.sum())


def test_dense_tasks_get_the_whole_mask(server: LiveServer, world: World) -> None:
    dense = MissionSpec(**{**SPEC.__dict__, "human_strategy": "dense", "budget_s": 30.0})
    log = flown(server, world, "dense", dense)
    stats = run_oracle(server.base_url, server.token("annotator"), world)

    assert stats.masks == stats.tasks == log.waypoint_frames
    with server.session() as session:
        tasks = session.execute(
            select(LabelTask, Frame)
            .join(Frame, LabelTask.frame_id == Frame.id)
            .where(LabelTask.mission_id == log.mission_id)
        ).all()
    assert tasks
    for task, frame in tasks:
        assert task.status == "done" and task.mask_png is not None
        mask = cv2.imdecode(np.frombuffer(task.mask_png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(mask, truth_under(world, frame))


def test_answer_labels_noise_is_uniform_over_other_classes() -> None:
    rng = np.random.default_rng(0)
    truth = np.full(60_000, 3, dtype=np.uint8)
    truth[:10_000] = VOID
    given, flipped = answer_labels(truth, noise_rate=1.0, rng=rng)
    assert np.all(given[:10_000] == VOID) and not flipped[:10_000].any()
    others = given[10_000:]
    assert np.all(others != 3) and flipped[10_000:].all()
    counts = np.bincount(others, minlength=7)[[1, 2, 4, 5, 6]]
    assert counts.min() > 0.9 * counts.mean()  # each of the 5 other classes ~1/5

    half, flipped = answer_labels(truth, noise_rate=0.5, rng=rng)
    assert 0.45 < flipped[10_000:].mean() < 0.55
    assert np.all((half == truth) | flipped)


def test_three_annotators_with_repeats_outvote_the_one_always_wrong(
    server: LiveServer, world: World
) -> None:
    """Every query asked of two (repeat_share 1), a third on disagreement, three oracle
    threads at once over HTTP, annotator 2 always wrong: every decided label is still the
    ground truth, nobody answered a query twice, training was queued once, and
    GET /labeling/annotators shows annotator 2 as the one who disagrees."""
    spec = MissionSpec(**{**SPEC.__dict__, "repeat_share": 1.0})
    log = flown(server, world, "repeats", spec)
    names = [f"repeat-{i}" for i in range(3)]
    tokens = [server.token("annotator", name=n) for n in names]
    stats = run_oracle(
        server.base_url,
        tokens,
        world,
        annotators=3,
        noise_rate=[0.0, 0.0, 1.0],
        rng_seed=3,
        stop_when_idle=False,
        mission_id=log.mission_id,
        idle_poll_s=0.05,
        timeout_s=120,
        batch_size=15,
    )

    rows = answered_queries(server, log.mission_id)
    truth = np.array([truth_under(world, f)[q.row, q.col] for q, f in rows])
    assert all(q.answered and q.votes_needed >= 2 for q, _f in rows)
    assert [q.class_id for q, _f in rows] == [None if t == VOID else int(t) for t in truth]
    with server.session() as session:
        votes = session.execute(
            select(QueryVote.query_id, func.count(), func.count(func.distinct(QueryVote.principal_id)))
            .where(QueryVote.query_id.in_([q.id for q, _ in rows]))
            .group_by(QueryVote.query_id)
        ).all()
        jobs = session.execute(select(Job.kind).where(Job.mission_id == log.mission_id)).all()
    assert len(votes) == len(rows)
    assert all(2 <= n == distinct <= 3 for _q, n, distinct in votes)
    assert stats.answers == sum(n for _q, n, _d in votes)
    # Each task finished once; before that, at least one annotator answered it in part.
    assert stats.tasks == log.waypoint_frames and stats.shares >= log.waypoint_frames
    assert [j.kind for j in jobs] == ["complete", "train"]  # its completion, one training
    with GroundStation(server.base_url, server.token("operator")) as operator:
        quality = {q["name"]: q for q in operator.annotators() if q["name"] in names}
        assert operator.get_mission(log.mission_id)["status"] == "training"
    clean, noisy = [quality[n] for n in names[:2]], quality[names[2]]
    assert all(q["agreement"] == 1.0 for q in clean)
    real = int((truth != VOID).sum())
    assert noisy["repeated_queries"] > 0 and noisy["agreement"] < 0.5, (noisy, real)


def test_noise_rates_are_one_for_all_or_one_per_annotator() -> None:
    assert noise_rates(0.3, 3) == [0.3, 0.3, 0.3]
    assert noise_rates([0.0, 0.0, 0.3], 3) == [0.0, 0.0, 0.3]
    assert noise_rates([0.1], 2) == [0.1, 0.1]
    with pytest.raises(ValueError, match="2 noise rates"):
        noise_rates([0.0, 0.3], 3)
    with pytest.raises(ValueError, match="got 1.5"):
        noise_rates([0.0, 1.5], 2)
