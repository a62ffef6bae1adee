"""The spread of one re-training: a campaign's final labels re-trained from the pretrained
checkpoint with other training seeds, as every campaign of a study re-trains.

Run: PYTHONPATH=. python -m benchmarks.retrain_spread [--study studies/retrain-spread.yaml]
         [--retrainings 3]
Flies the study (its runs keep their data; finished runs are kept, as `ipp study` does), then
for each run starts `ipp serve` on the run's own data and profile, queues ``--retrainings``
training runs over REST one after another (a new job each, so a new training seed; the same
labels, validation and test images; each from the pretrained checkpoint, IPP_RETRAIN_FROM's
default) and prints each test mIoU beside the campaign's own last one, with the mean, the
standard deviation and the range. The study's configuration has no pseudo labels, so the data
of every re-training is exactly the campaign's last training data.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.machine import print_machine
from mission_sim.client import GroundStation
from mission_sim.station import ipp, running_service


def retrain(url: str, token: str, env_id: int) -> float:
    with GroundStation(url, token) as operator:
        run = operator.queue_training_run(env_id)
        while run["status"] not in ("succeeded", "failed", "cancelled"):
            time.sleep(2.0)
            run = operator.get_training_run(int(run["id"]))
    if run["status"] != "succeeded":
        raise RuntimeError(f"training run {run['id']} {run['status']}: {run.get('error')}")
    return float(run["result"]["test_miou"])


def spread_of(run_dir: Path, retrainings: int) -> tuple[float, list[float]]:
    done = json.loads((run_dir / "done.json").read_text())
    last = float(done["history"][-1]["miou"])
    env = {
        "IPP_DATA_DIR": str(run_dir / "data"),
        "IPP_PROFILE": done["profile"]["name"],
        "IPP_PROFILE_FILE": str(run_dir / "profile.json"),
        "IPP_EMBEDDED_WORKER": "true",
    }
    token = (
        ipp(["token", "create", "--role", "operator", "--name", f"spread-{time.time_ns()}"], env)
        .strip()
        .splitlines()[-1]
    )
    scores = []
    with running_service(env, run_dir / "retrain-service.log") as url:
        with GroundStation(url, token) as operator:
            env_id = int(operator.list_environments()[0]["id"])
        for i in range(retrainings):
            started = time.perf_counter()
            scores.append(retrain(url, token, env_id))
            print(
                f"  re-training {i + 1}: test mIoU {100 * scores[-1]:.1f} % "
                f"({time.perf_counter() - started:.0f} s)",
                flush=True,
            )
    return last, scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--study", type=Path, default=Path("studies/retrain-spread.yaml"))
    parser.add_argument("--retrainings", type=int, default=3)
    args = parser.parse_args()
    print_machine()
    flown = subprocess.run(
        [sys.executable, "-m", "service.cli", "study", str(args.study)], check=False
    )
    if flown.returncode != 0:
        sys.exit(f"the study exited with {flown.returncode}")
    from mission_sim.study.config import load_study_config

    study = load_study_config(args.study)
    every = []
    for run_dir in sorted((study.results_dir() / "runs").iterdir()):
        print(f"{run_dir.name}:", flush=True)
        last, scores = spread_of(run_dir, args.retrainings)
        values = [last, *scores]
        every.append(values)
        print(
            f"  the campaign's own last training: {100 * last:.1f} %; over all {len(values)}: "
            f"mean {100 * statistics.mean(values):.1f}, sd {100 * statistics.stdev(values):.1f}"
            f", range {100 * min(values):.1f}-{100 * max(values):.1f} %",
            flush=True,
        )
    if len(every) > 1:
        pooled = statistics.mean(statistics.variance(v) for v in every) ** 0.5
        print(f"pooled sd over {len(every)} campaigns: {100 * pooled:.1f} points", flush=True)


if __name__ == "__main__":
    main()
