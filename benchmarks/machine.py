"""What every benchmark prints first: the machine's fp32 matmul GFLOP/s (one core and all
threads), native bf16 support, and the load average, so figures from different machines can be
read as ratios."""

from __future__ import annotations

import os
import platform
import time

import torch

from service.perception.hardware import bf16_supported


def matmul_gflops(threads: int, n: int = 1024, seconds: float = 0.5) -> float:
    """Sustained fp32 GEMM rate with ``threads`` torch threads (best of repeated n x n matmuls)."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b = torch.randn(n, n), torch.randn(n, n)
        torch.mm(a, b)  # warm-up
        best = float("inf")
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - t0)
        return 2 * n**3 / best / 1e9
    finally:
        torch.set_num_threads(before)


def load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def describe() -> str:
    cores = os.cpu_count() or 1
    one = matmul_gflops(1)
    every = matmul_gflops(torch.get_num_threads())
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return (
        f"machine: {platform.processor() or platform.machine()}, {cores} cores, GPU {gpu}; "
        f"fp32 matmul {one:.0f} GFLOP/s on 1 thread, {every:.0f} GFLOP/s on "
        f"{torch.get_num_threads()}; native bf16: {'yes' if bf16_supported('cpu') else 'no'}; "
        f"load average {load_average()}"
    )


def print_machine() -> None:
    print(describe(), flush=True)


if __name__ == "__main__":
    print_machine()
