import numpy as np
from investigation.common import *
from investigation.select_stats_lib import move_to_pure, pure_mask
w = target_world()
lab = w.labels[:160, :160].copy()
rng = np.random.default_rng(0)
px = np.stack([rng.integers(0, 160, 300), rng.integers(0, 160, 300)], 1)
m = move_to_pure(px, lab)
pure = pure_mask(lab)
print("moved all pure:", bool(pure[m[:, 0], m[:, 1]].all()), len(m))
# distance check against brute force for 20 points
ys, xs = np.nonzero(pure)
for p in px[:20]:
    d = np.hypot(ys - p[0], xs - p[1]).min()
    dm = np.hypot(m[:, 0] - p[0], m[:, 1] - p[1]).min()
    assert dm <= d + 1.01, (p, d, dm)
print("nearest ok; pure share", pure.mean())
