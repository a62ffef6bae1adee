"""MC-dropout inference benchmark: plain loop vs fast fp32 vs fast bf16.

Run from the repository root:

    .venv/bin/python benchmarks/perception.py [--runs 5] [--samples 8]

Random weights give near-tied logits, where bf16 rounding flips the argmax and the
agreement figure says nothing about a trained network. So the model is first fitted
for a few dozen steps on synthetic colour blocks (colour -> class), which makes its
predictions confident as a trained model's are; the printout says so.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import print_machine
from service.perception import mc_fast
from service.perception.erfnet import ERFNet, Width
from service.perception.mc_dropout import bf16_supported, mc_predict
from service.perception.mc_fast import (
    _dropout_mask,
    _get_plan,
    _NonBottleneck,
    _run_step,
    merge_samples,
)
from service.perception.registry import initial_model

FP32_FLOOR_S = 0.42  # T = 8, full ERFNet, 400x400 (from the design brief)
BF16_FLOOR_S = 0.06
TARGET_FP32_S = 0.55
TARGET_BF16_S = 0.20
TARGET_AGREEMENT = 0.99
TARGET_RANK_CORR = 0.95

PALETTE = np.array(
    [[255, 255, 255], [0, 0, 255], [0, 255, 255], [0, 255, 0], [255, 255, 0], [255, 0, 0]],
    np.float32,
)


def blob_batch(n: int, size: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Images of random colour rectangles with noise; label = colour index + 1."""
    rng = np.random.default_rng(seed)
    images = np.empty((n, size, size, 3), np.float32)
    labels = np.empty((n, size, size), np.int64)
    for i in range(n):
        lab = np.full((size, size), rng.integers(len(PALETTE)), np.int64)
        for _ in range(12):
            h, w = rng.integers(size // 10, size // 3, 2)
            r, c = rng.integers(0, size - h), rng.integers(0, size - w)
            lab[r : r + h, c : c + w] = rng.integers(len(PALETTE))
        images[i] = PALETTE[lab] / 255.0
        labels[i] = lab + 1
    images += rng.normal(0.0, 0.04, images.shape).astype(np.float32)
    x = torch.from_numpy(np.clip(images, 0, 1).transpose(0, 3, 1, 2).copy())
    return x, torch.from_numpy(labels)


def fit(model: ERFNet, steps: int, size: int) -> float:
    """Briefly train on blob images (dropout on, as in real training); returns the loss."""
    torch.manual_seed(0)
    opt = torch.optim.AdamW(model.parameters(), lr=5e-3)
    model.train()
    loss = torch.tensor(0.0)
    for step in range(steps):
        x, y = blob_batch(4, size, seed=step)
        loss = F.cross_entropy(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return float(loss.detach())


def gflop_per_pass(model: nn.Module, size: int) -> float:
    total = 0

    def hook(mod: nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal total
        assert isinstance(mod, nn.Conv2d | nn.ConvTranspose2d)
        kernel = mod.kernel_size[0] * mod.kernel_size[1]
        if isinstance(mod, nn.ConvTranspose2d):
            total += 2 * inp[0].numel() * mod.out_channels * kernel
        else:
            total += 2 * out.numel() * mod.in_channels * kernel

    handles = [
        m.register_forward_hook(hook)
        for m in model.modules()
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d)
    ]
    with torch.no_grad():
        model(torch.rand(1, 3, size, size))
    for h in handles:
        h.remove()
    return total / 1e9


def floor_pass(model: ERFNet, x: torch.Tensor, samples: int, bf16: bool) -> torch.Tensor:
    """The floor of MC dropout (issue 12): the deterministic prefix once, then the layers after
    the first dropout as ONE batched call at batch T (dropout masks applied), and the head;
    no softmax statistics. What any MC-dropout implementation has to compute at least."""
    plan = _get_plan(model, torch.bfloat16 if bf16 else torch.float32)
    first = plan.first_dropout
    assert first is not None
    n = int(x.shape[0])
    with torch.inference_mode():
        h = ERFNet.pad_input(x).to(dtype=plan.dtype, memory_format=torch.channels_last)
        for step in plan.steps[:first]:
            h = _run_step(step, h, None, stochastic=False)
        split = plan.steps[first]
        assert isinstance(split, _NonBottleneck)
        branch = split.branch(h)
        mask = _dropout_mask(n * samples, split.channels, split.p, x.device, None)
        h = merge_samples(branch, h, mask.to(plan.dtype))  # channels-last, batch T
        for step in plan.steps[first + 1 :]:
            h = _run_step(step, h, None, stochastic=True)
        return plan.head(h)


def median_time(fn: Callable[[], object], runs: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def rank_correlation(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman's rho: Pearson correlation of argsort ranks (ties broken by order)."""
    x, y = a.flatten().double().numpy(), b.flatten().double().numpy()
    rx = np.empty_like(x)
    ry = np.empty_like(y)
    rx[np.argsort(x, kind="stable")] = np.arange(x.size)
    ry[np.argsort(y, kind="stable")] = np.arange(y.size)
    return float(np.corrcoef(rx, ry)[0, 1])


def bench(width: Width, size: int, samples: int, runs: int, fit_steps: int) -> None:
    model = initial_model(width, 7, 0.5, seed=0)
    t0 = time.perf_counter()
    loss = fit(model, fit_steps, size=64)
    print(
        f"\n== {width} ERFNet, 1x3x{size}x{size}, T = {samples} "
        f"(fitted {fit_steps} steps on synthetic colour blocks in "
        f"{time.perf_counter() - t0:.1f} s, final loss {loss:.3f}: random weights would give "
        "near-tied logits and a meaningless bf16 agreement figure)"
    )
    gflop = gflop_per_pass(model, size)
    x, _ = blob_batch(1, size, seed=12345)
    native = bf16_supported("cpu")

    # Interleaved rounds: each round times every variant once, so load drifts hit all alike.
    variants: dict[str, Callable[[], object]] = {
        "plain": lambda: mc_predict(model, x, samples, fast=False, bf16=False),
        "fast32": lambda: mc_predict(model, x, samples, fast=True, bf16=False),
        "floor32": lambda: floor_pass(model, x, samples, bf16=False),
        "fast16": lambda: mc_predict(model, x, samples, fast=True, bf16=True),
        "floor16": lambda: floor_pass(model, x, samples, bf16=True),
    }
    for fn in variants.values():
        fn()  # warm-up: plans, allocator
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(runs):
        for key, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    plain, fast32, fast16 = med["plain"], med["fast32"], med["fast16"]

    def line(name: str, secs: float) -> str:
        rate = gflop * samples / secs
        return f"  {name:<34} {secs:7.3f} s/frame  ({rate:6.1f} GFLOP/s-equivalent)"

    print(f"  {gflop:.2f} GFLOP per full forward pass; median of {runs} runs after warm-up")
    print(line("(a) plain fp32 loop (baseline)", plain))
    print(line("(b) fast fp32", fast32) + f"  speed-up x{plain / fast32:.2f}")
    bf16_note = "native" if native else "EMULATED (no AMX/AVX512-BF16)"
    print(line(f"(c) fast bf16 [{bf16_note}]", fast16) + f"  speed-up x{plain / fast16:.2f}")
    print(line("(d) floor fp32 (same run)", med["floor32"]))
    print(line("(e) floor bf16 (same run)", med["floor16"]))
    print(
        f"  fast fp32 = {fast32 / med['floor32']:.2f} x its floor (target <= 1.25); "
        f"fast bf16 = {fast16 / med['floor16']:.2f} x its floor"
    )

    ref = mc_predict(model, x, samples, fast=True, bf16=False, seed=0)
    low = mc_predict(model, x, samples, fast=True, bf16=True, seed=0)
    agreement = float((ref.probs.argmax(1) == low.probs.argmax(1)).float().mean())
    confidence = float(ref.probs.amax(1).mean())
    rho = rank_correlation(ref.uncertainty, low.uncertainty)
    print(
        f"  mean max-probability of the fp32 MC mean {confidence:.3f}\n"
        f"  bf16 vs fp32 fast (same masks): argmax agreement {agreement * 100:.2f} %, "
        f"uncertainty rank correlation {rho:.4f}, max |dp| "
        f"{float((ref.probs - low.probs).abs().max()):.3f}"
    )

    if width == "full" and size == 400 and samples == 8:
        checks = [
            ("fp32 fast", fast32, TARGET_FP32_S, FP32_FLOOR_S),
            ("bf16 fast", fast16, TARGET_BF16_S, BF16_FLOOR_S),
        ]
        for name, secs, target, floor in checks:
            verdict = "met" if secs <= target else "MISSED"
            print(
                f"  {name}: {secs:.3f} s = {secs / floor:.2f} x floor ({floor} s); "
                f"target <= {target} s {verdict}"
            )
        for name, value, target in [
            ("agreement", agreement, TARGET_AGREEMENT),
            ("rank corr", rho, TARGET_RANK_CORR),
        ]:
            verdict = "met" if value >= target else "MISSED"
            print(f"  {name}: {value:.4f}; target >= {target} {verdict}")


def split_cells(model: ERFNet, x: torch.Tensor) -> int:
    """Cells per image at the first dropout's resolution (what the fast path chunks by)."""
    plan = _get_plan(model, torch.float32)
    assert plan.first_dropout is not None
    with torch.inference_mode():
        h = ERFNet.pad_input(x).to(memory_format=torch.channels_last)
        for step in plan.steps[: plan.first_dropout]:
            h = _run_step(step, h, None, stochastic=False)
    return int(h.shape[-2] * h.shape[-1])


def floor_only(samples: int, runs: int, sweep: bool, size: int = 400) -> None:
    model = initial_model("full", 7, 0.5, seed=0).eval()
    x, _ = blob_batch(1, size, seed=1)
    variants: dict[str, Callable[[], object]] = {
        "fast fp32": lambda: mc_predict(model, x, samples, fast=True, bf16=False),
        "floor fp32": lambda: floor_pass(model, x, samples, bf16=False),
    }
    threads = torch.get_num_threads()
    if sweep:
        cells = split_cells(model, x)
        names = ("_SAMPLE_PIXELS",)

        def per_call(k: int) -> Callable[[], object]:
            def run() -> object:
                saved = [getattr(mc_fast, name) for name in names]
                for name in names:
                    setattr(mc_fast, name, k * cells)
                try:
                    return mc_predict(model, x, samples, fast=True, bf16=False)
                finally:
                    for name, value in zip(names, saved, strict=True):
                        setattr(mc_fast, name, value)

            return run

        for k in sorted({1, 2, 4, samples}):
            if k <= samples:
                variants[f"fast, {k}/call"] = per_call(k)
    for fn in variants.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(runs):  # interleaved rounds
        for key, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    floor = med["floor fp32"]
    per_call_now = mc_fast.samples_per_call(samples, split_cells(model, x))
    print(
        f"  full ERFNet {size}², T = {samples}, {threads} threads, {runs} interleaved rounds; "
        f"the service's fast path runs {per_call_now} samples per call here"
    )
    for key, v in times.items():
        print(
            f"  {key:<14} median {med[key]:.3f} s (min {min(v):.3f}, max {max(v):.3f}) "
            f"= {med[key] / floor:.2f} x floor"
        )
    ratio = med["fast fp32"] / floor
    verdict = "met" if ratio <= 1.25 else "MISSED"
    print(f"  fast fp32 = {ratio:.2f} x its floor (target <= 1.25: {verdict}), {threads} threads")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--fit-steps", type=int, default=50)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument(
        "--floor-only",
        action="store_true",
        help="only fast fp32 against its floor, full ERFNet 400^2 (no fit, no bf16)",
    )
    parser.add_argument("--size", type=int, default=400, help="with --floor-only: image side")
    parser.add_argument(
        "--sweep",
        action="store_true",
        help="with --floor-only: also the fast path at 1, 2, 4 and T samples per batched call",
    )
    args = parser.parse_args()
    threads = args.threads
    torch.set_num_threads(threads)
    if args.floor_only:
        print_machine()
        floor_only(args.samples, args.runs, args.sweep, args.size)
        return
    print(
        f"torch {torch.__version__}, {threads} threads, CPU capability "
        f"{torch.backends.cpu.get_cpu_capability()}, native bf16: {bf16_supported('cpu')}, "
        f"load average {os.getloadavg()[0]:.2f} (other processes distort timings)"
    )
    print_machine()
    bench("full", 400, args.samples, args.runs, args.fit_steps)
    bench("lite", 200, args.samples, args.runs, args.fit_steps)


if __name__ == "__main__":
    main()
