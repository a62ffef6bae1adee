"""Pixel selections used by the experiments (re-exported so train_compare need not run stats)."""
import cv2
import numpy as np
from investigation.common import K
from service.selection import region_impurity, select_human_pixels


def pure_mask(lab):
    return region_impurity(lab, K, 1) <= 1e-6


def move_to_pure(px, lab):
    """Each pixel moved to the nearest pixel whose TRUE 3x3 label window is pure (dups merged)."""
    pure = pure_mask(lab)
    _, idx = cv2.distanceTransformWithLabels((~pure).astype(np.uint8), cv2.DIST_L2, 5,
                                             labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(pure)
    lut_r = np.zeros(idx.max() + 1, np.int64); lut_c = np.zeros(idx.max() + 1, np.int64)
    lut_r[1:ys.size + 1] = ys; lut_c[1:xs.size + 1] = xs
    l = idx[px[:, 0], px[:, 1]]
    return np.unique(np.stack([lut_r[l], lut_c[l]], 1), axis=0)


def selections_for(strategy, probs, unc, lab, alpha, rng, beta=0.05):
    if strategy == "impurity_pure":
        return move_to_pure(select_human_pixels("impurity_random", probs, unc, alpha, beta, rng), lab)
    if strategy == "gt_interior_random":  # control: random among pixels with pure true window
        idx = np.flatnonzero(pure_mask(lab))
        ch = rng.choice(idx, size=min(alpha, idx.size), replace=False)
        return np.stack(np.divmod(ch, lab.shape[1]), 1)
    return select_human_pixels(strategy, probs, unc, alpha, beta, rng)
