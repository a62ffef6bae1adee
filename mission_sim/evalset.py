"""Dense evaluation data: images and label masks at random poses, uploaded to an area.

The test images measure the model after each mission (mIoU); the validation images pick
the best checkpoint. Both are drawn at the missions' altitude, so they look like frames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mission_sim.camera import Camera, footprint_window
from mission_sim.client import GroundStation, JSONObject, Pose
from mission_sim.vehicle import encode_png
from mission_sim.world import World

__all__ = ["EvaluationPose", "random_poses", "upload_evaluation_set"]

Split = Literal["test", "val"]


@dataclass(frozen=True)
class EvaluationPose:
    split: Split
    pose: Pose


def random_poses(
    world: World, camera: Camera, altitude_m: float, n: int, rng: np.random.Generator
) -> list[Pose]:
    """``n`` poses at ``altitude_m`` whose footprints lie inside the world, uniform over
    every such footprint position."""
    res = world.resolution_m
    _row0, _col0, side = footprint_window(0.0, 0.0, altitude_m, camera.half_fov_deg, res)
    if side > min(world.height, world.width):
        raise ValueError(
            f"at altitude {altitude_m} m the footprint is {side} cells wide, larger than the "
            f"{world.height}x{world.width}-cell world"
        )
    rows0 = rng.integers(0, world.height - side + 1, size=n)
    cols0 = rng.integers(0, world.width - side + 1, size=n)
    # The centre of a window starting at (row0, col0); footprint_window rounds it back to
    # exactly that window (checked below, since a rounding tie would shift it by a cell).
    poses = [
        Pose(x=(c + side / 2) * res, y=(r + side / 2) * res, z=altitude_m)
        for r, c in zip(rows0.tolist(), cols0.tolist(), strict=True)
    ]
    for pose, r, c in zip(poses, rows0.tolist(), cols0.tolist(), strict=True):
        row0, col0, _side = footprint_window(pose.x, pose.y, pose.z, camera.half_fov_deg, res)
        if (row0, col0) != (r, c):
            raise AssertionError(f"pose {pose} maps to window ({row0}, {col0}), not ({r}, {c})")
    return poses


def upload_evaluation_set(
    client: GroundStation,
    env_id: int,
    world: World,
    camera: Camera,
    altitude: float,
    n_test: int,
    n_val: int,
    seed: int,
    *,
    progress: Callable[[EvaluationPose], None] | None = None,
) -> list[JSONObject]:
    """Capture ``n_test`` test and ``n_val`` validation images with their dense labels and
    upload them; returns the service's records, test images first.

    The splits are drawn from independent streams of ``seed``, so asking for more
    validation images never changes the test set (and the other way round)."""
    if n_test < 0 or n_val < 0:
        raise ValueError(f"n_test and n_val must be >= 0, got {n_test} and {n_val}")
    streams = np.random.SeedSequence(seed).spawn(2)
    plan: list[EvaluationPose] = []
    splits: tuple[tuple[Split, int, np.random.SeedSequence], ...] = (
        ("test", n_test, streams[0]),
        ("val", n_val, streams[1]),
    )
    for split, n, stream in splits:
        poses = random_poses(world, camera, altitude, n, np.random.default_rng(stream))
        plan += [EvaluationPose(split=split, pose=p) for p in poses]
    uploaded: list[JSONObject] = []
    for item in plan:
        rgb, labels = camera.capture(world, item.pose.x, item.pose.y, item.pose.z)
        uploaded.append(
            client.upload_evaluation_image(
                env_id,
                image_png=encode_png(rgb),
                labels_png=encode_png(labels),
                split=item.split,
            )
        )
        if progress is not None:
            progress(item)
    return uploaded
