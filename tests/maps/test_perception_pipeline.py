"""The perception pipeline behind the uploads (docs/design.md §2), on real SQLite files:
uploads answer once stored, frames are fused in id order by a thread per area, next-waypoint
waits for them (or answers 202), a restart picks up what was not fused, and the threads end
with the service."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from service.app import create_app
from service.core.auth import Role, create_token
from service.core.models import Environment, MapSnapshot
from service.core.settings import Settings
from service.maps.area import AreaMap, fuse_stored_frames, new_area_map
from service.perception.mc_dropout import predict_image, predict_images
from service.perception.registry import initial_model
from service.runtime import Runtime
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.maps import assert_same_map

Headers = dict[str, str]


def _settings(data_dir: Path, **kw: object) -> Settings:
    return Settings(data_dir=data_dir, profile="tiny", embedded_worker=False, **kw)  # type: ignore[arg-type]


def _token(runtime: Runtime) -> Headers:
    with runtime.sessions() as session:
        _p, token = create_token(session=session, role=Role.operator, name=f"op-{id(session)}")
        session.commit()
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    return tmp_path / "data"


@pytest.fixture
def served(data_dir: Path) -> Iterator[tuple[TestClient, Headers]]:
    with TestClient(create_app(_settings(data_dir)), raise_server_exceptions=False) as client:
        yield client, _token(client.app.state.runtime)  # type: ignore[attr-defined]


def _start(client: TestClient, headers: Headers) -> tuple[int, int]:
    env = client.post("/environments", json=TINY_ENV, headers=headers).json()
    mission = client.post(
        f"/environments/{env['id']}/missions", json=TINY_MISSION, headers=headers
    ).json()
    return int(env["id"]), int(mission["id"])


def _upload(client: TestClient, headers: Headers, mission_id: int, seqs: range) -> list[int]:
    ids = []
    for seq in seqs:
        kind = "waypoint" if seq % 2 == 0 else "in_between"
        r = client.post(
            f"/missions/{mission_id}/frames",
            headers=headers,
            files={"image": ("f.png", png(seed=seq), "image/png")},
            data={"meta": meta(seq, x=14.4 + 6.0 * seq, y=14.4 + 4.0 * seq, kind=kind)},
        )
        assert r.status_code == 201, r.text
        ids.append(int(r.json()["id"]))
    return ids


def _rebuilt(runtime: Runtime, env_id: int) -> AreaMap:
    with runtime.sessions() as session:
        env = session.get(Environment, env_id)
        assert env is not None
        _v, model = runtime.model(session, env)
    fresh = new_area_map(env, None)
    fuse_stored_frames(runtime.sessions, env, fresh, model, runtime.profile.mc_samples, batch=1)
    return fresh


def test_batched_mc_dropout_draws_what_each_image_draws_alone() -> None:
    model = initial_model("lite", 7, 0.5, seed=3)
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (40, 56, 3), dtype=np.uint8) for _ in range(3)]
    batched = predict_images(model, images, 4, [7, 8, 9])
    for image, seed, (probs, unc) in zip(images, [7, 8, 9], batched, strict=True):
        alone_p, alone_u = predict_image(model, image, 4, seed=seed)
        np.testing.assert_allclose(probs, alone_p, rtol=0, atol=1e-6)
        np.testing.assert_allclose(unc, alone_u, rtol=0, atol=1e-6)
    assert not np.allclose(batched[0][1], batched[1][1])  # distinct images, distinct maps


def test_next_waypoint_sees_every_frame_fused_in_id_order(
    served: tuple[TestClient, Headers],
) -> None:
    client, headers = served
    runtime: Runtime = client.app.state.runtime  # type: ignore[attr-defined]
    assert runtime.pipeline is not None
    env_id, mission_id = _start(client, headers)
    ids = _upload(client, headers, mission_id, range(7))
    r = client.get(f"/missions/{mission_id}/next-waypoint", headers=headers)
    assert r.status_code == 200, r.text
    assert r.json()["pose"] is not None
    assert runtime.areas[env_id].last_frame_id == max(ids)
    # Fused once each, in order, batched: the live map equals a one-by-one rebuild.
    assert_same_map(runtime.areas[env_id], _rebuilt(runtime, env_id))
    assert runtime.pipeline.stats.frames == len(ids)


def test_next_waypoint_answers_202_while_frames_are_not_fused(data_dir: Path) -> None:
    settings = _settings(data_dir, waypoint_wait_s=0.3)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        runtime: Runtime = client.app.state.runtime  # type: ignore[attr-defined]
        headers = _token(runtime)
        env_id, mission_id = _start(client, headers)
        _upload(client, headers, mission_id, range(1))
        assert client.get(f"/missions/{mission_id}/next-waypoint", headers=headers).is_success
        area = runtime.areas[env_id]
        with area.ingest:  # perception can't fuse meanwhile
            ids = _upload(client, headers, mission_id, range(1, 4))
            before = client.get(f"/missions/{mission_id}", headers=headers).json()
            r = client.get(f"/missions/{mission_id}/next-waypoint", headers=headers)
            assert r.status_code == 202, r.text
            body = r.json()
            assert body["pending"] is True and body["frames_pending"] == 3
            assert body["retry_after_s"] > 0 and int(r.headers["Retry-After"]) >= 1
            after = client.get(f"/missions/{mission_id}", headers=headers).json()
            assert after["budget_used_s"] == before["budget_used_s"]  # nothing charged
            assert area.last_frame_id < min(ids)
        assert runtime.pipeline is not None
        with runtime.sessions() as session:
            env = session.get(Environment, env_id)
            assert env is not None
        assert runtime.pipeline.wait_fused(env, max(ids), timeout_s=120) is area
        r = client.get(f"/missions/{mission_id}/next-waypoint", headers=headers)
        assert r.status_code == 200, r.text
        assert area.last_frame_id == max(ids)


def test_a_restart_fuses_what_was_left_once(data_dir: Path) -> None:
    # First run: frames stored but never fused (perception off), as after a crash.
    with TestClient(create_app(_settings(data_dir, perception="off"))) as client:
        headers = _token(client.app.state.runtime)  # type: ignore[attr-defined]
        env_id, mission_id = _start(client, headers)
        ids = _upload(client, headers, mission_id, range(5))
    with TestClient(create_app(_settings(data_dir))) as client:
        runtime: Runtime = client.app.state.runtime  # type: ignore[attr-defined]
        assert runtime.pipeline is not None
        # Picked up at start-up, without any request for this area.
        with runtime.sessions() as session:
            env = session.get(Environment, env_id)
            assert env is not None
        area = runtime.pipeline.wait_fused(env, max(ids), timeout_s=60)
        assert area is not None and area.last_frame_id == max(ids)
        threads = runtime.pipeline.threads()
        assert [t.name for t in threads] == [f"perception-area-{env_id}"]
        headers = _token(runtime)
        r = client.get(f"/missions/{mission_id}/next-waypoint", headers=headers)
        assert r.status_code == 200, r.text
        assert_same_map(runtime.areas[env_id], _rebuilt(runtime, env_id))
        assert int(runtime.areas[env_id].map.hits.max()) >= 1
        assert runtime.pipeline.stats.frames == len(ids)  # each fused once
    # The lifespan stopped the pipeline: no perception thread outlives the service.
    assert not any(t.is_alive() for t in threads)
    assert not [t for t in threading.enumerate() if t.name.startswith("perception-area-")]


def test_completion_sees_every_frame_fused(served: tuple[TestClient, Headers]) -> None:
    """The completion job (its own process's maps, made afresh from the stored frames) fuses
    every frame of the flight, into the same maps as the service's pipeline made."""
    from sqlalchemy import select

    from service.core import queue
    from service.core.db import unit_of_work
    from service.core.models import MapSnapshot
    from service.jobs.run import run_job
    from service.maps.area import area_from_snapshot

    client, headers = served
    runtime: Runtime = client.app.state.runtime  # type: ignore[attr-defined]
    env_id, mission_id = _start(client, headers)
    ids = _upload(client, headers, mission_id, range(6))
    with runtime.sessions() as session:
        env = session.get_one(Environment, env_id)
    live = runtime.refresh_area(env)  # the pipeline's work done: no MC inference runs beside
    r = client.post(f"/missions/{mission_id}/complete", headers=headers)
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "completing" and r.json()["completion_job_id"] is not None
    with unit_of_work(runtime.sessions) as session:
        job = queue.claim(session, worker="w")
        assert job is not None and job.id == r.json()["completion_job_id"]
    assert run_job(runtime.settings, job.id, "w") == 0  # on its own engine, as a job process
    mission = client.get(f"/missions/{mission_id}", headers=headers).json()
    assert (mission["status"], mission["tasks"]) == ("labelling", 3)  # one per waypoint frame
    with runtime.sessions() as session:
        snap = session.scalars(select(MapSnapshot).where(
            MapSnapshot.mission_id == mission_id, MapSnapshot.kind == "mission_end")).one()
        stored = area_from_snapshot(env, snap)
    assert stored.last_frame_id == max(ids)
    assert_same_map(live, stored)


def test_read_sessions_do_not_take_the_sqlite_write_lock(tmp_path: Path) -> None:
    from sqlalchemy import text
    from sqlalchemy.exc import OperationalError

    from service.core.db import make_engine, make_sessionmaker, read_sessions

    engine = make_engine(f"sqlite:///{tmp_path / 'x.sqlite3'}", busy_timeout_ms=200)
    writes = make_sessionmaker(engine)
    with writes() as session:
        session.execute(text("CREATE TABLE t (x INTEGER)"))
        session.commit()
    writer = writes()
    writer.execute(text("INSERT INTO t VALUES (1)"))  # holds the write lock
    try:
        with read_sessions(writes)() as reader:  # a snapshot from before the insert
            assert reader.execute(text("SELECT count(*) FROM t")).scalar() == 0
        with pytest.raises(OperationalError), writes() as other:
            other.execute(text("SELECT 1"))  # a second writer queues on the lock
    finally:
        writer.commit()
        writer.close()
        engine.dispose()


def test_ending_a_flight_stores_the_live_maps_for_its_completion(
    served: tuple[TestClient, Headers],
) -> None:
    """POST .../complete waits for the pipeline to fuse the mission's last frames and stores
    the live maps with the job it queues (the job adopts them: see
    tests/labels/test_complete_mission.py); asking again stores nothing more."""
    client, headers = served
    runtime: Runtime = client.app.state.runtime  # type: ignore[attr-defined]
    env_id, mission_id = _start(client, headers)
    ids = _upload(client, headers, mission_id, range(5))  # no next-waypoint: not waited for
    for _ in range(2):
        r = client.post(f"/missions/{mission_id}/complete", headers=headers)
        assert r.status_code == 202, r.text
    with runtime.sessions() as session:
        snaps = session.scalars(select(MapSnapshot).where(MapSnapshot.mission_id == mission_id))
        stored = [(s.kind, s.last_frame_id, s.model_version_id) for s in snaps]
    assert stored == [("flight_end", max(ids), None)]
    assert runtime.areas[env_id].last_frame_id == max(ids)
