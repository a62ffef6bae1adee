"""Training throughput: Lightning ``Trainer`` vs a plain PyTorch loop, and peak RSS.

For each ERFNet width and crop size, the same initial weights are trained on the same
pre-built batches (batch 8: 6 human + 2 pseudo, sparse masks) with the same optimiser
(AdamW + one-cycle), once by a plain loop and once by ``Trainer.fit`` with a fixed number of
steps (no validation, logging, checkpointing or progress bar). The first ``--warmup`` steps
are not timed. Lightning's share includes ``SegmentationModule``'s per-step metric updates and
``self.log``: that is what production runs. Peak memory is ``ru_maxrss`` of a fresh
subprocess that runs a few Lightning steps of the full model at batch 8 × 400².

    .venv/bin/python -m benchmarks.training [--steps 3] [--rounds 2] [--warmup 1] [--threads N]
    .venv/bin/python -m benchmarks.training --quick     # lite only, no RSS run
    .venv/bin/python -m benchmarks.training --configs full:200,full:400
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import statistics
import subprocess
import sys
import time
import warnings
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader

from service.learning.module import HUMAN, PSEUDO, SegmentationModule, semi_supervised_loss

Batch = dict[str, torch.Tensor]


def make_batches(n: int, batch_size: int, size: int, seed: int = 0) -> list[Batch]:
    gen = torch.Generator().manual_seed(seed)
    n_pseudo = max(1, round(batch_size / 4))
    batches = []
    for _ in range(n):
        mask = torch.randint(1, 7, (batch_size, size, size), generator=gen)
        mask[torch.rand(mask.shape, generator=gen) > 0.01] = 0  # ~1 % labelled, as α ≈ 0.6 %
        batches.append(
            {
                "image": torch.rand(batch_size, 3, size, size, generator=gen),
                "mask": mask,
                "source": torch.tensor([HUMAN] * (batch_size - n_pseudo) + [PSEUDO] * n_pseudo),
            }
        )
    return batches


def make_module(width: str, total_steps: int) -> SegmentationModule:
    torch.manual_seed(0)
    return SegmentationModule(
        width=width,  # type: ignore[arg-type]
        num_classes=7,
        lr=1e-3,
        weight_decay=1e-3,
        max_lr_steps=total_steps,
    )


def plain_loop(module: SegmentationModule, batches: list[Batch], warmup: int) -> list[float]:
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-3, weight_decay=1e-3)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, 1e-3, total_steps=len(batches))
    module.train()
    times = []
    for i, batch in enumerate(batches):
        start = time.perf_counter()
        loss, _, _ = semi_supervised_loss(module(batch["image"]), batch["mask"], batch["source"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


class StepTimer(L.Callback):
    """Wall time of each training step, batch start to batch end (as the plain loop)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self._start = 0.0

    def on_train_batch_start(self, *args: Any) -> None:
        self._start = time.perf_counter()

    def on_train_batch_end(self, *args: Any) -> None:
        self.times.append(time.perf_counter() - self._start)


def lightning_fit(module: SegmentationModule, batches: list[Batch], warmup: int) -> list[float]:
    timer = StepTimer()
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=len(batches),
        max_epochs=1,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[timer],
    )
    loader = DataLoader(batches, batch_size=None)  # type: ignore[arg-type, var-annotated]
    trainer.fit(module, train_dataloaders=loader)
    return timer.times[warmup:]


def rss_child(mode: str, width: str, size: int, batch_size: int, steps: int) -> None:
    batches = make_batches(steps, batch_size, size)
    module = make_module(width, steps)
    if mode == "lightning":
        lightning_fit(module, batches, 0)
    else:
        plain_loop(module, batches, 0)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def peak_rss_gib(mode: str, width: str, size: int, batch_size: int, steps: int) -> float:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.training",
            "--rss-child",
            mode,
            width,
            str(size),
            str(batch_size),
            str(steps),
        ],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    )
    return int(out.stdout.strip().splitlines()[-1]) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3, help="timed steps per run")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=2, help="plain/Lightning alternations")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--quick", action="store_true", help="lite only, no RSS run")
    parser.add_argument("--configs", default=None, help="e.g. full:200,full:400 (no RSS run)")
    parser.add_argument("--rss-child", nargs=5, metavar=("MODE", "WIDTH", "SIZE", "BATCH", "N"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.rss_child:
        mode, width, size, batch, n = args.rss_child
        rss_child(mode, width, int(size), int(batch), int(n))
        return
    logging.getLogger("lightning").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", module="lightning")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f}; batch {args.batch_size}, "
        f"median of {args.rounds} x {args.steps} timed steps (each run after {args.warmup} "
        "warm-up)"
    )
    configs = [("lite", 200), ("lite", 400)] + (
        [] if args.quick else [("full", 200), ("full", 400)]
    )
    if args.configs:
        configs = [(w, int(px)) for w, px in (c.split(":") for c in args.configs.split(","))]
    print(
        f"{'model':>6} {'crop':>5} {'plain steps/s':>14} {'Lightning steps/s':>18} {'overhead':>9}"
    )
    for width, size in configs:
        total = args.warmup + args.steps
        batches = make_batches(total, args.batch_size, size)
        plain: list[float] = []
        light: list[float] = []
        for _ in range(args.rounds):  # alternate, so drifting machine load hits both alike
            plain += plain_loop(make_module(width, total), batches, args.warmup)
            light += lightning_fit(make_module(width, total), batches, args.warmup)
        t_plain, t_light = statistics.median(plain), statistics.median(light)
        print(
            f"{width:>6} {size:>4}² {1 / t_plain:14.3f} {1 / t_light:18.3f} "
            f"{100 * (t_light / t_plain - 1):8.1f}%"
        )
    if not (args.quick or args.configs):
        for mode in ("lightning", "plain"):
            gib = peak_rss_gib(mode, "full", 400, args.batch_size, 2)
            print(f"peak RSS, full ERFNet, batch {args.batch_size} x 400², {mode}: {gib:.2f} GiB")


if __name__ == "__main__":
    main()
