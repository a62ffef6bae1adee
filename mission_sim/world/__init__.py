"""Worlds the simulated UAV flies over: synthetic orthomosaics and ISPRS Potsdam."""

from mission_sim.world.classes import (
    BUILDING,
    CAR,
    CLASS_COLORS,
    CLASS_NAMES,
    CLUTTER,
    IMPERVIOUS,
    LOW_VEGETATION,
    NUM_CLASSES,
    REAL_CLASSES,
    TREE,
    VOID,
)
from mission_sim.world.model import StyleName, World, WorldError, colorize, load_world, save_world
from mission_sim.world.potsdam import load_potsdam
from mission_sim.world.synthetic import generate_world

__all__ = [
    "BUILDING",
    "CAR",
    "CLASS_COLORS",
    "CLASS_NAMES",
    "CLUTTER",
    "IMPERVIOUS",
    "LOW_VEGETATION",
    "NUM_CLASSES",
    "REAL_CLASSES",
    "TREE",
    "VOID",
    "StyleName",
    "World",
    "WorldError",
    "colorize",
    "generate_world",
    "load_potsdam",
    "load_world",
    "save_world",
]
