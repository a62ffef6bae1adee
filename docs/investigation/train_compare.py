"""H2/H4: same 24 frames, same pixel count, labels chosen by different strategies; fine-tune the
pretrained lite ERFNet exactly as a campaign retraining does (quick profile: max_epochs 25,
patience 6, lr 1e-3, batch 8, best val mIoU on 8 dense val frames), score 16 dense test
frames from the right half of the world.  Human labels only (no pseudo labels), no noise.

usage: train_compare.py ALPHA SEED [strategies...]
"""
import json, pickle, sys, tempfile, time
from pathlib import Path
import numpy as np
from investigation.common import *
from investigation.select_stats_lib import selections_for
from service.learning.data import LabelledImage
from service.learning.train import TrainConfig, evaluate, fit
import logging
logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)

alpha, seed = int(sys.argv[1]), int(sys.argv[2])
strategies = sys.argv[3:] or ["random", "impurity_random", "impurity_pure"]
tag = "pretrained"
world = target_world()
half = world.labels.shape[1] // 2
train = crops(world, 24, P.camera_px, (0, half), seed=2)
val = crops(world, 8, P.camera_px, (half, world.labels.shape[1]), seed=3)
test = crops(world, 16, P.camera_px, (half, world.labels.shape[1]), seed=4)
preds = pickle.load(open(OUT / f"preds_{tag}.pkl", "rb"))
results = {}
for strategy in strategies:
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, alpha])
    images, n_px, cls = [], 0, np.zeros(K, np.int64)
    for (probs, unc), im in zip(preds, train):
        if strategy == "dense":
            mask = im.mask.copy()
        else:
            px = selections_for(strategy, probs, unc, im.mask, alpha, rng)
            mask = np.zeros_like(im.mask)
            mask[px[:, 0], px[:, 1]] = im.mask[px[:, 0], px[:, 1]]
        n_px += int(np.count_nonzero(mask)); cls += np.bincount(mask.ravel(), minlength=K)
        images.append(LabelledImage(rgb=im.rgb, mask=mask))
    cfg = TrainConfig(width=P.model_width, num_classes=K, dropout_p=P.dropout_p,
                      batch_size=P.batch_size, max_epochs=P.max_epochs, patience=P.patience,
                      lr=P.lr, seed=seed)
    with tempfile.TemporaryDirectory() as d:
        r = fit(config=cfg, train=images, val=val, init_checkpoint=OUT / "pretrained.ckpt",
                out_dir=Path(d))
        ev = evaluate(checkpoint_or_module=r.checkpoint_path, images=test, num_classes=K)
    results[strategy] = dict(miou=ev.miou, per_class={NAMES[k]: round(v, 3) for k, v in ev.per_class_iou.items()},
                             pixels=n_px, label_share=(cls[1:] / cls[1:].sum()).round(3).tolist(),
                             val=r.best_val_miou, epochs=r.epochs_run, s=round(time.perf_counter() - t0))
    print(json.dumps({"alpha": alpha, "seed": seed, "strategy": strategy, **results[strategy]}), flush=True)
with open(OUT / "train_compare.jsonl", "a") as f:
    for s, v in results.items():
        f.write(json.dumps({"alpha": alpha, "seed": seed, "strategy": s, **v}) + "\n")
