"""The map the tests expect, rebuilt without the service's fusion code: Eq. 1 log-odds in plain
float64 numpy from the stored frames, and the check that two maps agree."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.maps.area import AreaMap


def readme_window(x: float, y: float, z: float, half_fov_deg: float,
                  res: float) -> tuple[int, int, int]:
    """(row0, col0, side) of a footprint, straight from the README's Conventions."""
    import math

    side = round(2 * z * math.tan(math.radians(half_fov_deg)) / res)
    return round(y / res - side / 2), round(x / res - side / 2), side


@dataclass
class IndependentMap:
    """The map fused with plain float64 numpy from the stored frames (Eq. 1 log-odds summed,
    uncertainty averaged, hits counted), written without the service's fusion code."""

    log_odds: npt.NDArray[np.float64]  # [K, H, W] relative to the prior
    uncertainty: npt.NDArray[np.float64]
    hits: npt.NDArray[np.int64]
    train_hits: npt.NDArray[np.int64]

    def real_argmax(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """Argmax over the real classes (void 0 excluded) and its margin over the runner-up."""
        real = self.log_odds[1:]
        top2 = np.sort(real, axis=0)[-2:]
        return 1 + real.argmax(axis=0), top2[1] - top2[0]


def fuse_independently(session: Session, env_id: int, model: Any, samples: int,
                       shape: tuple[int, int], num_classes: int,
                       p_clip: tuple[float, float]) -> IndependentMap:
    from service.core.images import decode_rgb_png
    from service.core.models import Environment, Frame, Mission
    from service.perception.mc_dropout import predict_image

    rows = session.execute(
        select(Frame.id, Frame.kind, Frame.x, Frame.y, Frame.z, Frame.image_png,
               Mission.half_fov_deg, Mission.environment_id)
        .join(Mission, Frame.mission_id == Mission.id).order_by(Frame.id)).all()
    res = float(session.execute(select(Environment.resolution_m)
                                .where(Environment.id == env_id)).scalar_one())
    log_odds = np.zeros((num_classes, *shape))
    total_u, hits, train_hits = np.zeros(shape), np.zeros(shape, np.int64), np.zeros(shape,
                                                                                   np.int64)
    prior = np.log(1.0 / (num_classes - 1))
    for frame_id, kind, x, y, z, png_bytes, half_fov, frame_env in rows:
        if frame_env != env_id:
            continue
        probs, u = predict_image(model, decode_rgb_png(png_bytes), samples, seed=frame_id)
        row0, col0, side = readme_window(x, y, z, half_fov, res)
        assert probs.shape[1:] == (side, side), "the test flies one image pixel per cell"
        assert row0 >= 0 and col0 >= 0 and row0 + side <= shape[0] and col0 + side <= shape[1]
        p = np.clip(probs.astype(np.float64), *p_clip)
        p /= p.sum(axis=0)
        sl = (slice(row0, row0 + side), slice(col0, col0 + side))
        log_odds[(slice(None), *sl)] += np.log(p / (1 - p)) - prior
        total_u[sl] += u
        hits[sl] += 1
        train_hits[sl] += kind == "waypoint"
    mean_u = np.divide(total_u, hits, out=np.zeros(shape), where=hits > 0)
    return IndependentMap(log_odds, mean_u, hits, train_hits)


def assert_same_map(live: AreaMap, rebuilt: AreaMap) -> None:
    """Each frame fused once (the hit counts exactly); the uncertainty to float rounding: a
    batch of frames and one frame at a time may take different convolution kernels (bitwise
    equal with AVX-512, up to 2.4e-7 apart with AVX2 only, 2026-12-18)."""
    np.testing.assert_array_equal(live.map.hits, rebuilt.map.hits)
    np.testing.assert_array_equal(live.map.train_hits, rebuilt.map.train_hits)
    np.testing.assert_allclose(live.map.uncertainty, rebuilt.map.uncertainty, rtol=0, atol=1e-6)
