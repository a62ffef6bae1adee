"""Issue 12's figures in one go, for a quiet machine: every benchmark in sequence, the machine
line first, everything printed also written to a log file.

    PYTHONPATH=. .venv/bin/python -m benchmarks.quiet_run [--log FILE] [--progress-db FILE]
        [--only NAME ...] [--skip NAME ...] [--smoke]

Steps (about 30 minutes on a quiet 2-core machine; ``--smoke`` shrinks every size to check
the chain end to end in a few minutes, its figures mean nothing):

1. ``ingest``: upload with the perception pipeline fusing behind it, 4 vehicles (item 1), then
   the storage path alone with the same frames and clients as its baseline, both closed loop
   (saturation), and the storage path with its database in tmpfs (``/dev/shm``) as the
   control for the filesystem; then 4 vehicles paced at 2.5 frames/s each (25x a flying
   vehicle's rate) with the pipeline fusing behind them, and the same paced storage path alone;
2. ``labeling``: the labelling tail, 1 and 16 annotators (item 2);
3. ``planning``: fusion and the planner step on the 6000² map (item 3);
4. ``mc``: MC dropout against its floor in the same rounds, with the samples-per-call sweep, on
   2 threads and then 1 (item 4);
5. ``lightning``: Lightning's overhead as whole fits (item 6), 12-minute budget;
6. ``slowdemo``: the quick demo's first run on an emulated issue-12 machine (item 5,
   ``benchmarks/slow_machine.py``: needs root and the cgroup v1 cpu controller), ~10 minutes;
7. ``progress``: ``/labeling/progress`` at 5 M queries (issue 11); with ``--progress-db FILE``
   the file is seeded once (``--keep``) and timed again on later runs.

A step that fails is reported and the run goes on; the exit status is 1 if any step failed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Step:
    name: str
    title: str
    full: list[list[str]]
    smoke: list[list[str]]


def steps(progress_db: Path | None) -> list[Step]:
    py = sys.executable
    keep = ["--keep", str(progress_db)] if progress_db is not None else []
    smoke_db = ["--keep", str(progress_db.with_suffix(".smoke.sqlite3"))] if progress_db else []
    # The smoke planner runs on a 3200² map (the script keeps its cell indices, e.g. the
    # vehicle at (3000, 3000), so it needs at least that).
    small_planning = "import benchmarks.planning as p; p.H = p.W = 3200; p.main()"
    # A first run: an empty pretraining cache and a fresh output folder, both removed after.
    ipp = Path(py).with_name("ipp")
    demo = (
        'd=$(mktemp -d) && IPP_CACHE_DIR="$d/cache" ' + str(ipp) + ' demo --profile {} '
        '--out "$d/out"; rc=$?; cat "$d/out/phases.json"; sed -n 3,12p "$d/out/report.md"; '
        'rm -rf "$d"; exit $rc'
    )
    return [
        Step(
            "ingest",
            "item 1: upload p50/p99 with fusion on at 4 vehicles, then the storage path alone; "
            "closed loop, then paced",
            [
                [py, "benchmarks/ingest.py", "--frames", "400", "--clients", "4",
                 "--perception", "pipeline"],
                [py, "benchmarks/ingest.py", "--frames", "400", "--clients", "4",
                 "--perception", "off"],
                # Control: the same on a database in tmpfs, no disk and no filesystem journal
                # under the commits (the closed-loop tail is ext4's: benchmarks/HISTORY.md).
                ["env", "TMPDIR=/dev/shm", py, "benchmarks/ingest.py", "--frames", "400",
                 "--clients", "4", "--perception", "off"],
                [py, "benchmarks/ingest.py", "--frames", "200", "--clients", "4",
                 "--rate", "2.5", "--perception", "pipeline"],
                [py, "benchmarks/ingest.py", "--frames", "200", "--clients", "4",
                 "--rate", "2.5", "--perception", "off"],
            ],
            [
                [py, "benchmarks/ingest.py", "--frames", "4", "--clients", "4",
                 "--perception", "pipeline"],
                [py, "benchmarks/ingest.py", "--frames", "4", "--clients", "4",
                 "--perception", "off"],
                [py, "benchmarks/ingest.py", "--frames", "8", "--clients", "4",
                 "--rate", "2.5", "--perception", "pipeline"],
            ],
        ),
        Step(
            "labeling",
            "item 2: labelling tail, 1 and 16 annotators (answers/s, requests/s, p99)",
            [[py, "-m", "benchmarks.labeling", "--levels", "1", "16"]],
            [[py, "-m", "benchmarks.labeling", "--levels", "1", "4", "--queries", "50"]],
        ),
        Step(
            "planning",
            "item 3: planner step on the 6000² map, tables kept vs rebuilt",
            [[py, "benchmarks/planning.py"]],
            [[py, "-c", small_planning]],
        ),
        Step(
            "mc",
            "item 4: MC dropout vs its floor (full ERFNet 400², T = 8), 2 threads then 1",
            [
                [py, "benchmarks/perception.py", "--floor-only", "--sweep", "--runs", "5",
                 "--threads", "2"],
                [py, "benchmarks/perception.py", "--floor-only", "--sweep", "--runs", "5",
                 "--threads", "1"],
            ],
            [
                [py, "benchmarks/perception.py", "--floor-only", "--sweep", "--runs", "1",
                 "--threads", "2", "--size", "64"],
                [py, "benchmarks/perception.py", "--floor-only", "--sweep", "--runs", "1",
                 "--threads", "1", "--size", "64"],
            ],
        ),
        Step(
            "lightning",
            "item 6: Lightning overhead as whole fits (lite/full at 200² and 400²)",
            [[py, "-m", "benchmarks.lightning_overhead", "--minutes", "12"]],
            [
                [py, "-m", "benchmarks.lightning_overhead", "--steps", "4", "--rounds", "1",
                 "--configs", "lite:48:4,full:48:1", "--batches-per-epoch", "2"],
            ],
        ),
        Step(
            "slowdemo",
            "item 5: the quick demo, first run (empty pretraining cache), on an emulated "
            "issue-12 machine (AVX2, no bf16, CPU quota to 106 GFLOP/s; root, cgroup v1)",
            [[py, "-m", "benchmarks.slow_machine", "--", "sh", "-c", demo.format("quick")]],
            [[py, "-m", "benchmarks.slow_machine", "--", "sh", "-c", demo.format("tiny")]],
        ),
        Step(
            "progress",
            "issue 11: /labeling/progress at 5 M pixel queries, counters vs full scan",
            [[py, "-m", "benchmarks.progress", *keep]],
            [[py, "-m", "benchmarks.progress", "--queries", "20000", "--tasks", "40",
              "--repeats", "3", *smoke_db]],
        ),
    ]  # fmt: skip


class Tee:
    def __init__(self, log: TextIO) -> None:
        self.log = log

    def line(self, text: str) -> None:
        print(text, flush=True)
        self.log.write(text + "\n")
        self.log.flush()


def run(command: list[str], out: Tee, env: dict[str, str]) -> int:
    out.line("$ " + " ".join(command))
    proc = subprocess.Popen(
        command,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        bufsize=1,
    )
    assert proc.stdout is not None
    for text in proc.stdout:
        out.line(text.rstrip("\n"))
    return proc.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    parser.add_argument("--log", type=Path, default=Path(f"quiet_run-{stamp}.log"))
    parser.add_argument("--progress-db", type=Path, default=None, help="kept progress DB")
    parser.add_argument("--only", nargs="+", default=None, help="run only these steps")
    parser.add_argument("--skip", nargs="+", default=[], help="leave these steps out")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: checks the chain only")
    args = parser.parse_args()
    plan = steps(args.progress_db)
    names = [s.name for s in plan]
    for name in [*(args.only or []), *args.skip]:
        if name not in names:
            raise SystemExit(f"unknown step {name!r}; steps are {', '.join(names)}")
    chosen = [s for s in plan if (args.only is None or s.name in args.only)]
    chosen = [s for s in chosen if s.name not in args.skip]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("PYTHONWARNINGS", "ignore")
    started = time.perf_counter()
    results: list[tuple[str, int, float]] = []
    with args.log.open("w", encoding="utf-8") as log:
        out = Tee(log)
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        out.line(
            f"quiet run {'(SMOKE: tiny sizes, figures mean nothing) ' if args.smoke else ''}"
            f"{stamp}, commit {commit or '?'}, steps {' '.join(s.name for s in chosen)}, "
            f"log {args.log}"
        )
        run([sys.executable, "-m", "benchmarks.machine"], out, env)
        load = os.getloadavg()[0]
        if load > 0.5 and not args.smoke:
            out.line(f"WARNING: load average {load:.2f} at the start: the machine is not quiet")
        for step in chosen:
            out.line(f"\n===== {step.name}: {step.title}")
            t0 = time.perf_counter()
            rc = 0
            for command in step.smoke if args.smoke else step.full:
                rc = run(command, out, env) or rc
            elapsed = time.perf_counter() - t0
            results.append((step.name, rc, elapsed))
            out.line(f"----- {step.name}: {'ok' if rc == 0 else f'FAILED (exit {rc})'}, "
                     f"{elapsed:.0f} s")  # fmt: skip
        out.line("\n===== summary")
        for name, rc, elapsed in results:
            out.line(f"  {name:<10} {'ok' if rc == 0 else f'FAILED ({rc})':<12} {elapsed:6.0f} s")
        load_end = " ".join(f"{v:.2f}" for v in os.getloadavg())
        out.line(
            f"  total {time.perf_counter() - started:.0f} s; load average at the end {load_end}"
        )
    if any(rc for _n, rc, _t in results):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
