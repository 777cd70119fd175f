"""The experiment's configuration: every frozen dataclass an experiment config names.

A config file (``experiments/configs/*.py``) builds an `ExperimentConfig` from these classes:
the network (`ModelConfig`), its training targets (`TargetConfig`) and loss (`LossConfig`), the
optimizer (`OptimConfig`), the data (`DataConfig`) and the loop (`TrainConfig`).  Each class
checks its own fields; `ExperimentConfig` checks the fields that depend on each other.  This
module imports no jax, flax, optax or grain, so loading (and checking) a config is cheap; the
modules that use a config re-export its class (``jaxskel.model.ModelConfig`` is this
`ModelConfig`).
"""

from __future__ import annotations

import dataclasses

# The convolution formulations `ModelConfig.conv_impl` accepts (`jaxskel.model.conv3d`).
CONV_IMPLS = ("auto", "xla", "wide_out", "wide_mix")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Hyper-parameters of the network (defaults: the paper's).

  grid: input resolution (divisible by 8: three stride-2 levels).
  num_modules: hourglass modules in the stack (1–4).
  stem_features / encoder_features / control_features: widths (8; 16, 24, 36; 4).
  head_features: width of the prediction branches (4).
  dropout: dropout rate in the heads (0.2).
  stacking: "previous" (paper: module k refines module k-1) or "refine_first" (authors' code:
    every later module refines module 1's maps).
  control: how the granularity scalar becomes the control map: "dense" (a learned linear map to
    the full bottleneck map, position dependent) or "tile" (a learned 4-vector tiled over space).
  use_control: False removes the granularity input (the paper's "no control" ablation).
  control_encoding: how the granularity value g enters the network: "raw" (g itself, as the
    paper's code) or "log" (standardised log, clipped: ``clip((log(max(g, 1e-4)) −
    control_log_mean) / control_log_std, ±control_clip)``).  Raw values span 0.004–0.07 in the
    training data, too narrow a range for the dense layer to pick up in a short run: the model
    trained that way ignored its control.  control_log_mean / control_log_std: the training
    data's statistics of log g (set by the preset from a built dataset, `jaxskel data stats`).
  control_film: also condition every decoder level and the heads' input on the encoded
    granularity by FiLM (``x · (1 + γ(z)) + β(z)``, per channel, γ and β linear in z and
    initialised at zero, so a warm-started network starts out unchanged).  The paper's
    network sees the granularity only at the bottleneck; FiLM gives it a direct path to the
    fine levels where joints of thin parts appear or vanish.
  control_auto: add the ``auto`` granularity: a negative control value asks the network for
    the rig its training data gives such a shape, without a granularity.  Its control map is
    the map at ``control_auto_ref`` plus a learned offset (zero-initialised, so a
    warm-started network's ``auto`` starts out as ``control_auto_ref``); training teaches it
    with ``train.auto_control_prob``.  Not with ``control_film``.
  in_channels: input channels (5: sdf, k1, k2, lsd, density; fewer for channel ablations).
  position_input: also give the stem three position channels, the voxel's place in the grid
    (|x|, y, z, each in [-1, 1] from the grid's index; |x| so that the x-mirror augmentation and
    the bilateral symmetry leave them unchanged), computed inside the network.  The grid holds
    the shape's bounding box centred, so along a tube of constant cross-section, where every
    feature channel is the same, they are what tells one height from another (the artists'
    4-joint chains sit at fixed heights of a blob's axis; a translation-equivariant network
    smears them into a band).  A warm start from a model without them zero-extends the stem's
    kernel, so the new network starts out computing the old one's function.
  conv_impl: convolution formulation, see `jaxskel.model.conv3d` ("auto": "wide_mix" on the CPU,
    "xla" (lax's own 3D conv, cuDNN on a GPU) elsewhere; "wide_out" and "wide_mix" share their
    forward pass; every choice shares one parameter tree).
  dtype: computation dtype ("float32" or "bfloat16"); parameters stay float32.
  bn_momentum / bn_epsilon: BatchNorm running-average momentum and epsilon.
  """

  grid: int = 88
  num_modules: int = 4
  stem_features: int = 8
  encoder_features: tuple[int, int, int] = (16, 24, 36)
  control_features: int = 4
  head_features: int = 4
  dropout: float = 0.2
  stacking: str = "previous"
  control: str = "dense"
  use_control: bool = True
  control_encoding: str = "raw"
  control_log_mean: float = 0.0
  control_log_std: float = 1.0
  control_clip: float = 3.0
  control_film: bool = False
  control_auto: bool = False
  control_auto_ref: float = 0.02
  in_channels: int = 5
  position_input: bool = False
  conv_impl: str = "auto"
  dtype: str = "float32"
  bn_momentum: float = 0.9
  bn_epsilon: float = 1e-5

  def __post_init__(self):
    if self.grid % 8:
      raise ValueError(f"model grid {self.grid} is not divisible by 8")
    if not 1 <= self.num_modules <= 8:
      raise ValueError(f"num_modules {self.num_modules} outside 1..8")
    if self.stacking not in ("previous", "refine_first"):
      raise ValueError(f"stacking {self.stacking!r}: use 'previous' or 'refine_first'")
    if self.control not in ("dense", "tile"):
      raise ValueError(f"control {self.control!r}: use 'dense' or 'tile'")
    if self.conv_impl not in CONV_IMPLS:
      raise ValueError(f"conv_impl {self.conv_impl!r}: use one of {CONV_IMPLS}")
    if self.control_encoding not in ("raw", "log"):
      raise ValueError(f"control_encoding {self.control_encoding!r}: use 'raw' or 'log'")
    if not self.control_log_std > 0 or not self.control_clip > 0:
      raise ValueError("control_log_std and control_clip must be > 0")
    if self.control_auto and (self.control_film or not self.use_control):
      raise ValueError("control_auto needs use_control and does not work with control_film")
    if not 0 <= self.control_auto_ref <= 1:
      raise ValueError(f"control_auto_ref {self.control_auto_ref} outside [0, 1]")


@dataclasses.dataclass(frozen=True)
class TargetConfig:
  """sigma: Gaussian standard deviation in voxels (the paper: unit variance, σ = 1).
  where: "host" computes the maps in the data pipeline with `heatmaps_numpy` (each joint and
  bone touches only the voxels within ``cutoff`` σ of it: ~100× less work than the dense maps
  for a typical skeleton padded to 192 joints); "device" computes them densely inside the
  jitted step with `heatmaps`.  cutoff: window radius in σ (values beyond are below
  exp(-cutoff²/2): 3.4e-4 at 4σ).
  outside: what a joint outside the shape's mask (a game rig's root on the floor between the
  feet, a bone in the air below a floating body) becomes in the targets: "keep" (its Gaussian
  stays where it is, so the masked loss sees at most its tail) or "snap" (it moves to the
  nearest mask voxel, with its bones, so the network learns to put it on the shape where the
  masked soft-NMS can find it; `snap_to_mask`).  Host targets only; the references a model is
  judged against always keep their joints (BUILD_NOTES, "Joints outside the shape")."""

  sigma: float = 1.0
  where: str = "host"
  cutoff: float = 4.0
  outside: str = "keep"

  def __post_init__(self):
    if self.where not in ("host", "device"):
      raise ValueError(f"targets.where {self.where!r}: 'host' or 'device'")
    if not self.sigma > 0 or not self.cutoff > 0:
      raise ValueError("targets.sigma and targets.cutoff must be > 0")
    if self.outside not in ("keep", "snap"):
      raise ValueError(f"targets.outside {self.outside!r}: 'keep' or 'snap'")


@dataclasses.dataclass(frozen=True)
class LossConfig:
  """joint_weight / bone_weight: weights of the two terms; module_weights: None = all 1."""

  joint_weight: float = 1.0
  bone_weight: float = 1.0
  module_weights: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """dir: a dataset built by `jaxskel data build` (its resolution must equal model.grid), or
  several joined by commas, read as one (``data/proc-48,data/mh-48``).
  channels: the input channels used, indices into (sdf, k1, k2, lsd, density); ``model.in_channels``
  must equal their number (the channel ablations set both).  build_procedural: when ``dir``
  holds no dataset, `jaxskel.train.prepare_data` (which ``jaxskel train`` calls before
  training) builds one of this many procedural characters at model.grid with one augmented
  variant each (the ``runlocal`` variants; 0: refuse to start, naming the build command).
  batch_size: global batch.  max_joints: padding of the skeleton arrays.  mirror_prob:
  probability of the x-mirror random_map.  num_threads / prefetch: grain read threads and
  prefetch buffer.  train_split / val_split: split names.  val_limit: at most this many
  validation records per evaluation (None: all).  balance_power: each training record is
  drawn with weight (records sharing its skeleton template)^-power (0: uniform; 0.5 keeps a
  33-character pack that reuses one rig from dominating an epoch).  rig_size_power: each
  training record's weight is also multiplied by (its joints)^-power (0: no change; > 0 draws
  coarse rigs, such as the 4-7-joint head-body chains of game blobs, more often than 50-joint
  humans).  dir_weights: the share
  of each dataset of ``dir`` in the training stream (empty: proportional to its size)."""

  dir: str = ""
  batch_size: int = 4
  max_joints: int = 192
  mirror_prob: float = 0.5
  num_threads: int = 2
  prefetch: int = 4
  train_split: str = "train"
  val_split: str = "val"  # "none": no validation
  val_limit: int | None = None
  channels: tuple[int, ...] = (0, 1, 2, 3, 4)
  build_procedural: int = 0
  balance_power: float = 0.0
  rig_size_power: float = 0.0
  dir_weights: tuple[float, ...] = ()

  def __post_init__(self):
    if not self.channels or any(not 0 <= c < 5 for c in self.channels):
      raise ValueError(f"channels {self.channels}: indices into (sdf, k1, k2, lsd, density)")
    if (not self.balance_power >= 0 or not self.rig_size_power >= 0
        or any(not w > 0 for w in self.dir_weights)):
      raise ValueError("balance_power and rig_size_power must be >= 0 and dir_weights > 0")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  """Adam (the paper: lr 1e-4).  weight_decay with mode "l2" adds wd·θ to the gradient before
  Adam, as PyTorch's Adam(weight_decay=...) in the authors' code (1e-4); "decoupled" is AdamW.
  schedule: "constant" or "cosine" (to 0 at train.steps) after ``warmup_steps`` of linear
  warm-up.  grad_clip_norm: global-norm clipping (None: off)."""

  lr: float = 1e-4
  weight_decay: float = 0.0
  weight_decay_mode: str = "l2"
  b1: float = 0.9
  b2: float = 0.999
  eps: float = 1e-8
  schedule: str = "constant"
  warmup_steps: int = 0
  grad_clip_norm: float | None = None

  def __post_init__(self):
    if self.weight_decay_mode not in ("l2", "decoupled"):
      raise ValueError("weight_decay_mode must be 'l2' or 'decoupled'")
    if self.schedule not in ("constant", "cosine"):
      raise ValueError("schedule must be 'constant' or 'cosine'")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """steps: total optimizer steps.  eval_every / checkpoint_every / log_every: in steps.
  keep: checkpoints kept besides the best.  seed: parameter init and dropout
  (``fold_in(key(seed), step)``) and the data order.
  init_from: a model folder (``jaxskel export-model``, or the shipped one: "default") whose
  parameters and batch statistics start a new run (fresh optimizer, step 0; warm start).
  init_partial: warm start from a model whose layout differs (another grid, whose dense
  control map has another size; more modules): the arrays present in both with the same
  shape are loaded, the others keep their initial values and are listed (default: every
  array of the model must fit, else an error).
  init_grow: with `init_from` a one-module model and more hourglass modules here, each new
    module starts as a copy of its module, with zero weights for the inputs it has and the
    copy lacks (the previous module's two probability maps) and identity projection skips, so
    the deeper stack starts as the loaded network's exact function (inference mode; training
    mode differs only by the new skips' batch normalisation).
  resume_from: a checkpoints folder (or a training workdir holding one) to resume from when
  the workdir has none (a run carried across machines in the repository: params, batch
  statistics and optimizer state).
  auto_control_prob: probability that a training example that is not a coarsened copy is
    shown with the ``auto`` granularity (``model.control_auto``) instead of its own, so that
    ``auto`` learns the artists' rig of each shape (drawn in the step from
    ``fold_in(fold_in(key(seed), step), 1)``).
  stop_after_minutes: end the run cleanly, with a checkpoint, after this much wall time (0:
  off); the schedule still runs to ``steps``, and rerunning the command goes on."""

  steps: int = 1000
  eval_every: int = 200
  checkpoint_every: int = 200
  log_every: int = 10
  keep: int = 3
  seed: int = 0
  val_skeletons: int = 8
  init_from: str = ""
  init_partial: bool = False
  init_grow: bool = False
  resume_from: str = ""
  stop_after_minutes: float = 0.0
  auto_control_prob: float = 0.0

  def __post_init__(self):
    if not 0 <= self.auto_control_prob <= 1:
      raise ValueError(f"auto_control_prob {self.auto_control_prob} outside [0, 1]")
    if not self.stop_after_minutes >= 0:
      raise ValueError(f"stop_after_minutes {self.stop_after_minutes} < 0")
    if self.val_skeletons < 0:
      raise ValueError(f"val_skeletons {self.val_skeletons} < 0")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
  """One experiment: its name (the log's), and the sections above.  ``model.in_channels`` must
  equal the number of ``data.channels`` (the network's input width is the number of selected
  channels): a channel ablation sets both, e.g. ``--cfg.data.channels=(0,)
  --cfg.model.in_channels=1`` (overrides are applied together, `jaxskel.config`)."""

  name: str = "experiment"
  model: ModelConfig = ModelConfig()
  loss: LossConfig = LossConfig()
  targets: TargetConfig = TargetConfig()
  optim: OptimConfig = OptimConfig()
  data: DataConfig = DataConfig()
  train: TrainConfig = TrainConfig()

  def __post_init__(self):
    n = len(self.data.channels)
    if self.model.in_channels != n:
      raise ValueError(f"model.in_channels {self.model.in_channels} differs from the {n} "
                       f"data.channels {tuple(self.data.channels)}: set "
                       f"model.in_channels={n} too")
    if self.train.auto_control_prob > 0 and not self.model.control_auto:
      raise ValueError("train.auto_control_prob needs model.control_auto=True")
