"""Is the synthetic world something a CNN must *learn*? Side by side in one run: the
colour-only per-pixel classifier (RGB histogram) and a lite ERFNet, both trained on the left
half of a target world and scored on the right half (mIoU over the six real classes).

    .venv/bin/python -m benchmarks.world_learnability [--size 1200] [--res 0.3] [--steps 600]

Also scores the source→target domain shift: the same ERFNet trained on a *source*-style
world and tested on the target's right half (what pretraining gives before any mission).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from mission_sim.world import World, generate_world
from mission_sim.world.measures import colour_only_miou
from service.learning.data import LabelledImage
from service.learning.evaluation import evaluate
from service.learning.train import TrainConfig, fit


def crops(world: World, n: int, px: int, cols: tuple[int, int], seed: int) -> list[LabelledImage]:
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, world.height - px + 1, n)
    starts = rng.integers(cols[0], cols[1] - px + 1, n)
    return [LabelledImage(rgb=np.ascontiguousarray(world.rgb[r:r + px, c:c + px]),
                          mask=np.ascontiguousarray(world.labels[r:r + px, c:c + px]))
            for r, c in zip(rows, starts, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", type=int, default=1200)
    parser.add_argument("--res", type=float, default=0.3)
    parser.add_argument("--px", type=int, default=160)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--lr", type=float, default=5e-3)
    parser.add_argument("--width", default="lite")
    parser.add_argument("--dropout", type=float, default=0.5)
    args = parser.parse_args()
    target = generate_world(size=args.size, seed=7, style="target", resolution_m=args.res)
    source = generate_world(size=args.size, seed=1007, style="source", resolution_m=args.res)
    half = args.size // 2
    colour, _ = colour_only_miou(target)
    test = crops(target, 24, args.px, (half, args.size), seed=1)
    results = {}
    for name, world, cols in (("target left half", target, (0, half)),
                              ("source world", source, (0, args.size))):
        train = crops(world, 256, args.px, cols, seed=2)
        batches = len(train) // 8
        config = TrainConfig(width=args.width, num_classes=7, batch_size=8,
                             dropout_p=args.dropout,
                             max_epochs=max(1, args.steps // batches), patience=1000,
                             lr=args.lr, seed=0)
        started = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            result = fit(config=config, train=train, val=[], init_checkpoint=None,
                         out_dir=Path(tmp))
            scores = evaluate(checkpoint_or_module=result.checkpoint_path, images=test,
                              num_classes=7)
        results[name] = (scores.miou, time.perf_counter() - started)
    print(f"world {args.size}² at {args.res} m/px; test = 24 crops of {args.px}² from the "
          "target's right half")
    print(f"  colour-only histogram classifier (left → right): mIoU {colour:.3f}  (target <= 0.50)")
    for name, (miou, seconds) in results.items():
        print(f"  ERFNet-{args.width} (dropout {args.dropout}) trained on {name} "
              f"({args.steps} steps, {seconds:.0f} s): "
              f"mIoU {miou:.3f}")


if __name__ == "__main__":
    main()
