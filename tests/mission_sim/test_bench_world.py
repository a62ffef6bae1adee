"""The benchmark world style (several looks per class, rare cars, cloud shadows, dry patches,
a soft lens) and the oblique street-taxonomy views that stand in for Cityscapes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mission_sim.world.measures import colour_only_miou
from mission_sim.world import CAR, REAL_CLASSES, World, generate_world, styles
from mission_sim.world.classes import BUILDING, IMPERVIOUS, LOW_VEGETATION, TREE
from mission_sim.world.oblique import (
    STREET_CLASSES,
    ObliqueCamera,
    oblique_view,
    random_camera,
    street_class_table,
)


@pytest.fixture(scope="module")
def bench() -> World:
    return generate_world(size=800, seed=0, style="bench", resolution_m=0.3)


@pytest.fixture(scope="module")
def target() -> World:
    return generate_world(size=800, seed=0, style="target", resolution_m=0.3)


def test_bench_is_seeded_and_differs_from_target() -> None:
    a = generate_world(size=256, seed=4, style="bench", resolution_m=0.5)
    b = generate_world(size=256, seed=4, style="bench", resolution_m=0.5)
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.labels.tobytes() == b.labels.tobytes()
    other = generate_world(size=256, seed=4, style="target", resolution_m=0.5)
    assert a.labels.tobytes() != other.labels.tobytes()


def test_bench_has_rare_cars_and_every_class(bench: World, target: World) -> None:
    mix = bench.class_mix()
    assert 0.003 < mix[CAR] < 0.035 < target.class_mix()[CAR]  # Potsdam: 1.7 %
    assert all(mix[c] >= 0.01 for c in REAL_CLASSES)


def test_colour_alone_tells_bench_classes_apart_worse(bench: World, target: World) -> None:
    assert colour_only_miou(bench)[0] < colour_only_miou(target)[0] - 0.03


def test_bench_edges_are_soft_where_labels_are_crisp(bench: World, target: World) -> None:
    """Across a label boundary the image changes over more pixels (mixed pixels)."""

    def edge_sharpness(world: World) -> float:
        grey = world.rgb.astype(np.float32).mean(axis=2)
        step = np.abs(np.diff(grey, axis=1))
        boundary = np.diff(world.labels.astype(np.int16), axis=1) != 0
        return float(step[boundary].mean() / step[~boundary].mean())

    assert edge_sharpness(bench) < edge_sharpness(target)


def test_bench_details_change_each_host_look_and_no_label(
    bench: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Solar panels, markings, shrubs and the like repaint a few per cent of building,
    impervious and low vegetation with other classes' looks; the label map is exactly the
    one drawn without them, and the other classes' pixels keep their looks (but for the
    shadows the new shrubs cast)."""
    plain = dataclasses.replace(styles._STYLES["bench"], details_m2=0.0)
    monkeypatch.setitem(styles._STYLES, "bench", plain)
    without = generate_world(size=800, seed=0, style="bench", resolution_m=0.3)
    assert without.labels.tobytes() == bench.labels.tobytes()
    changed = np.abs(bench.rgb.astype(np.int16) - without.rgb).max(axis=2) > 40
    for host in (BUILDING, IMPERVIOUS, LOW_VEGETATION):
        assert 0.01 < changed[bench.labels == host].mean() < 0.25, host
    assert changed[bench.labels == TREE].mean() < 0.02


def test_an_oblique_camera_sees_sky_above_and_ground_below(target: World) -> None:
    camera = ObliqueCamera(x_m=120.0, y_m=120.0, height_m=20.0, tilt_deg=70.0, heading_deg=0.0)
    rgb, labels = oblique_view(target, camera, 64)
    assert rgb.shape == (64, 64, 3) and labels.shape == (64, 64)
    sky = dict((name, i) for i, name in STREET_CLASSES)["sky"]
    assert (labels[0] == sky).all() and not (labels[-1] == sky).any()
    assert set(np.unique(labels)) <= {i for i, _ in STREET_CLASSES}
    # The ground just below the camera is the world's (heading north: it lies straight down).
    nadir = ObliqueCamera(x_m=120.0, y_m=120.0, height_m=20.0, tilt_deg=0.0, heading_deg=0.0,
                          half_fov_deg=5.0)  # fmt: skip
    rgb0, _ = oblique_view(target, nadir, 8)
    centre = target.rgb[398:402, 398:402].reshape(-1, 3).mean(axis=0)
    assert np.abs(rgb0[3:5, 3:5].reshape(-1, 3).mean(axis=0) - centre).max() < 40


def test_random_cameras_are_seeded_and_the_table_maps_nothing(target: World) -> None:
    a = random_camera(target, np.random.default_rng(1))
    assert a == random_camera(target, np.random.default_rng(1))
    assert 45.0 <= a.tilt_deg <= 70.0
    table = street_class_table()
    assert all(entry["area"] is None for entry in table["classes"])  # type: ignore[attr-defined]
