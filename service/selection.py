"""Stable import path of the label selection (``service.selection.region_impurity`` and friends).

The code lives in :mod:`service.labels.selection` (Eq. 4 and the pseudo-label strategies).
"""

from service.labels.selection import *  # noqa: F403  (this module is only the old path)
from service.labels.selection import __all__ as __all__
