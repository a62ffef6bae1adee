"""Shared helpers for the issue-10 investigation (quick profile, world seed 7)."""
from __future__ import annotations

import math
import pickle
import time
from pathlib import Path

import numpy as np
import torch

from mission_sim.world import generate_world
from service.learning.data import LabelledImage
from service.profiles import PROFILES

P = PROFILES["quick"]
OUT = Path(__file__).resolve().parent / "out"
OUT.mkdir(exist_ok=True)
K = 7
VOID = 0
NAMES = {1: "impervious", 2: "building", 3: "lowveg", 4: "tree", 5: "car", 6: "clutter"}


def target_world():
    cache = OUT / "target.pkl"
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    w = generate_world(size=P.world_size_px, seed=P.world_seed, style="target",
                       resolution_m=P.resolution_m)
    cache.write_bytes(pickle.dumps(w))
    return w


def crops(world, n, px, cols, seed):
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, world.labels.shape[0] - px + 1, n)
    starts = rng.integers(cols[0], cols[1] - px + 1, n)
    return [LabelledImage(rgb=np.ascontiguousarray(world.rgb[r:r + px, c:c + px]),
                          mask=np.ascontiguousarray(world.labels[r:r + px, c:c + px]))
            for r, c in zip(rows, starts, strict=True)]


def class_share(labels, classes=range(1, 7)):
    lab = np.asarray(labels).ravel()
    n = max(1, np.count_nonzero(lab != VOID))
    return {NAMES[k]: float(np.count_nonzero(lab == k)) / n for k in classes}
