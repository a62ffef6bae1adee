"""Benchmark of the semantic map and the frontier planner on a Potsdam-sized (6000 x 6000) area.

Run: .venv/bin/python benchmarks/planning.py
Prints: fusing one 400 x 400 frame (K = 7), map memory, one planning step with all frontier
candidates with the tables rebuilt and as the service runs it (tables kept up to date by the
perception pipeline, vs. the rebuilt step measured in the same run; and vs. a dense cv2.integral
baseline), and the per-candidate scoring cost for several
footprint sides (vs. direct window sums).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from benchmarks.machine import print_machine
from service.maps.area import AreaMap
from service.maps.semantic_map import SemanticMap, Window
from service.maps.score_tables import TILE as _TILE
from service.maps.score_tables import ScoreTables, active_tiles
from service.missions.frontier import (
    _scores,
    frontier_candidates,
    information_scores,
    plan_next_waypoint,
)

H = W = 6000
K = 7
FRAME = 400


def median_ms(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def random_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    logits = rng.normal(size=(K, FRAME, FRAME)).astype(np.float32)
    probs = np.exp(logits)
    probs /= probs.sum(axis=0)
    return probs, rng.random((FRAME, FRAME), dtype=np.float32)


def dense_scores(
    unknown: np.ndarray,
    unc: np.ndarray,
    tc: np.ndarray,
    centers: np.ndarray,
    side: int,
    c_u: float,
) -> np.ndarray:
    """Baseline: per-cell value over the whole map and one dense float64 summed-area table."""
    value = unc / np.maximum(tc, 1).astype(np.float32)
    value[unknown] = c_u
    sat = cv2.integral(value, sdepth=cv2.CV_64F)
    top, left = centers[:, 0] - side // 2, centers[:, 1] - side // 2
    r0, r1 = np.clip(top, 0, H), np.clip(top + side, 0, H)
    c0, c1 = np.clip(left, 0, W), np.clip(left + side, 0, W)
    return np.asarray(sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0])


def naive_scores(value: np.ndarray, centers: np.ndarray, side: int) -> np.ndarray:
    """Baseline: sum each footprint directly (cost grows with the footprint area)."""
    out = np.empty(len(centers))
    for i, (r, c) in enumerate(centers):
        r0, c0 = max(r - side // 2, 0), max(c - side // 2, 0)
        out[i] = value[r0 : r - side // 2 + side, c0 : c - side // 2 + side].sum()
    return out


def main() -> None:
    rng = np.random.default_rng(0)
    print_machine()
    print(f"OpenCV threads: {cv2.getNumThreads()}")
    t0 = time.perf_counter()
    m = SemanticMap(H, W, K)
    print(f"map construction (preallocated): {(time.perf_counter() - t0) * 1e3:.0f} ms")
    print(f"map memory (all layers, {H}x{W}, K={K}): {m.nbytes / 2**20:.0f} MiB")

    # Fusion into a preallocated map; see SemanticMap(preallocate=False) for lazy pages.
    frames = [random_frame(rng) for _ in range(4)]
    windows = [
        Window(int(rng.integers(0, H - FRAME)), int(rng.integers(0, W - FRAME)), FRAME, FRAME)
        for _ in range(30)
    ]
    cold = []
    for i, win in enumerate(windows):
        probs, unc = frames[i % 4]
        t0 = time.perf_counter()
        m.fuse(win, probs, unc, training=i % 3 == 0)
        cold.append(time.perf_counter() - t0)
    probs, unc = frames[0]
    warm = median_ms(lambda: m.fuse(windows[0], probs, unc, training=False), 30)
    print(
        f"fuse one {FRAME}^2 frame: {np.median(cold) * 1e3:.2f} ms median over 30 new windows, "
        f"{warm:.2f} ms median re-fusing one window"
    )
    small = np.ascontiguousarray(probs[:, ::2, ::2]), np.ascontiguousarray(unc[::2, ::2])
    resized = median_ms(lambda: m.fuse(windows[1], *small, training=False), 10)
    print(f"fuse one 200^2 frame enlarged to a 400^2 window: {resized:.2f} ms median")

    # Planning on the 30-footprint map.
    known, uncertainty, train = m.observed, m.uncertainty, m.train_hits
    print(f"observed: {known.mean() * 100:.1f} % of the map")
    result: list[Any] = []

    def step() -> None:
        result.append(
            plan_next_waypoint(
                known=known,
                uncertainty=uncertainty,
                train_count=train,
                current_rc=(3000, 3000),
                budget_left_s=1800.0,
                resolution_m=0.15,
                footprint_cells=FRAME,
                rng=np.random.default_rng(0),
            )
        )

    plan_ms = median_ms(step, 7)
    cands = frontier_candidates(known, 100)
    print(
        f"planning step, tables rebuilt per step: {plan_ms:.1f} ms median, {len(cands)} "
        f"frontier candidates, best {result[-1]}"
    )
    # The service's step: the live map (AreaMap) keeps its observed mask and Eq. 2 tables; the
    # perception pipeline rebuilds the tile rows a batch touched right after fusing it (off the
    # request path), so next-waypoint only traces frontiers and scores. Hops of 100 m: a
    # waypoint and 4 in-between frames, fused in one batch.
    area = AreaMap(0, None, m, last_frame_id=0)
    with area.lock:
        area.score_tables(0.2, area.observed())  # the first step of a model version builds them
    steps, refresh = [], []
    frame_id = 0
    for hop in range(7):
        r0 = int(rng.integers(0, H - FRAME - 700))
        c0 = int(rng.integers(0, W - FRAME))
        for k in range(5):  # frames along a vertical 100 m (667-cell) hop
            frame_id += 1
            win = Window(r0 + k * 133, c0, FRAME, FRAME)
            area.fuse(win, *frames[k % 4], training=k == 4, frame_id=frame_id)
        t0 = time.perf_counter()
        with area.lock:
            area.refresh_tables()
        refresh.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        with area.lock:
            observed = area.observed()
            plan_next_waypoint(
                known=observed,
                uncertainty=m.uncertainty,
                train_count=m.train_hits,
                current_rc=(3000, 3000),
                budget_left_s=1800.0,
                resolution_m=0.15,
                footprint_cells=FRAME,
                rng=np.random.default_rng(hop),
                tables=area.score_tables(0.2, observed),
            )
        steps.append(time.perf_counter() - t0)
    step_ms = float(np.median(steps) * 1e3)
    print(
        f"planning step as the service runs it (tables kept by the pipeline): {step_ms:.1f} ms "
        f"median = {step_ms / plan_ms:.2f} x the uncached step (target <= 50 ms); the pipeline's "
        f"table refresh after a 5-frame batch: {np.median(refresh) * 1e3:.1f} ms median"
    )
    known, uncertainty, train = m.observed, m.uncertainty, m.train_hits
    cands = frontier_candidates(known, 100)
    unknown = ~known
    dense_ms = median_ms(lambda: dense_scores(unknown, uncertainty, train, cands, FRAME, 0.2), 3)
    contour_ms = median_ms(
        lambda: cv2.findContours(known.view(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE), 3
    )
    print(
        f"  baseline: dense value map + cv2.integral scoring {dense_ms:.1f} ms "
        f"+ whole-map findContours {contour_ms:.1f} ms"
    )
    ours = information_scores(unknown, uncertainty, train, cands, FRAME, 0.2)
    base = dense_scores(unknown, uncertainty, train, cands, FRAME, 0.2)
    print(f"  max |ours - dense| = {np.abs(ours - base).max():.2e} (score scale {base.max():.0f})")

    # Per-candidate scoring cost vs the footprint side, after the (footprint-independent)
    # prefix tables are built once: 20000 random centres per size.
    value = np.where(unknown, np.float32(0.2), uncertainty / np.maximum(train, 1))
    many = np.stack([rng.integers(0, H, 20000), rng.integers(0, W, 20000)], axis=1)
    build_ms = median_ms(
        lambda: ScoreTables(known, uncertainty, train, 0.2, active_tiles(known, _TILE)), 3
    )
    prefix = ScoreTables(known, uncertainty, train, 0.2, active_tiles(known, _TILE))
    print(f"per-candidate scoring cost (prefix tables built once in {build_ms:.1f} ms):")
    for side in (100, 400, 1600):
        ours = median_ms(lambda s=side: _scores(prefix, (H, W), many, s, 0.2), 5)
        naive = median_ms(lambda s=side: naive_scores(value, many[:50], s), 1)
        print(
            f"  footprint side {side:4d}: ours {ours / len(many) * 1e3:6.2f} us/candidate, "
            f"direct window sums {naive / 50 * 1e3:9.1f} us/candidate"
        )


if __name__ == "__main__":
    main()
