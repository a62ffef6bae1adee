"""What a ten-mission campaign of the ``paper`` profile costs on this machine, and an estimate
for one GPU (issue 25 item 4).

Measured here, fp32, on the machine's threads:

* **one re-training epoch** of mission 1: ``Trainer.fit`` with the service's flags (full
  ERFNet, the profile's 344² resize, batch 8, Eq. 3, AdamW, one-cycle), as many optimizer
  steps as the profile's epoch has at mission 1 (``epoch_over: longer``: the longer of the
  human and pseudo loaders), plus the epoch's validation pass (deterministic, the profile's
  ``eval_val_images``);
* **one frame's MC inference** at the camera's 400², T = ``mc_samples`` (50), on the fast path
  the perception pipeline runs; and one test image's MC prediction at 344²
  (``test_mc_samples``), as every mission's evaluation makes ``eval_test_images`` of them.

From these, a campaign: mission k trains ``max_epochs`` epochs over the k·F frames flown so
far (F frames per mission, each one human and one pseudo image; patience = max_epochs, so
no early stop), infers F frames and evaluates the test set; pretraining is ``pretrain_steps``
steps of the same step. The GPU column is an **estimate**: the campaign's FLOPs (counted with
``FlopCounterMode``) over a GPU's published dense peak times an assumed utilisation.

    PYTHONPATH=. .venv/bin/python -m benchmarks.paper_cost [--frames F] [--steps N]
        [--save FILE] [--measured FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.machine import describe
from benchmarks.perception import median_time
from benchmarks.training_floor import service_steps, step_flops
from service.learning.data import MixedBatchSampler
from service.missions.flight_time import flight_time
from service.perception.erfnet import build_model
from service.perception.mc_dropout import mc_predict
from service.profiles import PROFILES

# Published dense peaks (TFLOP/s): NVIDIA's data sheets, without sparsity; fp32 is the
# non-tensor rate, bf16 the tensor-core rate.
GPUS = {"A100 SXM": (19.5, 312.0), "H100 SXM": (67.0, 989.0)}
# Assumed shares of those peaks (an estimate, not a measurement): ERFNet's thin factorised
# 3x1 / 1x3 convolutions at batch 8 keep a GPU far from a GEMM's peak, tensor cores more so.
UTILISATION = {"fp32": 0.20, "bf16": 0.10}


@dataclass(frozen=True)
class Costs:
    step_s: float
    epoch1_s: float
    val_s: float
    frame_mc_s: float
    test_mc_s: float
    step_flop: float
    val_flop: float
    frame_mc_flop: float
    test_mc_flop: float


def default_frames(budget_s: float, spacing_m: float, v_max: float, a_max: float) -> int:
    """Frames per mission if every 20 m hop is a waypoint flown from rest: an upper bound."""
    return int(budget_s // flight_time(spacing_m, v_max, a_max)) + 1


def steps_per_epoch(frames: int, batch_size: int, epoch_over: str) -> int:
    sources = [0] * frames + [1] * frames  # one human and one pseudo image per frame
    return len(MixedBatchSampler(sources, batch_size, epoch=epoch_over))  # type: ignore[arg-type]


def flops_of(fn: object) -> float:
    assert callable(fn)
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return float(counter.get_total_flops())


def measure(frames: int, steps: int | None, runs: int) -> Costs:
    p = PROFILES["paper"]
    size, batch = p.image_width_px or p.camera_px, p.batch_size
    epoch_steps = steps or steps_per_epoch(frames, batch, p.epoch_over)
    print(f"one mission-1 epoch: {epoch_steps} steps of batch {batch} at {size}²", flush=True)
    gaps = service_steps(p.model_width, size, batch, epoch_steps)
    step_s = statistics.median(gaps)
    epoch1_s = step_s * epoch_steps  # the steady step; the first steps' warm-up left out
    print(f"  step {step_s:.2f} s (median of {len(gaps)}), epoch {epoch1_s:.0f} s", flush=True)

    torch.manual_seed(0)
    net = build_model(p.model_width, 7, p.dropout_p).eval()
    val_batch = torch.rand(batch, 3, size, size)
    val_batches = math.ceil(p.eval_val_images / batch)

    def val() -> None:
        with torch.inference_mode():
            net(val_batch)

    val_s = median_time(val, runs, warmup=1) * val_batches
    frame = torch.rand(1, 3, p.camera_px, p.camera_px)
    test = torch.rand(1, 3, size, size)
    frame_mc_s = median_time(
        lambda: mc_predict(net, frame, p.mc_samples, fast=True, bf16=False), runs, warmup=1
    )
    test_mc_s = median_time(
        lambda: mc_predict(net, test, p.test_mc_samples, fast=True, bf16=False), runs, warmup=1
    )
    print(
        f"  validation {val_s:.1f} s per epoch; MC T={p.mc_samples} {frame_mc_s:.2f} s per "
        f"400² frame, {test_mc_s:.2f} s per {size}² test image",
        flush=True,
    )
    return Costs(
        step_s=step_s,
        epoch1_s=epoch1_s,
        val_s=val_s,
        frame_mc_s=frame_mc_s,
        test_mc_s=test_mc_s,
        step_flop=step_flops(p.model_width, size, batch),
        val_flop=flops_of(val) * val_batches,
        frame_mc_flop=flops_of(lambda: mc_predict(net, frame, p.mc_samples, fast=True)),
        test_mc_flop=flops_of(lambda: mc_predict(net, test, p.test_mc_samples, fast=True)),
    )


def hours(seconds: float) -> str:
    return f"{seconds / 3600:,.1f} h" if seconds >= 3600 else f"{seconds / 60:,.1f} min"


def report(c: Costs, frames: int) -> None:
    p = PROFILES["paper"]
    rows = []  # (what, CPU seconds, FLOPs)
    pre_s, pre_f = p.pretrain_steps * c.step_s, p.pretrain_steps * c.step_flop
    rows.append((f"pretraining ({p.pretrain_steps} steps)", pre_s, pre_f))
    total_s, total_f = pre_s, pre_f
    for k in range(1, p.missions + 1):
        n = steps_per_epoch(k * frames, p.batch_size, p.epoch_over)
        train_s = p.max_epochs * (n * c.step_s + c.val_s)
        train_f = p.max_epochs * (n * c.step_flop + c.val_flop)
        infer_s = frames * c.frame_mc_s + p.eval_test_images * c.test_mc_s
        infer_f = frames * c.frame_mc_flop + p.eval_test_images * c.test_mc_flop
        rows.append(
            (
                f"mission {k}: {p.max_epochs} epochs × {n} steps; MC of {frames} frames "
                f"and {p.eval_test_images} test images",
                train_s + infer_s,
                train_f + infer_f,
            )
        )
        total_s += train_s + infer_s
        total_f += train_f + infer_f
    rows.append(("campaign", total_s, total_f))
    gpus = " | ".join(f"{g} fp32 / bf16 (estimate)" for g in GPUS)
    print(f"\n| what | this machine (measured step × count) | PFLOP | {gpus} |")
    print("|---|---|---|" + "---|" * len(GPUS))
    for what, secs, flop in rows:
        est = " | ".join(
            f"{hours(flop / (fp32 * 1e12 * UTILISATION['fp32']))} / "
            f"{hours(flop / (bf16 * 1e12 * UTILISATION['bf16']))}"
            for fp32, bf16 in GPUS.values()
        )
        print(f"| {what} | {hours(secs)} | {flop / 1e15:,.1f} | {est} |")
    print(
        "\nGPU columns: FLOPs / (published dense peak × an assumed utilisation, "
        f"{UTILISATION['fp32']:.0%} fp32, {UTILISATION['bf16']:.0%} bf16): an estimate, not a "
        "measurement. The CPU column is the measured step, validation and MC times times "
        "their counts."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p = PROFILES["paper"]
    parser.add_argument(
        "--frames",
        type=int,
        default=0,
        help="frames per mission (default: budget over a 20 m hop from rest, an upper bound)",
    )
    parser.add_argument(
        "--steps", type=int, default=0, help="steps to time (default: one mission-1 epoch)"
    )
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--save", type=Path, help="write the measured times and FLOPs here")
    parser.add_argument(
        "--measured", type=Path, help="report from a --save file instead of measuring"
    )
    args = parser.parse_args()
    frames = args.frames or default_frames(p.budget_s, p.capture_spacing_m, p.v_max, p.a_max)
    saved = json.loads(args.measured.read_text()) if args.measured else None
    machine = saved.pop("machine") if saved else describe()
    print(machine, flush=True)
    print(
        f"paper profile: {p.missions} missions, {frames} frames each, {p.max_epochs} epochs "
        f"(patience {p.patience}), MC T = {p.mc_samples}",
        flush=True,
    )
    if saved:
        costs = Costs(**saved)
    else:
        costs = measure(frames, args.steps or None, args.runs)
        if args.save:
            args.save.write_text(json.dumps({"machine": machine, **asdict(costs)}, indent=1))
    report(costs, frames)


if __name__ == "__main__":
    main()
