"""Materials and the two styles: palettes, layout statistics and lighting of the
`target` (mission) and `source` (pretraining) worlds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from mission_sim.world.model import F32, RGB

# --------------------------------------------------------------------------- materials
# Appearance-only material ids; textures are looked up per material, not per class,
# so two classes can share a material look (grey roof vs concrete) on purpose.
_GROUND, _ASPHALT, _PAVERS, _CONCRETE, _PAINT, _ROOF, _FLAT_ROOF, _GRASS = range(8)
_TREE_M, _CAR_M, _GLASS, _CONTAINER, _PILE, _WATER, _SOIL, _GRAVEL = range(8, 16)
_N_MAT: Final = 16


def _lut(values: dict[int, float]) -> F32:
    out = np.zeros(_N_MAT, np.float32)
    for k, v in values.items():
        out[k] = v
    return out


# Relative amplitude of the fine (~grain), medium (~clumps) and coarse (~patches)
# octaves, and of the coarse red/blue hue shift, per material.
_TEX_FINE = _lut(
    {_GROUND: 0.08, _ASPHALT: 0.10, _PAVERS: 0.12, _CONCRETE: 0.06, _PAINT: 0.04, _ROOF: 0.09,
     _FLAT_ROOF: 0.07, _GRASS: 0.10, _TREE_M: 0.14, _CAR_M: 0.03, _GLASS: 0.05,
     _CONTAINER: 0.05, _PILE: 0.14, _WATER: 0.03, _SOIL: 0.12, _GRAVEL: 0.16}
)  # fmt: skip
_TEX_MED = _lut(
    {_GROUND: 0.08, _ASPHALT: 0.05, _PAVERS: 0.05, _CONCRETE: 0.06, _PAINT: 0.02, _ROOF: 0.05,
     _FLAT_ROOF: 0.08, _GRASS: 0.10, _TREE_M: 0.22, _CAR_M: 0.02, _GLASS: 0.02,
     _CONTAINER: 0.04, _PILE: 0.15, _WATER: 0.04, _SOIL: 0.12, _GRAVEL: 0.10}
)  # fmt: skip
_TEX_COARSE = _lut(
    {_GROUND: 0.10, _ASPHALT: 0.08, _PAVERS: 0.06, _CONCRETE: 0.09, _PAINT: 0.02, _ROOF: 0.06,
     _FLAT_ROOF: 0.10, _GRASS: 0.14, _TREE_M: 0.10, _CAR_M: 0.0, _GLASS: 0.0,
     _CONTAINER: 0.03, _PILE: 0.10, _WATER: 0.05, _SOIL: 0.12, _GRAVEL: 0.10}
)  # fmt: skip
_TEX_HUE = _lut(
    {_GROUND: 0.06, _ASPHALT: 0.02, _PAVERS: 0.04, _CONCRETE: 0.02, _ROOF: 0.04,
     _FLAT_ROOF: 0.03, _GRASS: 0.10, _TREE_M: 0.08, _PILE: 0.05, _WATER: 0.04, _SOIL: 0.06,
     _GRAVEL: 0.04}
)  # fmt: skip

_RESIDENTIAL, _PERIMETER, _PARK, _PARKING, _INDUSTRIAL = (
    "residential",
    "perimeter",
    "park",
    "parking",
    "industrial",
)
_BLOCK_TYPES: Final = (_RESIDENTIAL, _PERIMETER, _PARK, _PARKING, _INDUSTRIAL)


@dataclass(frozen=True)
class _Style:
    """Layout statistics, palettes and lighting of one style."""

    block_m: tuple[float, float]
    street_m: tuple[float, float]
    sidewalk_m: tuple[float, float]
    drop_edge: float
    node_jitter_m: float
    slant: float
    arterials: int
    arterial_m: tuple[float, float]
    block_weights: tuple[float, float, float, float, float]
    street_tree_p: float
    street_parking_p: float
    parking_gap_m: tuple[float, float]
    lot_occupancy: tuple[float, float]
    garden_trees: float
    park_m2_per_tree: float
    house_w_m: tuple[float, float]
    gable_p: float
    asphalt: tuple[RGB, ...]
    pavers: tuple[RGB, ...]
    concrete: tuple[RGB, ...]
    roof: tuple[RGB, ...]
    flat_roof: tuple[RGB, ...]
    grass: tuple[RGB, ...]
    tree: tuple[RGB, ...]
    car: tuple[RGB, ...]
    container: tuple[RGB, ...]
    pile: tuple[RGB, ...]
    water: tuple[RGB, ...]
    soil: tuple[RGB, ...]
    sports: tuple[RGB, ...]
    pool: tuple[RGB, ...]
    sun_az_deg: tuple[float, float]
    sun_el_deg: tuple[float, float]
    gains: tuple[float, float, float]
    haze: tuple[float, float, float]
    contrast: float
    shadow_strength: tuple[float, float, float]
    illum_amp: float
    noise_sigma: float
    blur_px: float
    # What makes a world hard as real orthomosaics are (the `bench` style; the defaults leave
    # the older styles' bytes unchanged): car lengths (vans to small cars; None: 4.5 m ± 8 %),
    # patches of dry and shaded vegetation (the share of vegetation turned towards straw or
    # dark, at about 40 m), and cloud shadows across every boundary (darkening, and the
    # share of the area under cloud).
    car_length_m: tuple[float, float] | None = None
    veg_dry: float = 0.0
    veg_dry_colour: RGB = (150, 136, 92)
    cloud_dark: float = 0.0
    cloud_cover: float = 0.0
    # The long tail of looks inside a class (mission_sim/world/details.py): one detail per
    # this many m² of building, impervious surface and low vegetation (0: none).
    details_m2: float = 0.0


# Palettes overlap across classes on purpose: grey roofs ~ concrete, light crowns ~
# grass, containers ~ cars/roofs, sand piles ~ pavers, water ~ dark crowns/shadow.
_TARGET = _Style(
    block_m=(70.0, 115.0),
    street_m=(6.0, 9.0),
    sidewalk_m=(1.5, 2.6),
    drop_edge=0.15,
    node_jitter_m=3.0,
    slant=0.06,
    arterials=1,
    arterial_m=(10.0, 13.0),
    block_weights=(0.30, 0.32, 0.12, 0.06, 0.20),
    street_tree_p=0.6,
    street_parking_p=0.75,
    parking_gap_m=(0.6, 3.5),
    lot_occupancy=(0.6, 0.95),
    garden_trees=1.1,
    park_m2_per_tree=110.0,
    house_w_m=(10.0, 17.0),
    gable_p=0.7,
    asphalt=((92, 94, 96), (110, 110, 108), (78, 80, 84), (125, 123, 118)),
    pavers=((165, 160, 150), (185, 178, 166), (140, 136, 130), (168, 142, 128)),
    concrete=((172, 172, 168), (196, 194, 186), (150, 150, 146)),
    roof=(
        (160, 86, 66), (138, 72, 58), (118, 92, 78), (86, 86, 92), (150, 150, 148),
        (176, 172, 164), (96, 118, 72), (120, 64, 56),
    ),
    flat_roof=(
        (150, 150, 148), (182, 182, 178), (112, 112, 114), (150, 140, 124), (205, 205, 200),
        (98, 120, 74), (128, 126, 120),
    ),
    grass=((104, 134, 70), (120, 144, 80), (138, 148, 92), (94, 118, 64), (150, 150, 104)),
    tree=(
        (62, 86, 46), (76, 102, 56), (100, 128, 70), (50, 70, 42), (112, 126, 76),
        (88, 62, 56), (70, 96, 60),
    ),
    car=(
        (222, 222, 220), (172, 174, 176), (36, 36, 40), (82, 84, 88), (160, 34, 32),
        (42, 62, 122), (142, 140, 132), (52, 82, 62), (120, 20, 24),
    ),
    container=(
        (168, 62, 42), (52, 82, 140), (140, 140, 140), (88, 110, 78), (200, 200, 196),
        (180, 140, 60),
    ),
    pile=((190, 176, 142), (122, 118, 112), (92, 78, 62), (44, 44, 46), (160, 150, 134)),
    water=((56, 72, 66), (46, 62, 70), (70, 86, 72)),
    soil=((132, 112, 84), (150, 128, 98), (112, 96, 76)),
    sports=((170, 92, 62), (150, 72, 60), (86, 128, 72), (64, 92, 128), (120, 120, 116)),
    pool=((92, 168, 178), (60, 120, 150), (70, 90, 96)),
    sun_az_deg=(135.0, 165.0),
    sun_el_deg=(42.0, 55.0),
    gains=(1.0, 1.0, 1.0),
    haze=(4.0, 5.0, 7.0),
    contrast=1.0,
    shadow_strength=(0.52, 0.50, 0.44),
    illum_amp=0.07,
    noise_sigma=3.0,
    blur_px=0.7,
)  # fmt: skip

# Another town: smaller blocks, narrower streets, more houses and halls, fewer trees,
# warmer roofs and dry grass, low western sun with long shadows, warm colour cast.
_SOURCE = _Style(
    block_m=(55.0, 95.0),
    street_m=(5.0, 8.0),
    sidewalk_m=(1.2, 2.2),
    drop_edge=0.08,
    node_jitter_m=1.5,
    slant=0.03,
    arterials=2,
    arterial_m=(8.0, 11.0),
    block_weights=(0.46, 0.14, 0.10, 0.08, 0.22),
    street_tree_p=0.35,
    street_parking_p=0.85,
    parking_gap_m=(0.5, 2.5),
    lot_occupancy=(0.7, 0.98),
    garden_trees=0.6,
    park_m2_per_tree=170.0,
    house_w_m=(8.0, 12.0),
    gable_p=0.9,
    asphalt=((64, 66, 74), (80, 80, 88), (56, 58, 64)),
    pavers=((196, 180, 150), (210, 196, 168), (176, 150, 118)),
    concrete=((200, 196, 184), (220, 214, 200), (176, 172, 162)),
    roof=(
        (196, 92, 52), (176, 112, 72), (150, 66, 40), (110, 70, 52), (206, 126, 80),
        (126, 126, 132),
    ),
    flat_roof=((196, 190, 176), (160, 154, 146), (222, 218, 206), (136, 118, 100)),
    grass=((152, 156, 82), (172, 162, 92), (132, 146, 70), (186, 172, 110)),
    tree=((42, 72, 52), (56, 88, 62), (36, 60, 48), (80, 104, 62)),
    car=(
        (230, 230, 226), (190, 190, 192), (30, 30, 34), (190, 40, 30), (30, 70, 150),
        (210, 180, 60), (100, 100, 104),
    ),
    container=((200, 80, 40), (40, 100, 170), (210, 170, 50), (150, 150, 150)),
    pile=((214, 190, 146), (150, 140, 126), (110, 86, 62)),
    water=((40, 70, 90), (50, 84, 96)),
    soil=((170, 134, 92), (186, 150, 104)),
    sports=((196, 100, 56), (120, 150, 70), (70, 110, 160)),
    pool=((80, 180, 200), (60, 140, 180)),
    sun_az_deg=(230.0, 260.0),
    sun_el_deg=(28.0, 36.0),
    gains=(1.08, 1.0, 0.88),
    haze=(10.0, 8.0, 4.0),
    contrast=1.12,
    shadow_strength=(0.62, 0.58, 0.48),
    illum_amp=0.10,
    noise_sigma=4.0,
    blur_px=0.5,
)  # fmt: skip

# The benchmark world (harder, as a city orthomosaic is): several looks per class that
# overlap across classes (moss-green and grey roofs, grey flat roofs like pavement, dark
# lawns and light crowns, dry grass like soil), rare cars of many sizes and mostly grey,
# a low sun with long shadows, cloud shadows, dry patches, and a soft lens (boundary
# pixels mix their neighbours' colours while the labels stay crisp).
_BENCH = _Style(
    block_m=(65.0, 120.0),
    street_m=(6.0, 9.5),
    sidewalk_m=(1.5, 3.0),
    drop_edge=0.15,
    node_jitter_m=3.5,
    slant=0.08,
    arterials=1,
    arterial_m=(10.0, 13.0),
    block_weights=(0.34, 0.34, 0.12, 0.04, 0.16),
    street_tree_p=0.65,
    street_parking_p=0.3,
    parking_gap_m=(3.0, 14.0),
    lot_occupancy=(0.2, 0.55),
    garden_trees=1.2,
    park_m2_per_tree=90.0,
    house_w_m=(9.0, 18.0),
    gable_p=0.6,
    asphalt=((92, 94, 96), (110, 110, 108), (70, 72, 76), (128, 126, 120), (100, 98, 92)),
    pavers=((150, 148, 142), (176, 170, 160), (132, 130, 126), (160, 138, 124), (120, 122, 120)),
    concrete=((160, 160, 156), (186, 184, 178), (138, 138, 136), (122, 124, 124)),
    roof=(
        (160, 86, 66), (138, 72, 58), (118, 92, 78), (86, 86, 92), (150, 150, 148),
        (176, 172, 164), (96, 118, 72), (120, 64, 56), (72, 96, 62), (104, 104, 102),
        (150, 122, 96),
    ),
    flat_roof=(
        (150, 150, 148), (176, 174, 168), (112, 112, 114), (150, 140, 124), (196, 196, 190),
        (98, 120, 74), (128, 126, 120), (96, 96, 94), (84, 104, 66), (140, 130, 110),
    ),
    grass=(
        (104, 134, 70), (120, 144, 80), (138, 148, 92), (94, 118, 64), (150, 150, 104),
        (72, 98, 52), (84, 108, 62), (160, 150, 108),
    ),
    tree=(
        (62, 86, 46), (76, 102, 56), (100, 128, 70), (50, 70, 42), (112, 126, 76),
        (88, 62, 56), (70, 96, 60), (118, 138, 78), (128, 104, 64), (104, 122, 72),
    ),
    car=(
        (222, 222, 220), (172, 174, 176), (36, 36, 40), (82, 84, 88), (160, 34, 32),
        (42, 62, 122), (142, 140, 132), (52, 82, 62), (120, 20, 24), (112, 112, 110),
        (200, 200, 196), (60, 60, 64), (150, 130, 100),
    ),
    container=(
        (168, 62, 42), (52, 82, 140), (140, 140, 140), (88, 110, 78), (200, 200, 196),
        (180, 140, 60), (110, 110, 108),
    ),
    pile=((190, 176, 142), (122, 118, 112), (92, 78, 62), (44, 44, 46), (160, 150, 134),
          (118, 126, 84)),
    water=((56, 72, 66), (46, 62, 70), (70, 86, 72)),
    soil=((132, 112, 84), (150, 128, 98), (112, 96, 76), (128, 124, 90)),
    sports=((170, 92, 62), (150, 72, 60), (86, 128, 72), (64, 92, 128), (120, 120, 116)),
    pool=((92, 168, 178), (60, 120, 150), (70, 90, 96)),
    sun_az_deg=(120.0, 240.0),
    sun_el_deg=(30.0, 42.0),
    gains=(1.0, 1.0, 1.0),
    haze=(6.0, 7.0, 9.0),
    contrast=0.95,
    shadow_strength=(0.58, 0.56, 0.50),
    illum_amp=0.10,
    noise_sigma=4.0,
    blur_px=1.3,
    car_length_m=(3.4, 6.2),
    veg_dry=0.35,
    cloud_dark=0.35,
    cloud_cover=0.3,
    details_m2=80.0,
)  # fmt: skip

_STYLES: Final[dict[str, _Style]] = {"target": _TARGET, "source": _SOURCE, "bench": _BENCH}
_STYLE_IDS: Final[dict[str, int]] = {"target": 1, "source": 2, "bench": 3}
