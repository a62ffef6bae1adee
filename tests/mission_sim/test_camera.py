"""Nadir camera geometry (the README's Conventions) and in-between capture points."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission_sim.camera import Camera, footprint_side_m, footprint_window, in_between_points
from mission_sim.world import World


def _grid_world(h: int, w: int, res: float) -> World:
    """A world whose pixels encode their own position, so crops are checkable."""
    rows, cols = np.mgrid[0:h, 0:w]
    rgb = np.stack([rows % 256, cols % 256, (rows // 256) * 16 + cols // 256], -1)
    labels = ((rows // 7 + cols // 5) % 7).astype(np.uint8)
    return World(rgb=rgb.astype(np.uint8), labels=labels, resolution_m=res, style="grid")


def test_reference_pose_window() -> None:
    # Paper setup: 30 m altitude, 45 deg half FOV, 0.15 m cells -> a 400-cell footprint.
    assert footprint_side_m(30.0, 45.0) == pytest.approx(60.0)
    assert footprint_window(30.0, 30.0, 30.0, 45.0, 0.15) == (0, 0, 400)
    assert footprint_window(100.0, 45.0, 30.0, 45.0, 0.15) == (100, 467, 400)


def test_capture_crops_the_known_window() -> None:
    world = _grid_world(300, 400, 0.5)
    cam = Camera(camera_px=40, half_fov_deg=45.0)
    # z = 10 m -> 20 m footprint -> 40 cells; centre (60, 50) m -> col0 100, row0 80.
    rgb, lab = cam.capture(world, 60.0, 50.0, 10.0)
    assert cam.window(world, 60.0, 50.0, 10.0) == (80, 100, 40)
    assert np.array_equal(rgb, world.rgb[80:120, 100:140])
    assert np.array_equal(lab, world.labels[80:120, 100:140])


def test_capture_resizes_area_for_rgb_nearest_for_labels() -> None:
    world = _grid_world(300, 400, 0.5)
    cam = Camera(camera_px=16, half_fov_deg=45.0)
    rgb, lab = cam.capture(world, 60.0, 50.0, 10.0)
    crop_rgb, crop_lab = world.rgb[80:120, 100:140], world.labels[80:120, 100:140]
    assert rgb.shape == (16, 16, 3) and lab.shape == (16, 16)
    assert rgb.dtype == np.uint8 and lab.dtype == np.uint8
    assert np.array_equal(rgb, cv2.resize(crop_rgb, (16, 16), interpolation=cv2.INTER_AREA))
    assert np.array_equal(lab, cv2.resize(crop_lab, (16, 16), interpolation=cv2.INTER_NEAREST))
    assert set(np.unique(lab)) <= set(np.unique(crop_lab))


def test_footprint_outside_world_names_pose() -> None:
    world = _grid_world(100, 100, 0.5)
    cam = Camera(camera_px=20, half_fov_deg=45.0)
    with pytest.raises(ValueError, match=r"x=2\.0, y=25\.0, z=10\.0"):
        cam.capture(world, 2.0, 25.0, 10.0)
    with pytest.raises(ValueError, match="outside"):
        cam.capture(world, 25.0, 45.0, 10.0)


def test_invalid_parameters() -> None:
    with pytest.raises(ValueError):
        Camera(camera_px=0, half_fov_deg=45.0)
    with pytest.raises(ValueError):
        Camera(camera_px=10, half_fov_deg=90.0)
    with pytest.raises(ValueError, match="altitude"):
        footprint_window(1.0, 1.0, 0.0, 45.0, 0.15)


@settings(max_examples=100, deadline=None)
@given(
    x=st.floats(0.0, 200.0),
    y=st.floats(0.0, 150.0),
    z=st.floats(1.0, 60.0),
    fov=st.floats(10.0, 70.0),
    res=st.sampled_from([0.15, 0.3, 0.5]),
)
def test_window_matches_conventions(x: float, y: float, z: float, fov: float, res: float) -> None:
    row0, col0, side = footprint_window(x, y, z, fov, res)
    s = 2 * z * math.tan(math.radians(fov))
    assert side == round(s / res)
    assert col0 == round(x / res - side / 2)
    assert row0 == round(y / res - side / 2)
    # The window is centred on the pose within one cell.
    assert abs((col0 + side / 2) * res - x) <= res
    assert abs((row0 + side / 2) * res - y) <= res


@settings(max_examples=60, deadline=None)
@given(x=st.floats(0.0, 50.0), y=st.floats(0.0, 50.0), z=st.floats(2.0, 20.0))
def test_capture_inside_iff_window_inside(x: float, y: float, z: float) -> None:
    world = _grid_world(100, 100, 0.5)
    cam = Camera(camera_px=12, half_fov_deg=30.0)
    row0, col0, side = footprint_window(x, y, z, 30.0, 0.5)
    inside = row0 >= 0 and col0 >= 0 and row0 + side <= 100 and col0 + side <= 100
    if inside:
        rgb, lab = cam.capture(world, x, y, z)
        assert rgb.shape == (12, 12, 3) and lab.shape == (12, 12)
    else:
        with pytest.raises(ValueError, match="outside"):
            cam.capture(world, x, y, z)


def test_in_between_points_examples() -> None:
    assert in_between_points((0.0, 0.0), (50.0, 0.0), 20.0) == [(20.0, 0.0), (40.0, 0.0)]
    assert in_between_points((0.0, 0.0), (40.0, 0.0), 20.0) == [(20.0, 0.0)]
    assert in_between_points((0.0, 0.0), (20.0, 0.0), 20.0) == []
    assert in_between_points((5.0, 5.0), (5.0, 5.0), 20.0) == []
    pts = in_between_points((10.0, 10.0), (10.0, 60.0), 20.0)
    assert pts == [(10.0, 30.0), (10.0, 50.0)]
    with pytest.raises(ValueError, match="spacing"):
        in_between_points((0.0, 0.0), (1.0, 0.0), 0.0)


@settings(max_examples=100, deadline=None)
@given(
    sx=st.floats(-300, 300),
    sy=st.floats(-300, 300),
    ex=st.floats(-300, 300),
    ey=st.floats(-300, 300),
    spacing=st.floats(2.0, 100.0),
)
def test_in_between_spacing(sx: float, sy: float, ex: float, ey: float, spacing: float) -> None:
    pts = in_between_points((sx, sy), (ex, ey), spacing)
    length = math.hypot(ex - sx, ey - sy)
    # Every multiple of the spacing short of the end, and no more.
    assert len(pts) * spacing < length or not pts
    assert (len(pts) + 1) * spacing >= length - 1e-6
    prev = (sx, sy)
    for k, p in enumerate(pts, start=1):
        assert math.isclose(math.hypot(p[0] - sx, p[1] - sy), k * spacing, abs_tol=1e-6)
        assert math.isclose(math.hypot(p[0] - prev[0], p[1] - prev[1]), spacing, abs_tol=1e-6)
        assert math.hypot(ex - p[0], ey - p[1]) > 0  # end point excluded
        prev = p
