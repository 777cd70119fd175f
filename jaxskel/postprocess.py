"""Probability maps → skeleton: the package's one post-processing.

The network gives a joint and a bone probability map per mesh; everything after it is here, so
that prediction, tuning and the training run's validation skeletons compute the same thing:

* `symmetrize_maps`: both maps averaged across a bilateral plane found in the normalised frame
  (`voxel_plane` puts such a plane in voxel coordinates);
* `voxel_skeleton`: soft-NMS on the masked joint map, mirror pairing of the joints across the
  plane (`pair_mirrored`), then the minimum spanning tree over the bone map, all in voxel
  coordinates, with sub-voxel peak positions when ``NMSConfig.refine`` (`nms.refine_peaks`);
  an empty joint map gives one joint at the centroid and a `PredictionWarning`;
* `skeleton_from_maps`: the same in the input mesh's coordinates, as a named `Skeleton`;
* `check_control` / `control_input` / `format_control`: a granularity as users give it (a
  number in [0, 1] or ``"auto"``, the network's own choice for the shape) and as the network
  takes it (``auto`` is −1).

    jp, bp = symmetrize_maps(jp, bp, plane=plane, volume=volume)
    sk = skeleton_from_maps(jp, bp, volume, centroid_input=mesh.vertices.mean(0), plane=plane)
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from jaxskel import mst, nms, symmetry
from jaxskel.errors import JaxskelError
from jaxskel.io.rig import Skeleton

DEFAULT_CONTROL = 0.02
MIRROR_TOLERANCE = 1.5
AUTO_CONTROL = "auto"


def check_control(value) -> float | str:
  """A granularity as the API takes it: a number in [0, 1] (a string such as "0.05" too) or
  ``"auto"`` (the rig the network's training data gives such a shape; models trained with
  ``model.control_auto``).  Anything else is a `JaxskelError`."""
  if isinstance(value, str) and value.strip().lower() == AUTO_CONTROL:
    return AUTO_CONTROL
  try:
    c = float(value)
  except (TypeError, ValueError):
    raise JaxskelError(f"granularity {value!r}: a number in [0, 1] or 'auto'") from None
  if not 0.0 <= c <= 1.0:
    raise JaxskelError(f"granularity {c} outside [0, 1]")
  return c


def control_input(value) -> float:
  """The value the network takes for a granularity: the number, or −1 for ``auto``."""
  c = check_control(value)
  return -1.0 if c == AUTO_CONTROL else c


def format_control(value) -> str:
  c = check_control(value)
  return c if isinstance(c, str) else f"{c:g}"


class PredictionWarning(UserWarning):
  """A prediction that worked but is probably not what the user wanted (e.g. an empty joint
  map); the CLI prints it as ``jaxskel: warning: ...``."""


@dataclasses.dataclass(frozen=True)
class PredictConfig:
  """control: default granularity (the paper: 0.02; ``"auto"`` for models trained with
  ``model.control_auto``).  use_symmetry: average the maps across a
  detected bilateral plane.  mirror_tolerance: voxels within which reflected joints pair up."""

  control: float | str = DEFAULT_CONTROL
  use_symmetry: bool = True
  nms: nms.NMSConfig = nms.NMSConfig()
  mst: mst.MSTConfig = mst.MSTConfig()
  symmetry_cfg: symmetry.SymmetryConfig = symmetry.SymmetryConfig()
  mirror_tolerance: float = MIRROR_TOLERANCE


def voxel_plane(plane: symmetry.Plane, volume) -> symmetry.Plane:
  """A plane found in the normalised frame, in `volume`'s voxel coordinates
  (x_n = origin + h · i)."""
  return symmetry.Plane(plane.normal, (plane.offset - plane.normal @ volume.origin)
                        / volume.voxel_size, plane.score)


def symmetrize_maps(joint_prob: np.ndarray, bone_prob: np.ndarray, *,
                    plane: symmetry.Plane | None, volume) -> tuple[np.ndarray, np.ndarray]:
  """Both maps averaged with their reflection across `plane` (normalised coordinates, as
  `symmetry.detect` finds it on the normalised mesh); unchanged when `plane` is None."""
  if plane is None:
    return joint_prob, bone_prob
  pv = voxel_plane(plane, volume)
  return symmetry.symmetrize_volume(joint_prob, pv), symmetry.symmetrize_volume(bone_prob, pv)


def pair_mirrored(joints_vox: np.ndarray, plane_vox: symmetry.Plane | None, tol: float
                  ) -> np.ndarray | None:
  """mirror (K,): the joint each joint's reflection lands on (within `tol` voxels, closest
  pairs first; itself on the plane), -1 for none; None without a plane."""
  if plane_vox is None:
    return None
  refl = plane_vox.reflect(joints_vox)
  d = np.linalg.norm(refl[:, None] - joints_vox[None], axis=-1)
  mirror = np.full(len(joints_vox), -1)
  for j in np.argsort(d.min(1)):
    k = int(np.argmin(d[j]))
    if d[j, k] <= tol and mirror[j] < 0 and mirror[k] < 0:
      mirror[j], mirror[k] = k, j
  return mirror


def voxel_skeleton(joint_prob: np.ndarray, bone_prob: np.ndarray, mask: np.ndarray, *,
                   centroid: np.ndarray, plane: symmetry.Plane | None = None,
                   nms_cfg: nms.NMSConfig = nms.NMSConfig(),
                   mst_cfg: mst.MSTConfig = mst.MSTConfig(),
                   mirror_tolerance: float = MIRROR_TOLERANCE,
                   depth: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
  """(joints (K, 3) float64 voxel indices, parents (K,), scores (K,), root index).

  Soft-NMS on ``joint_prob * mask``; with `plane` (voxel coordinates) the joints are paired
  across it and the tree's edge costs averaged with their mirror images; then the MST over
  `bone_prob` rooted at the joint nearest `centroid` (voxel coordinates).  No joint above the
  threshold: one joint at `centroid` (parents [-1], score 0, root 0) and a `PredictionWarning`
  (attributed to the caller's caller, i.e. the user of `skeleton_from_maps`).  depth: voxels
  inside the shape (`depth_map`), needed when ``nms_cfg.depth_scale`` > 0."""
  mask = np.asarray(mask, bool)
  pos, score, valid = nms.soft_nms_jit(joint_prob * mask, cfg=nms_cfg, depth=depth)
  valid = np.asarray(valid)
  pos, score = np.asarray(pos)[valid], np.asarray(score)[valid]
  if len(pos) == 0:
    warnings.warn("no voxel of the joint map exceeds the NMS threshold "
                  f"{nms_cfg.threshold}: returning a one-joint skeleton at the centroid",
                  PredictionWarning, stacklevel=3)
    return np.asarray(centroid, np.float64)[None], np.array([-1]), np.zeros(1), 0
  joints = pos.astype(np.float64)
  mirror = pair_mirrored(joints, plane, mirror_tolerance)
  parents, root = mst.build_tree(joints, np.asarray(bone_prob), mask, centroid=centroid,
                                 mirror=mirror, cfg=mst_cfg,
                                 plane=None if plane is None else (plane.normal, plane.offset))
  if nms_cfg.refine:  # the tree is the voxel peaks'; only the positions move (≤ ½ voxel)
    joints = joints + nms.refine_peaks(joint_prob, pos, cfg=nms_cfg, depth=depth)
  return joints, parents, score, root


def depth_map(volume) -> np.ndarray:
  """Each voxel's depth inside the shape in voxels (its signed distance, negated, clipped at
  0): what `nms.NMSConfig.depth_scale` scales."""
  return (np.maximum(-volume.sdf, 0.0) / np.float32(volume.voxel_size)).astype(np.float32)


def skeleton_from_maps(joint_prob: np.ndarray, bone_prob: np.ndarray, volume, *,
                       centroid_input: np.ndarray, plane: symmetry.Plane | None,
                       cfg: PredictConfig = PredictConfig()) -> Skeleton:
  """`voxel_skeleton` on `volume`'s grid (its mask; `plane` and the centroid given in the
  normalised and the input frame), as a Skeleton in input coordinates: the root is named
  "root", the others "joint_i"."""
  centroid_vox = volume.input_to_index(centroid_input[None])[0]
  joints, parents, scores, root = voxel_skeleton(
      joint_prob, bone_prob, volume.mask, centroid=centroid_vox,
      plane=None if plane is None else voxel_plane(plane, volume), nms_cfg=cfg.nms,
      mst_cfg=cfg.mst, mirror_tolerance=cfg.mirror_tolerance,
      depth=depth_map(volume) if cfg.nms.depth_scale > 0 else None)
  # Every soft-NMS joint scores above the threshold; the empty-map fallback scores 0.
  if len(joints) == 1 and not scores[0] > np.float32(cfg.nms.threshold):
    return Skeleton(centroid_input[None], [-1], ("root",), np.zeros(1))
  names = tuple("root" if j == root else f"joint_{j}" for j in range(len(joints)))
  return Skeleton(volume.index_to_input(joints), parents, names, scores)
