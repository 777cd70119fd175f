"""Dataset building (characters → features + skeleton records in ArrayRecord shards) and the
grain data source that reads them with random access.

Layout of a dataset directory::

    manifest.json                 format, resolution, feature config, counts, splits, shards
    items/NAME.json               one per finished character (the resume marker, written last)
    items/NAME.vK.npz             its variants (K = 0 is the original)
    skipped.jsonl                 characters that could not be used, with the reason
    shards/SPLIT-IIIII.array_record   packed records, read by `SkeletonSource`
    index/SPLIT.jsonl             one line per record: name, variant, category, source, ...

A record (one variant of one character) is an ``.npz`` byte string: ``channels`` (5, N, N, N)
float16, ``mask`` (N, N, N) bool, ``joints`` (J, 3) float32 in voxel coordinates, ``parents``
(J,) int32, ``mirror`` (J,) int32 (bilateral partner, `jaxskel.augment.mirror_pairs`),
``granularity`` () float32, plus the voxel→normalised grid and the input transform.

Splits are 80/10/10 by character *identity* (a MakeHuman body shared by several rigs, a
character and all its augmented variants), deterministic in the seed; only training characters
are augmented.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import hashlib
import io
import json
import multiprocessing
import os
import re
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from jaxskel.errors import InputError, JaxskelError
from jaxskel.io import atomic
from jaxskel.progress import Progress

FORMAT = "jaxskel-dataset/1"
SPLITS = ("train", "val", "test")
SOURCES = ("procedural", "makehuman", "rignet", "gltf", "folder")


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


@dataclasses.dataclass(frozen=True)
class Item:
  """A character to process: name, identity (split key), category, source and a loader."""

  name: str
  identity: str
  category: str
  source: str
  load: Callable[[], tuple]  # → (Mesh, Rig) or (Mesh, Rig, {"category": ...})
  meta: dict = dataclasses.field(default_factory=dict)


# ----------------------------------------------------------------------------------- sources


def _folder_item(obj: Path, source: str) -> Item | None:
  from jaxskel.io import meshes, rig

  rig_path = obj.with_name(obj.stem + "_rig.txt")
  meta_path = obj.with_suffix(".json")
  meta = {}
  if meta_path.exists():
    try:
      meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
      meta = {}
  name = obj.stem
  load = functools.partial(_load_obj_rig, str(obj), str(rig_path))
  meta = {**meta, "root": str(obj.parent.resolve()), "path": obj.name}

  identity = str(meta.get("identity") or (f"makehuman_body_{meta['seed']}" if meta.get(
      "source") == "makehuman" and "seed" in meta else name))
  return Item(name, identity, str(meta.get("category", "unknown")), str(meta.get("source", source)),
              load, meta)


def _load_obj_rig(obj: str, rig_path: str):
  """Loads NAME.obj with its rig_info (vertex order kept so the skin lines match)."""
  from jaxskel.io import meshes, rig

  if not os.path.exists(rig_path):
    raise InputError(obj, f"no rig file {os.path.basename(rig_path)} beside it (unrigged)")
  mesh = meshes.load_mesh(obj, cfg=meshes.LoadConfig(weld=False, drop_degenerate=False))
  return mesh, rig.read_rig_info(rig_path, num_vertices=len(mesh.vertices))


def _load_gltf(path: str):
  from jaxskel.io import gltf

  mesh, r, _ = gltf.import_rig(path, clean=True)
  return mesh, r


def _load_procedural(seed: int, category: str | None):
  from jaxskel.data import procedural

  ch = procedural.generate(seed, category=category)
  return ch.mesh, ch.rig, {"category": ch.category}


def _load_makehuman(body: int, rig: str):
  from jaxskel.data import makehuman

  ch = makehuman.generate(body, rig=rig)
  return ch.mesh, ch.rig


def folder_items(directory: str | os.PathLike, source: str = "folder", *,
                 split_by: str = "identity") -> list[Item]:
  """Every NAME.obj in a folder (with NAME_rig.txt and optionally NAME.json).  split_by
  "template": characters whose rigs share a joint-name set share a split (their identity is
  the template), as for artist packs that reuse one rig."""
  d = Path(directory)
  if not d.is_dir():
    raise InputError(d, "not a directory")
  if split_by not in ("identity", "template"):
    raise JaxskelError(f"split_by {split_by!r}: 'identity' or 'template'")
  items = [it for it in (_folder_item(p, source) for p in sorted(d.glob("*.obj"))) if it]
  if split_by == "template":
    out = []
    for it in items:
      names = _rig_joint_names(str(d / f"{it.name}_rig.txt"))
      template = template_of(names) if names else it.name
      out.append(dataclasses.replace(it, identity=f"template_{template}",
                                     meta={**it.meta, "template": template}))
    items = out
  return items


def _rig_joint_names(path: str) -> tuple[str, ...]:
  """The joint names of a rig_info file, () when it does not read as one."""
  from jaxskel.io import rig

  try:
    return rig.read_rig_info(path).skeleton.names
  except JaxskelError:
    return ()


def rignet_items(directory: str | os.PathLike) -> list[Item]:
  """RigNet's ModelsResource-RigNetv1 layout: obj/ID.obj, rig_info/ID.txt and split lists
  (train_final.txt, val_final.txt, test_final.txt); the split lists, when present, are kept
  as the identities' split (meta['split'])."""
  from jaxskel.io import meshes, rig

  d = Path(directory)
  if not (d / "obj").is_dir() or not (d / "rig_info").is_dir():
    raise InputError(d, "not a RigNet dataset folder (expected obj/ and rig_info/)")
  split_of = {}
  for split, fname in (("train", "train_final.txt"), ("val", "val_final.txt"),
                       ("test", "test_final.txt")):
    f = d / fname
    if f.exists():
      for line in f.read_text().split():
        split_of[line.strip()] = split
  out = []
  for obj in sorted((d / "obj").glob("*.obj")):
    rig_path = d / "rig_info" / f"{obj.stem}.txt"
    load = functools.partial(_load_obj_rig, str(obj), str(rig_path))

    meta = {"split": split_of[obj.stem]} if obj.stem in split_of else {}
    out.append(Item(f"rignet_{obj.stem}", f"rignet_{obj.stem}", "rignet", "rignet", load, meta))
  return out


def template_of(names) -> str:
  """A skeleton template's label: a hash of its sorted joint-name set (characters of one pack
  that share a rig share it)."""
  return hashlib.sha256("\n".join(sorted(names)).encode()).hexdigest()[:12]


def gltf_items(directory: str | os.PathLike) -> list[Item]:
  """Every skinned .glb / .gltf under `directory` (recursively).  A character's name is its
  path below the folder joined by ``_``; its identity (the split key) is its skeleton
  template, so characters of one pack that share a rig land in one split and validation
  measures rigs the model never saw.  Files that do not import are kept as items (the build
  logs and skips them)."""
  d = Path(directory)
  if not d.is_dir():
    raise InputError(d, "not a directory")
  out = []
  paths = sorted(p for p in d.rglob("*") if p.suffix.lower() in (".glb", ".gltf") and p.is_file())
  for p in paths:
    rel = p.relative_to(d).with_suffix("")
    name = "_".join(rel.parts)
    load = functools.partial(_load_gltf, str(p))
    try:
      _, r = _load_gltf(str(p))
      template = template_of(r.skeleton.names)
    except JaxskelError:
      template = name
    out.append(Item(name, f"template_{template}", "gltf", "gltf", load,
                    {"root": str(d.resolve()), "path": str(rel.with_suffix(p.suffix)),
                     "template": template}))
  return out


def procedural_items(n: int, seed: int, category: str | None = None) -> list[Item]:
  from jaxskel.data import procedural

  out = []
  for i in range(n):
    s = procedural.derive_seed(seed, i)
    load = functools.partial(_load_procedural, s, category)

    out.append(Item(f"procedural_{s}", f"procedural_{s}", category or "procedural",
                    "procedural", load, {"seed": s,
                                         "generator_version": procedural.GENERATOR_VERSION}))
  return out


def makehuman_items(n: int, seed: int, rig: str | None = None) -> list[Item]:
  from jaxskel.data import makehuman

  rigs = [rig] if rig else list(makehuman.RIGS)
  out = []
  for i in range(n):
    body = seed + i
    for r in rigs:
      load = functools.partial(_load_makehuman, body, r)
      out.append(Item(makehuman.character_name(r, body), f"makehuman_body_{body}", "humanoid",
                      "makehuman", load, {"seed": body, "rig": r}))
  return out


# ----------------------------------------------------------------------------------- splitting


def split_of(identity: str, *, seed: int, fractions=(0.8, 0.1, 0.1)) -> str:
  """Deterministic split by identity: a hash of (seed, identity) → [0, 1) → train/val/test."""
  h = hashlib.sha256(f"{seed}:{identity}".encode()).digest()
  u = int.from_bytes(h[:8], "little") / 2**64
  edges = np.cumsum(fractions) / np.sum(fractions)
  return SPLITS[int(np.searchsorted(edges, u, side="right"))] if u < edges[-1] else SPLITS[-1]


# ------------------------------------------------------------------------------------- records


def _surface_diameters(volume, points: np.ndarray) -> np.ndarray:
  """The local shape diameter at the surface voxel (one that records a diameter) nearest to
  each point (input coordinates); empty when the volume has no such voxel."""
  from scipy.spatial import cKDTree

  surf = np.argwhere(volume.surface & (volume.lsd > 0))
  if len(surf) == 0:
    return np.zeros(0)
  _, nearest = cKDTree(surf).query(volume.input_to_index(points))
  return volume.lsd[tuple(surf[nearest].T)]


def bone_diameters(volume, skeleton, *, samples_per_bone: int = 16) -> np.ndarray:
  """(bones, samples) local shape diameters at the surface voxels nearest to dense samples on
  each bone (`skeleton.bones` order); (0, 1) when the skeleton has no bone or no surface."""
  bones = skeleton.bones
  if len(bones) == 0:
    return np.zeros((0, 1))
  p = skeleton.joints
  t = np.linspace(0, 1, samples_per_bone)[:, None, None]
  pts = (p[bones[:, 0]][None] * (1 - t) + p[bones[:, 1]][None] * t)  # S × B × 3
  values = _surface_diameters(volume, pts.reshape(-1, 3))
  if values.size == 0:
    return np.zeros((0, 1))
  return values.reshape(samples_per_bone, len(bones)).T


def granularity(volume, skeleton, *, percentile: float = 5.0, samples_per_bone: int = 16
                ) -> float:
  """The paper's training-time granularity: the given percentile of the local shape diameter at
  the surface points nearest to the bones.  Bones are sampled densely; for each sample the
  nearest surface voxel (one that records a shape diameter) gives its diameter.  A skeleton
  without bones: the diameter nearest to its joints."""
  values = (bone_diameters(volume, skeleton, samples_per_bone=samples_per_bone)
            if len(skeleton.bones) else _surface_diameters(volume, skeleton.joints))
  return float(np.percentile(values, percentile)) if values.size else 0.0


def encode_record(volume, skeleton, *, mirror: np.ndarray, granularity_value: float) -> bytes:
  buf = io.BytesIO()
  np.savez(buf, channels=volume.channels.astype(np.float16), mask=volume.mask,
           joints=volume.input_to_index(skeleton.joints).astype(np.float32),
           parents=skeleton.parents.astype(np.int32), mirror=np.asarray(mirror, np.int32),
           granularity=np.float32(granularity_value), origin=volume.origin,
           voxel_size=np.float64(volume.voxel_size), scale=np.float64(volume.scale),
           translation=volume.translation)
  return buf.getvalue()


RECORD_KEYS = ("channels", "mask", "joints", "parents", "mirror", "granularity", "origin",
               "voxel_size", "scale", "translation")
MAX_RECORD_ARRAY_BYTES = 2 * 5 * 256 ** 3  # float16 channels at the largest grid (256³)
MAX_RECORD_BYTES = 2 * MAX_RECORD_ARRAY_BYTES


def decode_record(data: bytes, *, where: str | None = None) -> dict[str, np.ndarray]:
  """A record's arrays (see `encode_record`).  The ``.npz`` is checked before it is inflated
  (`jaxskel.features.volume.read_npz`: member sizes and ``.npy`` headers against limits), so a
  corrupt or hostile record is a one-line `InputError` naming `where`, never a zip bomb."""
  from jaxskel.features.volume import read_npz

  where = where or "dataset record"
  if not isinstance(data, (bytes, bytearray, memoryview)):
    raise InputError(where, f"record is {type(data).__name__}, not bytes")
  rec = read_npz(io.BytesIO(data), path=where, max_array_bytes=MAX_RECORD_ARRAY_BYTES,
                 max_total_bytes=MAX_RECORD_BYTES, keys=RECORD_KEYS, what="record (.npz)")
  missing = [k for k in ("channels", "mask", "joints", "parents", "mirror", "granularity")
             if k not in rec]
  if missing:
    raise InputError(where, f"record lacks {', '.join(missing)}")
  ch, j = rec["channels"], rec["joints"]
  if ch.ndim != 4 or ch.shape[0] != 5 or len(set(ch.shape[1:])) != 1 or ch.dtype.kind != "f":
    raise InputError(where, f"record channels have shape {ch.shape} ({ch.dtype}), expected "
                     "(5, N, N, N) floats")
  if rec["mask"].shape != ch.shape[1:]:
    raise InputError(where, f"record mask has shape {rec['mask'].shape}, the channels "
                     f"{ch.shape[1:]}")
  if j.ndim != 2 or j.shape[1] != 3 or j.dtype.kind != "f" or not np.all(np.isfinite(j)):
    raise InputError(where, f"record joints have shape {j.shape} ({j.dtype}) or are not finite")
  n = len(j)
  for k in ("parents", "mirror"):
    a = rec[k]
    if a.shape != (n,) or a.dtype.kind not in "iu" or (n and (a.min() < -1 or a.max() >= n)):
      raise InputError(where, f"record {k} has shape {a.shape} or indices outside the "
                       f"{n} joints")
  if rec["granularity"].size != 1 or not np.all(np.isfinite(rec["granularity"])):
    raise InputError(where, "record granularity is not one finite number")
  return rec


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
      with ctx.Pool(workers, initializer=_worker_init) as pool:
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


def _worker_init():
  os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false "
                        "intra_op_parallelism_threads=1")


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


def read_manifest(directory: str | os.PathLike) -> dict:
  path = os.path.join(os.fspath(directory), "manifest.json")
  if not os.path.exists(path):
    raise InputError(directory, "not a jaxskel dataset (no manifest.json; build one with "
                     "`jaxskel data build`)")
  try:
    manifest = json.loads(Path(path).read_text())
  except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
    raise InputError(path, f"unreadable dataset manifest ({type(e).__name__})") from None
  if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
    raise InputError(path, f"unknown dataset format {manifest.get('format')!r}")
  return manifest


# ------------------------------------------------------------------------------- data source


class SkeletonSource:
  """A grain random-access source over one split's shards: ``source[i]`` is a dict of arrays
  (decoded record, joints padded to ``max_joints``: ``joints``, ``joint_valid``, ``parents``,
  ``mirror``), ready for `jaxskel.targets` and the model."""

  def __init__(self, directory: str | os.PathLike, split: str, *, max_joints: int = 192):
    import grain

    self.directory = os.fspath(directory)
    self.manifest = read_manifest(directory)
    splits = self.manifest.get("splits")
    if not isinstance(splits, dict) or split not in splits:
      raise InputError(directory, f"no split {split!r}")
    try:
      names = [str(f) for f in splits[split]["shards"]]
      self.resolution = int(self.manifest["resolution"])
    except (KeyError, TypeError, ValueError) as e:
      raise InputError(os.path.join(self.directory, "manifest.json"),
                       f"malformed split {split!r} ({type(e).__name__}: {e})") from None
    files = []
    for f in names:
      full = os.path.join(self.directory, "shards", f)
      if os.path.basename(f) != f or not os.path.isfile(full):
        raise InputError(full, f"shard of split {split!r} missing (rebuild with `jaxskel "
                         "data build`)")
      files.append(full)
    self.split = split
    self.max_joints = max_joints
    index = os.path.join(self.directory, "index", f"{split}.jsonl")
    try:
      with open(index) as f:
        self.index = [json.loads(line) for line in f if line.strip()]
    except (OSError, UnicodeDecodeError, ValueError) as e:
      raise InputError(index, f"unreadable split index ({type(e).__name__})") from None
    try:
      self._source = grain.sources.ArrayRecordDataSource(files) if files else None
    except Exception as e:  # a corrupt shard: array_record raises RuntimeError and others
      raise InputError(os.path.join(self.directory, "shards"), f"unreadable shards of split "
                       f"{split!r} ({type(e).__name__}: {str(e).splitlines()[0][:160]})"
                       ) from None

  def __len__(self) -> int:
    return 0 if self._source is None else len(self._source)

  def __getitem__(self, i: int) -> dict[str, np.ndarray]:
    rec = decode_record(self._source[int(i)],
                        where=f"{self.directory} ({self.split} record {int(i)})")
    return pad_record(rec, self.max_joints)

  def __repr__(self):
    return f"SkeletonSource({self.directory!r}, {self.split!r}, {len(self)} records)"


class ConcatSource:
  """Several sources read as one (``len`` = the sum; index i walks them in order).  Every
  part keeps its own records; the resolutions must agree."""

  def __init__(self, sources):
    self.sources = list(sources)
    res = {s.resolution for s in self.sources}
    if len(res) != 1:
      raise InputError(", ".join(s.directory for s in self.sources),
                       f"datasets of different resolutions {sorted(res)}")
    self.resolution = res.pop()
    self.index = [row for s in self.sources for row in s.index]
    self._starts = np.cumsum([0] + [len(s) for s in self.sources])

  def __len__(self) -> int:
    return int(self._starts[-1])

  def __getitem__(self, i: int) -> dict[str, np.ndarray]:
    i = int(i)
    if not 0 <= i < len(self):
      raise IndexError(i)
    k = int(np.searchsorted(self._starts, i, side="right")) - 1
    return self.sources[k][i - int(self._starts[k])]

  def __repr__(self):
    return f"ConcatSource({self.sources!r})"


def pad_record(rec: dict, max_joints: int) -> dict[str, np.ndarray]:
  j = rec["joints"].astype(np.float32)
  n = len(j)
  if n > max_joints:
    raise ValueError(f"record has {n} joints > max_joints={max_joints}")
  joints = np.zeros((max_joints, 3), np.float32)
  joints[:n] = j
  parents = np.full(max_joints, -1, np.int32)
  parents[:n] = rec["parents"]
  mirror = np.full(max_joints, -1, np.int32)
  mirror[:n] = rec["mirror"]
  valid = np.zeros(max_joints, bool)
  valid[:n] = True
  return {"volume": np.moveaxis(rec["channels"], 0, -1).astype(np.float32),
          "mask": rec["mask"].astype(bool), "joints": joints, "joint_valid": valid,
          "parents": parents, "mirror": mirror,
          "granularity": np.float32(rec["granularity"])}


def mirror_example(ex: dict) -> dict:
  """Reflects an example across the grid's x mid-plane (the features are invariant under
  reflection; joints map x → N-1-x).  The skeleton is unchanged as a tree."""
  n = ex["volume"].shape[0]
  out = dict(ex)
  out["volume"] = ex["volume"][::-1].copy()
  out["mask"] = ex["mask"][::-1].copy()
  joints = ex["joints"].copy()
  joints[:, 0] = np.where(ex["joint_valid"], (n - 1) - joints[:, 0], 0.0)
  out["joints"] = joints
  return out


# --------------------------------------------------------------------------------------- stats


def stats(directory: str | os.PathLike) -> dict:
  """Counts per split, category and source; joint-count histogram data; skipped items."""
  manifest = read_manifest(directory)
  d = os.fspath(directory)
  out = {"splits": {}, "categories": {}, "sources": {}, "joint_counts": [], "skipped": []}
  seen = set()
  for split in SPLITS:
    path = os.path.join(d, "index", f"{split}.jsonl")
    rows = [json.loads(l) for l in open(path)] if os.path.exists(path) else []
    out["splits"][split] = {"records": len(rows),
                            "characters": len({r["name"] for r in rows})}
    for r in rows:
      if r["name"] in seen:
        continue
      seen.add(r["name"])
      out["categories"][r["category"]] = out["categories"].get(r["category"], 0) + 1
      out["sources"][r["source"]] = out["sources"].get(r["source"], 0) + 1
      out["joint_counts"].append(r["num_joints"])
  skipped = os.path.join(d, "skipped.jsonl")
  if os.path.exists(skipped):
    out["skipped"] = [json.loads(l) for l in open(skipped)]
  out["resolution"] = manifest["resolution"]
  return out


def joint_histogram_png(st: dict, path: str | os.PathLike) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  counts = np.asarray(st["joint_counts"])
  fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
  if len(counts):
    bins = np.arange(counts.min(), counts.max() + 2) - 0.5 if counts.max() - counts.min() < 60 \
        else 40
    ax.hist(counts, bins=bins, color="#4477aa", edgecolor="white")
  ax.set_xlabel("joints per character")
  ax.set_ylabel("characters")
  ax.set_title(f"Joint counts ({len(counts)} characters)")
  fig.tight_layout()
  with atomic.atomic_path(path) as tmp:
    fig.savefig(tmp, format="png")
  plt.close(fig)


# -------------------------------------------------------------------------------------- export


def _export_procedural(marker: dict, log: Callable[[str], None]):
  """(mesh, rig) of a procedural character, regenerated from its seed (and recorded config)."""
  from jaxskel import config as config_lib
  from jaxskel.data import procedural

  meta = marker.get("meta") or {}
  seed = int(meta["seed"])
  category = meta.get("category", marker.get("category"))
  # procedural_items(n, seed) records "procedural" (the generator picked the category from the
  # seed, which is what None does again); a recorded real category gives the same character.
  category = category if category in procedural.CATEGORIES else None
  version = meta.get("generator_version")
  if version is not None and version != procedural.GENERATOR_VERSION:
    log(f"{marker['name']}: generated by version {version} of the procedural generator, "
        f"regenerated by {procedural.GENERATOR_VERSION}: the character may differ")
  if isinstance(meta.get("config"), dict):
    cfg = config_lib.from_dict(procedural.ProceduralConfig, meta["config"])
    if cfg != procedural.ProceduralConfig():
      ch = procedural.generate(seed, category=category, cfg=cfg)
      return ch.mesh, ch.rig
  mesh, rig, _ = _load_procedural(seed, category)
  return mesh, rig


def _export_copy(marker: dict, out_dir: str, log: Callable[[str], None]) -> list[str]:
  """Copies (OBJ + rig_info) or converts (glTF) a folder-sourced character from its recorded
  path; [] with a message when none is recorded or the files are gone."""
  import shutil

  from jaxskel.io import meshes, rig as rig_lib

  name, meta = marker["name"], marker.get("meta") or {}
  path = meta.get("path")
  if not path or not isinstance(path, str):
    log(f"{name}: source {marker.get('source')!r} records no file path; skipped (export "
        "regenerates procedural and MakeHuman characters only)")
    return []
  root = meta.get("root")
  if "\0" in path or (isinstance(root, str) and "\0" in root):
    log(f"{name}: recorded path {path!r} is not a file name; skipped")
    return []
  if root is None and os.path.isabs(path):
    # Datasets built before sources recorded their folder keep absolute paths: the file's
    # own folder is its root (the rig beside it must not lead elsewhere).
    root = os.path.dirname(path)
    path = os.path.basename(path)
  if not isinstance(root, str) or not os.path.isabs(root):
    log(f"{name}: records no source folder for {path!r}; skipped (rebuild the dataset to "
        "export it)")
    return []
  if os.path.isabs(path):
    log(f"{name}: recorded path {path!r} is not relative to its source folder; skipped")
    return []
  # The recorded file (after every symbolic link) must stay inside the folder the dataset was
  # built from: a marker cannot make export read, or copy out, anything else.
  real_root = os.path.realpath(root)
  inside = lambda p: os.path.commonpath([p, real_root]) == real_root
  path = os.path.realpath(os.path.join(real_root, path))
  if not inside(path):
    log(f"{name}: recorded path {meta.get('path')!r} leaves its source folder; skipped")
    return []
  if not os.path.isfile(path):
    log(f"{name}: recorded file {path} does not exist; skipped")
    return []
  obj_out = os.path.join(out_dir, f"{name}.obj")
  rig_out = os.path.join(out_dir, f"{name}_rig.txt")
  ext = os.path.splitext(path)[1].lower()
  if ext == ".obj":
    rig_path = os.path.realpath(os.path.join(os.path.dirname(path),
                                             Path(path).stem + "_rig.txt"))
    if not inside(rig_path):
      log(f"{name}: rig file of {path} leaves its source folder; skipped")
      return []
    if not os.path.isfile(rig_path):
      log(f"{name}: no rig file {rig_path}; skipped")
      return []
    for src, dst in ((rig_path, rig_out), (path, obj_out)):
      with atomic.atomic_path(dst, inputs=(path, rig_path)) as tmp:
        shutil.copyfile(src, tmp)
  elif ext in (".glb", ".gltf"):
    mesh, rig = _load_gltf(path)
    rig_lib.write_rig_info(rig_out, rig)
    meshes.save_mesh(obj_out, mesh)
  else:
    log(f"{name}: cannot export {path} (not OBJ or glTF); skipped")
    return []
  return [obj_out, rig_out]


_SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]{0,200}")


def export_split(directory: str | os.PathLike, split: str, out_dir: str | os.PathLike, *,
                 limit: int | None = None, log: Callable[[str], None] | None = None
                 ) -> list[str]:
  """Writes the original (not augmented) characters of one split of a built dataset as
  ``NAME.obj`` + ``NAME_rig.txt`` (with skin weights) into `out_dir`, ready for
  ``jaxskel evaluate --data``.  Datasets keep feature records only, so procedural and MakeHuman
  characters are regenerated from the seed (and rig) in their ``items/NAME.json`` marker;
  folder-sourced ones are copied from the path their marker records, or skipped with a message.
  `limit`: the first N characters by name.  Each file is written atomically (the rig first, so
  an OBJ never lacks its rig), with ``NAME.json`` (category, source, template).  Returns the
  written paths."""
  from jaxskel.io import meshes, rig as rig_lib

  directory, out_dir = os.fspath(directory), os.fspath(out_dir)
  log = log or (lambda m: print(m, file=sys.stderr))
  read_manifest(directory)
  if split not in SPLITS:
    raise InputError(directory, f"no split {split!r}; choose from {', '.join(SPLITS)}")
  if limit is not None and limit < 1:
    raise InputError(None, f"limit must be at least 1, got {limit}")
  index = os.path.join(directory, "index", f"{split}.jsonl")
  if not os.path.exists(index):
    raise InputError(index, "missing: the dataset was not packed (rerun `jaxskel data build`)")
  names = set()
  try:
    with open(index, encoding="utf-8") as f:
      for k, line in enumerate(f, 1):
        if line.strip():
          row = json.loads(line)
          if not isinstance(row, dict) or not isinstance(row.get("name"), str):
            raise InputError(index, f"line {k}: no character name")
          names.add(row["name"])
  except (OSError, UnicodeDecodeError, ValueError) as e:
    raise InputError(index, f"unreadable split index ({type(e).__name__})") from None
  # Names become file names in out_dir: nothing with a folder in it ("../x", "a/b"), no hidden
  # or absolute names, so nothing is ever written outside out_dir.  A dataset with such a name
  # was tampered with: refused as a whole, before anything is written.
  for name in sorted(names):
    if not _SAFE_NAME.fullmatch(name):
      raise InputError(index, f"character name {name[:80]!r} is not a plain file name (it "
                       "would be written outside the output folder)")
  names = sorted(names)[:limit] if limit else sorted(names)
  atomic.make_output_dir(out_dir)
  written = []
  for name in names:
    marker_path = os.path.join(directory, "items", f"{name}.json")
    try:
      marker = json.loads(Path(marker_path).read_text(encoding="utf-8"))
      if not isinstance(marker, dict) or not isinstance(marker.get("meta") or {}, dict):
        raise ValueError("not a JSON object")
    except (OSError, UnicodeDecodeError, ValueError) as e:
      log(f"{name}: unreadable marker {marker_path} ({type(e).__name__}); skipped")
      continue
    marker["name"] = name  # the file names come from the checked index name, never the marker
    source, meta = marker.get("source"), marker.get("meta") or {}
    try:
      if source == "procedural" and "seed" in meta:
        mesh, rig = _export_procedural(marker, log)
      elif source == "makehuman" and "seed" in meta and "rig" in meta:
        mesh, rig = _load_makehuman(int(meta["seed"]), str(meta["rig"]))
      else:
        written += _export_copy(marker, out_dir, log)
        continue
    except JaxskelError as e:
      log(f"{name}: cannot export ({e}); skipped")
      continue
    except (TypeError, ValueError, KeyError) as e:  # a hand-edited marker: bad seed or config
      log(f"{name}: bad marker {marker_path} ({type(e).__name__}: {e}); skipped")
      continue
    obj_out = os.path.join(out_dir, f"{name}.obj")
    rig_out = os.path.join(out_dir, f"{name}_rig.txt")
    rig_lib.write_rig_info(rig_out, rig)
    meshes.save_mesh(obj_out, mesh)
    info_out = os.path.join(out_dir, f"{name}.json")
    atomic.write_text(info_out, json.dumps({k: marker.get(k) for k in (
        "name", "category", "source", "template", "num_joints")}))
    written += [obj_out, rig_out, info_out]
  return written
