"""Reading a built dataset: the grain random-access sources over its shards (`SkeletonSource`,
`ConcatSource`), the padded example and its mirror image, and the counts of `stats`."""

from __future__ import annotations

import json
import os

import numpy as np

from jaxskel.data.records import SPLITS, decode_record, read_manifest
from jaxskel.errors import InputError
from jaxskel.io import atomic


class SkeletonSource:
  """A grain random-access source over one split's shards: ``source[i]`` is a dict of arrays
  (decoded record, joints padded to ``max_joints``: ``joints``, ``joint_valid``, ``parents``,
  ``mirror``; ``coarse``: the record is a coarsened-rig copy, from the split's index), ready
  for `jaxskel.targets` and the model."""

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
    out = pad_record(rec, self.max_joints)
    row = self.index[int(i)] if int(i) < len(self.index) else {}
    out["coarse"] = np.bool_(row.get("kind") == "coarse")
    return out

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
