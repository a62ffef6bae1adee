"""Stable import path of two label-selection functions (``service.selection.region_impurity``
and ``service.selection.sample_top_share``), kept for code written against it. The selection
lives in :mod:`service.labels.selection` (Eq. 4 and the pseudo-label strategies).
"""

from service.labels.selection import region_impurity, sample_top_share

__all__ = ["region_impurity", "sample_top_share"]
