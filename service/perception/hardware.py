"""Which number formats the hardware computes natively (bf16 on CPU AMX / AVX512-BF16, CUDA),
and how fast it multiplies fp32 matrices (the machine line every benchmark prints)."""

from __future__ import annotations

import functools
import os
import time

import torch
from torch import nn

__all__ = ["bf16_supported", "matmul_gflops", "model_device"]


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


# oneDNN ISA caps (ONEDNN_MAX_CPU_ISA) under which it has no native bf16 instructions: a process
# capped like this (e.g. to emulate an older CPU) would run bf16 emulated, slower than fp32.
_ONEDNN_ISAS_WITHOUT_BF16 = frozenset(
    {"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI"}
)


@functools.cache
def _cpu_has_native_bf16() -> bool:
    cap = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").upper()
    if cap in _ONEDNN_ISAS_WITHOUT_BF16:
        return False
    # get_cpu_capability() reports "AMX" only for AMX parts (AVX512-BF16 shows as plain
    # "AVX512"), so the kernel's flag list is the authoritative source on Linux.
    capability = torch.backends.cpu.get_cpu_capability().upper()
    if "AMX" in capability:
        return True
    flags = _cpu_flags()
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """True where bfloat16 matrix maths runs natively (not emulated) on ``device``."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    if dev.type == "cpu":
        return _cpu_has_native_bf16()
    return False


def model_device(model: nn.Module) -> torch.device:
    """The device of the model's first parameter (CPU for a model without any)."""
    for p in model.parameters():
        return p.device
    return torch.device("cpu")


def matmul_gflops(threads: int | None = None, n: int = 1024, seconds: float = 0.5) -> float:
    """Sustained fp32 GEMM rate with ``threads`` torch threads (None: torch's current number),
    the best of repeated n x n matmuls over about ``seconds``."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads or before)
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
