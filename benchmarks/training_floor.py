"""A training step against its floor (issue 25): how far the service's re-training step is from
what the machine can do.

For each configuration (``quick``: lite ERFNet, 160², batch 8; ``paper``: full ERFNet, 344² —
the paper profile's resize of its 400² frames — batch 8), fp32, in a fresh process per
configuration, rounds that interleave:

* **step**: one optimizer step as the service's ``fit`` runs it — ``Trainer.fit`` with the
  fit's own flags (``trainer_flags``), ``SegmentationModule`` (forward, Eq. 3 loss,
  labelled-pixel metrics, backward, AdamW, one-cycle step) and ``SegmentationDataModule``
  (mixed human/pseudo batches, dihedral augmentation); the median of the times between
  consecutive ``on_train_batch_end`` hooks, so data fetching and Lightning's loop are in it;
* **conv floor**: forward and backward (input and weight gradients; none for the image) of
  the step's own convolutions at their own input shapes, channels-last, in a tight loop;

and once, before the rounds, the step's FLOPs (``FlopCounterMode`` over forward, loss and
backward), whose **FLOP floor** is FLOPs / the machine's fp32 matmul GFLOP/s on the same
threads. Printed: achieved GFLOP/s, the step's ratio to each floor, a profile of a plain
loop over the same module and loader (``torch.profiler``, each op's self time put in
convolutions, batch norm, dropout, other ops, loss, metrics, optimizer, data or Python), the
Lightning loop's share (the step minus that plain step) and the peak RSS of the process.

``--before TREE`` runs the same measurement with ``service`` imported from another checkout
(e.g. a ``git worktree`` of an older commit), in the same interleaved rounds, and prints the
after/before ratio: both sides must offer ``build_module``, ``build_data`` and
``trainer_flags``.

    PYTHONPATH=. .venv/bin/python -m benchmarks.training_floor [--configs quick,paper]
        [--rounds 3] [--steps 12] [--threads N] [--before TREE]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import statistics
import subprocess
import sys
import time
import warnings
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

CONFIGS: dict[str, tuple[str, int, int]] = {
    "quick": ("lite", 160, 8),
    "paper": ("full", 344, 8),
}
WARMUP_STEPS = 3


@dataclass(frozen=True)
class Measured:
    step_s: list[float]
    floor_s: list[float]
    flops: float
    gflops_machine: float
    profile: dict[str, float]  # category -> seconds per step (plain loop, under the profiler)
    plain_step_s: float
    peak_rss_gib: float
    threads: int


def make_images(size: int, batch_size: int, batches: int, seed: int = 0) -> list[Any]:
    """Human and pseudo images in the service's 6 : 2 mix; ~1 % of each mask labelled."""
    from service.learning.data import LabelledImage, pseudo_share

    rng = np.random.default_rng(seed)
    n_pseudo = pseudo_share(batch_size)
    images = []
    for source, count in (("human", batch_size - n_pseudo), ("pseudo", n_pseudo)):
        for _ in range(count * batches):
            rgb = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
            mask = rng.integers(1, 7, (size, size), dtype=np.uint8)
            mask[rng.random(mask.shape) > 0.01] = 0
            images.append(LabelledImage(rgb, mask, source))
    return images


def _config(width: str, batch_size: int, steps: int, batches: int) -> Any:
    from service.learning.train import TrainConfig

    return TrainConfig(
        width=width,  # type: ignore[arg-type]
        batch_size=batch_size,
        max_epochs=-(-steps // batches),
        max_steps=steps,
        accelerator="cpu",
        devices=1,
    )


def service_steps(width: str, size: int, batch_size: int, steps: int) -> list[float]:
    """Seconds per optimizer step of ``Trainer.fit`` with the service's flags (after a warm-up
    of WARMUP_STEPS steps), from the gaps between ``on_train_batch_end`` hooks."""
    import lightning as L
    from lightning.pytorch.callbacks import Callback

    from service.learning.train import build_data, build_module, trainer_flags

    batches = 4
    total = steps + WARMUP_STEPS + 1
    images = make_images(size, batch_size, batches)
    config = _config(width, batch_size, total, batches)
    torch.manual_seed(0)
    module = build_module(config, n_train=len(images), max_lr_steps=total)
    data = build_data(config, images)
    stamps: list[float] = []

    class Stamp(Callback):
        def on_train_batch_end(self, *args: Any, **kwargs: Any) -> None:
            stamps.append(time.perf_counter())

    trainer = L.Trainer(
        **trainer_flags(config, n_batches=batches, has_val=False),
        logger=False,
        enable_checkpointing=False,
        callbacks=[Stamp()],
    )
    trainer.fit(module, datamodule=data)
    gaps = np.diff(stamps)[WARMUP_STEPS:]
    return [float(g) for g in gaps]


def _convolutions(width: str, size: int, batch_size: int) -> list[tuple[nn.Module, torch.Size]]:
    """Every convolution of the network with the input shape it sees in a training step."""
    from service.perception.erfnet import build_model

    net = build_model(width, 7, 0.5)  # type: ignore[arg-type]
    found: list[tuple[nn.Module, torch.Size]] = []
    hooks = [
        module.register_forward_pre_hook(
            lambda m, args: found.append((m, args[0].shape))  # type: ignore[misc]
        )
        for module in net.modules()
        if isinstance(module, nn.Conv2d | nn.ConvTranspose2d)
    ]
    with torch.no_grad():
        net.train()(torch.rand(batch_size, 3, size, size))
    for hook in hooks:
        hook.remove()
    return found


def conv_floor_s(
    convs: list[tuple[nn.Module, torch.Size]], inputs: list[torch.Tensor], reps: int = 3
) -> float:
    """Median seconds of forward + backward over every convolution, channels-last."""
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        for (conv, _), x in zip(convs, inputs, strict=True):
            y = conv(x)
            y.backward(torch.ones_like(y))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def floor_inputs(convs: list[tuple[nn.Module, torch.Size]]) -> list[torch.Tensor]:
    inputs = []
    for index, (conv, shape) in enumerate(convs):
        conv.to(memory_format=torch.channels_last)
        x = torch.rand(shape).contiguous(memory_format=torch.channels_last)
        inputs.append(x.requires_grad_(index > 0))  # the image needs no gradient
    return inputs


def step_flops(width: str, size: int, batch_size: int) -> float:
    """FLOPs of forward, Eq. 3 loss and backward of one batch."""
    from torch.utils.flop_counter import FlopCounterMode

    from service.learning.module import semi_supervised_loss
    from service.perception.erfnet import build_model

    net = build_model(width, 7, 0.5).train()  # type: ignore[arg-type]
    image = torch.rand(batch_size, 3, size, size)
    mask = torch.randint(0, 7, (batch_size, size, size))
    source = torch.zeros(batch_size, dtype=torch.long)
    counter = FlopCounterMode(display=False)
    with counter:
        loss, _, _ = semi_supervised_loss(net(image), mask, source)
        loss.backward()  # type: ignore[no-untyped-call]
    return float(counter.get_total_flops())


CATEGORIES = (
    "convolutions",
    "batch norm",
    "dropout",
    "other ops (ReLU, add, cat, pool, pad)",
    "loss",
    "metrics",
    "optimizer",
    "data",
    "Python (plain loop)",
)


def _category(event: Any) -> str:
    chain = []
    node = event
    while node is not None:
        chain.append(node.name)
        node = node.cpu_parent
    for name in chain:  # the phase ranges decide for everything but forward and backward
        for phase in ("data", "loss", "metrics", "optimizer"):
            if name == f"phase:{phase}":
                return phase
    if event.name.startswith("phase:"):
        return "Python (plain loop)"
    for name in chain:  # innermost first
        lowered = name.lower()
        if "convolution" in lowered:
            return "convolutions"
        if "batch_norm" in lowered or "batchnorm" in lowered:
            return "batch norm"
        if "dropout" in lowered or "bernoulli" in lowered or "mulbackward" in lowered:
            return "dropout"
        if "nll_loss" in lowered or "log_softmax" in lowered or "nllloss" in lowered:
            return "loss"
        if "logsoftmax" in lowered or "wherebackward" in lowered:
            return "loss"
    return "other ops (ReLU, add, cat, pool, pad)"


def profiled_plain_steps(
    width: str, size: int, batch_size: int, steps: int
) -> tuple[dict[str, float], float]:
    """A plain loop of the module's training work under ``torch.profiler``: seconds per step
    by category, and the unprofiled plain step (median) measured just before."""
    from torch.profiler import ProfilerActivity, profile, record_function

    from service.learning.module import labelled_predictions, semi_supervised_loss
    from service.learning.train import build_data, build_module

    batches = 4
    images = make_images(size, batch_size, batches)
    config = _config(width, batch_size, 4 * steps, batches)
    torch.manual_seed(0)
    module = build_module(config, n_train=len(images), max_lr_steps=4 * steps)
    data = build_data(config, images)
    optimizer = module.configure_optimizers()["optimizer"]  # the service's own AdamW
    module.train()

    def batches_forever() -> Iterator[dict[str, torch.Tensor]]:
        while True:
            yield from data.train_dataloader()

    feed = batches_forever()

    def one_step() -> None:
        with record_function("phase:data"):
            batch = next(feed)
        with record_function("phase:forward"):
            logits = module(batch["image"])
        with record_function("phase:loss"):
            loss, _, _ = semi_supervised_loss(logits, batch["mask"], batch["source"])
        with record_function("phase:metrics"):
            preds, target = labelled_predictions(logits, batch["mask"])
            module.train_iou.update(preds, target)
            module.train_acc.update(preds, target)
        with record_function("phase:backward"):
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
        with record_function("phase:optimizer"):
            optimizer.step()

    for _ in range(WARMUP_STEPS):
        one_step()
    plain = []
    for _ in range(steps):
        start = time.perf_counter()
        one_step()
        plain.append(time.perf_counter() - start)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for _ in range(steps):
            one_step()
        wall = time.perf_counter() - start
    seconds: dict[str, float] = defaultdict(float)
    for event in prof.events():
        if event.thread != prof.events()[0].thread:
            continue  # only the main thread's timeline adds up to the wall time
        seconds[_category(event)] += event.self_cpu_time_total / 1e6
    accounted = sum(seconds.values())
    seconds["Python (plain loop)"] += max(0.0, wall - accounted)  # between the ranges
    return {k: v / steps for k, v in seconds.items()}, statistics.median(plain)


def child(name: str, rounds: int, steps: int, threads: int | None) -> None:
    from service.perception.hardware import matmul_gflops

    logging.getLogger("lightning").setLevel(logging.ERROR)
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    if threads:
        torch.set_num_threads(threads)
    width, size, batch_size = CONFIGS[name]
    gflops = matmul_gflops(torch.get_num_threads())
    flops = step_flops(width, size, batch_size)
    convs = _convolutions(width, size, batch_size)
    inputs = floor_inputs(convs)
    conv_floor_s(convs, inputs, reps=1)  # warm-up
    step_s: list[float] = []
    floor_s: list[float] = []
    peak = 0.0
    for index in range(rounds):
        step_s += service_steps(width, size, batch_size, steps)
        if index == 0:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        floor_s.append(conv_floor_s(convs, inputs))
    profile, plain = profiled_plain_steps(width, size, batch_size, max(4, steps // 2))
    print(
        json.dumps(
            Measured(
                step_s, floor_s, flops, gflops, profile, plain, peak, torch.get_num_threads()
            ).__dict__
        )
    )


def run_child(
    name: str, tree: Path, rounds: int, steps: int, threads: int | None
) -> Measured:
    here = Path(__file__).resolve().parent.parent
    env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{here}", PYTHONWARNINGS="ignore")
    command = [sys.executable, "-m", "benchmarks.training_floor", "--child", name]
    command += ["--rounds", str(rounds), "--steps", str(steps)]
    if threads:
        command += ["--threads", str(threads)]
    out = subprocess.run(command, check=True, capture_output=True, text=True, env=env, cwd=here)
    return Measured(**json.loads(out.stdout.strip().splitlines()[-1]))


def report(name: str, label: str, m: Measured) -> float:
    width, size, batch_size = CONFIGS[name]
    step = statistics.median(m.step_s)
    floor = statistics.median(m.floor_s)
    flop_floor = m.flops / (m.gflops_machine * 1e9)
    print(
        f"\n{name} ({width} ERFNet, {size}², batch {batch_size}, fp32, {m.threads} threads) "
        f"— {label}"
    )
    print(
        f"  step {step * 1e3:.1f} ms (median of {len(m.step_s)}, "
        f"[{min(m.step_s) * 1e3:.1f}, {max(m.step_s) * 1e3:.1f}]); "
        f"{m.flops / 1e9:.1f} GFLOP a step → {m.flops / step / 1e9:.1f} GFLOP/s achieved"
    )
    print(
        f"  FLOP floor {flop_floor * 1e3:.1f} ms at {m.gflops_machine:.0f} GFLOP/s matmul: "
        f"step = {step / flop_floor:.1f}x; conv floor (channels-last, fwd+bwd) "
        f"{floor * 1e3:.1f} ms: step = {step / floor:.2f}x"
    )
    print(
        f"  plain loop step {m.plain_step_s * 1e3:.1f} ms; Lightning's loop "
        f"{(step - m.plain_step_s) * 1e3:+.1f} ms; peak RSS {m.peak_rss_gib:.2f} GiB"
    )
    total = sum(m.profile.values())
    print("  profile of the plain step (under torch.profiler):")
    for category in CATEGORIES:
        value = m.profile.get(category, 0.0)
        print(f"    {category:<40} {value * 1e3:8.1f} ms {100 * value / total:5.1f} %")
    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default="quick,paper")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=12, help="timed steps per round")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--before", type=Path, default=None, help="a checkout to compare with")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.rounds, args.steps, args.threads)
        return
    from benchmarks.machine import print_machine

    print_machine()
    here = Path(__file__).resolve().parent.parent
    for name in args.configs.split(","):
        if name not in CONFIGS:
            raise SystemExit(f"configuration {name!r} is unknown; choose from {sorted(CONFIGS)}")
        if args.before is None:
            report(name, "this tree", run_child(name, here, args.rounds, args.steps, args.threads))
            continue
        # Interleaved: before, after, after, before (ABBA) with one round each side per child.
        sides: dict[str, list[Measured]] = {"before": [], "after": []}
        for order in (("before", "after"), ("after", "before")):
            for side in order:
                tree = args.before if side == "before" else here
                sides[side].append(run_child(name, tree, args.rounds, args.steps, args.threads))
        steps = {}
        for side, runs in sides.items():
            merged = Measured(
                step_s=[s for m in runs for s in m.step_s],
                floor_s=[s for m in runs for s in m.floor_s],
                flops=runs[0].flops,
                gflops_machine=statistics.median(m.gflops_machine for m in runs),
                profile={
                    k: statistics.mean(m.profile.get(k, 0.0) for m in runs) for k in CATEGORIES
                },
                plain_step_s=statistics.median(m.plain_step_s for m in runs),
                peak_rss_gib=max(m.peak_rss_gib for m in runs),
                threads=runs[0].threads,
            )
            tree = args.before if side == "before" else here
            steps[side] = report(name, f"{side} ({tree})", merged)
        print(f"\n{name}: after / before step time = {steps['after'] / steps['before']:.2f}")


if __name__ == "__main__":
    main()
