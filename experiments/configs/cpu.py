"""The preset sized for a 2-core CPU machine (it trains the shipped default model).

    jaxskel train --config experiments/configs/cpu.py --workdir W [--cfg.data.dir=DATA]
    jaxskel train --config experiments/configs/cpu.py:runlocal --workdir W   # minutes, tiny data

Grid 48³ and 1 hourglass module: a forward/backward pass at 88³ with 4 modules costs ~73 GFLOP
per example, far beyond a 2-core budget; 48³ keeps the paper's three stride-2 levels
(48 → 24 → 12 → 6) with limbs still 2–3 voxels thick.  One module: in the paper's ablation
(supplementary Table "number of hourglass modules") going from 1 to 4 modules gains 0.6 points
of CD-joint, while here every module adds ~2 s to a training step, so on a fixed CPU budget
one module gets twice the optimizer steps of two.  The default data is procedural creatures
plus MakeHuman bodies (all rigs), both built at 48³:

    jaxskel data build --source procedural -n 200 --resolution 48 --augment 1 --out data/proc-48
    jaxskel data build --source makehuman -n 50 --resolution 48 --augment 0 --out data/mh-48

See BUILD_NOTES.md for the measurements behind the choice and the run that trained the
shipped model.
"""

import dataclasses

from jaxskel.model import ModelConfig
from jaxskel.train import DataConfig, ExperimentConfig, OptimConfig, TrainConfig


def get_config(arg=None):
  cfg = ExperimentConfig(
      name="cpu",
      model=ModelConfig(grid=48, num_modules=1),
      optim=OptimConfig(lr=1e-3, weight_decay=1e-4, schedule="cosine", warmup_steps=100,
                        grad_clip_norm=1.0),
      data=DataConfig(dir="data/proc-48,data/mh-48", batch_size=4, max_joints=192),
      train=TrainConfig(steps=2000, eval_every=250, checkpoint_every=250, log_every=10),
  )
  if arg == "runlocal":
    cfg = dataclasses.replace(
        cfg, name="cpu-runlocal",
        model=dataclasses.replace(cfg.model, grid=32, num_modules=1,
                                  encoder_features=(8, 12, 16)),
        optim=dataclasses.replace(cfg.optim, warmup_steps=5, lr=3e-3),
        data=dataclasses.replace(cfg.data, dir="data/runlocal-32", batch_size=2, val_limit=4,
                                 build_procedural=16),
        train=TrainConfig(steps=40, eval_every=20, checkpoint_every=20, log_every=5))
  elif arg not in (None, ""):
    raise ValueError(f"unknown variant {arg!r}; use 'runlocal' or nothing")
  return cfg


def sweep_lr(arg=None):
  """Learning rate × weight decay."""
  for lr in (3e-4, 1e-3, 3e-3):
    for wd in (0.0, 1e-4):
      yield {"optim.lr": lr, "optim.weight_decay": wd}
