"""Perception and maps inside the service: frames are fused on arrival, a rebuild from the
stored frames equals the live map, and a corrupted checkpoint never takes the area down."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from service.core.models import Environment, ModelVersion
from service.maps.area import fuse_stored_frames, new_area_map
from service.maps.semantic_map import _P_MAX, _P_MIN, EVIDENCE_SCALE
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.maps import assert_same_map, fuse_independently

Headers = dict[str, str]


def _fly(client: TestClient, headers: Headers, frames: int) -> tuple[int, int]:
    env = client.post("/environments", json=TINY_ENV, headers=headers).json()
    mission = client.post(f"/environments/{env['id']}/missions", json=TINY_MISSION,
                          headers=headers).json()
    positions = [(14.4 + 9.0 * i, 14.4 + 5.0 * i) for i in range(frames)]
    for seq, (x, y) in enumerate(positions):
        r = client.post(f"/missions/{mission['id']}/frames", headers=headers,
                        files={"image": ("f.png", png(seed=seq), "image/png")},
                        data={"meta": meta(seq, x=x, y=y, kind="waypoint" if seq % 2 == 0
                                           else "in_between")})
        assert r.status_code == 201, r.text
    return int(env["id"]), int(mission["id"])


def test_frames_are_fused_on_arrival_and_a_rebuild_equals_the_live_map(
    client: TestClient, operator: Headers, db_session: Session
) -> None:
    env_id, _mission = _fly(client, operator, frames=4)
    runtime = client.app.state.runtime  # type: ignore[attr-defined]
    live = runtime.areas[env_id]
    assert live.last_frame_id > 0
    assert live.map.observed.any() and live.map.train_hits.max() >= 1
    env = db_session.get(Environment, env_id)
    assert env is not None
    rebuilt = new_area_map(env, None)
    _version, model = runtime.model(db_session, env)
    fused = fuse_stored_frames(runtime.sessions, env, rebuilt, model, runtime.profile.mc_samples)
    assert fused == 4
    # A batch of frames and one frame at a time may take different convolution kernels (see
    # assert_same_map): a probability 2.4e-7 apart can round a view's increment to the next
    # of the 2^16 units per nat, so the evidence agrees to one unit per class and fusion.
    diff = np.abs(rebuilt.map.evidence.astype(np.int64) - live.map.evidence)
    assert diff.max() <= 2 * fused, diff.max()
    assert_same_map(live, rebuilt)
    # ... and both equal the map fused independently from the stored frames: counts exactly
    # (two of the four frames are waypoints), the rest to fixed-point rounding.
    truth = fuse_independently(db_session, env_id, model, runtime.profile.mc_samples,
                               live.map.shape, len(env.classes), (_P_MIN, _P_MAX))
    np.testing.assert_array_equal(live.map.hits, truth.hits)
    np.testing.assert_array_equal(live.map.train_hits, truth.train_hits)
    assert truth.train_hits.max() == 2 and truth.hits.max() >= 2
    np.testing.assert_allclose(live.map.uncertainty, truth.uncertainty, atol=1e-5)
    # The map keeps each class's log-odds relative to the cell's leader, with no clamp near it,
    # each view's increment rounded to 1/EVIDENCE_SCALE nat (4 fusions, 2 classes per gap).
    evidence = live.map.evidence.astype(np.float64) / EVIDENCE_SCALE
    relative = truth.log_odds - truth.log_odds.max(axis=0)
    np.testing.assert_allclose(evidence, relative, atol=8 * 1.2 / EVIDENCE_SCALE)


def test_map_pictures(client: TestClient, operator: Headers) -> None:
    env_id, _mission = _fly(client, operator, frames=3)
    for layer in ("semantics", "uncertainty", "coverage"):
        r = client.get(f"/environments/{env_id}/maps/{layer}.png", headers=operator)
        assert r.status_code == 200 and r.content.startswith(b"\x89PNG")
    bad = client.get(f"/environments/{env_id}/maps/heights.png", headers=operator)
    assert bad.status_code == 422 and "heights" in bad.json()["detail"]
    missing = client.get(f"/environments/{env_id}/maps/semantics.png?mission_id=77",
                         headers=operator)
    assert missing.status_code == 404


def test_corrupted_checkpoint_keeps_the_previous_model(
    client: TestClient, operator: Headers, db_session: Session, tmp_path: Any
) -> None:
    env_id, mission_id = _fly(client, operator, frames=2)
    broken = tmp_path / "broken.ckpt"
    broken.write_bytes(b"this is not a checkpoint")
    version = ModelVersion(environment_id=env_id, version=1, checkpoint_path=str(broken),
                           width="tiny")
    db_session.add(version)
    db_session.flush()
    env = db_session.get(Environment, env_id)
    assert env is not None
    env.current_model_id = version.id
    db_session.commit()
    for seq in (2, 3):  # both uploads work: no 5xx loop
        r = client.post(f"/missions/{mission_id}/frames", headers=operator,
                        files={"image": ("f.png", png(seed=10 + seq), "image/png")},
                        data={"meta": meta(seq, x=40.0, y=40.0)})
        assert r.status_code == 201, r.text
    got = client.get(f"/environments/{env_id}", headers=operator).json()
    assert "broken.ckpt" in got["model_error"]
    assert client.get(f"/missions/{mission_id}/next-waypoint", headers=operator).status_code == 200


def test_checkpoint_error_stays_visible_when_no_model_was_held(
    client: TestClient, operator: Headers, db_session: Session, tmp_path: Any
) -> None:
    # Regression (issue 10, 1.6): one model() call with no previous model held recorded the error
    # and erased it on the way out; the error must stay until a model loads.
    env_id = client.post("/environments", json=TINY_ENV, headers=operator).json()["id"]
    broken = tmp_path / "broken.ckpt"
    broken.write_bytes(b"this is not a checkpoint")
    version = ModelVersion(environment_id=env_id, version=1, checkpoint_path=str(broken),
                           width="tiny")
    db_session.add(version)
    db_session.flush()
    env = db_session.get(Environment, env_id)
    assert env is not None
    env.current_model_id = version.id
    db_session.commit()
    runtime = client.app.state.runtime  # type: ignore[attr-defined]
    assert env_id not in runtime.model_errors
    got_version, model = runtime.model(db_session, env)  # exactly once
    assert got_version is None and model is not None  # the fixed-seed stand-in serves meanwhile
    assert "broken.ckpt" in runtime.model_errors[env_id]
    shown = client.get(f"/environments/{env_id}", headers=operator).json()
    assert "broken.ckpt" in shown["model_error"]
    # Once a model loads (here: the version is withdrawn), the error goes.
    env.current_model_id = None
    db_session.commit()
    assert runtime.model(db_session, env)[0] is None
    assert env_id not in runtime.model_errors
    assert client.get(f"/environments/{env_id}", headers=operator).json()["model_error"] is None
