"""Which number formats the hardware computes natively (bf16 on CPU AMX / AVX512-BF16, CUDA)."""

from __future__ import annotations

import functools

import torch
from torch import nn

__all__ = ["bf16_supported", "model_device"]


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


@functools.cache
def _cpu_has_native_bf16() -> bool:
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
