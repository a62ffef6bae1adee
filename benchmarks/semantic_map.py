"""Benchmark of the semantic map's storage: memory of a 6000 x 6000, K = 7 map, and fusion cost,
the service's map beside the int16 map it replaced, in one run.

Run: PYTHONPATH=. python -m benchmarks.semantic_map [--repeats N]
Prints: the machine line; for each layout the layer bytes, the resident memory a preallocated
map adds (/proc/self/statm) and the median time to fuse one 400 x 400 frame into random places;
the ratio of the two fusion times; and the bare float32 log-odds addition into a K x 400 x 400
block (the least any per-class update has to do). The layouts are timed in interleaved rounds
so that load drifting during the run charges both alike.

The baseline, ``Int16LeaderMap``, is the service's previous layout, kept here only to be
measured against: int16 leader-relative evidence at 1600 units per nat, clamped 20.48 nat below
the leader (which made a cell forget after a few confident views).
"""

from __future__ import annotations

import argparse
import gc
import os
import time
from collections.abc import Callable

import cv2
import numpy as np
import numpy.typing as npt

from benchmarks.machine import print_machine
from service.maps.semantic_map import SemanticMap, Window

H = W = 6000
K = 7
FRAME = 400


class Int16LeaderMap:
    """The previous layout: int16 evidence, float32 uncertainty, two uint16 counts per cell."""

    scale = 1600.0

    def __init__(self, height: int, width: int, k: int) -> None:
        self.k = k
        self.evidence = np.zeros((k, height, width), np.int16)
        self.uncertainty = np.zeros((height, width), np.float32)
        self.hits = np.zeros((height, width), np.uint16)
        self.train_hits = np.zeros((height, width), np.uint16)
        for layer in (self.evidence, self.uncertainty, self.hits, self.train_hits):
            layer.fill(0)  # preallocated, as the service's map

    @property
    def nbytes(self) -> int:
        layers = (self.evidence, self.uncertainty, self.hits, self.train_hits)
        return int(sum(a.nbytes for a in layers))

    def fuse(
        self, window: Window, probs: npt.NDArray[np.float32], unc: npt.NDArray[np.float32]
    ) -> None:
        rows = slice(window.row0, window.row0 + window.rows)
        cols = slice(window.col0, window.col0 + window.cols)
        p = np.clip(probs, 0.01, 0.99)
        s = p.sum(axis=0)
        logit = np.log(p / (s - p))
        ev = self.evidence[:, rows, cols]
        for i in range(self.k):  # e_i + S * logit_i, and the running max
            cv2.addWeighted(ev[i], 1.0, logit[i], self.scale, 0.0, dst=logit[i], dtype=cv2.CV_32F)
            if i == 0:
                np.copyto(s, logit[0])
            else:
                np.maximum(s, logit[i], out=s)
        for i in range(self.k):  # minus the max, rounded and saturated to int16
            cv2.addWeighted(logit[i], 1.0, s, -1.0, 0.0, dst=ev[i], dtype=cv2.CV_16S)
        hits = self.hits[rows, cols]
        np.add(hits, 1, out=hits, where=hits < np.iinfo(np.uint16).max)
        mean = self.uncertainty[rows, cols]
        delta = unc - mean
        delta /= hits
        mean += delta


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def timed_ms(fn: Callable[[], None]) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=60, help="frames fused per layout")
    args = parser.parse_args()
    print_machine()
    rng = np.random.default_rng(0)

    before = rss_bytes()
    old = Int16LeaderMap(H, W, K)
    old_rss = rss_bytes() - before
    before = rss_bytes()
    new = SemanticMap(H, W, K)  # preallocated: every page touched
    new_rss = rss_bytes() - before
    for name, nbytes, rss in (
        ("int16 leader-relative (before)", old.nbytes, old_rss),
        ("int32 leader-relative (service)", new.nbytes, new_rss),
    ):
        print(
            f"{name}: layers {nbytes / 2**30:.3f} GiB ({nbytes / 2**20:.0f} MiB), resident "
            f"memory added by a preallocated {H}x{W}, K={K} map {rss / 2**30:.3f} GiB"
        )

    logits = rng.normal(size=(K, FRAME, FRAME)).astype(np.float32)
    probs = np.exp(logits)
    probs /= probs.sum(axis=0)
    unc = rng.random((FRAME, FRAME), dtype=np.float32)

    def window() -> Window:
        return Window(
            int(rng.integers(0, H - FRAME)), int(rng.integers(0, W - FRAME)), FRAME, FRAME
        )

    times: dict[str, list[float]] = {"before": [], "service": []}
    gc.disable()
    for i in range(args.repeats):  # interleaved, alternating which goes first
        pair = [
            ("before", lambda w=window(): old.fuse(w, probs, unc)),
            ("service", lambda w=window(): new.fuse(w, probs, unc, training=False)),
        ]
        for name, fn in pair if i % 2 == 0 else pair[::-1]:
            times[name].append(timed_ms(fn))
    gc.enable()
    block = np.zeros((K, FRAME, FRAME), np.float32)
    base = float(np.median([timed_ms(lambda: np.add(block, logits, out=block)) for _ in range(30)]))
    t_old, t_new = (float(np.median(times[n])) for n in ("before", "service"))
    print(
        f"fuse one {FRAME}^2 frame, median of {args.repeats}: int16 (before) {t_old:.2f} ms, "
        f"int32 (service) {t_new:.2f} ms, ratio service/before {t_new / t_old:.2f} "
        f"(target <= 1.5); bare float32 addition {base:.2f} ms"
    )
    print(f"peak resident memory: {rss_bytes() / 2**30:.3f} GiB (both maps)")


if __name__ == "__main__":
    main()
