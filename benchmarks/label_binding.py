"""Do labels bind on a world? A cheap stand-in for the calibration campaigns, side by side
for each world seed: a profile's network pretrained as the service would (nadir crops in the
area's classes, or oblique views in the street taxonomy with the head re-initialised), then
re-trained from that checkpoint on ``n`` random mission-like frames of the target world with
dense labels and with α random human pixels per frame, as the service's `train` jobs would.

    PYTHONPATH=. .venv/bin/python -m benchmarks.label_binding --profile bench --seeds 21,22
    PYTHONPATH=. .venv/bin/python -m benchmarks.label_binding --profile quick --seeds 7,8

Prints per seed: the mission-0 mIoU (the pretrained model on the test crops), and for each
frame count the dense and random test mIoU and Random / Dense (the paper's Table I: 0.70 /
0.76 / 0.77 at missions 3 / 6 / 9), with the colour-only classifier's mIoU of the world.
Frames are random crops, not the planner's: this ranks worlds, the campaigns calibrate them.
Pretrained checkpoints are cached under ``--cache`` by their inputs.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import torch

from benchmarks.machine import describe
from mission_sim.dataset import oblique_crops, world_crops
from mission_sim.world import REAL_CLASSES, StyleName, World, generate_world, styles
from mission_sim.world.measures import colour_only_miou
from mission_sim.world.oblique import STREET_CLASSES, STREET_VOID
from service.core.settings import Settings
from service.jobs.pretraining import pretrain_config
from service.jobs.tasks import train_config
from service.learning.data import LabelledImage
from service.learning.evaluation import evaluate
from service.learning.train import fit
from service.learning.transfer import transfer_head
from service.perception.erfnet import ERFNet
from service.perception.registry import initial_model, load_checkpoint, save_checkpoint
from service.profiles import Profile, load_profile

AREA_CLASSES = [{"id": i, "name": str(i)} for i in range(7)]
# `--taxonomy merged`: nadir views labelled in a coarser taxonomy of their own (void,
# ground, roof, vegetation, vehicle, other: low vegetation and tree are one class), as a
# start that has seen aerial views but not the area's classes.
MERGED = np.array([0, 1, 2, 3, 3, 4, 5], np.uint8)


def frames(world: World, n: int, px: int, cols: tuple[int, int], seed: int) -> list[LabelledImage]:
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, world.height - px + 1, n)
    starts = rng.integers(cols[0], cols[1] - px + 1, n)
    return [
        LabelledImage(
            rgb=np.ascontiguousarray(world.rgb[r : r + px, c : c + px]),
            mask=np.ascontiguousarray(world.labels[r : r + px, c : c + px]),
        )
        for r, c in zip(rows, starts, strict=True)
    ]


def sparse(images: list[LabelledImage], alpha: int, seed: int) -> list[LabelledImage]:
    """α uniformly random labelled pixels per image, void elsewhere (the `random` rule)."""
    rng = np.random.default_rng(seed)
    out = []
    for image in images:
        keep = np.zeros(image.mask.size, bool)
        keep[rng.choice(image.mask.size, size=alpha, replace=False)] = True
        mask = np.where(keep.reshape(image.mask.shape), image.mask, 0).astype(np.uint8)
        out.append(LabelledImage(rgb=image.rgb, mask=mask))
    return out


def pretrained(
    profile: Profile, cache: Path, rows: dict[int, int] | None = None, taxonomy: str = "area"
) -> Path:
    """The area-ready checkpoint of version 0 (its head re-initialised for oblique views or
    the merged nadir taxonomy, but for ``rows``: area class -> source class, whose head rows
    are carried over)."""
    oblique = profile.pretraining_view == "oblique"
    merged = taxonomy == "merged" and not oblique
    own_taxonomy = oblique or merged  # a source head of its own, re-initialised for the area
    key_fields = {
        k: getattr(profile, k)
        for k in ("world_size_px", "resolution_m", "source_seed", "camera_px", "model_width",
                  "dropout_p", "pretrain_steps", "pretrain_lr", "batch_size",
                  "pretrain_eval_every", "pretrain_patience", "pretrain_min_steps",
                  "val_smoothing", "pretraining_view")
    }  # fmt: skip
    if merged:
        key_fields["taxonomy"] = taxonomy
    key = hashlib.sha256(json.dumps(key_fields, sort_keys=True).encode()).hexdigest()[:12]
    mapped = "".join(f"-{to}from{frm}" for to, frm in sorted((rows or {}).items()))
    area_ckpt = cache / f"label-binding-{key}-area{mapped}.ckpt"
    source_ckpt = cache / f"label-binding-{key}-source.ckpt"
    if area_ckpt.exists():
        return area_ckpt
    if own_taxonomy and source_ckpt.exists():
        save_checkpoint(_with_head(profile, load_checkpoint(source_ckpt), rows), area_ckpt)
        return area_ckpt
    crops = list(
        (oblique_crops if oblique else world_crops)(
            style="source",
            size=profile.world_size_px,
            seed=profile.source_seed,
            resolution_m=profile.resolution_m,
            crop_px=profile.camera_px,
        )
    )
    images = [(c.split, LabelledImage(rgb=c.rgb, mask=MERGED[c.labels] if merged else c.labels))
              for c in crops]  # fmt: skip
    train = [image for split, image in images if split == "train"]
    val = [image for split, image in images if split == "val"]
    num_classes = int(MERGED.max()) + 1 if merged else len(STREET_CLASSES) + 1 if oblique else 7
    with tempfile.TemporaryDirectory() as tmp:
        config = pretrain_config(
            Settings(), profile, num_classes, len(train), Path(tmp), STREET_VOID
        )
        result = fit(config=config, train=train, val=val, init_checkpoint=None, out_dir=Path(tmp))
        source = load_checkpoint(result.checkpoint_path)
    cache.mkdir(parents=True, exist_ok=True)
    if own_taxonomy:
        save_checkpoint(source, source_ckpt)  # other head transfers need no new pretraining
        source = _with_head(profile, source, rows)  # by default no source class is an area's
    save_checkpoint(source, area_ckpt)
    return area_ckpt


def _with_head(profile: Profile, source: ERFNet, rows: dict[int, int] | None) -> ERFNet:
    """``source``'s weights in a network of the area's classes, whose head rows are copied
    where ``rows`` (area class -> source class) says and freshly initialised elsewhere."""
    target = initial_model(profile.model_width, 7, profile.dropout_p, seed=profile.source_seed)
    transfer_head(source, target, rows or {})
    return target


def untrained(profile: Profile, cache: Path) -> Path:
    """A randomly initialised network in the area's classes: no pretraining at all (the
    bound of a start that transfers nothing)."""
    path = cache / f"label-binding-random-{profile.model_width}-{profile.source_seed}.ckpt"
    if not path.exists():
        cache.mkdir(parents=True, exist_ok=True)
        model = initial_model(profile.model_width, 7, profile.dropout_p, seed=profile.source_seed)
        save_checkpoint(model, path)
    return path


def fresh_head(profile: Profile, init: Path) -> Path:
    """``init`` with its head re-initialised as an area's head is where no class maps."""
    path = init.with_name(init.stem + "-fresh-head.ckpt")
    if not path.exists():
        save_checkpoint(_with_head(profile, load_checkpoint(init), None), path)
    return path


def retrain(
    profile: Profile, init: Path, train: list[LabelledImage], val: list[LabelledImage],
    test: list[LabelledImage], seed: int,
) -> tuple[float, dict[int, float], float]:  # fmt: skip
    env = SimpleNamespace(classes=AREA_CLASSES, void_id=0)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        config = train_config(Settings(), profile, cast(Any, env), seed, Path(tmp) / "logs")
        result = fit(config=config, train=train, val=val, init_checkpoint=init, out_dir=Path(tmp))
        scores = evaluate(checkpoint_or_module=result.checkpoint_path, images=test, num_classes=7)
    return scores.miou, dict(scores.per_class_iou), time.perf_counter() - started


def head_only(
    init: Path, train: list[LabelledImage], test: list[LabelledImage], seed: int,
    steps: int = 400,
) -> tuple[float, dict[int, float], float]:  # fmt: skip
    """A fresh output layer trained on the frozen features of ``init`` (full-batch Adam):
    how far the start's own features take the labels, without re-training the network."""
    started = time.perf_counter()
    model = load_checkpoint(init).eval()
    torch.manual_seed(seed)
    model.output_conv.reset_parameters()
    rgb = torch.from_numpy(np.stack([image.rgb for image in train])).permute(0, 3, 1, 2)
    x = model.pad_input(rgb.float() / 255).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        features = model.decoder(model.encoder(x))
    target = torch.from_numpy(np.stack([image.mask for image in train])).long()
    optimizer = torch.optim.Adam(model.output_conv.parameters(), lr=0.02)
    for _ in range(steps):
        logits = model.head(features, (int(rgb.shape[-2]), int(rgb.shape[-1])))
        loss = torch.nn.functional.cross_entropy(logits, target, ignore_index=0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    scores = evaluate(checkpoint_or_module=model, images=test, num_classes=7)
    return scores.miou, dict(scores.per_class_iou), time.perf_counter() - started


def _style_value(value: Any) -> Any:
    """JSON lists as the style's tuples (palettes and ranges are tuples of tuples)."""
    if isinstance(value, list):
        return tuple(_style_value(v) for v in value)
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--profile", default="bench")
    parser.add_argument("--seeds", default="21,22")
    parser.add_argument("--frames", default="45,135", help="frames at missions 3 (and 9)")
    parser.add_argument("--test", type=int, default=200)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/label-binding"))
    parser.add_argument("--set", nargs="*", default=[], help="profile overrides FIELD=JSON")
    parser.add_argument(
        "--style",
        nargs="*",
        default=[],
        help="overrides FIELD=JSON of the profile's world style (mission_sim/world/styles.py), "
        "to rank a draft before it is written into the style",
    )
    parser.add_argument(
        "--map",
        nargs="*",
        default=[],
        help="AREA=STREET class ids whose head rows the oblique start carries over (e.g. 5=4: "
        "car from vehicle); by default the head is re-initialised",
    )
    parser.add_argument(
        "--init",
        choices=("pretrained", "random"),
        default="pretrained",
        help="start from the profile's pretraining, or from random weights",
    )
    parser.add_argument(
        "--taxonomy",
        choices=("area", "merged"),
        default="area",
        help="the nadir pretraining's classes: the area's, or a merged taxonomy of its own "
        "(low vegetation and tree one class) with the head re-initialised",
    )
    parser.add_argument(
        "--reinit-head",
        action="store_true",
        help="re-initialise the start's head (a nadir start in the area's classes, its "
        "features kept: a zero-shot start that has seen aerial views)",
    )
    parser.add_argument(
        "--head-only",
        action="store_true",
        help="train only a fresh output layer on the start's frozen features",
    )
    args = parser.parse_args()
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    style_overrides = {k: _style_value(json.loads(v)) for k, v in
                       (item.split("=", 1) for item in args.style)}  # fmt: skip
    print(describe())
    counts = [int(n) for n in args.frames.split(",")]
    summary: dict[int, list[float]] = {n: [] for n in counts}
    for seed in (int(s) for s in args.seeds.split(",")):
        # One pretraining for every world seed, as a study's runs share it.
        profile = load_profile(args.profile, overrides={**overrides, "world_seed": seed})
        px = profile.camera_px
        if style_overrides:  # this process's world style only (the pretraining's is another)
            base = styles._STYLES[profile.world_style]
            styles._STYLES[profile.world_style] = dataclasses.replace(base, **style_overrides)
            print(f"style {profile.world_style} with {style_overrides}")
        world = generate_world(
            size=profile.world_size_px,
            seed=seed,
            style=cast(StyleName, profile.world_style),
            resolution_m=profile.resolution_m,
        )
        split = int(world.width * 0.7)
        test = frames(world, args.test, px, (split, world.width), seed=1)
        val = frames(world, profile.eval_val_images, px, (split, world.width), seed=2)
        pool = frames(world, max(counts), px, (0, split), seed=3)
        colour, _ = colour_only_miou(world)
        started = time.perf_counter()
        rows = {int(k): int(v) for k, v in (item.split("=", 1) for item in args.map)}
        init = (
            pretrained(profile, args.cache, rows, args.taxonomy)
            if args.init == "pretrained"
            else untrained(profile, args.cache)
        )
        if args.reinit_head:
            init = fresh_head(profile, init)
        zero = evaluate(checkpoint_or_module=init, images=test, num_classes=7).miou
        took = time.perf_counter() - started
        print(f"\n{args.profile} world {seed} ({profile.world_style}, {world.width}², "
              f"{args.init} ({profile.pretraining_view} views), {took:.0f} s): "
              f"mission 0 {100 * zero:.1f} %, colour-only {colour:.3f}")  # fmt: skip
        print(f"  {'frames':>6} {'dense':>7} {'random':>7} {'R/D':>6}   per class dense | random")
        for n in counts:
            if args.head_only:
                dense, dense_pc, t_d = head_only(init, pool[:n], test, seed)
                rand, rand_pc, t_r = head_only(
                    init, sparse(pool[:n], profile.alpha, seed), test, seed
                )
            else:
                dense, dense_pc, t_d = retrain(profile, init, pool[:n], val, test, seed)
                rand, rand_pc, t_r = retrain(
                    profile, init, sparse(pool[:n], profile.alpha, seed), val, test, seed
                )
            summary[n].append(rand / dense)
            per = " ".join(f"{100 * dense_pc.get(c, float('nan')):.0f}" for c in REAL_CLASSES)
            per_r = " ".join(f"{100 * rand_pc.get(c, float('nan')):.0f}" for c in REAL_CLASSES)
            print(f"  {n:6d} {100 * dense:6.1f} {100 * rand:7.1f} {rand / dense:6.2f}   "
                  f"{per} | {per_r}   ({t_d:.0f} + {t_r:.0f} s)", flush=True)  # fmt: skip
    print("\nmean Random / Dense: " + ", ".join(
        f"{n} frames {np.mean(v):.2f}" for n, v in summary.items()))  # fmt: skip


if __name__ == "__main__":
    main()
