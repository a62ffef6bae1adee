"""Synthetic world generator, save/load and the ISPRS Potsdam loader."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from mission_sim.world import (
    CLASS_COLORS,
    CLASS_NAMES,
    REAL_CLASSES,
    VOID,
    World,
    WorldError,
    generate_world,
    load_potsdam,
    load_world,
    save_world,
)
from mission_sim.world.potsdam import colours_to_ids


@pytest.fixture(scope="module")
def target() -> World:
    return generate_world(size=800, seed=0, style="target", resolution_m=0.3)


@pytest.fixture(scope="module")
def source() -> World:
    return generate_world(size=800, seed=0, style="source", resolution_m=0.3)


def test_classes_are_potsdams() -> None:
    assert VOID == 0
    assert CLASS_COLORS[1] == (255, 255, 255)
    assert CLASS_COLORS[2] == (0, 0, 255)
    assert CLASS_COLORS[5] == (255, 255, 0)
    assert set(CLASS_NAMES) == set(CLASS_COLORS) == {0, 1, 2, 3, 4, 5, 6}


def test_same_seed_gives_identical_bytes() -> None:
    a = generate_world(size=256, seed=7, resolution_m=0.5)
    b = generate_world(size=256, seed=7, resolution_m=0.5)
    assert a.rgb.tobytes() == b.rgb.tobytes()
    assert a.labels.tobytes() == b.labels.tobytes()
    c = generate_world(size=256, seed=8, resolution_m=0.5)
    assert a.rgb.tobytes() != c.rgb.tobytes()
    assert a.labels.tobytes() != c.labels.tobytes()


def test_world_shape_and_metadata(target: World) -> None:
    assert target.rgb.shape == (800, 800, 3) and target.rgb.dtype == np.uint8
    assert target.labels.shape == (800, 800) and target.labels.dtype == np.uint8
    assert target.resolution_m == 0.3
    assert target.width_m == pytest.approx(240.0)
    assert (target.style, target.seed) == ("target", 0)


def test_labels_only_hold_class_ids(target: World, source: World) -> None:
    for w in (target, source):
        assert int(w.labels.max()) <= 6
        mix = w.class_mix()
        assert sum(mix.values()) == pytest.approx(1.0)
        assert mix[VOID] == 0.0  # the generator labels every cell


@pytest.mark.parametrize("style", ["target", "source"])
def test_every_real_class_covers_two_percent(style: str, target: World, source: World) -> None:
    mix = (target if style == "target" else source).class_mix()
    for c in REAL_CLASSES:
        assert mix[c] >= 0.02, f"{CLASS_NAMES[c]} covers only {mix[c]:.3%}"


def test_source_and_target_differ_in_colour(target: World, source: World) -> None:
    mt = target.rgb.reshape(-1, 3).mean(axis=0)
    ms = source.rgb.reshape(-1, 3).mean(axis=0)
    # Warm cast in the source: red minus blue differs clearly between the styles.
    assert abs((mt[0] - mt[2]) - (ms[0] - ms[2])) > 8.0
    # Per-class colour differs too (the domain shift is not just a global tint).
    veg_t = target.rgb[target.labels == 3].mean(axis=0)
    veg_s = source.rgb[source.labels == 3].mean(axis=0)
    assert np.abs(veg_t - veg_s).max() > 10.0


def test_metric_scale_keeps_cars_car_sized(target: World) -> None:
    # Same seed, half the resolution: the car share stays similar as objects are in metres.
    coarse = generate_world(size=400, seed=0, resolution_m=0.6).class_mix()[5]
    assert 0.5 < coarse / target.class_mix()[5] < 2.0


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="style"):
        generate_world(size=64, seed=0, style="other")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="resolution_m"):
        generate_world(size=64, seed=0, resolution_m=0.0)
    with pytest.raises(ValueError, match="seed"):
        generate_world(size=64, seed=-1)


def test_save_load_round_trip(tmp_path: Path) -> None:
    w = generate_world(size=128, seed=2, style="source", resolution_m=0.5)
    meta = save_world(w, tmp_path / "w")
    for name in ("rgb.png", "labels.png", "preview.png", "world.json"):
        assert (tmp_path / "w" / name).is_file()
    assert meta["resolution_m"] == 0.5 and meta["style"] == "source"
    assert sum(meta["class_mix"].values()) == pytest.approx(1.0)
    back = load_world(tmp_path / "w")
    assert np.array_equal(back.rgb, w.rgb)
    assert np.array_equal(back.labels, w.labels)
    assert (back.resolution_m, back.style, back.seed) == (0.5, "source", 2)
    preview = cv2.imread(str(tmp_path / "w" / "preview.png"))[..., ::-1]
    lut = np.array([CLASS_COLORS[k] for k in range(7)], np.uint8)
    assert np.array_equal(preview, lut[w.labels])


def test_load_world_missing_file_names_it(tmp_path: Path) -> None:
    save_world(generate_world(size=64, seed=0, resolution_m=0.5), tmp_path)
    (tmp_path / "labels.png").unlink()
    with pytest.raises(WorldError, match=re.escape("labels.png")):
        load_world(tmp_path)


# ----------------------------------------------------------------------------- Potsdam
PALETTE = [c for k, c in CLASS_COLORS.items() if k != VOID]


def _write_tile(folder: Path, r: int, c: int, h: int = 6, w: int = 9) -> tuple[np.ndarray, ...]:
    """A constant-colour RGB tile and a striped colour label tile, Potsdam naming."""
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:] = (10 * r, 10 * c, 200)
    lab = np.zeros((h, w, 3), np.uint8)
    for col in range(w):
        lab[:, col] = PALETTE[(r + c + col) % len(PALETTE)]
    lab[0, 0] = (12, 34, 56)  # not a Potsdam colour
    assert cv2.imwrite(str(folder / f"top_potsdam_{r}_{c}_RGB.tif"), rgb[..., ::-1])
    assert cv2.imwrite(str(folder / f"top_potsdam_{r}_{c}_label.tif"), lab[..., ::-1])
    return rgb, lab


def test_potsdam_mosaic_and_label_mapping(tmp_path: Path) -> None:
    tiles = {(r, c): _write_tile(tmp_path, r, c) for r in (2, 3) for c in (10, 11, 12)}
    w = load_potsdam(tmp_path, rows=(2, 3), cols=(10, 11, 12), factor=1)
    assert w.rgb.shape == (12, 27, 3) and w.labels.shape == (12, 27)
    assert w.resolution_m == pytest.approx(0.05)
    # Tile (3, 11) sits at rows 6..12, cols 9..18, in RGB order (cv2's BGR undone).
    assert tuple(int(v) for v in w.rgb[7, 10]) == (30, 110, 200)
    _rgb, lab = tiles[(3, 11)]
    ids = w.labels[6:12, 9:18]
    assert ids[0, 0] == VOID  # the odd colour
    for col in range(1, 9):
        expect = 1 + (3 + 11 + col) % 6
        assert CLASS_COLORS[expect] == tuple(int(v) for v in lab[1, col])
        assert (ids[1:, col] == expect).all()


def test_potsdam_downsizes_by_factor(tmp_path: Path) -> None:
    tiles = {(r, c): _write_tile(tmp_path, r, c, h=6, w=9) for r in (2, 3) for c in (10, 11)}
    w = load_potsdam(tmp_path, rows=(2, 3), cols=(10, 11), factor=3)
    assert w.rgb.shape == (4, 6, 3)
    assert w.resolution_m == pytest.approx(0.15)
    assert tuple(int(v) for v in w.rgb[0, 0]) == (20, 100, 200)  # INTER_AREA of a flat tile
    # Nearest neighbour picks source cells (0, 3, 6, ...): exact ids, never blends.
    expect = np.vstack(
        [np.hstack([colours_to_ids(tiles[(r, c)][1][::3, ::3]) for c in (10, 11)]) for r in (2, 3)]
    )
    assert np.array_equal(w.labels, expect)


def test_potsdam_missing_tile_names_file(tmp_path: Path) -> None:
    _write_tile(tmp_path, 2, 10)
    with pytest.raises(WorldError, match=re.escape("top_potsdam_2_11_RGB.tif")):
        load_potsdam(tmp_path, rows=(2,), cols=(10, 11), factor=1)


def test_potsdam_corrupt_file_names_it(tmp_path: Path) -> None:
    _write_tile(tmp_path, 2, 10)
    (tmp_path / "top_potsdam_2_10_label.tif").write_bytes(b"this is not a tiff")
    with pytest.raises(WorldError, match=re.escape("top_potsdam_2_10_label.tif")):
        load_potsdam(tmp_path, rows=(2,), cols=(10,), factor=1)


def test_potsdam_tile_size_mismatch_names_file(tmp_path: Path) -> None:
    _write_tile(tmp_path, 2, 10, h=6, w=9)
    _write_tile(tmp_path, 2, 11, h=5, w=9)
    with pytest.raises(WorldError, match=re.escape("top_potsdam_2_11_RGB.tif")):
        load_potsdam(tmp_path, rows=(2,), cols=(10, 11), factor=1)
    _write_tile(tmp_path, 3, 10, h=6, w=8)
    with pytest.raises(WorldError, match=re.escape("top_potsdam_3_10_RGB.tif")):
        load_potsdam(tmp_path, rows=(2, 3), cols=(10,), factor=1)
