"""Colour renderings of map layers for the web UI and reports (pure numpy/cv2, RGB uint8)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

UNOBSERVED_GREY = (128, 128, 128)
RGB = tuple[int, int, int]

# The fixed scales of the pictures, the same in every render (a rollback or a new frame
# never re-colours the cells that did not change) and the same in the console's and the
# report's colour bars. Uncertainty: the mutual information of the MC-dropout samples, in
# nats, which for K classes is at most ln K (:func:`uncertainty_bound`), on a square-root
# scale: a trained model's cells mostly lie far below ln K, and on a linear scale its map
# was nearly black; on this one a tenth of ln K is a third of the way up. Coverage: views
# per cell on a log scale, 1 to COVERAGE_MAX_HITS (more saturate).
COVERAGE_MAX_HITS = 32
UNCERTAINTY_GAMMA = 0.5  # colour position = (value / ln K) ** gamma


def uncertainty_bound(num_classes: int) -> float:
    """The largest mutual information of ``num_classes`` classes, ln K nats: the top of the
    uncertainty scale."""
    if num_classes < 2:
        raise ValueError(f"need at least 2 classes, got {num_classes}")
    return math.log(num_classes)


def colorize_semantics(
    labels: npt.NDArray[np.integer], colors: dict[int, RGB]
) -> npt.NDArray[np.uint8]:
    """Class ids [H, W] -> RGB [H, W, 3] via a lookup table; ids without a colour are black."""
    lut = np.zeros((256, 3), np.uint8)
    for cls, rgb in colors.items():
        lut[cls] = rgb
    return lut[np.asarray(labels, np.uint8)]


def _colormap(
    values: npt.NDArray[np.floating], vmax: float, colormap: int, gamma: float = 1.0
) -> npt.NDArray[np.uint8]:
    """``colormap`` over 0..``vmax`` (higher saturates), at position (value / vmax) ** gamma."""
    scaled = np.clip(values * (255.0 / vmax) if vmax > 0 else values * 0.0, 0.0, 255.0)
    if gamma != 1.0:
        scaled = 255.0 * (scaled / 255.0) ** gamma
    bgr = cv2.applyColorMap(scaled.astype(np.uint8), colormap)
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def colorize_uncertainty(
    unc: npt.NDArray[np.floating],
    observed: npt.NDArray[np.bool_],
    vmax: float,
) -> npt.NDArray[np.uint8]:
    """Uncertainty heat map (inferno, 0..``vmax`` on a square-root scale, higher values
    saturate); unobserved cells grey. ``vmax`` is a fixed bound (:func:`uncertainty_bound` of
    the area's classes), never the map's own maximum: a cell's colour depends on its value
    only."""
    if not vmax > 0:
        raise ValueError(f"vmax must be positive, got {vmax}")
    rgb = _colormap(np.asarray(unc, np.float32), vmax, cv2.COLORMAP_INFERNO, UNCERTAINTY_GAMMA)
    rgb[~observed] = UNOBSERVED_GREY
    return rgb


def colorize_coverage(
    hits: npt.NDArray[np.integer], max_hits: int = COVERAGE_MAX_HITS
) -> npt.NDArray[np.uint8]:
    """Hit counts on a fixed log scale (viridis): 1 view at the bottom, ``max_hits`` or more
    at the top; never-observed cells grey."""
    logh = np.log(np.maximum(np.asarray(hits, np.float32), 1.0))
    rgb = _colormap(logh, math.log(max_hits), cv2.COLORMAP_VIRIDIS)
    rgb[hits == 0] = UNOBSERVED_GREY
    return rgb


def draw_paths(
    rgb: npt.NDArray[np.uint8],
    paths: Sequence[Sequence[tuple[int, int]]],
    colors: Sequence[RGB],
    *,
    thickness: int = 2,
    radius: int = 4,
) -> npt.NDArray[np.uint8]:
    """Copy of ``rgb`` with each path (list of (row, col)) as a polyline and dots at waypoints.

    Path i uses ``colors[i % len(colors)]``.
    """
    out = np.ascontiguousarray(rgb).copy()
    if not colors:
        raise ValueError("need at least one colour")
    for i, path in enumerate(paths):
        if not path:
            continue
        color = tuple(int(v) for v in colors[i % len(colors)])
        xy = np.asarray(path, np.int32)[:, ::-1].copy()  # (row, col) -> OpenCV's (x, y)
        if len(xy) > 1:
            cv2.polylines(out, [xy.reshape(-1, 1, 2)], False, color, thickness, cv2.LINE_AA)
        for x, y in xy:
            cv2.circle(out, (int(x), int(y)), radius, color, -1, cv2.LINE_AA)
    return out
