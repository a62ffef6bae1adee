"""H5 end to end: one quick-profile mission through the real service (run_demo), pretraining
taken from the cache (our checkpoint placed under the service's cache key), then audit the DB."""
import os, shutil, sys
from pathlib import Path
from investigation.common import *

cache = OUT / "cache"
os.environ["IPP_CACHE_DIR"] = str(cache)
from service.jobs.pretraining import pretrain_cache_key
from service.profiles import load_profile
prof = load_profile("quick", overrides={"missions": 1})
cache.mkdir(exist_ok=True)
dst = cache / f"pretrained-{prof.name}-source-{pretrain_cache_key(prof, K, 'source')}.ckpt"
shutil.copyfile(OUT / "pretrained.ckpt", dst)
from service.demo import run_demo
res = run_demo(prof, OUT / "demo1")
print([(r.mission_id, r.status, r.waypoint_frames, r.human_pixels, r.miou) for r in res.rows])
