"""How correct are the pseudo labels the map gives the in-between frames? Scored against the
world's truth, per mission, from the labels the service stored.

Run, after `ipp study studies/quick.yaml` (whose runs keep their data):
    PYTHONPATH=. python -m benchmarks.pseudo_label_accuracy [--results results/quick]
        [--config CONFIG_ID ...]
Reads each finished run's SQLite file (every run with pseudo labels, or those of the given
configurations): for mission k, the pseudo labels that trained mission k's model are, per
in-between frame, the first rows stored after mission k (rendered when the flight completed);
the rows re-rendered after its maps were rebuilt are scored separately. Each labelled pixel is
compared with the world's label at that pixel of the frame (the simulator's camera over the
run's saved world). Prints per mission: pixels, share correct, and the class mix of the pseudo
labels with the share correct per class.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks.machine import print_machine
from mission_sim.camera import Camera
from mission_sim.world.model import load_world


def score_run(run_dir: Path) -> list[str]:
    world = load_world(run_dir / "world")
    names = json.loads((run_dir / "done.json").read_text())["class_names"]
    db = sqlite3.connect(f"file:{run_dir / 'data' / 'ipp.sqlite3'}?mode=ro", uri=True)
    missions = {
        mid: (index, Camera(camera_px, half_fov))
        for mid, index, camera_px, half_fov in db.execute(
            'SELECT id, "index", camera_px, half_fov_deg FROM mission'
        )
    }
    frames = {
        fid: (mid, x, y, z)
        for fid, mid, x, y, z in db.execute("SELECT id, mission_id, x, y, z FROM frame")
    }
    truth_cache: dict[int, np.ndarray] = {}

    def truth(frame_id: int) -> np.ndarray:
        if frame_id not in truth_cache:
            mid, x, y, z = frames[frame_id]
            truth_cache[frame_id] = missions[mid][1].capture(world, x, y, z)[1]
        return truth_cache[frame_id]

    rows = db.execute(
        "SELECT id, frame_id, after_mission_id, pixels FROM pseudo_label ORDER BY id"
    ).fetchall()
    renders: dict[tuple[int, int], list[list[list[int]]]] = defaultdict(list)
    for _id, frame_id, after, pixels in rows:
        renders[(after, frame_id)].append(json.loads(pixels))
    lines = []
    for after in sorted({a for a, _ in renders}, key=lambda m: missions[m][0]):
        for which, label in ((0, "that trained its model"), (-1, "re-rendered after its rebuild")):
            got = np.zeros(256, np.int64)
            right = np.zeros(256, np.int64)
            for (a, frame_id), versions in renders.items():
                if a != after or (which == -1 and len(versions) < 2):
                    continue
                px = np.asarray(versions[which], np.int64).reshape(-1, 3)
                t = truth(frame_id)[px[:, 0], px[:, 1]]
                np.add.at(got, px[:, 2], 1)
                np.add.at(right, px[:, 2], (t == px[:, 2]).astype(np.int64))
            total = int(got.sum())
            if total == 0:
                continue
            mix = ", ".join(
                f"{names.get(str(c), c)} {100 * got[c] / total:.0f} % "
                f"({100 * right[c] / got[c]:.0f} % right)"
                for c in np.flatnonzero(got)
            )
            lines.append(
                f"  mission {missions[after][0]}, pseudo labels {label}: {total} px, "
                f"{100 * right.sum() / total:.1f} % correct; {mix}"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=Path("results/quick"))
    parser.add_argument("--config", action="append", default=[], help="configuration id")
    args = parser.parse_args()
    print_machine()
    for run_dir in sorted((args.results / "runs").iterdir()):
        if args.config and not any(run_dir.name.startswith(f"{c}--") for c in args.config):
            continue
        if not (run_dir / "done.json").exists() or not (run_dir / "data").is_dir():
            continue
        lines = score_run(run_dir)
        if lines:
            print(f"{run_dir.name}:", flush=True)
            for line in lines:
                print(line, flush=True)


if __name__ == "__main__":
    main()
