"""Synthetic world figures: class mix, colour-only mIoU, generation time and peak memory.

Run: ``.venv/bin/python benchmarks/world.py`` (add ``--quick`` to skip the 6000² run).
Targets: every real class >= 2 % of a 2000² world (0.15 and 0.3 m/px) but the bench
world's cars (rare on purpose, as in a city: Potsdam 1.7 %); a 16³-bin colour-only classifier
(left half -> right half) scores mIoU <= 0.50 on the target world and no more than on the
target on the bench world; 2000² in <= 5 s and 6000² in <= 30 s with <= 2 GiB peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mission_sim.world import CLASS_NAMES, REAL_CLASSES, World, generate_world
from mission_sim.world.measures import colour_only_miou


def _child(size: int, res: float, style: str, seed: int) -> None:
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t, c = time.perf_counter(), time.process_time()
    generate_world(size=size, seed=seed, style=style, resolution_m=res)  # type: ignore[arg-type]
    dt, dc = time.perf_counter() - t, time.process_time() - c
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"seconds": dt, "cpu_s": dc, "peak_rss_kib": peak, "import_rss_kib": base}))


def _timed(size: int, res: float, style: str, seed: int) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--child", str(size), str(res), style, str(seed)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="skip the 6000² timing")
    ap.add_argument("--child", nargs=4, metavar=("SIZE", "RES", "STYLE", "SEED"))
    args = ap.parse_args()
    if args.child:
        size, res, style, seed = args.child
        _child(int(size), float(res), style, int(seed))
        return

    names = [CLASS_NAMES[c] for c in REAL_CLASSES]
    print("class mix (% of cells), seed", args.seed)
    print(f"{'world':28s}" + "".join(f"{n[:10]:>11s}" for n in names) + "   min")
    worlds: dict[tuple[str, float], World] = {}
    for style in ("target", "source", "bench"):
        for res in (0.15, 0.3):
            w = generate_world(size=2000, seed=args.seed, style=style, resolution_m=res)  # type: ignore[arg-type]
            worlds[(style, res)] = w
            mix = w.class_mix()
            low = min(mix[c] for c in REAL_CLASSES)
            flag = "" if low >= 0.02 else "  < 2 %!"
            print(
                f"{style + f' 2000² @ {res} m':28s}"
                + "".join(f"{100 * mix[c]:11.1f}" for c in REAL_CLASSES)
                + f"{100 * low:6.1f}{flag}"
            )

    print("\ncolour-only classifier (16³ RGB bins, left half -> right half)")
    for (style, res), w in worlds.items():
        miou, ious = colour_only_miou(w)
        per = " ".join(f"{CLASS_NAMES[c][:4]}={ious[c]:.2f}" for c in REAL_CLASSES)
        print(f"  {style} 2000² @ {res} m: mIoU {miou:.3f}   ({per})")

    print("\ngeneration (fresh subprocess per run; peak RSS includes numpy/cv2 imports)")
    load = os.getloadavg()[0]
    print(f"  (load average {load:.1f} on {os.cpu_count()} CPUs; wall time is shared)")
    sizes = [(2000, 0.15), (2000, 0.3)] + ([] if args.quick else [(6000, 0.15)])
    for size, res in sizes:
        for style in ("target", "source", "bench"):
            r = _timed(size, res, style, args.seed)
            print(
                f"  {style} {size}² @ {res} m: {r['seconds']:6.2f} s wall, "
                f"{r['cpu_s']:6.2f} s CPU, "
                f"peak RSS {r['peak_rss_kib'] / 2**20:5.2f} GiB "
                f"(after imports {r['import_rss_kib'] / 2**20:4.2f} GiB)"
            )


if __name__ == "__main__":
    main()
