"""Audit the demo DB: stored queries == select_human_pixels re-run on the stored frame with the
stored model; oracle answers == world labels at (row, col) of the frame's footprint; the
training target (human_images mask -> SegmentationDataset tensor) holds that class there;
fast MC path == plain path; frames are exact crops (no resize)."""
import numpy as np, torch
from sqlalchemy import select
from investigation.common import *
from mission_sim.camera import Camera, footprint_window
from mission_sim.world import load_world
from service.db import make_engine, make_sessionmaker
from service.images import decode_rgb_png
from service.jobs.training_data import human_images
from service.learning.data import SegmentationDataset
from service.learning.module import SegmentationModule
from service.models import Environment, Frame, LabelTask, Mission, ModelVersion, PixelQuery
from service.perception.mc_dropout import predict_image

from service.selection import select_human_pixels

world = target_world()
eng = make_engine(f"sqlite:///{OUT / 'demo1' / 'data' / 'ipp.sqlite3'}")
S = make_sessionmaker(eng)
with S() as s:
    env = s.scalars(select(Environment)).one()
    m = s.scalars(select(Mission)).first()
    v0 = s.scalars(select(ModelVersion).where(ModelVersion.version == 0)).one()
    tasks = s.scalars(select(LabelTask).where(LabelTask.mission_id == m.id).order_by(LabelTask.id)).all()
    print(f"mission {m.id} seed {m.seed} alpha {m.human_alpha} beta {m.human_beta} strategy {m.human_strategy}; "
          f"{len(tasks)} tasks; altitude {m.altitude_m}; env res {env.resolution_m} void {env.void_id}")
    net = SegmentationModule.load_from_checkpoint(OUT / "pretrained.ckpt", map_location="cpu").net.eval()
    rng = np.random.default_rng([m.seed, m.id])
    n_q = n_ok = n_unsure = n_sel_same = n_frames_exact = 0
    fast_diff = 0.0
    frames = []
    for t in tasks:
        f = s.get(Frame, t.frame_id)
        rgb = decode_rgb_png(f.image_png)
        r0, c0, side = footprint_window(f.x, f.y, f.z, m.half_fov_deg, env.resolution_m)
        exact = side == rgb.shape[0] and np.array_equal(rgb, world.rgb[r0:r0 + side, c0:c0 + side])
        n_frames_exact += exact
        truth = world.labels[r0:r0 + side, c0:c0 + side]
        qs = s.scalars(select(PixelQuery).where(PixelQuery.task_id == t.id).order_by(PixelQuery.id)).all()
        probs, unc = predict_image(net, rgb, P.mc_samples, seed=f.id)
        if len(frames) < 2:
            p2, u2 = predict_image(net, rgb, P.mc_samples, seed=f.id, fast=False)
            fast_diff = max(fast_diff, float(np.abs(p2 - probs).max()))
        px = select_human_pixels(m.human_strategy, probs, unc, m.human_alpha, m.human_beta, rng, void_id=env.void_id)
        stored = np.array([(q.row, q.col) for q in qs])
        n_sel_same += np.array_equal(stored, px)
        for q in qs:
            n_q += 1
            if q.class_id is None:
                n_unsure += 1
            elif q.class_id == truth[q.row, q.col]:
                n_ok += 1
        frames.append((t.id, rgb, truth, qs))
    print(f"frames exact crops of the world (no resize): {n_frames_exact}/{len(tasks)}")
    print(f"fast vs plain MC path max |dprob| = {fast_diff:.2e}")
    print(f"stored queries identical to a re-run of select_human_pixels: {n_sel_same}/{len(tasks)}")
    print(f"answers == world label at (row, col): {n_ok}/{n_q - n_unsure} (unsure {n_unsure})")
    imgs, npx = human_images(s, env)
    ds = SegmentationDataset(imgs)
    ok = tot = 0
    for i, (tid, rgb, truth, qs) in enumerate(frames):
        item = ds[i]
        assert np.array_equal(item["image"].permute(1, 2, 0).mul(255).round().byte().numpy(), rgb)
        tgt = item["mask"].numpy()
        for q in qs:
            if q.class_id is not None:
                tot += 1; ok += int(tgt[q.row, q.col] == q.class_id == truth[q.row, q.col])
        assert int((tgt != 0).sum()) == sum(q.class_id is not None for q in qs)
    print(f"training target tensor == answer == truth at the queried pixel: {ok}/{tot}; "
          f"no other labelled pixels: True")
