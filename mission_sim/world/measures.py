"""How hard a world is to segment without learning: a colour-only classifier's mIoU."""

from __future__ import annotations

import numpy as np

from mission_sim.world.classes import REAL_CLASSES
from mission_sim.world.model import World


def colour_only_miou(world: World, bits: int = 4) -> tuple[float, dict[int, float]]:
    """Majority class per RGB histogram bin, fitted on the left half, scored on the right."""
    q = (world.rgb >> (8 - bits)).astype(np.int64)
    key = (q[..., 0] << (2 * bits)) | (q[..., 1] << bits) | q[..., 2]
    half = world.width // 2
    nb = 1 << (3 * bits)
    k_tr, y_tr = key[:, :half].ravel(), world.labels[:, :half].ravel().astype(np.int64)
    k_te, y_te = key[:, half:].ravel(), world.labels[:, half:].ravel().astype(np.int64)
    keep = y_tr != 0
    counts = np.zeros((nb, 7), np.int64)
    np.add.at(counts, (k_tr[keep], y_tr[keep]), 1)
    counts[:, 0] = -1  # never predict void
    fallback = int(np.bincount(y_tr[keep], minlength=7).argmax())
    pred_bin = counts.argmax(axis=1)
    pred_bin[counts[:, 1:].sum(axis=1) == 0] = fallback
    pred = pred_bin[k_te]
    valid = y_te != 0
    conf = np.bincount(y_te[valid] * 7 + pred[valid], minlength=49).reshape(7, 7)
    ious: dict[int, float] = {}
    for c in REAL_CLASSES:
        tp = conf[c, c]
        denom = conf[c, :].sum() + conf[:, c].sum() - tp
        ious[c] = float(tp / denom) if denom else float("nan")
    return float(np.nanmean(list(ious.values()))), ious
