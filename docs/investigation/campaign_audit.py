"""Per campaign DB: per-mission mIoU and per-class IoU, human label class share, pseudo label
class share and correctness against the world (frames re-cut from the world at their pose).
usage: campaign_audit.py DIR [DIR...]"""
import sys
import numpy as np
from sqlalchemy import select
from investigation.common import *
from mission_sim.camera import footprint_window
from service.db import make_engine, make_sessionmaker
from service.models import Environment, Evaluation, Frame, LabelTask, Mission, PixelQuery, PseudoLabel

world = target_world()
for d in sys.argv[1:]:
    eng = make_engine(f"sqlite:///{OUT / d / 'data' / 'ipp.sqlite3'}")
    with make_sessionmaker(eng)() as s:
        env = s.scalars(select(Environment)).one()
        print(f"== {d}")
        for e in s.scalars(select(Evaluation).order_by(Evaluation.id)):
            pc = {NAMES[int(k)]: round(v, 2) for k, v in e.per_class_iou.items()}
            print(f"  mission {e.mission_id}: mIoU {e.miou:.3f} human px {e.human_pixels} pseudo px {e.pseudo_pixels} {pc}")
        for m in s.scalars(select(Mission).order_by(Mission.id)):
            q = s.execute(select(PixelQuery.class_id).join(LabelTask).where(
                LabelTask.mission_id == m.id, PixelQuery.class_id.is_not(None))).scalars().all()
            h = np.bincount(np.array(q, int), minlength=K)[1:] if q else np.zeros(6)
            pl = s.execute(select(PseudoLabel.pixels, Frame.x, Frame.y, Frame.z).join(Frame).where(
                PseudoLabel.after_mission_id == m.id)).all()
            cls = np.zeros(K); ok = tot = 0
            for pix, x, y, z in pl:
                a = np.asarray(pix, np.int64).reshape(-1, 3)
                if not len(a): continue
                r0, c0, side = footprint_window(x, y, z, m.half_fov_deg, env.resolution_m)
                t = world.labels[r0:r0 + side, c0:c0 + side][a[:, 0], a[:, 1]]
                ok += int((t == a[:, 2]).sum()); tot += len(a); cls += np.bincount(a[:, 2], minlength=K)
            sh = lambda v: " ".join(f"{NAMES[k]}={x:.2f}" for k, x in zip(range(1, 7), v / max(1, v.sum())))
            print(f"  mission {m.id} {m.human_strategy}: human labels {sh(h)}")
            if tot:
                print(f"  mission {m.id} pseudo labels ({tot} px, {ok/tot:.3f} correct): {sh(cls[1:])}")
