"""What every benchmark prints first: the machine's fp32 matmul GFLOP/s (one core and all
threads), native bf16 support, and the load average, so figures from different machines can be
read as ratios."""

from __future__ import annotations

import os
import platform

import torch

from service.perception.hardware import bf16_supported, matmul_gflops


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
