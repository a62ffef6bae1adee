"""Which number formats count as native: a process whose oneDNN is capped below bf16 must not
choose bf16 (it would run emulated, slower than fp32)."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = "from service.perception.hardware import bf16_supported; print(bf16_supported('cpu'))"


def _probe(env: dict[str, str]) -> str:
    import os

    out = subprocess.run([sys.executable, "-c", PROBE], env={**os.environ, **env},
                         capture_output=True, text=True, check=True, timeout=120)
    return out.stdout.strip()


@pytest.mark.parametrize("var", ["ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"])
@pytest.mark.parametrize("isa", ["AVX2", "avx512_core"])
def test_an_isa_cap_below_bf16_means_no_native_bf16(var: str, isa: str) -> None:
    assert _probe({var: isa}) == "False"


def _kernel_says_bf16() -> bool | None:
    """What the kernel's CPU flags say (None where there is no /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return None
    flags = {f for line in text.splitlines() if line.startswith("flags") for f in line.split()}
    return bool(flags & {"avx512_bf16", "amx_bf16"})


def test_an_isa_cap_with_bf16_leaves_the_cpu_to_decide() -> None:
    # Uncapped, and capped at an ISA that has bf16, the answer is the CPU's own: on Linux,
    # whether the kernel lists a bf16 instruction set among the CPU's flags.
    uncapped = _probe({"ONEDNN_MAX_CPU_ISA": ""})
    expected = _kernel_says_bf16()
    if expected is None:
        pytest.skip("no /proc/cpuinfo to read the CPU's flags from")
    assert uncapped == str(expected)
    assert _probe({"ONEDNN_MAX_CPU_ISA": "AVX512_CORE_AMX"}) == uncapped
