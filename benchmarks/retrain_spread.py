"""The spread of one re-training: a campaign's final labels re-trained from the pretrained
checkpoint with other training seeds, as every campaign of a study re-trains.

Run, after `ipp study studies/quick.yaml` (whose runs keep their data):
    PYTHONPATH=. python -m benchmarks.retrain_spread [--results results/quick]
        [--config impurity_random+none--frontier--a1000--loss-eq3] [--retrainings 2]
For each finished run of that configuration, starts `ipp serve` on the run's own data and
profile and queues ``--retrainings`` training runs over REST one after another: a new job each,
so a new training seed, on the same labels, validation and test images, each from the
pretrained checkpoint (IPP_RETRAIN_FROM's default). Prints each test mIoU beside the
campaign's own last one, with the mean, the standard deviation and the range, and the sd
pooled over the runs. Take a configuration without pseudo labels: then the data of every
re-training is exactly the campaign's last training data (a re-training rebuilds the maps,
which would re-render pseudo labels).
"""

from __future__ import annotations

import argparse
import json
import statistics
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
    parser.add_argument("--results", type=Path, default=Path("results/quick"))
    parser.add_argument("--config", default="impurity_random+none--frontier--a1000--loss-eq3")
    parser.add_argument("--retrainings", type=int, default=2)
    args = parser.parse_args()
    print_machine()
    every = []
    for run_dir in sorted((args.results / "runs").glob(f"{args.config}--*")):
        if not (run_dir / "done.json").exists() or not (run_dir / "data").is_dir():
            print(f"{run_dir.name}: not finished, or its data was not kept; skipped")
            continue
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
        print(f"sd pooled over {len(every)} campaigns: {100 * pooled:.1f} points", flush=True)


if __name__ == "__main__":
    main()
