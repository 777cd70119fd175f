"""The preset sized for a 2-core CPU machine (it trains the shipped default model).

    jaxskel train --config experiments/configs/cpu.py --workdir W [--cfg.data.dir=DATA]
    jaxskel train --config experiments/configs/cpu.py:runlocal --workdir W   # minutes, tiny data

Grid 48³ and 1 hourglass module: a forward/backward pass at 88³ with 4 modules costs ~73 GFLOP
per example, far beyond a 2-core budget; 48³ keeps the paper's three stride-2 levels
(48 → 24 → 12 → 6) with limbs still 2–3 voxels thick.  One module: in the paper's ablation
(supplementary Table "number of hourglass modules") going from 1 to 4 modules gains 0.6 points
of CD-joint, while here every module adds ~2 s to a training step, so on a fixed CPU budget
one module gets twice the optimizer steps of two.  The default data is the artist-rigged
game characters of ``../shared/data/train-artist`` (split by skeleton template), procedural
creatures and MakeHuman bodies (all rigs), built at 48³ with one coarsened-rig copy of every
training record (what teaches the granularity input):

    jaxskel data build --source gltf ../shared/data/train-artist/originals --split 0.85,0.15,0 \
        --resolution 48 --augment 3 --coarse 1 --workers 2 --out data/artist-48
    jaxskel data build --source procedural -n 200 --resolution 48 --augment 1 --coarse 1 \
        --workers 2 --out data/proc-48
    jaxskel data build --source procedural -n 160 --seed 1 --resolution 48 --augment 1 \
        --coarse 1 --workers 2 --out data/zoo-48     # generator 1.1: game-character traits
    jaxskel data build --source makehuman -n 50 --resolution 48 --augment 0 --coarse 1 \
        --workers 2 --out data/mh-48
    jaxskel data build --source procedural --category blob -n 80 --seed 3 --resolution 48 \
        --augment 1 --coarse 1 --workers 2 --out data/blob2-48  # hats, spikes and cactus
        # arms (generator 1.2 on); since 1.4 rigged with the artists' chain template

The granularity enters as a standardised log (``control_encoding="log"``; mean and spread of
log g over those training records), joints outside the shape are snapped onto it in the targets
(``targets.outside="snap"``), each skeleton template's records are drawn with weight 1/√(its
records) × (its joints)^-1 (coarse rigs, such as game blobs' bare chains, drawn more often) and
the artist data is three sevenths of the stream (3 : 1 : 1 : 1 : 1 with the blobs). Half of the
training examples that are not coarsened copies are shown without their granularity, as the
``auto`` token (``model.control_auto``, ``train.auto_control_prob``), the rig the training
data gives such a shape (the shipped card's default in sessions 9–12; tuning chose 0.02 for
the models of sessions 13 and 14).  The legs of sessions 13 and 14 added ``data/zoo2-48``,
``data/blob3-48``, ``data/zoo3-48`` and ``data/blob4-48`` (seeds 4, 5, 6, 7; commands and
weights in the shipped card and docs/LOG.md); session 15's three legs added the position input
(``model.position_input``: the grid's |x|, y, z as three more stem inputs, zero-extended from the
ninth leg's weights) and raised the procedural share to 3; session 17's legs rebuilt the blob
sets and the zoo's blobs with generator 1.4 (the shipped card names each dataset). The run
starts from the shipped model's parameters (``train.init_from="default"``) and may span
machines:
``--cfg.train.resume_from=experiments/state/cpu`` carries it from the committed state.

See BUILD_NOTES.md for the measurements behind the choice and the run that trained the
shipped model.
"""

import dataclasses

from jaxskel.experiment import (DataConfig, ExperimentConfig, ModelConfig, OptimConfig,
                                TargetConfig, TrainConfig)


def get_config(arg=None):
  cfg = ExperimentConfig(
      name="cpu",
      model=ModelConfig(grid=48, num_modules=1, control_encoding="log", control_log_mean=-3.45,
                        control_log_std=1.25, control_auto=True, position_input=True),
      targets=TargetConfig(outside="snap"),
      optim=OptimConfig(lr=3e-4, weight_decay=1e-4, schedule="cosine", warmup_steps=100,
                        grad_clip_norm=1.0),
      data=DataConfig(dir="data/artist-48,data/proc-48,data/zoo-48,data/mh-48,data/blob2-48",
                      batch_size=4, max_joints=192, balance_power=0.5, rig_size_power=1.0,
                      dir_weights=(3.0, 1.0, 1.0, 1.0, 1.0)),
      train=TrainConfig(steps=1200, eval_every=200, checkpoint_every=200, log_every=10,
                        init_from="default", auto_control_prob=0.5),
  )
  if arg == "runlocal":
    cfg = dataclasses.replace(
        cfg, name="cpu-runlocal",
        model=dataclasses.replace(cfg.model, grid=32, num_modules=1,
                                  encoder_features=(8, 12, 16)),
        optim=dataclasses.replace(cfg.optim, warmup_steps=5, lr=3e-3),
        data=dataclasses.replace(cfg.data, dir="data/runlocal-32", batch_size=2, val_limit=4,
                                 build_procedural=16, dir_weights=()),
        train=TrainConfig(steps=40, eval_every=20, checkpoint_every=20, log_every=5,
                          auto_control_prob=0.5))
  elif arg not in (None, ""):
    raise ValueError(f"unknown variant {arg!r}; use 'runlocal' or nothing")
  return cfg


def sweep_lr(arg=None):
  """Learning rate × weight decay."""
  for lr in (3e-4, 1e-3, 3e-3):
    for wd in (0.0, 1e-4):
      yield {"optim.lr": lr, "optim.weight_decay": wd}
