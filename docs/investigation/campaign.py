"""Reproduce the issue: the quick demo (3 missions) per human strategy, pretraining from the
cache (investigation/out/pretrained.ckpt under the service's cache key).
usage: campaign.py STRATEGY [MISSIONS] [key=value overrides...]"""
import json, os, shutil, sys
from investigation.common import *

cache = OUT / "cache"
os.environ["IPP_CACHE_DIR"] = str(cache)
from service.jobs.pretraining import pretrain_cache_key
from service.profiles import load_profile
strategy = sys.argv[1]
missions = int(sys.argv[2]) if len(sys.argv) > 2 else 3
extra = dict(a.split("=", 1) for a in sys.argv[3:])
for k in ("alpha_per_400",):
    if k in extra: extra[k] = int(extra[k])
prof = load_profile("quick", overrides={"missions": missions, "human_strategy": strategy, **extra})
cache.mkdir(exist_ok=True)
dst = cache / f"pretrained-{prof.name}-source-{pretrain_cache_key(prof, K, 'source')}.ckpt"
shutil.copyfile(OUT / "pretrained.ckpt", dst)
from service.demo import run_demo
name = f"camp_{strategy}_" + "_".join(f"{k}{v}" for k, v in extra.items())
res = run_demo(prof, OUT / name)
rows = [dict(mission=r.mission_index, frames=r.waypoint_frames, human=r.human_pixels,
             pseudo=r.pseudo_pixels, miou=r.miou) for r in res.rows]
print(json.dumps({"strategy": strategy, **extra, "rows": rows}))
with open(OUT / "campaigns.jsonl", "a") as f:
    f.write(json.dumps({"strategy": strategy, **extra, "rows": rows}) + "\n")
