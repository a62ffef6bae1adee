"""H1/H3/H5(tie) measurements: what do impurity_random and random pick on target frames?

Frames: 24 camera-sized (160 px, 0.3 m: exactly the quick demo's frames, which are plain crops
because the footprint is 160 cells) crops from the left half of the target world (seed 7).
Selection model: the quick profile's pretrained checkpoint (what selects mission 1), T=8.
"""
import pickle, sys
import cv2
import numpy as np
import torch
from investigation.common import *
from service.learning.module import SegmentationModule
from service.perception.mc_dropout import predict_image
from service.selection import region_impurity, select_human_pixels, _ml_labels

ckpt = sys.argv[1] if len(sys.argv) > 1 else str(OUT / "pretrained.ckpt")
tag = sys.argv[2] if len(sys.argv) > 2 else "pretrained"
torch.manual_seed(0)
world = target_world()
train = crops(world, 24, P.camera_px, (0, world.labels.shape[1] // 2), seed=2)
net = SegmentationModule.load_from_checkpoint(ckpt, map_location="cpu").net.eval()
preds = []
for i, im in enumerate(train):
    probs, unc = predict_image(net, im.rgb, P.mc_samples, seed=i)
    preds.append((probs, unc))
pickle.dump(preds, open(OUT / f"preds_{tag}.pkl", "wb"))


def pure_mask(lab):
    """True where the 3x3 window of the TRUE labels holds one class (border: in-image part)."""
    return region_impurity(lab, K, 1) <= 1e-6


def move_to_pure(px, lab):
    """Each pixel moved to the nearest pixel whose true 3x3 neighbourhood is pure (distinct)."""
    pure = pure_mask(lab)
    _, idx = cv2.distanceTransformWithLabels((~pure).astype(np.uint8), cv2.DIST_L2, 5,
                                             labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(pure)  # label i -> i-th zero pixel in raster order
    lut_r = np.zeros(idx.max() + 1, np.int64); lut_c = np.zeros(idx.max() + 1, np.int64)
    # DIST_LABEL_PIXEL labels zero pixels in raster order starting at 1
    lut_r[1:ys.size + 1] = ys; lut_c[1:xs.size + 1] = xs
    l = idx[px[:, 0], px[:, 1]]
    out = np.stack([lut_r[l], lut_c[l]], 1)
    return np.unique(out, axis=0)


def majority3(lab):
    counts = np.stack([cv2.boxFilter((lab == k).astype(np.uint8), cv2.CV_16U, (3, 3),
                                     normalize=False, borderType=cv2.BORDER_CONSTANT)
                       for k in range(K)])
    return counts.argmax(0)


def render_consistent(lab, sigma=0.7):
    """Label probabilities blurred like the RGB (GaussianBlur sigma 0.7 px in the target style)."""
    oh = np.stack([(lab == k).astype(np.float32) for k in range(K)])
    return np.stack([cv2.GaussianBlur(o, (0, 0), sigma) for o in oh])


def selections(probs, unc, lab, alpha, rng):
    out = {}
    out["random"] = select_human_pixels("random", probs, unc, alpha, 0.05, rng)
    out["impurity_random"] = select_human_pixels("impurity_random", probs, unc, alpha, 0.05, rng)
    out["impurity_pure"] = move_to_pure(out["impurity_random"], lab)
    return out


if __name__ == "__main__":
    alpha = P.alpha
    rng = np.random.default_rng(0)
    stats = {s: dict(n=0, edge=0, notmaj=0, blurdis=0, blurlow=0, predwrong=0, cls=np.zeros(K))
             for s in ("random", "impurity_random", "impurity_pure")}
    nz_counts, tie_counts, gt_edge = [], [], []
    world_share = class_share(world.labels)
    frame_cls = np.zeros(K)
    sel_store = []
    for (probs, unc), im in zip(preds, train):
        lab = im.mask
        ml = _ml_labels(probs, VOID)
        imp = region_impurity(ml, K, 1)
        nz_counts.append(int(np.count_nonzero(imp > 1e-6)))
        gt_edge.append(float(np.mean(~pure_mask(lab))))
        pure = pure_mask(lab); maj = majority3(lab); soft = render_consistent(lab)
        frame_cls += np.bincount(lab.ravel(), minlength=K)
        sel = selections(probs, unc, lab, alpha, rng)
        sel_store.append(sel)
        for s, px in sel.items():
            r, c = px[:, 0], px[:, 1]
            y = lab[r, c]
            st = stats[s]
            st["n"] += len(px)
            st["edge"] += int(np.count_nonzero(~pure[r, c]))
            st["notmaj"] += int(np.count_nonzero(maj[r, c] != y))
            p = soft[:, r, c]
            st["blurdis"] += int(np.count_nonzero(p.argmax(0) != y))
            st["blurlow"] += int(np.count_nonzero(p[y, np.arange(len(y))] < 0.5))
            st["predwrong"] += int(np.count_nonzero(ml[r, c] != y))
            st["cls"] += np.bincount(y, minlength=K)
    pickle.dump(sel_store, open(OUT / f"sel_{tag}.pkl", "wb"))
    npx = P.camera_px ** 2
    print(f"selection model: {tag}; alpha={alpha}, beta=0.05 -> top set {int(np.ceil(0.05*npx))} of {npx} px")
    print(f"pixels with impurity>0 in the MC-mean ML labels per frame: median {np.median(nz_counts):.0f} "
          f"(min {min(nz_counts)}, max {max(nz_counts)}); frames where <5%: "
          f"{sum(n < 0.05*npx for n in nz_counts)}/{len(nz_counts)}")
    print(f"true-label edge pixels (3x3 impure) share of frame: {np.mean(gt_edge):.3f}")
    names = [NAMES[k] for k in range(1, 7)]
    fs = frame_cls[1:] / frame_cls[1:].sum()
    print("class share  world:  " + " ".join(f"{n}={world_share[n]:.3f}" for n in names))
    print("class share  frames: " + " ".join(f"{n}={v:.3f}" for n, v in zip(names, fs)))
    for s, st in stats.items():
        n = st["n"]
        cs = st["cls"][1:] / max(1, st["cls"][1:].sum())
        print(f"{s:16s} n={n:5d} on true edge(3x3 impure)={st['edge']/n:.3f} "
              f"label!=3x3 majority={st['notmaj']/n:.3f} label!=blurred-label argmax={st['blurdis']/n:.3f} "
              f"blurred p(label)<0.5={st['blurlow']/n:.3f} selector-ML wrong={st['predwrong']/n:.3f}")
        print(f"{'':16s} classes: " + " ".join(f"{nm}={v:.3f}" for nm, v in zip(names, cs)))
