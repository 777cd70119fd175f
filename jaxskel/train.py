"""Training: the experiment config, a pure jitted `train_step`, the grain pipeline, and the loop.

    state = create_state(key, cfg=cfg)                    # a pytree (TrainState)
    step_fn = make_train_step(cfg)                        # jit, donates the state
    state, metrics = step_fn(state, batch)

The loop (`fit`) feeds batches from a grain pipeline (seeded shuffle, random_map mirror
augmentation, batch with drop_remainder, prefetch threads), validates every
``train.eval_every`` steps, writes ``WORKDIR/metrics.jsonl`` (one JSON object per line with
``step``, ``split`` and ``loss``) and TensorBoard event files, and checkpoints with
`jaxskel.checkpoint.Checkpointer` (last K and best by validation loss).  Rerunning the same
command resumes from the last complete checkpoint; on CPU the resumed run is bit-identical.

Data parallelism: the batch is sharded over every device along a ``data`` mesh axis and the
state is replicated (`jax.sharding`); gradients are all-reduced by XLA's partitioner.  On
several hosts, call `jax.distributed.initialize()` first (``jaxskel train --distributed``): each
process reads its own slice of every global batch.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import Any, Callable, Iterator

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxskel import losses, model, targets
from jaxskel.errors import JaxskelError
from jaxskel.progress import Progress


# --------------------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """dir: a dataset built by `jaxskel data build` (its resolution must equal model.grid), or
  several joined by commas, read as one (``data/proc-48,data/mh-48``).
  channels: the input channels used, indices into (sdf, k1, k2, lsd, density); the model's
  ``in_channels`` follows it (the channel ablations).  build_procedural: when ``dir`` holds no
  dataset, first build one of this many procedural characters at model.grid with one augmented
  variant each (the ``runlocal`` variants; 0: refuse to start, naming the build command).
  batch_size: global batch.  max_joints: padding of the skeleton arrays.  mirror_prob:
  probability of the x-mirror random_map.  num_threads / prefetch: grain read threads and
  prefetch buffer.  train_split / val_split: split names.  val_limit: at most this many
  validation records per evaluation (None: all).  balance_power: each training record is
  drawn with weight (records sharing its skeleton template)^-power (0: uniform; 0.5 keeps a
  33-character pack that reuses one rig from dominating an epoch).  dir_weights: the share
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
  dir_weights: tuple[float, ...] = ()

  def __post_init__(self):
    if not self.channels or any(not 0 <= c < 5 for c in self.channels):
      raise ValueError(f"channels {self.channels}: indices into (sdf, k1, k2, lsd, density)")
    if not self.balance_power >= 0 or any(not w > 0 for w in self.dir_weights):
      raise ValueError("balance_power must be >= 0 and dir_weights > 0")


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
  resume_from: a checkpoints folder to resume from when the workdir has none (a run carried
  across machines in the repository: params, batch statistics and optimizer state).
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
  resume_from: str = ""
  stop_after_minutes: float = 0.0

  def __post_init__(self):
    if not self.stop_after_minutes >= 0:
      raise ValueError(f"stop_after_minutes {self.stop_after_minutes} < 0")
    if self.val_skeletons < 0:
      raise ValueError(f"val_skeletons {self.val_skeletons} < 0")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
  name: str = "experiment"
  model: model.ModelConfig = model.ModelConfig()
  loss: losses.LossConfig = losses.LossConfig()
  targets: targets.TargetConfig = targets.TargetConfig()
  optim: OptimConfig = OptimConfig()
  data: DataConfig = DataConfig()
  train: TrainConfig = TrainConfig()

  def __post_init__(self):
    # The network's input width is the number of selected channels, always.
    if self.model.in_channels != len(self.data.channels):
      object.__setattr__(self, "model", dataclasses.replace(
          self.model, in_channels=len(self.data.channels)))


# ---------------------------------------------------------------------------------------- state


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
  if cfg.schedule == "cosine":
    lr = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(cfg.warmup_steps, 0),
                                            max(total_steps, cfg.warmup_steps + 1), 0.0)
  elif cfg.warmup_steps > 0:
    lr = optax.linear_schedule(0.0, cfg.lr, cfg.warmup_steps)
  else:
    lr = cfg.lr
  parts = []
  if cfg.grad_clip_norm:
    parts.append(optax.clip_by_global_norm(cfg.grad_clip_norm))
  if cfg.weight_decay and cfg.weight_decay_mode == "l2":
    parts.append(optax.add_decayed_weights(cfg.weight_decay))
    parts.append(optax.adam(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps))
  elif cfg.weight_decay:
    parts.append(optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                             weight_decay=cfg.weight_decay))
  else:
    parts.append(optax.adam(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps))
  return optax.chain(*parts)


def create_state(key: jax.Array, *, cfg: ExperimentConfig) -> TrainState:
  params, batch_stats = model.init(key, cfg=cfg.model)
  opt = make_optimizer(cfg.optim, cfg.train.steps)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=batch_stats,
                    opt_state=opt.init(params))


def abstract_state(*, cfg: ExperimentConfig) -> TrainState:
  """The state's shapes and dtypes without allocating it (`jax.eval_shape`)."""
  return jax.eval_shape(lambda k: create_state(k, cfg=cfg), jax.random.key(0))


# ------------------------------------------------------------------------------------ the step


def batch_targets(batch: dict, *, grid: int, cfg: targets.TargetConfig):
  """Joint and bone target maps for a batch of padded skeletons (vmapped)."""
  def one(joints, valid, parents):
    heads = joints[jnp.maximum(parents, 0)]
    bone_valid = valid & (parents >= 0)
    sk = {"joints": joints, "joint_valid": valid, "bone_heads": heads, "bone_tails": joints,
          "bone_valid": bone_valid}
    return targets.heatmaps(sk, grid=grid, cfg=cfg)

  return jax.vmap(one)(batch["joints"], batch["joint_valid"], batch["parents"])


def targets_of(batch: dict, *, cfg: ExperimentConfig):
  """The batch's joint and bone target maps: from the pipeline (``targets.where="host"``)
  or computed densely here."""
  if "joint_target" in batch:
    return batch["joint_target"], batch["bone_target"]
  return batch_targets(batch, grid=cfg.model.grid, cfg=cfg.targets)


def loss_fn(params, batch_stats, batch, rng, *, cfg: ExperimentConfig, train: bool):
  jt, bt = targets_of(batch, cfg=cfg)
  outputs, new_stats = model.apply(params, batch_stats, batch["volume"], batch["granularity"],
                                   train=train, rng=rng, cfg=cfg.model)
  loss, parts = losses.batch_loss(outputs, jt, bt, batch["mask"], cfg=cfg.loss)
  return loss, (new_stats, parts)


def make_train_step(cfg: ExperimentConfig) -> Callable:
  """`train_step(state, batch) -> (state, metrics)`, jitted, donating the old state."""
  opt = make_optimizer(cfg.optim, cfg.train.steps)
  base = jax.random.key(cfg.train.seed)

  def train_step(state: TrainState, batch: dict):
    rng = jax.random.fold_in(base, state.step)
    (loss, (new_stats, parts)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params, state.batch_stats, batch, rng, cfg=cfg, train=True)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), **parts}
    return TrainState(step=state.step + 1, params=params, batch_stats=new_stats,
                      opt_state=opt_state), metrics

  return jax.jit(train_step, donate_argnums=(0,))


def make_eval_step(cfg: ExperimentConfig) -> Callable:
  """`eval_step(state, batch) -> (metrics, (joint_prob, bone_prob))`: the losses and the last
  module's probability maps (B, G, G, G) in inference mode."""
  def eval_step(state: TrainState, batch: dict):
    jt, bt = targets_of(batch, cfg=cfg)
    outputs, _ = model.apply(state.params, state.batch_stats, batch["volume"],
                             batch["granularity"], train=False, rng=None, cfg=cfg.model)
    loss, parts = losses.batch_loss(outputs, jt, bt, batch["mask"], cfg=cfg.loss)
    joint, bone = outputs[-1]
    return {"loss": loss, **parts}, (jax.nn.sigmoid(joint), jax.nn.sigmoid(bone))

  return jax.jit(eval_step)


def skeleton_metrics(joint_prob: np.ndarray, bone_prob: np.ndarray, example: dict, *,
                     nms_cfg=None, mst_cfg=None) -> dict[str, float]:
  """One validation example's predicted skeleton (soft-NMS on the masked joint map, then the
  MST, all in voxel coordinates, no symmetry step) against its reference: CD-joint and
  CD-joint2bone in % of the longest side of the shape's voxel bounding box, and the joint
  counts."""
  from jaxskel import metrics, mst, nms
  from jaxskel.io.rig import Skeleton

  nms_cfg = nms_cfg or nms.NMSConfig()
  mask = np.asarray(example["mask"], bool)
  valid = np.asarray(example["joint_valid"], bool)
  ref = Skeleton(np.asarray(example["joints"])[valid], np.asarray(example["parents"])[valid], ())
  pos, _, ok = nms.soft_nms_jit(jnp.asarray(joint_prob * mask), cfg=nms_cfg)
  joints = np.asarray(pos)[np.asarray(ok)].astype(np.float64)
  idx = np.argwhere(mask)
  centroid = idx.mean(0) if len(idx) else np.full(3, (mask.shape[0] - 1) / 2)
  if len(joints) == 0:
    joints, parents = centroid[None], np.array([-1])
  else:
    parents, _ = mst.build_tree(joints, np.asarray(bone_prob), mask, centroid=centroid,
                                     cfg=mst_cfg or mst.MSTConfig())
  pred = Skeleton(joints, parents, ())
  extent = float((idx.max(0) - idx.min(0) + 1).max()) if len(idx) else float(mask.shape[0])
  return {"cd_joint": 100 * metrics.cd_joint(pred, ref) / extent,
          "cd_joint2bone": 100 * metrics.cd_joint2bone(pred, ref) / extent,
          "pred_joints": float(len(joints)), "ref_joints": float(valid.sum())}


def evaluate_val(state: TrainState, val: list[dict], eval_step: Callable, mesh, *,
                 skeletons: int) -> dict[str, float]:
  """Mean losses over the validation batches, and the mean skeleton metrics of the first
  `skeletons` records."""
  losses_, sk = [], []
  for b in val:
    m, maps = eval_step(state, shard_batch(b, mesh))
    losses_.append(jax.device_get(m))
    if len(sk) < skeletons:
      jp, bp = (np.asarray(jax.device_get(x)) for x in maps)
      for i in range(min(len(jp), skeletons - len(sk))):
        sk.append(skeleton_metrics(jp[i], bp[i], {k: v[i] for k, v in b.items()}))
  out = {k: float(np.mean([v[k] for v in losses_])) for k in losses_[0]}
  if sk:
    out.update({k: float(np.mean([r[k] for r in sk])) for k in sk[0]})
  return out


# ------------------------------------------------------------------------------------ sharding


def data_mesh() -> jax.sharding.Mesh:
  return jax.make_mesh((jax.device_count(),), ("data",),
                       axis_types=(jax.sharding.AxisType.Auto,))


def shard_batch(batch: dict, mesh: jax.sharding.Mesh) -> dict:
  """Local (per-process) numpy batch → global arrays sharded over ``data`` on the batch axis."""
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
          for k, v in batch.items()}


def replicate(tree, mesh: jax.sharding.Mesh):
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
  return jax.device_put(tree, sharding)


# ----------------------------------------------------------------------------------------- data


class MirrorAugment:
  """grain random_map: reflect the example across the grid's x mid-plane with probability p."""

  def __init__(self, p: float):
    self.p = p

  def random_map(self, example: dict, rng: np.random.Generator) -> dict:
    from jaxskel.data.dataset import mirror_example

    return mirror_example(example) if rng.uniform() < self.p else example


def data_dirs(cfg: ExperimentConfig) -> list[str]:
  """``data.dir`` names one dataset or several joined by commas (read as one)."""
  dirs = [d.strip() for d in cfg.data.dir.split(",") if d.strip()]
  if not dirs:
    raise JaxskelError("no dataset: set --cfg.data.dir=DIR (or DIR1,DIR2,...)")
  return dirs


def split_source(cfg: ExperimentConfig, split: str):
  """One split of every dataset in ``data.dir``, concatenated, checked against the model."""
  from jaxskel.data.dataset import ConcatSource, SkeletonSource

  sources = []
  for d in data_dirs(cfg):
    if cfg.data.build_procedural and not os.path.exists(os.path.join(d, "manifest.json")):
      from jaxskel.data import dataset

      print(f"jaxskel: no dataset at {d}; building {cfg.data.build_procedural} procedural "
            f"characters at {cfg.model.grid}³ first", file=sys.stderr)
      dataset.build(dataset.procedural_items(cfg.data.build_procedural, cfg.train.seed), d,
                    cfg=dataset.BuildConfig(resolution=cfg.model.grid, seed=cfg.train.seed,
                                            augment=1, max_joints=cfg.data.max_joints),
                    workers=min(2, os.cpu_count() or 1))
    if not os.path.exists(os.path.join(d, "manifest.json")):
      raise JaxskelError(
          f"no dataset at {d!r}; build one first, e.g. `jaxskel data build --source "
          f"procedural -n 16 --resolution {cfg.model.grid} --augment 1 --out {d}`, or "
          "point --cfg.data.dir at yours")
    source = SkeletonSource(d, split, max_joints=cfg.data.max_joints)
    if source.resolution != cfg.model.grid:
      raise JaxskelError(f"{d}: dataset resolution {source.resolution} differs from "
                         f"model.grid {cfg.model.grid} (set --cfg.model.grid={source.resolution})")
    sources.append(source)
  return sources[0] if len(sources) == 1 else ConcatSource(sources)


def train_dataset(cfg: ExperimentConfig):
  """The training pipeline as a grain MapDataset of global batches (index = step), so the
  batch of any step is known without replaying the ones before it."""
  import grain

  source = split_source(cfg, cfg.data.train_split)
  if len(source) < cfg.data.batch_size:
    raise JaxskelError(f"{cfg.data.dir}: {len(source)} training records, fewer than one batch "
                       f"of {cfg.data.batch_size}")
  weights = sampling_weights(source, cfg.data)
  base = grain.MapDataset.source(source)
  if weights is not None:
    order = weighted_epoch(weights, seed=cfg.train.seed)
    base = grain.MapDataset.range(len(order)).map(_Take(source, order))
  ds = (base.seed(cfg.train.seed).shuffle().repeat()
        .random_map(_RandomMap(cfg.data.mirror_prob)))
  if cfg.targets.where == "host":
    ds = ds.map(_AddTargets(cfg.model.grid, cfg.targets))
  return ds.batch(cfg.data.batch_size, drop_remainder=True), source


def sampling_weights(source, cfg: DataConfig) -> np.ndarray | None:
  """Per-record draw weights of the training stream (None: uniform): template balancing
  (``balance_power``) times the datasets' shares (``dir_weights``), each dataset's weights
  summing to its share."""
  if not cfg.balance_power and not cfg.dir_weights:
    return None
  parts = list(getattr(source, "sources", [source]))
  if cfg.dir_weights and len(cfg.dir_weights) != len(parts):
    raise JaxskelError(f"data.dir_weights has {len(cfg.dir_weights)} values for {len(parts)} "
                       "datasets")
  out = []
  for k, part in enumerate(parts):
    groups = [row.get("template") or row.get("identity") or row.get("name") for row in part.index]
    counts: dict = {}
    for g in groups:
      counts[g] = counts.get(g, 0) + 1
    w = np.array([counts[g] ** -cfg.balance_power for g in groups], np.float64)
    share = cfg.dir_weights[k] if cfg.dir_weights else len(part)
    out.append(w / w.sum() * share if len(w) else w)
  w = np.concatenate(out)
  return w / w.sum()


def weighted_epoch(weights: np.ndarray, *, seed: int) -> np.ndarray:
  """One epoch of record indices (as many as records) drawn by systematic sampling with the
  given weights: each record appears ⌊n·w⌋ or ⌈n·w⌉ times; seeded, so every process and every
  resumed run sees the same stream."""
  n = len(weights)
  u = np.random.default_rng([seed, 0xBA1]).uniform()
  edges = np.cumsum(weights) / np.sum(weights)
  return np.minimum(np.searchsorted(edges, (np.arange(n) + u) / n, side="right"), n - 1)


class _Take:
  """grain map: position → record order[position] of the source."""

  def __init__(self, source, order):
    self.source, self.order = source, np.asarray(order)

  def __call__(self, i):
    return self.source[int(self.order[int(i)])]


class _AddTargets:
  """grain map: the joint and bone target maps of one example (`targets.heatmaps_numpy`),
  joints outside the mask snapped onto it first when ``cfg.outside == "snap"``."""

  def __init__(self, grid: int, cfg: targets.TargetConfig):
    self.grid, self.cfg = grid, cfg

  def __call__(self, ex: dict) -> dict:
    valid = np.asarray(ex["joint_valid"], bool)
    if self.cfg.outside == "snap":
      joints = np.asarray(ex["joints"], np.float32).copy()
      joints[valid] = targets.snap_to_mask(joints[valid], np.asarray(ex["mask"], bool))
      ex = {**ex, "joints": joints}
    jt, bt = targets.heatmaps_numpy(np.asarray(ex["joints"])[valid],
                                    np.asarray(ex["parents"])[valid], grid=self.grid,
                                    cfg=self.cfg)
    return {**ex, "joint_target": jt, "bone_target": bt}


class _RandomMap:
  """Adapter: grain's MapDataset.random_map calls fn(element, rng)."""

  def __init__(self, p):
    self.aug = MirrorAugment(p)

  def __call__(self, example, rng):
    return self.aug.random_map(example, rng)


def select_channels(batch: dict, channels: tuple[int, ...]) -> dict:
  if tuple(channels) == tuple(range(batch["volume"].shape[-1])):
    return batch
  return {**batch, "volume": batch["volume"][..., list(channels)]}


def train_iterator(cfg: ExperimentConfig, start_step: int):
  """A prefetching iterator over this process's share of the global batches from `start_step`."""
  import grain

  ds, _ = train_dataset(cfg)
  n, i = jax.process_count(), jax.process_index()
  per = cfg.data.batch_size // n
  channels = cfg.data.channels
  ds = ds[start_step:].map(lambda b: select_channels(
      {k: v[i * per:(i + 1) * per] for k, v in b.items()}, channels))
  it = ds.to_iter_dataset(grain.ReadOptions(num_threads=cfg.data.num_threads,
                                            prefetch_buffer_size=cfg.data.prefetch))
  return iter(it)


def val_batches(cfg: ExperimentConfig) -> list[dict]:
  if cfg.data.val_split in ("", "none"):
    return []
  source = split_source(cfg, cfg.data.val_split)
  n = len(source) if cfg.data.val_limit is None else min(len(source), cfg.data.val_limit)
  b = cfg.data.batch_size
  add = _AddTargets(cfg.model.grid, cfg.targets) if cfg.targets.where == "host" else None
  get = (lambda i: add(source[i])) if add else (lambda i: source[i])
  out = []
  for s in range(0, n - n % b if n >= b else 0, b):
    items = [get(i) for i in range(s, s + b)]
    out.append({k: np.stack([it[k] for it in items]) for k in items[0]})
  if not out and n:  # fewer records than a batch: repeat them to fill one (loss is a mean)
    items = [get(i % n) for i in range(b)]
    out.append({k: np.stack([it[k] for it in items]) for k in items[0]})
  return [select_channels(b, cfg.data.channels) for b in out]


# ------------------------------------------------------------------------------------- logging


class MetricsWriter:
  """metrics.jsonl (one object per line: step, split, loss, ...) and TensorBoard events."""

  def __init__(self, workdir: str):
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.tb = None
    if jax.process_index() == 0:
      try:
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(os.path.join(workdir, "tensorboard"))
      except ImportError:  # optional: metrics.jsonl is always written
        self.tb = None

  def write(self, step: int, split: str, metrics: dict):
    if jax.process_index() != 0:
      return
    row = {"step": int(step), "split": split, "time": time.time(),
           **{k: float(v) for k, v in metrics.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(row) + "\n")
    if self.tb is not None:
      for k, v in metrics.items():
        self.tb.add_scalar(f"{split}/{k}", float(v), int(step))
      self.tb.flush()

  def truncate_after(self, step: int):
    """Drops lines past `step` (a resumed run rewrites what the killed one logged after its
    last checkpoint)."""
    if not os.path.exists(self.path) or jax.process_index() != 0:
      return
    keep = []
    with open(self.path) as f:
      for line in f:
        try:
          if json.loads(line)["step"] <= step:
            keep.append(line)
        except (json.JSONDecodeError, KeyError):
          continue
    from jaxskel.io import atomic

    atomic.write_text(self.path, "".join(keep))

  def close(self):
    if self.tb is not None:
      self.tb.close()


# ---------------------------------------------------------------------------------------- loop


def fit(cfg: ExperimentConfig, workdir: str, *, log: Callable[[str], None] | None = None,
        progress: bool = True) -> dict:
  """Trains (or resumes) under `workdir`.  Returns a summary dict."""
  from jaxskel import config as config_lib
  from jaxskel.checkpoint import Checkpointer

  log = log or (lambda m: print(m, file=sys.stderr))
  # Everything that can be refused is checked before anything is created in the workdir (no
  # checkpoints folder, no TensorBoard files for a run that cannot start).
  if cfg.data.batch_size < 1:
    raise JaxskelError(f"data.batch_size {cfg.data.batch_size} must be at least 1")
  if cfg.data.batch_size % jax.process_count():
    raise JaxskelError(f"batch_size {cfg.data.batch_size} is not divisible by "
                       f"{jax.process_count()} processes")
  if cfg.data.batch_size % jax.device_count():
    raise JaxskelError(f"batch_size {cfg.data.batch_size} is not divisible by "
                       f"{jax.device_count()} devices")
  check_data(cfg)
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise JaxskelError(f"--workdir {workdir}: exists and is not a folder")
  has_checkpoints = os.path.isdir(os.path.join(workdir, "checkpoints")) and any(
      n.isdigit() for n in os.listdir(os.path.join(workdir, "checkpoints")))
  if cfg.train.resume_from and not has_checkpoints and not os.path.isdir(cfg.train.resume_from):
    raise JaxskelError(f"train.resume_from {cfg.train.resume_from!r}: no such folder")
  if cfg.train.init_from and not has_checkpoints and not cfg.train.resume_from:
    load_warm_start(cfg.train.init_from)  # a broken model folder: one line, nothing created
  os.makedirs(workdir, exist_ok=True)
  mesh = data_mesh()
  ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), keep=cfg.train.keep, log=log)
  cfg_dict = config_lib.to_dict(cfg)
  restored = ckpt.restore(abstract_state(cfg=cfg))
  if restored is None and cfg.train.resume_from:
    if not os.path.isdir(cfg.train.resume_from):
      raise JaxskelError(f"train.resume_from {cfg.train.resume_from!r}: no such folder")
    with Checkpointer(cfg.train.resume_from, keep=cfg.train.keep, log=log) as carried:
      restored = carried.restore(abstract_state(cfg=cfg))
    if restored is None:
      raise JaxskelError(f"train.resume_from {cfg.train.resume_from!r}: no loadable checkpoint")
    log(f"carrying {cfg.name} over from {cfg.train.resume_from} (step {restored[2]})")
  if restored is None:
    state = create_state(jax.random.key(cfg.train.seed), cfg=cfg)
    if cfg.train.init_from:
      state = warm_start(state, cfg.train.init_from, log=log)
    start = 0
    log(f"starting {cfg.name}: {model.num_params(state.params):,} parameters, "
        f"{jax.device_count()} device(s) ({jax.devices()[0].platform})")
  else:
    state, meta, start = restored
    if meta.get("config") and meta["config"] != json.loads(json.dumps(cfg_dict)):
      log("jaxskel: warning: the config differs from the checkpoint's; resuming with the new one")
    log(f"resuming {cfg.name} from step {start}")
  state = replicate(state, mesh)
  writer = MetricsWriter(workdir)
  writer.truncate_after(start)
  train_step, eval_step = make_train_step(cfg), make_eval_step(cfg)
  val = val_batches(cfg)
  it = train_iterator(cfg, start)
  bar = Progress(cfg.train.steps, "training", unit="steps", start=start) if progress else None
  best = None
  t_last, last_step = time.perf_counter(), start
  deadline = (time.perf_counter() + 60 * cfg.train.stop_after_minutes
              if cfg.train.stop_after_minutes else None)
  step = start
  summary = {"start_step": start}
  try:
    while step < cfg.train.steps:
      batch = shard_batch(next(it), mesh)
      state, metrics = train_step(state, batch)
      step += 1
      last = step == cfg.train.steps or (deadline is not None and time.perf_counter() > deadline)
      log_now = step % cfg.train.log_every == 0 or last
      eval_now = bool(val) and (step % cfg.train.eval_every == 0 or last)
      save_now = step % cfg.train.checkpoint_every == 0 or last or eval_now
      if log_now or save_now:
        m = jax.device_get(metrics)
        if not np.isfinite(m["loss"]):  # checked before anything is logged or saved
          raise JaxskelError(f"loss became {m['loss']} at step {step}; stopped. The last good "
                             f"checkpoint (step {ckpt.latest_step()}) is kept; lower "
                             "--cfg.optim.lr or enable --cfg.optim.grad_clip_norm")
      if log_now:
        now = time.perf_counter()
        eps = (step - last_step) * cfg.data.batch_size / max(now - t_last, 1e-9)
        t_last, last_step = now, step
        writer.write(step, "train", {**m, "examples_per_second": eps})
        if bar:
          bar.update(step - bar.done, extra=f"loss {float(m['loss']):.4f} {eps:.2f} ex/s")
      val_loss = None
      if eval_now:
        vm = evaluate_val(state, val, eval_step, mesh, skeletons=cfg.train.val_skeletons)
        writer.write(step, "val", vm)
        val_loss = vm["loss"]
        best = val_loss if best is None else min(best, val_loss)
        summary.setdefault("val_history", []).append((step, val_loss))
      if save_now:
        ckpt.save(step, jax.device_get(state), meta={
            "config": cfg_dict, "data_iterator": {"next_batch": step}, "step": step},
            metrics=None if val_loss is None else {"val_loss": val_loss})
      if last and step < cfg.train.steps:
        log(f"stopping at step {step} after {cfg.train.stop_after_minutes:g} minutes "
            "(train.stop_after_minutes); rerun the same command to go on")
        break
  finally:
    if bar:
      bar.close()
    writer.close()
    ckpt.close()
  summary.update(final_step=step, best_val_loss=best, state=state)
  return summary


def check_data(cfg: ExperimentConfig) -> None:
  """Refuses (one line) a run whose training or validation data is missing or unusable, before
  `fit` creates anything: the datasets of ``data.dir`` exist (or are built first, with
  ``data.build_procedural``), have the model's grid, and the training split holds a batch."""
  source = split_source(cfg, cfg.data.train_split)
  if len(source) < cfg.data.batch_size:
    raise JaxskelError(f"{cfg.data.dir}: {len(source)} training records, fewer than one batch "
                       f"of {cfg.data.batch_size}")
  if cfg.data.val_split not in ("", "none"):
    split_source(cfg, cfg.data.val_split)


def load_warm_start(path: str):
  """The model folder of ``train.init_from`` (``"default"``: the shipped model), loaded; every
  problem a one-line error naming the setting."""
  from jaxskel import inference

  if path == "default":
    path = inference.default_model_path() or ""
    if not path:
      raise JaxskelError("train.init_from='default': no model ships with this installation")
  try:
    return inference.load_model(path)
  except JaxskelError as e:
    raise JaxskelError(f"train.init_from: {e}") from None


def warm_start(state: TrainState, path: str, *, log: Callable[[str], None]) -> TrainState:
  """`state` with parameters and batch statistics from a model folder or training workdir
  (``"default"``: the shipped model).  Every array of the loaded model must exist here with
  the same shape; arrays only this model has (a layer added to the architecture, e.g. FiLM
  conditioning) keep their initial values and are listed."""
  from flax import traverse_util

  from jaxskel import inference

  if path == "default":
    path = inference.default_model_path() or ""
    if not path:
      raise JaxskelError("train.init_from='default': no model ships with this installation")
  loaded = inference.load_model(path)
  out = {}
  fresh = []
  for part in ("params", "batch_stats"):
    old = traverse_util.flatten_dict(jax.device_get(getattr(state, part)) or {})
    new = traverse_util.flatten_dict(jax.device_get(getattr(loaded, part)) or {})
    bad = [k for k in new if k not in old or np.shape(new[k]) != np.shape(old[k])]
    if bad:
      raise JaxskelError(f"train.init_from {path!r}: its parameters do not match this model "
                         f"({'/'.join(map(str, bad[0]))} and {len(bad) - 1} more)")
    fresh += ["/".join(map(str, k)) for k in old if k not in new]
    out[part] = traverse_util.unflatten_dict(
        {k: jnp.asarray(new[k], np.asarray(v).dtype) if k in new else v for k, v in old.items()})
  log(f"warm start from {loaded.source}" + (f"; {len(fresh)} new arrays keep their "
                                            f"initial values ({', '.join(fresh[:4])}...)"
                                            if fresh else ""))
  # Adam's moments start at zero whatever the parameters, so the fresh state's optimizer
  # state stays valid.
  return state.replace(params=out["params"], batch_stats=out["batch_stats"])


def read_metrics(workdir: str) -> list[dict]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(l) for l in f if l.strip()]
