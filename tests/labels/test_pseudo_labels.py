"""Pseudo labels rendered from the map (§III-D): on the chosen pixels they are the map's
argmax over the frame's footprint, drawn from the lowest-uncertainty share, never void."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core.models import Environment, Frame
from service.labels.pseudo import PseudoSpec, render_pseudo_labels
from service.maps.semantic_map import _P_MAX, _P_MIN, footprint_window
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.maps import fuse_independently, readme_window

Headers = dict[str, str]


def _area_with_frames(client: TestClient, headers: Headers) -> int:
    env = client.post("/environments", json=TINY_ENV, headers=headers).json()
    mission = client.post(f"/environments/{env['id']}/missions", json=TINY_MISSION,
                          headers=headers).json()
    for seq, (x, y, kind) in enumerate([(14.4, 14.4, "waypoint"), (30.0, 20.0, "in_between"),
                                        (45.0, 26.0, "in_between"), (60.0, 30.0, "waypoint")]):
        r = client.post(f"/missions/{mission['id']}/frames", headers=headers,
                        files={"image": ("f.png", png(seed=seq), "image/png")},
                        data={"meta": meta(seq, x=x, y=y, kind=kind)})
        assert r.status_code == 201, r.text
    return int(env["id"])


def test_pseudo_labels_are_the_map_argmax_on_low_uncertainty_pixels(
    client: TestClient, operator: Headers, db_session: Session
) -> None:
    env_id = _area_with_frames(client, operator)
    runtime = client.app.state.runtime  # type: ignore[attr-defined]
    env = db_session.get(Environment, env_id)
    assert env is not None
    area = runtime.areas[env_id]
    spec = PseudoSpec("uncertainty_random", alpha=30, beta=0.1, seed=0)
    labels = render_pseudo_labels(runtime.sessions, env, area, spec)
    in_between = db_session.scalars(
        select(Frame).where(Frame.kind == "in_between").order_by(Frame.id)).all()
    assert [p.frame_id for p in labels] == [f.id for f in in_between]
    # The expectation is computed without the service's fusion, footprint or render code.
    _version, model = runtime.model(db_session, env)
    truth = fuse_independently(db_session, env_id, model, runtime.profile.mc_samples,
                               area.map.shape, len(env.classes), (_P_MIN, _P_MAX))
    argmax, margin = truth.real_argmax()
    for pseudo, frame in zip(labels, in_between, strict=True):
        assert len(pseudo.pixels) == 30
        row0, col0, side = readme_window(frame.x, frame.y, frame.z, 45.0, env.resolution_m)
        assert side == frame.width_px  # one image pixel is one cell in this profile
        rows, cols, classes = pseudo.pixels.T
        clear = margin[row0 + rows, col0 + cols] > 0.01  # not a fixed-point near-tie
        assert clear.mean() > 0.8
        np.testing.assert_array_equal(classes[clear], argmax[row0 + rows, col0 + cols][clear])
        assert (classes != env.void_id).all()
        # drawn from the β = 10 % lowest-uncertainty pixels of the footprint
        uncertainty = truth.uncertainty[row0:row0 + side, col0:col0 + side]
        threshold = np.quantile(uncertainty, 0.1)
        assert (uncertainty[rows, cols] <= threshold + 1e-5).all()


def test_no_pseudo_labels_for_strategy_none(
    client: TestClient, operator: Headers, db_session: Session
) -> None:
    env_id = _area_with_frames(client, operator)
    runtime = client.app.state.runtime  # type: ignore[attr-defined]
    env = db_session.get(Environment, env_id)
    assert env is not None
    assert render_pseudo_labels(runtime.sessions, env, runtime.areas[env_id],
                                PseudoSpec("none", 30, 0.1, 0)) == []


def test_dist_align_sets_its_thresholds_on_the_waypoint_frames_and_keeps_all_below(
    client: TestClient, operator: Headers, db_session: Session
) -> None:
    # As the reference: the per-class thresholds come from the map over the human-labelled
    # waypoint frames (n_k = floor(α * n_waypoints * f_k), f from the dense validation labels),
    # and every pixel of an in-between frame below its class's threshold is kept, no cap.
    from service.core.images import encode_png

    env_id = _area_with_frames(client, operator)
    runtime = client.app.state.runtime  # type: ignore[attr-defined]
    env = db_session.get(Environment, env_id)
    assert env is not None
    area = runtime.areas[env_id]
    spec = PseudoSpec("dist_align", alpha=30, beta=0.1, seed=0)
    # No validation labels yet: the β lowest-uncertainty draw, α per image.
    assert [len(p.pixels) for p in render_pseudo_labels(runtime.sessions, env, area, spec)] == [
        30, 30]

    def rendered(kind: str) -> list[tuple[np.ndarray, np.ndarray]]:
        frames = db_session.scalars(
            select(Frame).where(Frame.kind == kind).order_by(Frame.id)).all()
        return [area.map.render(footprint_window(f.x, f.y, f.z, 45.0, env.resolution_m),
                                f.width_px, real_classes_only=True)[:2] for f in frames]

    waypoints, in_between = rendered("waypoint"), rendered("in_between")
    assert len(waypoints) == 2 and len(in_between) == 2
    classes, counts = np.unique(np.concatenate([lab.ravel() for lab, _ in in_between]),
                                return_counts=True)
    c = int(classes[np.argmax(counts)])  # the class the map shows most in these footprints
    # Validation labels: three quarters class c, one quarter void (void never counts): f_c = 1.
    val = np.full((48, 48), c, np.uint8)
    val[:12] = env.void_id
    r = client.post(f"/environments/{env_id}/evaluation-images", headers=operator,
                    files={"image": ("i.png", png(seed=99), "image/png"),
                           "labels": ("l.png", encode_png(val, rgb=False), "image/png")},
                    data={"split": "val"})
    assert r.status_code == 201, r.text
    u_c = np.sort(np.concatenate([u[lab == c] for lab, u in waypoints]))
    u_own = np.sort(np.concatenate([u[lab == c] for lab, u in in_between]))
    differs = False
    # The tiny model is sure of itself: most rendered uncertainties are exactly 0, so only an α
    # past the zeros (2 * 1700 of 4608 pixels) puts the threshold where the frames differ.
    for alpha in (30, 1700):
        got = render_pseudo_labels(runtime.sessions, env, area,
                                   PseudoSpec("dist_align", alpha=alpha, beta=0.1, seed=0))
        assert all((p.pixels[:, 2] == c).all() for p in got)  # no class the val labels lack
        # The threshold: the (α * 2)-th least uncertain class-c pixel of the two waypoints.
        assert u_c.size > 2 * alpha
        threshold = u_c[2 * alpha - 1]
        expected = [int(((lab == c) & (u <= threshold)).sum()) for lab, u in in_between]
        assert [len(p.pixels) for p in got] == expected
        if alpha == 30:
            assert max(expected) > alpha  # what a cap at α per image would have cut
        # Thresholds set over the in-between frames themselves would keep other counts.
        own = [int(((lab == c) & (u <= u_own[2 * alpha - 1])).sum()) for lab, u in in_between]
        differs |= own != expected
    assert differs
