"""Dataset building (characters → features + skeleton records in ArrayRecord shards) and the
grain data source that reads them with random access.

Layout of a dataset directory::

    manifest.json                 format, resolution, feature config, counts, splits, shards
    items/NAME.json               one per finished character (the resume marker, written last)
    items/NAME.vK.npz             its variants (K = 0 is the original)
    skipped.jsonl                 characters that could not be used, with the reason
    shards/SPLIT-IIIII.array_record   packed records, read by `SkeletonSource`
    index/SPLIT.jsonl             one line per record: name, variant, category, source, ...

A record (one variant of one character) is an ``.npz`` byte string (`jaxskel.data.records`).

Splits are 80/10/10 by character *identity* (a MakeHuman body shared by several rigs, a
character and all its augmented variants), deterministic in the seed; only training characters
are augmented.

The item sources are in `jaxskel.data.sources`, the record format in `jaxskel.data.records`, the
readers in `jaxskel.data.reader` and the export in `jaxskel.data.dataset_export`; their names
stay importable from here.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import multiprocessing
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from jaxskel import runtime
from jaxskel.data.dataset_export import export_split
from jaxskel.data.reader import (ConcatSource, SkeletonSource, joint_histogram_png,
                                 mirror_example, pad_record, stats)
from jaxskel.data.records import (FORMAT, MAX_RECORD_ARRAY_BYTES, MAX_RECORD_BYTES, RECORD_KEYS,
                                  SPLITS, bone_diameters, decode_record, encode_record,
                                  granularity, read_manifest)
from jaxskel.data.sources import (SOURCES, Item, folder_items, gltf_items, makehuman_items,
                                  procedural_items, rignet_items, template_of)
from jaxskel.errors import InputError, JaxskelError
from jaxskel.io import atomic
from jaxskel.progress import Progress

__all__ = ["FORMAT", "MAX_RECORD_ARRAY_BYTES", "MAX_RECORD_BYTES", "RECORD_KEYS", "SOURCES",
           "SPLITS", "BuildConfig", "ConcatSource", "Item", "SkeletonSource", "bone_diameters",
           "build", "decode_record", "encode_record", "export_split", "folder_items",
           "gltf_items", "granularity", "joint_histogram_png", "makehuman_items",
           "mirror_example", "pack", "pad_record", "procedural_items", "process_item",
           "read_manifest", "rignet_items", "split_of", "stats", "template_of"]


@dataclasses.dataclass(frozen=True)
class BuildConfig:
  """resolution: feature grid N.  seed: split and augmentation seed.
  split_fractions: train/val/test fractions by identity.  augment: variants per training
  character (0 = none; the paper made up to 5).  granularity_percentile: the paper's 5th
  percentile of the shape diameter near the bones.  shard_bytes: target shard size.
  max_joints: characters with more joints are skipped (the training batch pads to this).
  coarse: coarsened copies of every training record (`augment.coarsen`: the same shape with
  the joints in its thinnest parts removed and a larger granularity), so the network sees
  one shape with rigs of several granularities — what teaches it to use its control input."""

  resolution: int = 88
  seed: int = 0
  split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
  augment: int = 5
  granularity_percentile: float = 5.0
  shard_bytes: int = 256 << 20
  max_joints: int = 192
  coarse: int = 0
# ----------------------------------------------------------------------------------- splitting


def split_of(identity: str, *, seed: int, fractions=(0.8, 0.1, 0.1)) -> str:
  """Deterministic split by identity: a hash of (seed, identity) → [0, 1) → train/val/test."""
  h = hashlib.sha256(f"{seed}:{identity}".encode()).digest()
  u = int.from_bytes(h[:8], "little") / 2**64
  edges = np.cumsum(fractions) / np.sum(fractions)
  return SPLITS[int(np.searchsorted(edges, u, side="right"))] if u < edges[-1] else SPLITS[-1]
# ------------------------------------------------------------------------------------- records


def process_item(item: Item, *, cfg: BuildConfig, out_dir: str, split: str) -> dict:
  """Computes every variant of one character and writes items/NAME.vK.npz, then NAME.json.
  Returns the marker dict.  Raises on unusable input (the caller logs and skips)."""
  from jaxskel import augment, features
  from jaxskel.io import rig as rig_lib
  from jaxskel.io.meshes import Mesh

  t0 = time.perf_counter()
  loaded = item.load()
  mesh, rig = loaded[:2]
  category = (loaded[2] if len(loaded) > 2 else {}).get("category", item.category)
  sk = rig.skeleton
  if sk.num_joints > cfg.max_joints:
    raise InputError(None, f"{sk.num_joints} joints, over max_joints={cfg.max_joints}")
  if split == "train" and cfg.augment > 0:
    if rig.weights is None:
      variants = []
    else:
      variants = augment.variants(mesh, rig, seed=cfg.seed, index=_stable_int(item.name),
                                  cfg=augment.AugmentConfig(num_variants=cfg.augment))
  else:
    variants = []
  versions = [(Mesh(*mesh), sk, "original", {})] + [(v.mesh, v.skeleton, v.kind, v.params)
                                                    for v in variants]
  fcfg = features.FeatureConfig(resolution=cfg.resolution)
  mirror = augment.mirror_pairs(sk)
  records = []
  items_dir = os.path.join(out_dir, "items")

  def write(vol, s, mirror, kind, params, floor=0.0):
    g = max(granularity(vol, s, percentile=cfg.granularity_percentile), floor)
    inside = float(np.mean(_inside(vol, s)))
    data = encode_record(vol, s, mirror=mirror, granularity_value=g)
    k = len(records)
    atomic.write_bytes(os.path.join(items_dir, f"{item.name}.v{k}.npz"), data)
    records.append({"variant": k, "kind": kind, "granularity": g, "joints_inside": inside,
                    "num_joints": s.num_joints, "params": params})

  for k, (m, s, kind, params) in enumerate(versions):
    import warnings

    with warnings.catch_warnings():
      warnings.simplefilter("ignore", features.FeatureWarning)
      vol = features.extract(m.vertices, m.faces, cfg=fcfg)
    first = len(records)
    write(vol, s, mirror, kind, params)
    if split == "train" and cfg.coarse > 0:
      diam = bone_diameters(vol, s)
      for c in range(cfg.coarse):
        rng = np.random.default_rng([cfg.seed, _stable_int(item.name), k, c, 0xC0A5])
        got = augment.coarsen(s, diam, rng, mirror=mirror)
        if got is None:
          break
        keep, tau = got
        new_index = np.full(s.num_joints, -1, np.int64)
        new_index[keep] = np.arange(len(keep))
        sub = rig_lib.subset_rig(rig_lib.Rig(s), keep, s.parents).skeleton
        sub_mirror = np.where(mirror[keep] >= 0, new_index[np.maximum(mirror[keep], 0)], -1)
        # Every part thinner than τ lost its bones, so the rig is coarser than τ by
        # construction; the paper's 5th percentile alone can stay low when one kept bone
        # passes a thin shell (clothes over a torso), hence the floor.
        write(vol, sub, sub_mirror, "coarse", {"of": first, "tau": tau}, floor=tau)
  marker = {"name": item.name, "identity": item.identity, "category": category,
            "source": item.source, "split": split, "num_joints": sk.num_joints,
            "template": item.meta.get("template") or template_of(sk.names),
            "records": records, "seconds": time.perf_counter() - t0, "meta": item.meta}
  atomic.write_text(os.path.join(items_dir, f"{item.name}.json"), json.dumps(marker))
  return marker


def _inside(vol, skeleton) -> np.ndarray:
  idx = np.clip(np.rint(vol.input_to_index(skeleton.joints)).astype(int), 0, vol.resolution - 1)
  return vol.sdf[tuple(idx.T)] < 0.5 * vol.voxel_size


def _stable_int(text: str) -> int:
  return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")


def _worker(args):
  item, cfg, out_dir, split = args
  try:
    return ("ok", process_item(item, cfg=cfg, out_dir=out_dir, split=split))
  except (JaxskelError, ValueError, MemoryError) as e:
    return ("skip", {"name": item.name, "reason": " ".join(str(e).split())[:300]})
  except Exception as e:  # an unexpected failure on one item never aborts the build
    tb = traceback.format_exc().splitlines()[-1]
    return ("skip", {"name": item.name, "reason": f"{type(e).__name__}: {e}"[:300],
                     "traceback": tb})
# --------------------------------------------------------------------------------------- build


def build(items: list[Item], out_dir: str | os.PathLike, *, cfg: BuildConfig = BuildConfig(),
          workers: int = 1, log: Callable[[str], None] | None = None) -> dict:
  """Builds (or resumes) a dataset.  Returns the manifest."""
  out_dir = os.fspath(out_dir)
  log = log or (lambda m: print(m, file=sys.stderr))
  os.makedirs(os.path.join(out_dir, "items"), exist_ok=True)
  manifest_path = os.path.join(out_dir, "manifest.json")
  if os.path.exists(manifest_path):
    old = json.loads(Path(manifest_path).read_text())
    if old.get("resolution") != cfg.resolution:
      raise JaxskelError(f"{out_dir}: existing dataset has resolution {old.get('resolution')}, "
                         f"not {cfg.resolution}; use another --out")
  names = [it.name for it in items]
  if len(set(names)) != len(names):
    raise JaxskelError("two characters share a name; names must be unique within a dataset")
  skipped_path = os.path.join(out_dir, "skipped.jsonl")
  todo = []
  for it in items:
    if os.path.exists(os.path.join(out_dir, "items", f"{it.name}.json")):
      continue
    split = it.meta.get("split") or split_of(it.identity, seed=cfg.seed,
                                             fractions=cfg.split_fractions)
    todo.append((it, cfg, out_dir, split))
  log(f"{len(items) - len(todo)} of {len(items)} characters already built; {len(todo)} to go")
  progress = Progress(len(todo), "building", unit="characters")
  skipped = 0
  t0 = time.perf_counter()
  if todo:
    if workers > 1:
      ctx = multiprocessing.get_context("spawn")
      cache = runtime.compilation_cache_settings()
      with ctx.Pool(workers, initializer=_worker_init, initargs=(cache,)) as pool:
        results = pool.imap_unordered(_worker, todo)
        skipped += _collect(results, progress, skipped_path)
    else:
      skipped += _collect((_worker(a) for a in todo), progress, skipped_path)
  progress.close()
  elapsed = time.perf_counter() - t0
  manifest = pack(out_dir, cfg=cfg)
  manifest["last_build"] = {"characters": len(todo), "skipped": skipped, "seconds": elapsed,
                            "workers": workers,
                            "characters_per_second": (len(todo) - skipped) / elapsed
                            if elapsed > 0 and todo else None}
  atomic.write_text(manifest_path, json.dumps(manifest, indent=1))
  log(f"built {len(todo) - skipped} characters in {elapsed:.1f} s ({skipped} skipped); "
      f"records: " + ", ".join(f"{s} {manifest['splits'][s]['records']}" for s in SPLITS))
  return manifest


def _worker_init(cache: dict | None = None):
  os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false "
                        "intra_op_parallelism_threads=1")
  runtime.apply_jax_settings(cache or {})  # the parent's compilation cache


def _collect(results: Iterable, progress: Progress, skipped_path: str) -> int:
  skipped = 0
  for status, info in results:
    if status == "skip":
      skipped += 1
      with open(skipped_path, "a") as f:
        f.write(json.dumps(info) + "\n")
      progress.update(extra=f"skipped {info['name']}: {info['reason'][:60]}")
    else:
      progress.update(extra=info["name"])
  return skipped


def pack(out_dir: str, *, cfg: BuildConfig) -> dict:
  """Packs items/ into per-split ArrayRecord shards and index files; returns the manifest."""
  from array_record.python.array_record_module import ArrayRecordWriter

  markers = []
  for p in sorted(glob.glob(os.path.join(out_dir, "items", "*.json"))):
    try:
      markers.append(json.loads(Path(p).read_text()))
    except (OSError, json.JSONDecodeError):
      continue
  shards_dir, index_dir = os.path.join(out_dir, "shards"), os.path.join(out_dir, "index")
  tmp_shards, tmp_index = shards_dir + ".partial", index_dir + ".partial"
  for d in (tmp_shards, tmp_index):
    if os.path.exists(d):
      import shutil
      shutil.rmtree(d)
    os.makedirs(d)
  splits = {}
  for split in SPLITS:
    ms = [m for m in markers if m["split"] == split]
    shard, size, count, files = None, 0, 0, []
    with open(os.path.join(tmp_index, f"{split}.jsonl"), "w") as index:
      for m in ms:
        for r in m["records"]:
          path = os.path.join(out_dir, "items", f"{m['name']}.v{r['variant']}.npz")
          data = Path(path).read_bytes()
          if shard is None or size + len(data) > cfg.shard_bytes:
            if shard is not None:
              shard.close()
            files.append(f"{split}-{len(files):05d}.array_record")
            shard = ArrayRecordWriter(os.path.join(tmp_shards, files[-1]), "group_size:1")
            size = 0
          shard.write(data)
          size += len(data)
          index.write(json.dumps({"name": m["name"], "identity": m["identity"],
                                  "variant": r["variant"], "kind": r["kind"],
                                  "category": m["category"], "source": m["source"],
                                  "num_joints": r.get("num_joints", m["num_joints"]),
                                  "granularity": r["granularity"],
                                  "template": m.get("template") or m["identity"],
                                  "shard": files[-1]}) + "\n")
          count += 1
    if shard is not None:
      shard.close()
    splits[split] = {"characters": len(ms), "records": count, "shards": files}
  import shutil

  for tmp, final in ((tmp_shards, shards_dir), (tmp_index, index_dir)):
    if os.path.exists(final):
      shutil.rmtree(final)
    os.replace(tmp, final)
  from jaxskel import features

  return {"format": FORMAT, "resolution": cfg.resolution, "build_config": dataclasses.asdict(cfg),
          "feature_config": dataclasses.asdict(features.FeatureConfig(resolution=cfg.resolution)),
          "splits": splits, "characters": len(markers)}
