"""The training data: dataset sources, sampling weights, the grain pipeline, validation batches.

The training stream is a grain MapDataset of global batches indexed by step (seeded shuffle of
the records, or of a weighted epoch; random_map x-mirror augmentation; host-side targets; batch
with drop_remainder), so the batch of any step is known without replaying the ones before it;
`train_iterator` reads this process's share of each from a step on, with prefetch threads.

Reading a dataset never builds one: `prepare_data` builds the missing procedural datasets a
config asks for (``data.build_procedural``), as an explicit step before `fit`.
"""

from __future__ import annotations

import os
import sys
from typing import Callable

import jax
import numpy as np

from jaxskel import targets
from jaxskel.errors import JaxskelError
from jaxskel.experiment import DataConfig, ExperimentConfig, TargetConfig


def data_dirs(cfg: ExperimentConfig) -> list[str]:
  """``data.dir`` names one dataset or several joined by commas (read as one)."""
  dirs = [d.strip() for d in cfg.data.dir.split(",") if d.strip()]
  if not dirs:
    raise JaxskelError("no dataset: set --cfg.data.dir=DIR (or DIR1,DIR2,...)")
  return dirs


def _has_dataset(d: str) -> bool:
  return os.path.exists(os.path.join(d, "manifest.json"))


def prepare_data(cfg: ExperimentConfig, *, log: Callable[[str], None] | None = None
                 ) -> list[str]:
  """Builds each dataset of ``data.dir`` that does not exist yet as ``data.build_procedural``
  procedural characters at model.grid, one augmented variant each (the ``runlocal``
  variants), logging what it builds; returns the folders built (none when
  ``build_procedural`` is 0 or every dataset exists).  ``jaxskel train`` calls it before
  `fit`, which never builds data."""
  if not cfg.data.build_procedural:
    return []
  log = log or (lambda m: print(m, file=sys.stderr))
  built = []
  for d in data_dirs(cfg):
    if _has_dataset(d):
      continue
    from jaxskel.data import dataset

    log(f"jaxskel: no dataset at {d}; building {cfg.data.build_procedural} procedural "
        f"characters at {cfg.model.grid}³ first")
    dataset.build(dataset.procedural_items(cfg.data.build_procedural, cfg.train.seed), d,
                  cfg=dataset.BuildConfig(resolution=cfg.model.grid, seed=cfg.train.seed,
                                          augment=1, max_joints=cfg.data.max_joints),
                  workers=min(2, os.cpu_count() or 1))
    built.append(d)
  return built


def split_source(cfg: ExperimentConfig, split: str):
  """One split of every dataset in ``data.dir``, concatenated, checked against the model."""
  from jaxskel.data.dataset import ConcatSource, SkeletonSource

  sources = []
  for d in data_dirs(cfg):
    if not _has_dataset(d):
      how = (" (data.build_procedural is set: `jaxskel train` builds it, or call "
             "jaxskel.train.prepare_data(cfg))" if cfg.data.build_procedural else "")
      raise JaxskelError(
          f"no dataset at {d!r}; build one first, e.g. `jaxskel data build --source "
          f"procedural -n 16 --resolution {cfg.model.grid} --augment 1 --out {d}`, or "
          f"point --cfg.data.dir at yours{how}")
    source = SkeletonSource(d, split, max_joints=cfg.data.max_joints)
    if source.resolution != cfg.model.grid:
      raise JaxskelError(f"{d}: dataset resolution {source.resolution} differs from "
                         f"model.grid {cfg.model.grid} (set --cfg.model.grid={source.resolution})")
    sources.append(source)
  return sources[0] if len(sources) == 1 else ConcatSource(sources)


def check_data(cfg: ExperimentConfig) -> None:
  """Refuses (one line) a run whose training or validation data is missing or unusable, before
  `fit` creates anything: the datasets of ``data.dir`` exist (`prepare_data` builds those of
  ``data.build_procedural``), have the model's grid, and the training split holds a batch."""
  source = split_source(cfg, cfg.data.train_split)
  if len(source) < cfg.data.batch_size:
    raise JaxskelError(f"{cfg.data.dir}: {len(source)} training records, fewer than one batch "
                       f"of {cfg.data.batch_size}")
  if cfg.data.val_split not in ("", "none"):
    split_source(cfg, cfg.data.val_split)


# ------------------------------------------------------------------------------------ sampling


def sampling_weights(source, cfg: DataConfig) -> np.ndarray | None:
  """Per-record draw weights of the training stream (None: uniform): template balancing
  (``balance_power``) and rig size (``rig_size_power``: joints^-power) times the datasets'
  shares (``dir_weights``), each dataset's weights summing to its share."""
  if not cfg.balance_power and not cfg.dir_weights and not cfg.rig_size_power:
    return None
  parts = list(getattr(source, "sources", [source]))
  if cfg.dir_weights and len(cfg.dir_weights) != len(parts):
    raise JaxskelError(f"data.dir_weights has {len(cfg.dir_weights)} values for {len(parts)} "
                       "datasets")
  out = []
  for k, part in enumerate(parts):
    groups = [row.get("template") or row.get("identity") or row.get("name")
              for row in part.index]
    counts: dict = {}
    for g in groups:
      counts[g] = counts.get(g, 0) + 1
    w = np.array([counts[g] ** -cfg.balance_power for g in groups], np.float64)
    if cfg.rig_size_power:
      joints = np.array([max(int(row.get("num_joints") or 1), 1) for row in part.index],
                        np.float64)
      w = w * joints ** -cfg.rig_size_power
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


# ------------------------------------------------------------------------------ the transforms


class MirrorAugment:
  """grain random_map: reflect the example across the grid's x mid-plane with probability p."""

  def __init__(self, p: float):
    self.p = p

  def random_map(self, example: dict, rng: np.random.Generator) -> dict:
    from jaxskel.data.dataset import mirror_example

    return mirror_example(example) if rng.uniform() < self.p else example


class _Take:
  """grain map: position → record order[position] of the source."""

  def __init__(self, source, order):
    self.source, self.order = source, np.asarray(order)

  def __call__(self, i):
    return self.source[int(self.order[int(i)])]


class _AddTargets:
  """grain map: the joint and bone target maps of one example (`targets.heatmaps_numpy`),
  joints outside the mask snapped onto it first when ``cfg.outside == "snap"``."""

  def __init__(self, grid: int, cfg: TargetConfig):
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


# -------------------------------------------------------------------------------- the datasets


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
