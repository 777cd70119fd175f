"""Training targets: joint and bone heatmaps on the feature grid (pure, jit- and vmap-able).

Coordinates are in voxel units (the centre of voxel [i, j, k] is (i, j, k)); convert normalised
positions with `FeatureVolume`'s grid transform first.  Joints and bones come padded to a fixed
count with a validity mask, so a batch of skeletons of different sizes vmaps.

joint map:  max over joints of exp(-|x - p|² / 2σ²)
bone map:   max over bones of exp(-d(x, segment)² / 2σ²)

The paper builds the bone map from Gaussians at "dense samples over bones"; the maximum over
samples of a Gaussian converges to the Gaussian of the distance to the segment as the samples get
denser, so the exact segment distance is that construction without its sampling error.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class TargetConfig:
  """sigma: Gaussian standard deviation in voxels (the paper: unit variance, σ = 1)."""

  sigma: float = 1.0


def _grid_points(grid: int) -> Array:
  r = jnp.arange(grid, dtype=jnp.float32)
  return jnp.stack(jnp.meshgrid(r, r, r, indexing="ij"), -1)  # (G, G, G, 3)


def joint_heatmap(joints: Array, valid: Array, *, grid: int, cfg: TargetConfig = TargetConfig()
                  ) -> Array:
  """joints (J, 3) voxel coordinates, valid (J,) bool → (G, G, G) float32 in [0, 1]."""
  pts = _grid_points(grid)
  inv = 1.0 / (2.0 * cfg.sigma ** 2)

  def body(acc, jv):
    p, ok = jv
    d2 = jnp.sum((pts - p) ** 2, -1)
    return jnp.maximum(acc, jnp.where(ok, jnp.exp(-d2 * inv), 0.0)), None

  out, _ = jax.lax.scan(body, jnp.zeros((grid,) * 3, jnp.float32),
                        (jnp.asarray(joints, jnp.float32), jnp.asarray(valid, bool)))
  return out


def segment_distance2(points: Array, a: Array, b: Array) -> Array:
  """Squared distance from points (..., 3) to the segment a-b (a point when a == b)."""
  ab = b - a
  denom = jnp.maximum(jnp.dot(ab, ab), 1e-12)
  t = jnp.clip(jnp.sum((points - a) * ab, -1) / denom, 0.0, 1.0)
  closest = a + t[..., None] * ab
  return jnp.sum((points - closest) ** 2, -1)


def bone_heatmap(heads: Array, tails: Array, valid: Array, *, grid: int,
                 cfg: TargetConfig = TargetConfig()) -> Array:
  """Bones as segments heads[i]-tails[i] (B, 3) in voxel coordinates → (G, G, G) float32."""
  pts = _grid_points(grid)
  inv = 1.0 / (2.0 * cfg.sigma ** 2)

  def body(acc, seg):
    a, b, ok = seg
    d2 = segment_distance2(pts, a, b)
    return jnp.maximum(acc, jnp.where(ok, jnp.exp(-d2 * inv), 0.0)), None

  out, _ = jax.lax.scan(body, jnp.zeros((grid,) * 3, jnp.float32),
                        (jnp.asarray(heads, jnp.float32), jnp.asarray(tails, jnp.float32),
                         jnp.asarray(valid, bool)))
  return out


def pad_skeleton(joints_vox: np.ndarray, parents: np.ndarray, max_joints: int
                 ) -> dict[str, np.ndarray]:
  """Host-side helper: a skeleton in voxel coordinates as fixed-size arrays for `heatmaps`.

  Returns {"joints": (M, 3), "joint_valid": (M,), "bone_heads": (M, 3), "bone_tails": (M, 3),
  "bone_valid": (M,)}; bone i runs from joint i's parent to joint i (the root has none).
  """
  j = np.asarray(joints_vox, np.float32)
  n = len(j)
  if n > max_joints:
    raise ValueError(f"{n} joints exceed max_joints={max_joints}")
  parents = np.asarray(parents)
  out = {"joints": np.zeros((max_joints, 3), np.float32),
         "joint_valid": np.zeros(max_joints, bool),
         "bone_heads": np.zeros((max_joints, 3), np.float32),
         "bone_tails": np.zeros((max_joints, 3), np.float32),
         "bone_valid": np.zeros(max_joints, bool)}
  out["joints"][:n] = j
  out["joint_valid"][:n] = True
  has = parents >= 0
  out["bone_heads"][:n][has] = j[parents[has]]
  out["bone_tails"][:n][has] = j[has]
  out["bone_valid"][:n] = has
  return out


def heatmaps(skel: dict, *, grid: int, cfg: TargetConfig = TargetConfig()) -> tuple[Array, Array]:
  """(joint map, bone map) from a `pad_skeleton` dict (vmap over a leading batch axis)."""
  return (joint_heatmap(skel["joints"], skel["joint_valid"], grid=grid, cfg=cfg),
          bone_heatmap(skel["bone_heads"], skel["bone_tails"], skel["bone_valid"], grid=grid,
                       cfg=cfg))
