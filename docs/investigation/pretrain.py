"""Pretrain exactly as service/jobs/pretraining.py does for the quick profile (source world)."""
import math, shutil, time
from investigation.common import *
from service.learning.source import source_training_set
from service.learning.train import TrainConfig, fit

t = time.perf_counter()
train, val = source_training_set(P)
cfg = TrainConfig(width=P.model_width, num_classes=K, dropout_p=P.dropout_p, batch_size=P.batch_size,
                  max_epochs=max(1, math.ceil(P.pretrain_steps / math.ceil(len(train) / P.batch_size))),
                  patience=10_000, lr=P.pretrain_lr, seed=P.source_seed)
r = fit(config=cfg, train=train, val=val, init_checkpoint=None, out_dir=OUT / "pretrain")
shutil.copyfile(r.checkpoint_path, OUT / "pretrained.ckpt")
print("pretrained", r.best_val_miou, r.epochs_run, time.perf_counter() - t)
