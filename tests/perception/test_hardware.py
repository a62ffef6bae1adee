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


def test_an_isa_cap_with_bf16_leaves_the_cpu_to_decide() -> None:
    uncapped = _probe({"ONEDNN_MAX_CPU_ISA": ""})
    assert uncapped in {"True", "False"}
    assert _probe({"ONEDNN_MAX_CPU_ISA": "AVX512_CORE_AMX"}) == uncapped
