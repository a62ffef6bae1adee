"""GET latency while vehicles upload frames: the read-session dependency against the commit
before it, in one run. Each side runs its own ``ipp serve --no-worker`` (tiny profile,
perception inline, so every upload is a write transaction plus its fusion) on a fresh SQLite
file; ``--vehicles`` threads upload frames as fast as they are answered while ``--readers``
threads read the mission, its list and its frames. Prints p50/p99 of the reads and the
uploads per side and the ratio current / baseline.

    .venv/bin/python -m benchmarks.read_latency [--baseline REF] [--seconds 30]
        [--vehicles 4] [--readers 4] [--rounds 3] [--other-writer HOLD_S,PAUSE_S]

``--baseline`` (default ``HEAD~1``) is checked out into a temporary git worktree and served
with this checkout's Python environment; ``--baseline none`` measures this checkout only.
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

from benchmarks.live import free_port, wait_for_health
from benchmarks.machine import describe
from service.core.images import encode_png
from service.core.processes import stop_process

ROOT = Path(__file__).resolve().parents[1]
ENV = {"name": "reads", "width_m": 115.2, "height_m": 115.2, "resolution_m": 0.6}
MISSION = {"budget_s": 100_000.0, "altitude_m": 14.4, "camera_px": 48, "step_px": 24}


@contextmanager
def served(tree: Path, data_dir: Path) -> Iterator[tuple[str, str]]:
    """``ipp serve`` of the source in ``tree``; yields its URL and an operator token."""
    port = free_port()
    env = {
        **os.environ,
        "PYTHONPATH": str(tree),
        "IPP_DATA_DIR": str(data_dir),
        "IPP_PROFILE": "tiny",
        "IPP_PERCEPTION": "inline",
        "IPP_EMBEDDED_WORKER": "false",
    }
    env.pop("IPP_DATABASE_URL", None)
    cli = [sys.executable, "-m", "service.cli"]
    subprocess.run([*cli, "db", "upgrade"], env=env, cwd=tree, check=True, capture_output=True)
    made = subprocess.run(
        [*cli, "token", "create", "--role", "operator", "--name", "bench"],
        env=env,
        cwd=tree,
        check=True,
        capture_output=True,
        text=True,
    )
    token = made.stdout.strip().split()[-1]
    command = [*cli, "serve", "--no-worker", "--port", str(port)]
    process = subprocess.Popen(
        command, env=env, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for_health(process, base)
        yield base, token
    finally:
        stop_process(process, timeout_s=30)


def measure(
    base: str,
    token: str,
    seconds: float,
    vehicles: int,
    readers: int,
    other_writer: tuple[Path, float, float] | None = None,
) -> dict[str, list[float]]:
    """``other_writer``: (the database file, hold s, pause s): another process's writes (the
    worker storing a model version, a rebuild's snapshot) hold SQLite's write lock that long,
    then let go for the pause, over and over."""
    headers = {"Authorization": f"Bearer {token}"}
    latency: dict[str, list[float]] = defaultdict(list)
    statuses: dict[int, int] = defaultdict(int)
    lock = threading.Lock()
    with httpx.Client(base_url=base, headers=headers, timeout=60) as client:
        env = client.post("/environments", json=ENV).json()
        missions = []
        for k in range(vehicles):  # one area per vehicle: one flying mission per area
            area = client.post("/environments", json={**ENV, "name": f"reads-{k}"}).json()
            missions.append(
                client.post(f"/environments/{area['id']}/missions", json=MISSION).json()
            )
        del env
    stop = threading.Event()
    rng = np.random.default_rng(0)
    image = encode_png(rng.integers(0, 255, (48, 48, 3), dtype=np.uint8))

    def timed(client: httpx.Client, name: str, method: str, url: str, **kw: object) -> None:
        started = time.perf_counter()
        response = client.request(method, url, **kw)  # type: ignore[arg-type]
        took = (time.perf_counter() - started) * 1000
        with lock:
            latency[name].append(took)
            statuses[response.status_code] += 1

    def fly(mission: dict[str, object]) -> None:
        with httpx.Client(base_url=base, headers=headers, timeout=60) as client:
            seq = 0
            while not stop.is_set():
                x = 14.4 + (seq % 20) * 4.0
                pose = {"x": x, "y": 14.4, "z": 14.4}
                meta = json.dumps({"seq": seq, "kind": "in_between", "pose": pose})
                timed(
                    client,
                    "POST frame",
                    "POST",
                    f"/missions/{mission['id']}/frames",
                    files={"image": ("f.png", image, "image/png")},
                    data={"meta": meta},
                )
                seq += 1

    def read(k: int) -> None:
        mission = missions[k % len(missions)]
        paths = [
            f"/missions/{mission['id']}",
            f"/environments/{mission['environment_id']}/missions",
            f"/missions/{mission['id']}/frames",
        ]
        with httpx.Client(base_url=base, headers=headers, timeout=60) as client:
            i = 0
            while not stop.is_set():
                timed(client, "GET", "GET", paths[i % len(paths)])
                i += 1

    def write_elsewhere(path: Path, hold_s: float, pause_s: float) -> None:
        other = sqlite3.connect(str(path), timeout=30, isolation_level=None)
        try:
            while not stop.is_set():
                other.execute("BEGIN IMMEDIATE")
                other.execute("UPDATE principal SET name = name")
                time.sleep(hold_s)
                other.execute("COMMIT")
                time.sleep(pause_s)
        finally:
            other.close()

    threads = [threading.Thread(target=fly, args=(m,)) for m in missions]
    if other_writer is not None:
        threads.append(threading.Thread(target=write_elsewhere, args=other_writer))
    threads += [threading.Thread(target=read, args=(k,)) for k in range(readers)]
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    bad = {s: n for s, n in statuses.items() if s >= 500}
    if bad:
        print(f"  5xx answers: {bad}", flush=True)
    return latency


def baseline_tree(ref: str, tmp: Path) -> Path:
    tree = tmp / "baseline"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), ref],
        check=True,
        capture_output=True,
    )
    return tree


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="HEAD~1", help="git ref, or 'none'")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--vehicles", type=int, default=4)
    parser.add_argument("--readers", type=int, default=4)
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="the sides alternate this many times (ABAB...): a load that "
        "drifts over the run falls on both",
    )
    parser.add_argument(
        "--other-writer",
        default=None,
        metavar="HOLD_S,PAUSE_S",
        help="also hold the write lock from another connection HOLD_S seconds out of every "
        "HOLD_S + PAUSE_S (as the worker's writes do)",
    )
    args = parser.parse_args()
    print(describe(), flush=True)
    results: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    rounds: dict[str, list[float]] = defaultdict(list)  # GET p99 of each round, per side
    with tempfile.TemporaryDirectory(prefix="ipp-reads-") as tmp_name:
        tmp = Path(tmp_name)
        sides = [("current", ROOT)]
        if args.baseline != "none":
            sides.insert(0, (f"baseline {args.baseline}", baseline_tree(args.baseline, tmp)))
        try:
            for k in range(args.rounds):
                for name, tree in sides:
                    data_dir = tmp / f"{name.replace(' ', '-')}-{k}"
                    other = None
                    if args.other_writer:
                        hold, pause = (float(v) for v in args.other_writer.split(","))
                        other = (data_dir / "ipp.sqlite3", hold, pause)
                    with served(tree, data_dir) as (base, token):
                        got = measure(base, token, args.seconds, args.vehicles, args.readers, other)
                    for what, values in got.items():
                        results[name][what] += values
                    rounds[name].append(float(np.percentile(got["GET"], 99)))
                    print(
                        f"round {k + 1} {name}: {args.vehicles} vehicles upload, "
                        f"{args.readers} readers, {args.seconds:.0f} s: GET p99 "
                        f"{rounds[name][-1]:.1f} ms",
                        flush=True,
                    )
        finally:
            if args.baseline != "none":
                subprocess.run(
                    [
                        "git",
                        "-C",
                        str(ROOT),
                        "worktree",
                        "remove",
                        "--force",
                        str(tmp / "baseline"),
                    ],
                    capture_output=True,
                )
    print(f"\n{'side':<24}{'what':<12}{'n':>7}{'p50 ms':>9}{'p99 ms':>9}")
    for name, latency in results.items():
        for what in sorted(latency):
            p50, p99 = np.percentile(latency[what], [50, 99])
            print(f"{name:<24}{what:<12}{len(latency[what]):>7}{p50:>9.1f}{p99:>9.1f}")
    if len(results) == 2:
        (_, before), (_, after) = results.items()
        for what in ("GET", "POST frame"):
            b99, a99 = np.percentile(before[what], 99), np.percentile(after[what], 99)
            print(f"{what}: p99 current / baseline = {a99 / b99:.2f} (pooled over rounds)")
        (_, b_rounds), (_, a_rounds) = rounds.items()
        ratios = [a / b for a, b in zip(a_rounds, b_rounds, strict=True)]
        print("GET p99 current / baseline per round: " + ", ".join(f"{r:.2f}" for r in ratios))
    return 0


if __name__ == "__main__":
    sys.exit(main())
