"""Upload latency and fusion throughput: a real uvicorn server on loopback, clients posting
400x400 PNG frames (validation, sha256, SQLite insert).

    .venv/bin/python benchmarks/ingest.py [--frames 400] [--clients 4] [--perception off|pipeline]
                                          [--rate R]

``--perception off`` (default): the storage path alone (target >= 100 frames/s on 2 cores).
``--perception pipeline``: what the service runs: uploads answer once stored while the perception
pipeline fuses behind them (quick profile's model, MC dropout); prints upload p50/p99 (target
p99 <= 50 ms at 4 vehicles), frames fused per second per core, and the delay from an upload's
answer to its frame being fused (polled from the live map).

Without ``--rate`` each client posts its next frame as soon as the last is answered (closed
loop, no pause): the store's saturation throughput, where the latency is about clients /
throughput by Little's law. ``--rate R``: each client is a vehicle sending R frames/s on a fixed
schedule (open loop, clients staggered), whatever the answers do; a frame's latency counts from
its scheduled send time, so a server that falls behind is charged for the queue too (no
coordinated omission). A flying vehicle sends about 0.1 frames/s (a waypoint image every 20 m
at 2 m/s, in-between frames on the way)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.live import live_server, token
from benchmarks.machine import print_machine
from service.core.images import encode_png
from service.core.settings import Settings


def filesystem(path: str) -> str:
    """The type of the filesystem ``path`` lies on (Linux /proc/mounts; "?" elsewhere)."""
    best, kind = "", "?"
    try:
        with open("/proc/mounts") as mounts:
            for line in mounts:
                _dev, point, fstype = line.split()[:3]
                if (path == point or path.startswith(point.rstrip("/") + "/")) and \
                        len(point) > len(best):
                    best, kind = point, fstype
    except OSError:
        pass
    return kind


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--perception", choices=["off", "pipeline"], default="off")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="frames/s per client on a fixed schedule (0: closed loop)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    # Smooth-ish images compress like real ones (pure noise would be 480 kB per PNG).
    base = rng.integers(0, 256, (50, 50, 3), dtype=np.uint8)
    import cv2

    images = []
    for i in range(16):
        img = cv2.resize(np.roll(base, i, axis=0), (400, 400), interpolation=cv2.INTER_CUBIC)
        noise = rng.integers(0, 8, img.shape, dtype=np.uint8)
        images.append(encode_png(cv2.add(img, noise)))
    with tempfile.TemporaryDirectory() as tmp:
        fstype = filesystem(os.path.realpath(tmp))
        settings = Settings(data_dir=Path(tmp), profile="quick", perception=args.perception,
                            embedded_worker=False)
        with live_server(settings) as server:
            url = server.url
            op = {"Authorization": f"Bearer {token(settings, 'operator')}"}
            with httpx.Client(base_url=url, headers=op, timeout=60) as c:
                env = c.post("/environments", json={"name": "bench", "width_m": 900,
                                                    "height_m": 900, "resolution_m": 0.15}).json()
                mission = c.post(f"/environments/{env['id']}/missions", json={
                    "budget_s": 1800, "altitude_m": 30, "camera_px": 400}).json()
            mid = mission["id"]

            start = [0.0]  # the paced schedule's origin, set when the timed part begins

            def post(seq: int) -> float:
                x = 30 + (seq % 20) * 40.0
                y = 30 + (seq // 20 % 20) * 40.0
                meta = json.dumps({"seq": seq, "kind": "waypoint" if seq == 0 else "in_between",
                                   "pose": {"x": x, "y": y, "z": 30}})
                t0 = time.perf_counter()
                if args.rate > 0 and seq < args.frames:
                    # Frame seq is client seq % clients's (seq // clients)-th send.
                    t0 = start[0] + (seq // args.clients + (seq % args.clients) / args.clients) \
                        / args.rate
                    time.sleep(max(0.0, t0 - time.perf_counter()))
                r = client.post(f"/missions/{mid}/frames", data={"meta": meta},
                                files={"image": ("f.png", images[seq % 16], "image/png")})
                assert r.status_code == 201, r.text
                return time.perf_counter() - t0

            with httpx.Client(base_url=url, headers=op, timeout=60,
                              limits=httpx.Limits(max_connections=args.clients)) as client:
                for seq in range(args.frames, args.frames + 8):  # warm-up: connections, caches
                    post(seq)
                t0 = start[0] = time.perf_counter()
                with ThreadPoolExecutor(args.clients) as pool:
                    # Client i sends frames i, i + clients, ... in order (its own thread).
                    per_client = [range(i, args.frames, args.clients) for i in range(args.clients)]
                    runs = pool.map(lambda seqs: [post(q) for q in seqs], per_client)
                    latencies = [lat for run in runs for lat in run]
                elapsed = time.perf_counter() - t0
                answered = time.perf_counter()
                drained = None
                if args.perception == "pipeline":
                    # next-waypoint answers once every frame of the mission is fused.
                    while True:
                        r = client.get(f"/missions/{mid}/next-waypoint")
                        if r.status_code == 200:
                            break
                        assert r.status_code == 202, r.text
                    drained = time.perf_counter()
    lat = np.asarray(latencies) * 1000
    size_kb = np.mean([len(i) for i in images]) / 1024
    print_machine()
    pacing = (f"each paced at {args.rate:g} frames/s ({args.rate * args.clients:g} frames/s "
              f"offered)" if args.rate > 0 else "closed loop, no pause")
    print(f"ingest ({'storage, perception pipeline behind it' if drained else 'storage path'}): "
          f"{args.frames} frames of 400x400 PNG (~{size_kb:.0f} KiB) with {args.clients} clients, "
          f"{pacing}; database on {fstype}")
    print(f"  {args.frames / elapsed:.1f} frames/s   p50 {np.percentile(lat, 50):.1f} ms   "
          f"p99 {np.percentile(lat, 99):.1f} ms   (targets: >= 100 frames/s storage path; "
          f"p99 <= 50 ms with the pipeline)")
    if drained is not None:
        total = drained - t0
        cores = os.cpu_count() or 1
        print(f"  fused {args.frames} frames in {total:.1f} s from the first upload: "
              f"{args.frames / total:.2f} frames/s = {args.frames / total / cores:.2f} per core; "
              f"last upload answered -> all fused: {drained - answered:.1f} s "
              f"(the end-to-end delay of the last frame)")


if __name__ == "__main__":
    main()
