"""What idle event streams cost the server: `/health` latency and the server's CPU with N open,
idle `GET /events` streams, the service's code beside an older tree's, in one run, and what a
vehicle's frame upload takes meanwhile.

Run: PYTHONPATH=. python -m benchmarks.event_streams [--streams 200,1000] [--seconds 10]
         [--before TREE] [--before-streams 200]
``TREE`` is a checkout of the code to compare with (e.g. `git worktree add /tmp/before
<commit>`); without it only this tree is measured. For each tree: `ipp serve` (tiny profile, a
fresh SQLite file, no worker) in its own process; first nothing open, then each N of streams, an
SSE connection that stays idle (no event is recorded); over ``--seconds``, `/health` is asked
20 times a second, a vehicle uploads a 48² frame to its mission 4 times a second (each
upload records an event, which every open stream is then sent: the streams are idle only
between uploads), and the server's CPU time is read from /proc. Prints p50/p99 of `/health`
and of the uploads, and the server's share of one core, with and without the streams.
Tokens: one per 8 streams (the default per-token cap).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

from benchmarks.live import cpu_seconds, live_server
from benchmarks.machine import print_machine

HERE = Path(__file__).resolve().parents[1]
PER_TOKEN = 8


def ipp(tree: Path, env: dict[str, str], *args: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        env={**env, "PYTHONPATH": str(tree)},
        cwd=tree,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    return done.stdout.strip().splitlines()[-1]


@dataclass
class Uploads:
    """Where the vehicle uploads, and the next frame's seq (one mission for every N)."""

    mission_id: int
    token: str
    seq: int = 0


def frame_png(seq: int) -> bytes:
    from service.core.images import encode_png

    rng = np.random.default_rng(seq)
    return encode_png(rng.integers(0, 256, (48, 48, 3), dtype=np.uint8))


def quantiles(latencies: list[float]) -> tuple[float, float]:
    p50 = statistics.median(latencies)
    p99 = statistics.quantiles(latencies, n=100)[98] if len(latencies) >= 2 else latencies[0]
    return p50, p99


async def measure(
    url: str, pid: int, tokens: list[str], streams: int, seconds: float, uploads: Uploads
) -> str:
    limits = httpx.Limits(max_connections=streams + 50, max_keepalive_connections=streams + 50)
    async with httpx.AsyncClient(timeout=120, limits=limits) as http:
        opened: list[httpx.Response] = []
        for i in range(streams):
            request = http.build_request(
                "GET",
                f"{url}/events",
                headers={"Authorization": f"Bearer {tokens[i // PER_TOKEN]}"},
            )
            response = await http.send(request, stream=True)
            if response.status_code != 200:
                raise RuntimeError(f"stream {i} answered {response.status_code}")
            opened.append(response)
        await asyncio.sleep(2.0)  # the streams' first reads are done
        latencies: list[float] = []
        # A client of its own: httpx's pool scans its connections on each request, and the
        # one holding the streams has a thousand of them.
        async with httpx.AsyncClient(timeout=120) as probe:
            upload_ms: list[float] = []
            vehicle = {"Authorization": f"Bearer {uploads.token}"}
            cpu0, t0 = cpu_seconds(pid), time.monotonic()
            tick = 0
            while time.monotonic() - t0 < seconds:
                start = time.perf_counter()
                assert (await probe.get(f"{url}/health")).status_code == 200
                latencies.append((time.perf_counter() - start) * 1e3)
                if tick % 5 == 0:  # 4 uploads a second beside 20 health checks
                    meta = json.dumps(
                        {
                            "seq": uploads.seq,
                            "kind": "waypoint",
                            "pose": {"x": 14.4, "y": 14.4, "z": 14.4},
                        }
                    )
                    sent = time.perf_counter()
                    answer = await probe.post(
                        f"{url}/missions/{uploads.mission_id}/frames",
                        headers=vehicle,
                        files={"image": ("f.png", frame_png(uploads.seq), "image/png")},
                        data={"meta": meta},
                    )
                    assert answer.status_code == 201, answer.text
                    upload_ms.append((time.perf_counter() - sent) * 1e3)
                    uploads.seq += 1
                tick += 1
                await asyncio.sleep(max(0.0, 0.05 - (time.perf_counter() - start)))
            share = (cpu_seconds(pid) - cpu0) / (time.monotonic() - t0)
        for response in opened:
            await response.aclose()
    p50, p99 = quantiles(latencies)
    up50, up99 = quantiles(upload_ms)
    return (
        f"{streams:5d} idle streams: /health p50 {p50:7.1f} ms, p99 {p99:8.1f} ms "
        f"({len(latencies)} requests); upload p50 {up50:7.1f} ms, p99 {up99:8.1f} ms "
        f"({len(upload_ms)} frames); server CPU {100 * share:5.1f} % of a core"
    )


def make_mission(url: str, operator: str, vehicle: str) -> Uploads:
    """A tiny area and a mission for the vehicle's uploads (48² camera, as the tiny profile)."""
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {operator}"}) as http:
        env = http.post(
            "/environments",
            json={"name": "bench", "width_m": 115.2, "height_m": 115.2, "resolution_m": 0.6},
        ).json()
        mission = http.post(
            f"/environments/{env['id']}/missions",
            json={"budget_s": 150.0, "altitude_m": 14.4, "camera_px": 48},
        )
        mission.raise_for_status()
    return Uploads(mission_id=int(mission.json()["id"]), token=vehicle)


def run_tree(tree: Path, label: str, streams: list[int], seconds: float) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        env = {
            **os.environ,
            "IPP_DATA_DIR": tmp,
            "IPP_PROFILE": "tiny",
            "IPP_EMBEDDED_WORKER": "false",
            "IPP_PERCEPTION": "off",
        }
        ipp(tree, env, "db", "upgrade")
        tokens = [
            ipp(tree, env, "token", "create", "--role", "annotator", "--name", f"bench-{i}")
            for i in range(max(streams) // PER_TOKEN + 1)
        ]
        with live_server({**env, "PYTHONPATH": str(tree)}, cwd=tree, timeout_s=60) as server:
            uploads = make_mission(
                server.url,
                ipp(tree, env, "token", "create", "--role", "operator", "--name", "bench-op"),
                ipp(tree, env, "token", "create", "--role", "vehicle", "--name", "bench-uav"),
            )
            for n in (0, *streams):
                figures = asyncio.run(
                    measure(server.url, server.pid, tokens, n, seconds, uploads)
                )
                print(f"{label}: {figures}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--streams", default="200,1000", help="comma-separated counts")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--before", type=Path, help="a checkout of the code to compare with")
    parser.add_argument("--before-streams", default="200", help="comma-separated counts")
    args = parser.parse_args()
    _soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 65536), hard))  # children inherit
    print_machine()
    if args.before is not None:
        counts = [int(n) for n in args.before_streams.split(",")]
        run_tree(args.before.resolve(), "before", counts, args.seconds)
    run_tree(HERE, "this tree", [int(n) for n in args.streams.split(",")], args.seconds)


if __name__ == "__main__":
    main()
