"""Frames/s for the storage path: a real uvicorn server on loopback, clients posting 400x400
PNG frames (validation, sha256, SQLite insert). Target: >= 100 frames/s on 2 cores.

    .venv/bin/python benchmarks/ingest.py [--frames 400] [--clients 4] [--fuse]

``--fuse`` also runs MC-dropout perception and map fusion per frame (the quick profile's
model), to show what the full ingest path costs next to the storage path."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.live import live_server, token
from service.core.images import encode_png
from service.core.settings import Settings


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--fuse", action="store_true")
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
        settings = Settings(data_dir=Path(tmp), profile="quick", fuse_on_ingest=args.fuse,
                            embedded_worker=False)
        with live_server(settings) as url:
            op = {"Authorization": f"Bearer {token(settings, 'operator')}"}
            with httpx.Client(base_url=url, headers=op, timeout=60) as c:
                env = c.post("/environments", json={"name": "bench", "width_m": 900,
                                                    "height_m": 900, "resolution_m": 0.15}).json()
                mission = c.post(f"/environments/{env['id']}/missions", json={
                    "budget_s": 1800, "altitude_m": 30, "camera_px": 400}).json()
            mid = mission["id"]

            def post(seq: int) -> float:
                x = 30 + (seq % 20) * 40.0
                y = 30 + (seq // 20 % 20) * 40.0
                meta = json.dumps({"seq": seq, "kind": "in_between",
                                   "pose": {"x": x, "y": y, "z": 30}})
                t0 = time.perf_counter()
                r = client.post(f"/missions/{mid}/frames", data={"meta": meta},
                                files={"image": ("f.png", images[seq % 16], "image/png")})
                assert r.status_code == 201, r.text
                return time.perf_counter() - t0

            with httpx.Client(base_url=url, headers=op, timeout=60,
                              limits=httpx.Limits(max_connections=args.clients)) as client:
                for seq in range(args.frames, args.frames + 8):  # warm-up: connections, caches
                    post(seq)
                t0 = time.perf_counter()
                with ThreadPoolExecutor(args.clients) as pool:
                    latencies = list(pool.map(post, range(args.frames)))
                elapsed = time.perf_counter() - t0
    lat = np.asarray(latencies) * 1000
    size_kb = np.mean([len(i) for i in images]) / 1024
    print(f"ingest ({'storage + perception + fusion' if args.fuse else 'storage path'}): "
          f"{args.frames} frames of 400x400 PNG (~{size_kb:.0f} KiB) with {args.clients} clients")
    print(f"  {args.frames / elapsed:.1f} frames/s   p50 {np.percentile(lat, 50):.1f} ms   "
          f"p99 {np.percentile(lat, 99):.1f} ms   (target >= 100 frames/s for the storage path)")


if __name__ == "__main__":
    main()
