"""Peak memory of training: ``ru_maxrss`` of a fresh subprocess that runs a few optimizer steps of
the full ERFNet at batch 8 x 400² through the service's fit path (``Trainer`` with the fit's
flags, or the plain loop of ``benchmarks/lightning_overhead.py``). Target: <= 6 GiB.

Lightning's time overhead is measured as whole fits by ``benchmarks/lightning_overhead.py``
(this script's former per-batch hook timing left out Lightning's fetching and loop work).

    PYTHONPATH=. .venv/bin/python -m benchmarks.training [--steps 2] [--batch-size 8] [--size 400]
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import subprocess
import sys
import warnings

TARGET_GIB = 6.0


def rss_child(mode: str, width: str, size: int, batch_size: int, steps: int) -> None:
    from service.learning.train import build_data
    from tests.support.fits import (
        Setup,
        fresh,
        lightning_fit,
        make_config,
        make_images,
        plain_fit,
    )

    logging.getLogger("lightning").setLevel(logging.ERROR)
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    setup = Setup(width, size, batch_size)  # type: ignore[arg-type]
    images = make_images(setup, 1)
    config = make_config(setup, steps, 1)
    module = fresh(config, images, steps)
    data = build_data(config, images)
    if mode == "lightning":
        lightning_fit(module, data, config, 1, None)
    else:
        plain_fit(module, data, steps, None)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def peak_rss_gib(mode: str, width: str, size: int, batch_size: int, steps: int) -> float:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    args = [mode, width, str(size), str(batch_size), str(steps)]
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.training", "--rss-child", *args],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    )
    return int(out.stdout.strip().splitlines()[-1]) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--size", type=int, default=400)
    parser.add_argument("--width", default="full", choices=["full", "lite", "tiny"])
    parser.add_argument("--rss-child", nargs=5, metavar=("MODE", "WIDTH", "SIZE", "BATCH", "N"))
    args = parser.parse_args()
    if args.rss_child:
        mode, width, size, batch, n = args.rss_child
        rss_child(mode, width, int(size), int(batch), int(n))
        return
    from benchmarks.machine import print_machine

    print_machine()
    for mode in ("lightning", "plain"):
        gib = peak_rss_gib(mode, args.width, args.size, args.batch_size, args.steps)
        verdict = "met" if gib <= TARGET_GIB else "MISSED"
        print(
            f"peak RSS, {args.width} ERFNet, batch {args.batch_size} x {args.size}², {mode}: "
            f"{gib:.2f} GiB (target <= {TARGET_GIB:.0f} GiB: {verdict})",
            flush=True,
        )


if __name__ == "__main__":
    main()
