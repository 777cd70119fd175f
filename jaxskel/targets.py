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

import jax
import jax.numpy as jnp
import numpy as np

from jaxskel.experiment import TargetConfig  # noqa: F401  (re-exported)

Array = jax.Array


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


def heatmaps_numpy(joints: np.ndarray, parents: np.ndarray, *, grid: int,
                   cfg: TargetConfig = TargetConfig()) -> tuple[np.ndarray, np.ndarray]:
  """The same maps as `heatmaps` on the host, touching only voxels within ``cfg.cutoff`` σ of
  each joint / bone (exact there; 0 beyond, where the dense value is < exp(-cutoff²/2)).
  joints (J, 3) voxel coordinates (valid ones only), parents (J,) with -1 at the root."""
  joints = np.asarray(joints, np.float64).reshape(-1, 3)
  parents = np.asarray(parents).reshape(-1)
  inv = 1.0 / (2.0 * cfg.sigma ** 2)
  r = cfg.cutoff * cfg.sigma
  jmap = np.zeros((grid,) * 3, np.float32)
  bmap = np.zeros((grid,) * 3, np.float32)

  def box(lo, hi):
    lo = np.clip(np.ceil(lo - r).astype(int), 0, grid)
    hi = np.clip(np.floor(hi + r).astype(int) + 1, 0, grid)
    return lo, hi

  def axes(lo, hi):
    return [np.arange(lo[k], hi[k], dtype=np.float64) for k in range(3)]

  for p in joints:
    lo, hi = box(p, p)
    if np.any(hi <= lo):
      continue
    x, y, z = axes(lo, hi)
    d2 = ((x - p[0]) ** 2)[:, None, None] + ((y - p[1]) ** 2)[None, :, None] + \
        ((z - p[2]) ** 2)[None, None, :]
    v = np.where(d2 <= r * r, np.exp(-d2 * inv), 0.0).astype(np.float32)
    sl = tuple(slice(lo[k], hi[k]) for k in range(3))
    np.maximum(jmap[sl], v, out=jmap[sl])
  for c, par in enumerate(parents):
    if par < 0:
      continue
    a, b = joints[par], joints[c]
    lo, hi = box(np.minimum(a, b), np.maximum(a, b))
    if np.any(hi <= lo):
      continue
    x, y, z = axes(lo, hi)
    pts = np.stack(np.meshgrid(x, y, z, indexing="ij"), -1)
    ab = b - a
    t = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    d2 = np.sum((pts - (a + t[..., None] * ab)) ** 2, -1)
    v = np.where(d2 <= r * r, np.exp(-d2 * inv), 0.0).astype(np.float32)
    sl = tuple(slice(lo[k], hi[k]) for k in range(3))
    np.maximum(bmap[sl], v, out=bmap[sl])
  return jmap, bmap


def outside_mask(joints: np.ndarray, mask: np.ndarray) -> np.ndarray:
  """(J,) bool: the joints (voxel coordinates) whose nearest voxel is not in `mask` (or that lie
  off the grid)."""
  joints = np.asarray(joints, np.float64).reshape(-1, 3)
  idx = np.rint(joints).astype(np.int64)
  on = np.all((idx >= 0) & (idx < np.asarray(mask.shape)), axis=1)
  out = ~on
  k = np.flatnonzero(on)
  out[k] = ~mask[tuple(idx[k].T)]
  return out


def snap_to_mask(joints: np.ndarray, mask: np.ndarray) -> np.ndarray:
  """Joints (voxel coordinates) with every joint outside `mask` moved to the centre of the
  nearest mask voxel (Euclidean, from the distance transform's feature indices); the others
  unchanged.  An empty mask changes nothing."""
  joints = np.asarray(joints, np.float64).reshape(-1, 3)
  out = outside_mask(joints, mask)
  if not out.any() or not mask.any():
    return joints
  from scipy import ndimage

  near = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
  g = np.asarray(mask.shape) - 1
  idx = np.clip(np.rint(joints[out]).astype(np.int64), 0, g)
  snapped = joints.copy()
  snapped[out] = np.stack([near[a][tuple(idx.T)] for a in range(3)], -1).astype(np.float64)
  return snapped
