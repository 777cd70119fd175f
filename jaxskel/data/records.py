"""The on-disk format of a built dataset: the manifest (`read_manifest`), the splits and the
records, with the granularity each record carries.

A record (one variant of one character) is an ``.npz`` byte string: ``channels`` (5, N, N, N)
float16, ``mask`` (N, N, N) bool, ``joints`` (J, 3) float32 in voxel coordinates, ``parents``
(J,) int32, ``mirror`` (J,) int32 (bilateral partner, `jaxskel.augment.mirror_pairs`),
``granularity`` () float32, plus the voxel→normalised grid and the input transform."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from jaxskel.errors import InputError


FORMAT = "jaxskel-dataset/1"
SPLITS = ("train", "val", "test")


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
