"""Benchmark of the semantic map's storage: resident memory of a 6000 x 6000, K = 7 map, and fusion.

Run: PYTHONPATH=. python -m benchmarks.semantic_map
Prints: the map's layer bytes, the process's resident memory before and after a preallocated map
(psutil-free: /proc/self/statm), the time to fuse one 400 x 400 frame (leader-relative int16
evidence) beside a baseline measured in the same run (the bare float32 log-odds addition into a
K x 400 x 400 float32 block, the least any per-class log-odds update has to do).
"""

from __future__ import annotations

import os
import time

import numpy as np

from service.maps.semantic_map import SemanticMap, Window

H = W = 6000
K = 7
FRAME = 400


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def median_ms(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def main() -> None:
    rng = np.random.default_rng(0)
    before = rss_bytes()
    m = SemanticMap(H, W, K)  # preallocated: every page touched
    after = rss_bytes()
    print(f"map layers ({H}x{W}, K={K}): {m.nbytes / 2**30:.3f} GiB ({m.nbytes / 2**20:.0f} MiB)")
    print(f"resident memory added by the preallocated map: {(after - before) / 2**30:.3f} GiB")
    logits = rng.normal(size=(K, FRAME, FRAME)).astype(np.float32)
    probs = np.exp(logits)
    probs /= probs.sum(axis=0)
    unc = rng.random((FRAME, FRAME), dtype=np.float32)
    wins = [
        Window(int(rng.integers(0, H - FRAME)), int(rng.integers(0, W - FRAME)), FRAME, FRAME)
        for _ in range(30)
    ]
    it = iter(wins * 2)
    fuse = median_ms(lambda: m.fuse(next(it), probs, unc, training=False), 30)
    block = np.zeros((K, FRAME, FRAME), np.float32)
    base = median_ms(lambda: np.add(block, logits, out=block), 30)
    print(
        f"fuse one {FRAME}^2 frame: {fuse:.2f} ms; bare float32 addition: {base:.2f} ms "
        f"(ratio {fuse / base:.1f})"
    )
    print(f"peak resident memory: {rss_bytes() / 2**30:.3f} GiB")


if __name__ == "__main__":
    main()
