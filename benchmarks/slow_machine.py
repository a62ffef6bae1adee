"""Run a command on an emulated slower machine: the CPU's vector ISA capped below AVX-512 and
bf16 (oneDNN, MKL and ATen), and a CPU-time quota that brings fp32 matmul down to a target
GFLOP/s over all cores (cgroup v1 ``cpu`` controller; needs root).

    sudo PYTHONPATH=. .venv/bin/python -m benchmarks.slow_machine [--gflops 106] -- CMD ...

The default target is the issue-12 machine: 53 GFLOP/s per core on 2 cores, no native bf16.
The group gets 10x the default CPU shares, so other processes on the machine take only what
its quota leaves (the figures still mean most on a quiet machine). It prints the GFLOP/s
measured inside the group before running the command, and the command's wall time after;
the command's exit status is passed on. The group is removed at the end.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

CGROUP_CPU = Path("/sys/fs/cgroup/cpu")
PERIOD_US = 20_000  # short periods: a throttled group runs in small slices, not 100 ms bursts
# No AVX-512 and no bf16 anywhere torch computes (oneDNN convolutions, MKL GEMM, ATen kernels).
CAPPED_ISA = {
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
    "ATEN_CPU_CAPABILITY": "avx2",
}
PROBE = (
    "import torch; from service.perception.hardware import bf16_supported, matmul_gflops; "
    "print(f'{matmul_gflops(torch.get_num_threads(), seconds={seconds}):.1f}', "
    "bf16_supported('cpu'))"
)


def probe(env: dict[str, str], seconds: float, cgroup: Path | None = None) -> tuple[float, bool]:
    """(fp32 matmul GFLOP/s on all threads, native bf16) of a fresh process with ``env``."""
    code = PROBE.replace("{seconds}", str(seconds))
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
        preexec_fn=(lambda: join(cgroup)) if cgroup else None,
    ).stdout.split()
    return float(out[0]), out[1] == "True"


def join(cgroup: Path) -> None:
    (cgroup / "cgroup.procs").write_text(str(os.getpid()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gflops", type=float, default=106.0,
                        help="fp32 matmul GFLOP/s over all cores to emulate (default 2 x 53)")
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to run after --")
    if not (CGROUP_CPU / "cpu.cfs_quota_us").exists():
        sys.exit(f"no cgroup v1 cpu controller at {CGROUP_CPU}: cannot emulate a slower machine")
    cores = os.cpu_count() or 1
    env = {**os.environ, **CAPPED_ISA}
    cgroup = CGROUP_CPU / f"ipp-slow-{os.getpid()}"
    cgroup.mkdir()
    try:
        (cgroup / "cpu.cfs_period_us").write_text(str(PERIOD_US))
        (cgroup / "cpu.shares").write_text("10240")
        capped, _ = probe(env, seconds=2.0, cgroup=cgroup)  # the ISA cap alone, no quota yet
        share = min(1.0, args.gflops / capped)
        for _ in range(6):  # the quota's effect on the probe is not exactly linear: correct it
            (cgroup / "cpu.cfs_quota_us").write_text(
                str(max(1000, round(share * cores * PERIOD_US)))
            )
            inside, bf16 = probe(env, seconds=3.0, cgroup=cgroup)
            if abs(inside / args.gflops - 1) < 0.03:
                break
            share = min(1.0, share * args.gflops / inside)
        print(
            f"slow machine: {cores} cores capped to AVX2 ({capped:.0f} GFLOP/s), quota "
            f"{share * cores:.2f} cores -> {inside:.0f} GFLOP/s measured inside (target "
            f"{args.gflops:.0f}); native bf16: {'yes' if bf16 else 'no'}",
            flush=True,
        )
        start = time.perf_counter()
        child = subprocess.Popen(command, env=env, preexec_fn=lambda: join(cgroup))
        # SIGTERM / SIGINT go to the command (which ends what it started), then the group goes.
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda signum, _frame: child.send_signal(signum))
        code = child.wait()
        print(f"slow machine: the command took {time.perf_counter() - start:.1f} s (exit {code})",
              flush=True)
    finally:
        # Anything the command left behind is moved out, so the group can go.
        for pid in (cgroup / "cgroup.procs").read_text().split():
            (CGROUP_CPU / "cgroup.procs").write_text(pid)
        cgroup.rmdir()
    sys.exit(code)


if __name__ == "__main__":
    main()
