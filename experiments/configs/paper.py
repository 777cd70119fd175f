"""The paper's setting: 88³ grid, 4 hourglass modules, batch 4, Adam lr 1e-4, 50 epochs.

    jaxskel train --config experiments/configs/paper.py --workdir W --cfg.data.dir=DATA

``train.steps`` is 50 epochs of the paper's 15,526 augmented training models at batch 4; set
it from your dataset's size (records / batch_size × 50).  The authors' code adds weight decay
1e-4 (``--cfg.optim.weight_decay=1e-4``) and feeds module 1's maps to every later module
(``--cfg.model.stacking=refine_first``).
"""

import dataclasses

from jaxskel.experiment import DataConfig, ExperimentConfig, ModelConfig, OptimConfig, TrainConfig


def get_config(arg=None):
  cfg = ExperimentConfig(
      name="paper",
      model=ModelConfig(grid=88, num_modules=4),
      optim=OptimConfig(lr=1e-4),
      data=DataConfig(dir="data/paper-88", batch_size=4),
      train=TrainConfig(steps=15526 // 4 * 50, eval_every=2000, checkpoint_every=2000,
                        log_every=50),
  )
  if arg == "runlocal":
    cfg = dataclasses.replace(
        cfg, name="paper-runlocal",
        model=dataclasses.replace(cfg.model, grid=32, num_modules=2,
                                  encoder_features=(8, 12, 16)),
        data=dataclasses.replace(cfg.data, dir="data/runlocal-32", batch_size=2, val_limit=4,
                                 build_procedural=16),
        train=TrainConfig(steps=20, eval_every=10, checkpoint_every=10, log_every=5))
  elif arg not in (None, ""):
    raise ValueError(f"unknown variant {arg!r}; use 'runlocal' or nothing")
  return cfg
