"""ISPRS Potsdam class ids, names and label colours (the README's Conventions)."""

from __future__ import annotations

from typing import Final

VOID: Final = 0
IMPERVIOUS: Final = 1
BUILDING: Final = 2
LOW_VEGETATION: Final = 3
TREE: Final = 4
CAR: Final = 5
CLUTTER: Final = 6

NUM_CLASSES: Final = 7
REAL_CLASSES: Final[tuple[int, ...]] = (1, 2, 3, 4, 5, 6)

CLASS_NAMES: Final[dict[int, str]] = {
    VOID: "void",
    IMPERVIOUS: "impervious",
    BUILDING: "building",
    LOW_VEGETATION: "low_vegetation",
    TREE: "tree",
    CAR: "car",
    CLUTTER: "clutter",
}

# RGB (not BGR) label colours of the Potsdam ground truth.
CLASS_COLORS: Final[dict[int, tuple[int, int, int]]] = {
    VOID: (0, 0, 0),
    IMPERVIOUS: (255, 255, 255),
    BUILDING: (0, 0, 255),
    LOW_VEGETATION: (0, 255, 255),
    TREE: (0, 255, 0),
    CAR: (255, 255, 0),
    CLUTTER: (255, 0, 0),
}
