"""Stable import path of the label selection (``service.selection.region_impurity`` and friends).

The code lives in :mod:`service.labels.selection` (Eq. 4 and the pseudo-label strategies).
"""

from service.labels.selection import (
    HUMAN_STRATEGIES,
    PSEUDO_STRATEGIES,
    region_impurity,
    sample_top_share,
    scale_alpha,
    select_human_pixels,
    select_pseudo_pixels,
)

__all__ = [
    "HUMAN_STRATEGIES",
    "PSEUDO_STRATEGIES",
    "region_impurity",
    "sample_top_share",
    "scale_alpha",
    "select_human_pixels",
    "select_pseudo_pixels",
]
