"""How many test images does the quick profile need for a ±1 point mIoU interval?

    PYTHONPATH=. python -m benchmarks.eval_ci [--steps 300] [--sizes 16,32,64,128,256]
        [--seeds 0,1,2]

Trains a lite ERFNet on crops of the left half of the quick target world (1200² at 0.3 m,
seed 7), then evaluates it on N camera-sized (160²) crops of the right half and prints the
bootstrap 95 % interval of the mIoU over the test images (service.learning.train) for each N,
and N for ±1 point extrapolated as N * (half-width / 0.01)². With several ``--seeds`` the same
configuration is re-trained per seed (training seed only: same data, same test set of the
largest N) and the spread of the test mIoU over the repeats is printed beside the interval.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.world_learnability import crops
from mission_sim.world import generate_world
from service.learning.evaluation import evaluate
from service.learning.train import TrainConfig, fit


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--sizes", default="16,32,64,128,256")
    parser.add_argument("--seeds", default="0")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"torch threads: {torch.get_num_threads()}")
    world = generate_world(size=1200, seed=7, style="target", resolution_m=0.3)
    train = crops(world, 128, 160, (0, 600), seed=2)
    largest = crops(world, max(sizes), 160, (600, 1200), seed=100 + max(sizes))
    repeats = []
    for seed in seeds:
        config = TrainConfig(width="lite", num_classes=7, batch_size=8, dropout_p=0.1,
                             max_epochs=max(1, args.steps // 16), patience=1000, lr=5e-3,
                             seed=seed, accelerator="cpu", devices=1)
        started = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            result = fit(config=config, train=train, val=[], init_checkpoint=None,
                         out_dir=Path(tmp))
            print(f"seed {seed}: trained {result.epochs_run} epochs in "
                  f"{time.perf_counter() - started:.0f} s")
            for n in sizes if seed == seeds[0] else [max(sizes)]:
                test = largest if n == max(sizes) else crops(world, n, 160, (600, 1200),
                                                             seed=100 + n)
                scores = evaluate(checkpoint_or_module=result.checkpoint_path, images=test,
                                  num_classes=7)
                assert scores.miou_ci is not None
                lo, hi = scores.miou_ci
                half = (hi - lo) / 2
                need = n * (half / 0.01) ** 2
                print(f"  N = {n:4d}: mIoU {scores.miou:.3f}, 95 % CI [{lo:.3f}, {hi:.3f}] "
                      f"(±{half * 100:.1f} points); ±1 point needs N ≈ {need:.0f}")
                if n == max(sizes):
                    repeats.append(scores.miou)
    if len(repeats) > 1:
        print(f"test mIoU over {len(repeats)} training seeds (N = {max(sizes)}): "
              f"{' '.join(f'{m:.3f}' for m in repeats)}; mean {np.mean(repeats):.3f}, "
              f"std {np.std(repeats, ddof=1):.3f}, range {np.ptp(repeats):.3f}")

if __name__ == "__main__":
    main()
