"""Lightning's overhead as whole fits: ``Trainer.fit`` against a plain PyTorch loop (issue 12).

For each ERFNet width, crop size and batch size, the same in-memory images (3/4 human, 1/4
pseudo, sparse masks) are fitted for the same number of optimizer steps, from the same initial
weights, by

* **lightning**: ``Trainer(**trainer_flags(...)).fit(module, datamodule=data)`` with the
  service's own flags (``service.learning.train.trainer_flags``: no progress bar, no model
  summary, no sanity validation, ``log_every_n_steps`` as in a fit), the service's
  ``SegmentationModule`` and ``SegmentationDataModule`` (``build_module``, ``build_data``);
  timed from building the ``Trainer`` to the end of ``fit``. Included: Lightning's loop,
  fetching, hooks, ``self.log`` of the step loss and the epoch-end metric logging. Left out
  (the plain loop has no counterpart): validation (no val images), checkpointing and loggers
  (``--service-extras`` adds the fit's CSV logger and its last-weights checkpoint, which the
  service writes; the plain loop then saves its state dict once at the end too).
* **plain**: the same module's ``model_step`` (forward, Eq. 3 loss, labelled-pixel
  predictions), its train metric updates each step and their compute/reset each epoch, the
  module's own ``configure_optimizers`` (AdamW + one-cycle, stepped each step), over the same
  data module's loader; timed from building the loader to the last step.

Both fits live in ``tests/support/fits.py``, where ``tests/learning/test_fit_parity.py`` checks
that they do the same work.

Each timed fit runs in a fresh process (``--isolation process``, the default), as the service
runs each training job in its own, with glibc keeping freed memory as the job's process does
(``service.core.processes.keep_freed_memory``): the process warms both kinds up for 2 steps,
then times one fit. In one long process (``--isolation none``) the ratio depends on what ran
before in it (each Lightning fit leaves its Trainer and module in reference cycles), which
charged Lightning 10-16 % on full 200² b2 where fresh processes showed 0-4 %. Rounds run plain
then lightning, then lightning then plain (ABBA, so a machine that slows down or speeds up over
the run favours neither side: fits of one side drifted by 14 % over a quiet run), after an
untimed warm-up fit of each and a 3-step probe of the plain step time in this process; with
``--rounds 0`` (default) as many whole pairs of rounds as the probe says fit in ``--minutes``
(2 or 4). Printed per configuration: median [min, max] seconds
per fit of each, the ratio of the medians, the median [min, max] of the per-round ratios, the
CPU-time ratio (a check when the machine is busy) and how far the two final weights differ
(0: the same work). Target: Lightning ≤ 1.05 × plain. The default batches (lite 200² b4, lite
400² b2, full 200² b2, full 400² b1) are smaller than training's 8 to keep the run near 12
minutes on 2 cores; a cheaper step makes the same per-step overhead count for more.

    PYTHONPATH=. .venv/bin/python -m benchmarks.lightning_overhead [--steps 200] [--rounds 0]
        [--minutes 12] [--configs lite:200:4,lite:400:2,full:200:2,full:400:1] [--threads N]
        [--batches-per-epoch 10] [--service-extras] [--isolation process|none]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import torch

from benchmarks.machine import print_machine
from service.core.processes import keep_freed_memory
from service.learning.data import LabelledImage, SegmentationDataModule
from service.learning.module import SegmentationModule
from service.learning.train import TrainConfig, build_data
from tests.support.fits import (
    Setup,
    fresh,
    lightning_fit,
    make_config,
    make_images,
    plain_fit,
)

TARGET = 1.05
DEFAULT_CONFIGS = "lite:200:4,lite:400:2,full:200:2,full:400:1"


def parse_configs(text: str) -> list[Setup]:
    setups = []
    for item in text.split(","):
        width, size, batch = item.split(":")
        if width not in ("full", "lite", "tiny"):
            raise SystemExit(f"width {width!r} in --configs is unknown; full, lite or tiny")
        setups.append(Setup(width, int(size), int(batch)))  # type: ignore[arg-type]
    return setups


def machine_busy_seconds() -> float:
    """CPU seconds every process of the machine (and the host's steal) has used since boot,
    from /proc/stat; 0 where there is none. Minus the fit's own CPU time it says how much else
    ran during a fit: with as many torch threads as cores, another process makes the idle
    OpenMP workers spin and stall, which inflates the fit's CPU time too, so the CPU-time
    ratio alone is no check for load (issue 12 item 6: a +13 % that 1-thread profiles did not
    reproduce)."""
    try:
        with open("/proc/stat") as stat:
            fields = stat.readline().split()[1:]
    except OSError:
        return 0.0
    # user nice system idle iowait irq softirq steal: all but idle and iowait are busy.
    busy = sum(int(v) for i, v in enumerate(fields[:8]) if i not in (3, 4))
    return busy / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class FitResult:
    wall_s: float
    cpu_s: float  # this process's CPU time during the fit (every thread)
    others_cpu_s: float  # what the rest of the machine used meanwhile (and the host's steal)


def timed_fit(
    module: SegmentationModule,
    data: SegmentationDataModule,
    mode: str,
    config: TrainConfig,
    batches_per_epoch: int,
    extras_dir: Path | None,
) -> FitResult:
    """One whole fit of ``mode`` (plain or lightning), with the CPU the machine spent beside."""
    c0, b0 = time.process_time(), machine_busy_seconds()
    if mode == "plain":
        save = extras_dir / "plain.pt" if extras_dir is not None else None
        if save is not None:
            save.parent.mkdir(parents=True, exist_ok=True)
        wall = plain_fit(module, data, config.max_steps, save)
    else:
        wall = lightning_fit(module, data, config, batches_per_epoch, extras_dir)
    cpu = time.process_time() - c0
    return FitResult(wall, cpu, max(0.0, machine_busy_seconds() - b0 - cpu))


def fit_in_child(
    setup: Setup,
    mode: str,
    steps: int,
    batches_per_epoch: int,
    service_extras: bool,
    weights_to: Path | None,
) -> FitResult:
    """:func:`child_main` in a fresh interpreter: one timed fit, as a training job runs in its
    own process. In one long process each Lightning fit leaves its Trainer and module in
    reference cycles (~4400 objects, ~40 MB) until a full collection, and later fits of both
    kinds run on that heap: 200-step Lightning fits then took 1.03-1.16x the plain ones, fresh
    processes 0.98-1.04x on the same machine (2026-12-18)."""
    command = [
        sys.executable,
        "-m",
        "benchmarks.lightning_overhead",
        "--child",
        mode,
        "--configs",
        f"{setup.width}:{setup.size}:{setup.batch_size}",
        "--steps",
        str(steps),
        "--batches-per-epoch",
        str(batches_per_epoch),
        "--threads",
        str(torch.get_num_threads()),
    ]
    if service_extras:
        command.append("--service-extras")
    if weights_to is not None:
        command += ["--weights-to", str(weights_to)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"the {mode} fit's process failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    return FitResult(result["wall_s"], result["cpu_s"], result["others_cpu_s"])


def child_main(
    setup: Setup,
    mode: str,
    steps: int,
    batches_per_epoch: int,
    service_extras: bool,
    weights_to: Path | None,
) -> None:
    """A fresh process's fit, set up as the service's job process is (glibc keeps freed
    memory: ``keep_freed_memory``), both kinds warmed up for 2 steps (the same process state
    for either mode), then one timed fit of ``mode``; prints its :class:`FitResult` as JSON."""
    keep_freed_memory()
    images = make_images(setup, batches_per_epoch)
    warm = make_config(setup, 2, batches_per_epoch)
    plain_fit(fresh(warm, images, 2), build_data(warm, images), 2, None)
    lightning_fit(fresh(warm, images, 2), build_data(warm, images), warm, batches_per_epoch, None)
    config = make_config(setup, steps, batches_per_epoch)
    module = fresh(config, images, steps)
    with tempfile.TemporaryDirectory() as tmp:
        extras = Path(tmp) / mode if service_extras else None
        fit = timed_fit(module, build_data(config, images), mode, config, batches_per_epoch, extras)
    if weights_to is not None:
        torch.save([p.detach() for p in module.parameters()], weights_to)
    print(json.dumps(dataclasses.asdict(fit)), flush=True)


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):7.2f} [{min(values):.2f}, {max(values):.2f}]"


@dataclass
class Bench:
    """One configuration's data, warmed up, with its plain step time probed."""

    setup: Setup
    images: list[LabelledImage]
    config: TrainConfig
    step_s: float

    @classmethod
    def prepare(cls, setup: Setup, steps: int, batches_per_epoch: int) -> Bench:
        images = make_images(setup, batches_per_epoch)
        config = make_config(setup, steps, batches_per_epoch)
        # Warm-up (untimed): oneDNN primitives, allocator, Lightning's first-use imports.
        warm = make_config(setup, 2, batches_per_epoch)
        plain_fit(fresh(warm, images, 2), build_data(warm, images), 2, None)
        data = build_data(warm, images)
        lightning_fit(fresh(warm, images, 2), data, warm, batches_per_epoch, None)
        probe = make_config(setup, 3, batches_per_epoch)
        seconds = plain_fit(fresh(probe, images, 3), build_data(probe, images), 3, None)
        return cls(setup, images, config, seconds / 3)

    def run(
        self,
        steps: int,
        rounds: int,
        batches_per_epoch: int,
        service_extras: bool,
        isolation: str = "process",
    ) -> float:
        """Interleaved rounds of whole fits, plain first in even rounds and Lightning first in
        odd ones (ABBA: a machine that slows or speeds up steadily over the run favours neither
        side); with ``isolation="process"`` each fit in a fresh process, as the service runs
        each training job; prints the line and returns the median ratio."""
        config, images = self.config, self.images
        wall: dict[str, list[float]] = {"plain": [], "lightning": []}
        cpu: dict[str, list[float]] = {"plain": [], "lightning": []}
        others: list[float] = []  # CPU seconds the rest of the machine used during each fit
        order: list[str] = []  # the modes in run order
        final: dict[str, list[torch.Tensor]] = {}  # each mode's first fit's final weights
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            for r in range(rounds):
                for mode in ("plain", "lightning") if r % 2 == 0 else ("lightning", "plain"):
                    order.append(mode)
                    if isolation == "process":  # the child keeps its extras in its own folder
                        weights = root / f"{mode}-weights.pt" if mode not in final else None
                        fit = fit_in_child(
                            self.setup, mode, steps, batches_per_epoch, service_extras, weights
                        )
                        if weights is not None:
                            final[mode] = torch.load(weights)
                    else:
                        module = fresh(config, images, steps)
                        extras = root / f"{mode}{r}" if service_extras else None
                        fit = timed_fit(
                            module,
                            build_data(config, images),
                            mode,
                            config,
                            batches_per_epoch,
                            extras,
                        )
                        final.setdefault(mode, [p.detach().clone() for p in module.parameters()])
                    wall[mode].append(fit.wall_s)
                    cpu[mode].append(fit.cpu_s)
                    others.append(fit.others_cpu_s)
        # Same work: from the same seed both must end with the same weights.
        delta = max(
            float((a - b).abs().max())
            for a, b in zip(final["plain"], final["lightning"], strict=True)
        )
        p, lt = wall["plain"], wall["lightning"]
        ratios = [b / a for a, b in zip(p, lt, strict=True)]
        ratio = statistics.median(lt) / statistics.median(p)
        cpu_ratio = statistics.median(cpu["lightning"]) / statistics.median(cpu["plain"])
        verdict = "met" if ratio <= TARGET else "MISSED"
        print(
            f"{self.setup.name:>16}  plain {spread(p)} s  lightning {spread(lt)} s  "
            f"({steps / statistics.median(p):5.2f} steps/s plain)  ratio {ratio:.3f}, per "
            f"round {statistics.median(ratios):.3f} [{min(ratios):.3f}, {max(ratios):.3f}], "
            f"CPU-time ratio {cpu_ratio:.3f}: overhead {100 * (ratio - 1):+.1f} % ({verdict}); "
            f"final weights differ by {delta:.1e}; other processes used "
            f"{max(others):.1f} CPU-s at most during one fit ({sum(others):.1f} in all)",
            flush=True,
        )
        # Per fit, in run order: wall seconds / CPU-s others used meanwhile (a busy round shows).
        seen = {"plain": 0, "lightning": 0}
        fits = []
        for mode, busy in zip(order, others, strict=True):
            fits.append(f"{mode[0]} {wall[mode][seen[mode]]:.1f}/{busy:.1f}")
            seen[mode] += 1
        print(f"{'':>16}  fits (wall s / others' CPU-s): {', '.join(fits)}", flush=True)
        return ratio


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="optimizer steps per fit")
    parser.add_argument(
        "--rounds",
        type=int,
        default=0,
        help="plain/lightning alternations; 0: as many as --minutes allows (2 to 5)",
    )
    parser.add_argument("--minutes", type=float, default=12.0, help="budget for --rounds 0")
    parser.add_argument(
        "--configs", default=DEFAULT_CONFIGS, help="width:crop:batch, comma separated"
    )
    parser.add_argument(
        "--batches-per-epoch", type=int, default=10, help="training images = this x batch"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument(
        "--service-extras",
        action="store_true",
        help="Lightning with the fit's CSV logger and last-weights checkpoint (plain saves once)",
    )
    parser.add_argument(
        "--isolation",
        choices=("process", "none"),
        default="process",
        help="process: each timed fit in a fresh process, as the service runs each training "
        "job (default); none: every fit in this one process",
    )
    parser.add_argument("--child", choices=("plain", "lightning"), help=argparse.SUPPRESS)
    parser.add_argument("--weights-to", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    logging.getLogger("lightning").setLevel(logging.ERROR)
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", module="lightning")
    warnings.filterwarnings("ignore", module="torch.utils.data")
    if args.child:
        (setup,) = parse_configs(args.configs)
        child_main(
            setup,
            args.child,
            args.steps,
            args.batches_per_epoch,
            args.service_extras,
            args.weights_to,
        )
        return
    start = time.perf_counter()
    print_machine()
    print(
        f"torch {torch.__version__}, lightning {L.__version__}, {torch.get_num_threads()} "
        f"threads; {args.steps} optimizer steps per fit, {args.batches_per_epoch} batches per "
        f"epoch; configs (width:crop:batch) {args.configs}; "
        f"{'with' if args.service_extras else 'without'} the fit's logger and checkpoint; "
        + ("each fit in a fresh process" if args.isolation == "process" else "one process"),
        flush=True,
    )
    benches = [
        Bench.prepare(setup, args.steps, args.batches_per_epoch)
        for setup in parse_configs(args.configs)
    ]
    per_round = sum(2 * args.steps * b.step_s for b in benches)
    rounds = args.rounds
    if rounds <= 0:
        left = args.minutes * 60 - (time.perf_counter() - start)
        rounds = max(2, min(4, int(left // max(per_round, 1e-9))))
        rounds -= rounds % 2  # whole ABBA pairs
    steps_line = ", ".join(f"{b.setup.name} {b.step_s:.2f}" for b in benches)
    print(
        f"plain s/step (probed after warm-up): {steps_line}; {rounds} interleaved rounds "
        f"(plain, lightning, then lightning, plain, ...), estimated "
        f"{rounds * per_round / 60:.1f} min",
        flush=True,
    )
    print("seconds per whole fit: median [min, max]; ratio = lightning / plain (target <= 1.05)")
    for bench in benches:
        bench.run(args.steps, rounds, args.batches_per_epoch, args.service_extras, args.isolation)
    print(f"total {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
