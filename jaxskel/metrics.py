"""Skeleton similarity measures, as the paper (and RigNet) define them.

All distances are divided by the length of the longest axis of the shape's bounding box and
reported in percent, like the paper's Table 1.

- CD-joint: symmetric Chamfer distance between the joint sets (mean of the two directions).
- CD-joint2bone: each joint to the nearest point on the other skeleton's bone segments, both
  ways, averaged.
- CD-bone2bone (RigNet): Chamfer distance between dense samples on the two sets of bones.
- MR-pred / MR-ref: the percentage of predicted (reference) joints whose nearest reference
  (predicted) joint is within a tolerance of 0.5 × the local shape diameter at the reference
  joint concerned (rays perpendicular to its bone, averaged over opposite pairs of hits).
- IoU, precision, recall (RigNet): a one-to-one matching of predicted to reference joints
  (Hungarian, on distance) where a pair counts when it is within the reference joint's
  tolerance; precision = matched / predicted, recall = matched / reference,
  IoU = matched / (predicted + reference − matched).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Skeleton

COLUMNS = ("cd_joint", "cd_joint2bone", "cd_bone2bone", "mr_pred", "mr_ref", "iou", "precision",
           "recall")


@dataclasses.dataclass(frozen=True)
class MetricConfig:
  """tolerance_factor: × local shape diameter (0.5).  rays: directions around each bone.
  bone_samples: points per bone for CD-bone2bone (per unit of longest axis: samples are spaced
  ``1 / bone_samples``)."""

  tolerance_factor: float = 0.5
  rays: int = 8
  bone_samples: int = 200


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """(P, S) distances from points (P, 3) to segments a-b (S, 3)."""
  ab = b - a
  denom = np.maximum(np.einsum("sd,sd->s", ab, ab), 1e-18)
  t = np.clip(np.einsum("psd,sd->ps", points[:, None] - a[None], ab) / denom, 0, 1)
  closest = a[None] + t[..., None] * ab[None]
  return np.linalg.norm(points[:, None] - closest, axis=-1)


def _segments(sk: Skeleton) -> tuple[np.ndarray, np.ndarray]:
  if sk.num_joints == 1:
    return sk.joints, sk.joints  # a lone joint is a point "bone"
  b = sk.bones
  return sk.joints[b[:, 0]], sk.joints[b[:, 1]]


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
  da = cKDTree(b).query(a)[0]
  db = cKDTree(a).query(b)[0]
  return 0.5 * (da.mean() + db.mean())


def cd_joint(pred: Skeleton, ref: Skeleton) -> float:
  return chamfer(pred.joints, ref.joints)


def cd_joint2bone(pred: Skeleton, ref: Skeleton) -> float:
  ra, rb = _segments(ref)
  pa, pb = _segments(pred)
  d1 = point_segment_distance(pred.joints, ra, rb).min(1).mean()
  d2 = point_segment_distance(ref.joints, pa, pb).min(1).mean()
  return 0.5 * (d1 + d2)


def bone_samples(sk: Skeleton, spacing: float) -> np.ndarray:
  a, b = _segments(sk)
  pts = [sk.joints]
  for x, y in zip(a, b):
    n = max(int(np.ceil(np.linalg.norm(y - x) / spacing)), 1)
    t = np.linspace(0, 1, n + 1)[:, None]
    pts.append(x + t * (y - x))
  return np.concatenate(pts)


def cd_bone2bone(pred: Skeleton, ref: Skeleton, *, spacing: float) -> float:
  return chamfer(bone_samples(pred, spacing), bone_samples(ref, spacing))


def local_shape_diameter(mesh: Mesh, sk: Skeleton, *, rays: int = 8) -> np.ndarray:
  """Per joint: the mean over `rays` directions perpendicular to its bone of the distance
  between the first surface hits in the two opposite directions (rays from the joint).

  The bone of a joint is the segment to its parent (the root: to its first child; a lone
  joint: the y axis).  Directions that miss on either side are left out; when all miss (a joint
  outside the shape), twice the distance to the nearest surface point is used."""
  import trimesh

  tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
  n = sk.num_joints
  axis = np.zeros((n, 3))
  for j in range(n):
    p = sk.parents[j]
    if p >= 0:
      axis[j] = sk.joints[j] - sk.joints[p]
    else:
      kids = sk.children(j)
      axis[j] = sk.joints[kids[0]] - sk.joints[j] if len(kids) else [0, 1, 0]
  norm = np.linalg.norm(axis, axis=1, keepdims=True)
  axis = np.where(norm > 1e-12, axis / np.maximum(norm, 1e-12), [0.0, 1.0, 0.0])
  helper = np.where(np.abs(axis[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
  u = np.cross(axis, helper)
  u /= np.linalg.norm(u, axis=1, keepdims=True)
  v = np.cross(axis, u)
  ang = np.pi * np.arange(rays) / rays  # half circle: each direction and its opposite
  dirs = np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * v[:, None]
  origins = np.repeat(sk.joints, rays, axis=0)
  d = dirs.reshape(-1, 3)
  both = np.concatenate([d, -d])
  locs, ray_idx, _ = tm.ray.intersects_location(np.concatenate([origins, origins]), both,
                                                multiple_hits=True)
  first = np.full(len(both), np.inf)
  if len(ray_idx):
    dist = np.linalg.norm(locs - np.concatenate([origins, origins])[ray_idx], axis=1)
    np.minimum.at(first, ray_idx, dist)
  fwd, back = first[: len(d)].reshape(n, rays), first[len(d):].reshape(n, rays)
  total = fwd + back
  ok = np.isfinite(total)
  diam = np.where(ok.any(1), np.where(ok, total, 0).sum(1) / np.maximum(ok.sum(1), 1), np.nan)
  missing = ~np.isfinite(diam)
  if missing.any():
    closest, dist, _ = trimesh.proximity.closest_point(tm, sk.joints[missing])
    diam[missing] = 2 * dist
  return diam


def evaluate(pred: Skeleton, ref: Skeleton, mesh: Mesh, *, cfg: MetricConfig = MetricConfig(),
             ref_diameter: np.ndarray | None = None) -> dict[str, float]:
  """All measures in percent (distances as % of the longest bounding-box axis)."""
  extent = float(np.max(mesh.vertices.max(0) - mesh.vertices.min(0)))
  if ref_diameter is None:
    ref_diameter = local_shape_diameter(mesh, ref, rays=cfg.rays)
  tol = cfg.tolerance_factor * ref_diameter
  d = np.linalg.norm(pred.joints[:, None] - ref.joints[None], axis=-1)  # (P, R)
  nearest_ref = d.argmin(1)
  mr_pred = float(np.mean(d[np.arange(len(d)), nearest_ref] < tol[nearest_ref]))
  mr_ref = float(np.mean(d.min(0) < tol))
  rows, cols = linear_sum_assignment(d)
  matched = int(np.sum(d[rows, cols] < tol[cols]))
  p, r = pred.num_joints, ref.num_joints
  return {
      "cd_joint": 100 * cd_joint(pred, ref) / extent,
      "cd_joint2bone": 100 * cd_joint2bone(pred, ref) / extent,
      "cd_bone2bone": 100 * cd_bone2bone(pred, ref, spacing=extent / cfg.bone_samples) / extent,
      "mr_pred": 100 * mr_pred,
      "mr_ref": 100 * mr_ref,
      "iou": 100 * matched / (p + r - matched),
      "precision": 100 * matched / p,
      "recall": 100 * matched / r,
  }


def mean_table(rows: list[dict], *, label: str = "method") -> str:
  """The paper's Table 1 layout (CD-joint, CD-joint2bone, MR-pred, MR-ref) plus RigNet's."""
  if not rows:
    return "(no results)"
  mean = {k: float(np.mean([r[k] for r in rows])) for k in COLUMNS}
  head = ["", "CD-joint", "CD-joint2bone", "CD-bone2bone", "MR-pred", "MR-ref", "IoU",
          "Precision", "Recall"]
  vals = [label] + [f"{mean[k]:.2f}%" for k in COLUMNS]
  return ("| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n| " + " | ".join(vals)
          + " |\n" + f"({len(rows)} characters)")
