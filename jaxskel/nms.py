"""Soft non-maximum suppression on a joint probability volume (the paper's procedure), jittable.

Take the voxel with the highest probability, emit a joint there, multiply the map by
``1 - exp(-|x - x_joint|² / 2σ²)`` (an isotropic Gaussian decay centred on it, σ = 4.5 voxels in
the paper; the authors' code used 15), and repeat until no voxel exceeds the threshold
(t = 0.013).  Optionally (`NMSConfig.depth_scale` > 0) the σ of each emitted joint grows with
its depth inside the shape, σ_j = max(σ, depth_scale · depth_j) voxels (depth: the distance to
the surface, from the signed distance): joints deep in a thick part (a blob's body, a torso)
are farther apart than joints in a thin one (fingers), so one σ either splits a thick part's
broad ridge of probability into a row of peaks or merges neighbouring fingers.  `soft_nms`
runs a fixed maximum number of iterations under `jax.lax.while_loop` and returns positions,
scores and a validity mask; `soft_nms_numpy` is the plain loop it is tested against.  Ties
are broken by the lowest flat index (x-major), in both.

Peaks are voxels; `refine_peaks` (``NMSConfig.refine``) moves each to the vertex of a
parabola fitted, per axis, to the logarithm of the map at the voxel and its two neighbours:
the sub-voxel peak of a Gaussian blob, which is what the training targets are.  The fit is on
the input map where its three values make a maximum along that axis, else on the map as it
stood when the joint was picked (the input times the decays of the joints picked before it,
a maximum by construction: a peak on a neighbour's flank), since a neighbour's decay would
tilt a peak that has its own maximum away from that neighbour.  It uses the map without the
shape mask (a voxel beside the surface has a masked neighbour of probability 0, whose
logarithm would pull every such joint half a voxel inward), and an axis whose values make no
maximum on either map keeps its integer position.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxskel import aot

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class NMSConfig:
  """sigma: decay standard deviation in voxels.  threshold: stop below this probability.
  max_joints: fixed output size (the loop stops early when the map is exhausted).
  depth_scale: each joint's σ is max(sigma, depth_scale × its depth in voxels); 0 (the
  paper's constant σ) needs no depth map.  refine: sub-voxel peak positions (`refine_peaks`);
  False (the paper) keeps voxel centres."""

  sigma: float = 4.5
  threshold: float = 0.013
  max_joints: int = 256
  depth_scale: float = 0.0
  refine: bool = False

  def __post_init__(self):
    for name in ("sigma", "threshold", "depth_scale"):
      v = getattr(self, name)
      if not np.isfinite(v) or v < 0 or (name == "sigma" and v == 0):
        raise ValueError(f"NMSConfig.{name} must be finite and {'>' if name == 'sigma' else '≥'}"
                         f" 0, got {v}")


def _soft_nms(prob: Array, depth: Array, sigma: Array, scale: Array, threshold: Array, *,
              max_joints: int) -> tuple[Array, Array, Array]:
  """The loop; `sigma`, `scale` (depth_scale) and `threshold` are float32 scalars (traced
  under jit), `depth` a float32 map of prob's shape."""
  prob = jnp.asarray(prob, jnp.float32)
  depth = jnp.asarray(depth, jnp.float32).reshape(-1)
  shape = prob.shape
  axes = [jnp.arange(n, dtype=jnp.float32) for n in shape]
  m = max_joints

  def cond(carry):
    i, p, _, _, _ = carry
    return (i < m) & (jnp.max(p) > threshold)

  def body(carry):
    i, p, pos, score, valid = carry
    flat = jnp.argmax(p)
    idx = jnp.stack(jnp.unravel_index(flat, shape)).astype(jnp.int32)
    s = p.reshape(-1)[flat]
    c = idx.astype(jnp.float32)
    sj = jnp.maximum(sigma, scale * depth[flat])
    inv = 1.0 / (2.0 * sj * sj)
    # The Gaussian is separable: exp(-(dx² + dy² + dz²)/2σ²) = gx ⊗ gy ⊗ gz.
    gx, gy, gz = (jnp.exp(-(a - ci) ** 2 * inv) for a, ci in zip(axes, c))
    decay = 1.0 - gx[:, None, None] * gy[None, :, None] * gz[None, None, :]
    return (i + 1, p * decay, pos.at[i].set(idx), score.at[i].set(s), valid.at[i].set(True))

  init = (jnp.int32(0), prob, jnp.zeros((m, 3), jnp.int32), jnp.zeros((m,), jnp.float32),
          jnp.zeros((m,), bool))
  _, _, pos, score, valid = jax.lax.while_loop(cond, body, init)
  return pos, score, valid


# Compiled once per (map shape, max_joints): σ, the depth scale and the threshold are traced,
# so a grid over them (`jaxskel tune`) reuses one compilation.
_soft_nms_compiled = aot.jit(_soft_nms, static_argnames=("max_joints",))


def _inputs(prob, depth, cfg: NMSConfig) -> tuple:
  """(depth map, σ, depth scale, threshold), the scalars rounded to float32 once on the host;
  a depth map is required when ``cfg.depth_scale`` > 0 (zeros stand in otherwise)."""
  shape = np.shape(prob)
  if depth is None:
    if cfg.depth_scale > 0:
      raise ValueError("NMSConfig.depth_scale > 0 needs a depth map (voxels inside the shape)")
    depth = np.zeros(shape, np.float32)
  elif np.shape(depth) != shape:
    raise ValueError(f"depth map of shape {np.shape(depth)} for a probability map of {shape}")
  return (depth, np.float32(cfg.sigma), np.float32(cfg.depth_scale), np.float32(cfg.threshold))


def soft_nms(prob: Array, *, cfg: NMSConfig = NMSConfig(), depth: Array | None = None
             ) -> tuple[Array, Array, Array]:
  """prob (X, Y, Z) → (positions (M, 3) int32 voxel indices, scores (M,), valid (M,) bool).
  depth: (X, Y, Z) depth inside the shape in voxels (needed for ``cfg.depth_scale`` > 0)."""
  return _soft_nms(prob, *_inputs(prob, depth, cfg), max_joints=cfg.max_joints)


def soft_nms_jit(prob: Array, *, cfg: NMSConfig = NMSConfig(), depth: Array | None = None
                 ) -> tuple[Array, Array, Array]:
  """`soft_nms`, jitted: one compilation per map shape and ``cfg.max_joints``."""
  return _soft_nms_compiled(prob, *_inputs(prob, depth, cfg), max_joints=cfg.max_joints)


def soft_nms_numpy(prob: np.ndarray, *, cfg: NMSConfig = NMSConfig(),
                   depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
  """The reference loop: (positions (K, 3), scores (K,)) for the K joints found."""
  p = np.asarray(prob, np.float32).copy()
  d = np.zeros(p.shape, np.float32) if depth is None else np.asarray(depth, np.float32)
  axes = [np.arange(n, dtype=np.float32) for n in p.shape]
  pos, scores = [], []
  while len(pos) < cfg.max_joints and p.max() > cfg.threshold:
    flat = int(np.argmax(p))
    idx = np.array(np.unravel_index(flat, p.shape))
    pos.append(idx)
    scores.append(p.reshape(-1)[flat])
    sj = max(np.float32(cfg.sigma), np.float32(cfg.depth_scale) * d.reshape(-1)[flat])
    inv = np.float32(1.0) / (np.float32(2.0) * sj * sj)
    gx, gy, gz = (np.exp(-(a - np.float32(c)) ** 2 * inv) for a, c in zip(axes, idx))
    p = p * (np.float32(1.0) - gx[:, None, None] * gy[None, :, None] * gz[None, None, :])
  return np.asarray(pos, np.int64).reshape(-1, 3), np.asarray(scores, np.float32)


def refine_peaks(prob: np.ndarray, pos: np.ndarray, *, cfg: NMSConfig = NMSConfig(),
                 depth: np.ndarray | None = None) -> np.ndarray:
  """Sub-voxel offsets (K, 3) in [-0.5, 0.5] of the soft-NMS peaks `pos` (K, 3) (voxel
  indices, in the order they were picked) on `prob` (X, Y, Z): per axis the vertex of the
  parabola through the logarithm of the map at the peak and its two neighbours, on `prob`
  itself where those three values make a maximum, else on the map as it stood when the peak
  was picked (`prob` times the decays of the peaks before it, with their σ as `soft_nms` gives
  them).  An axis at the grid's edge, or whose three values are not positive or make no
  maximum on either map, gets 0.  Host NumPy: 7 voxels per peak."""
  p = np.asarray(prob, np.float32)
  pos = np.asarray(pos, np.int64).reshape(-1, 3)
  d, sigma, scale, _ = _inputs(p, depth, cfg)  # the σ and depth map soft-NMS used
  d = np.asarray(d, np.float32)
  shape = np.asarray(p.shape)
  steps = np.concatenate([np.zeros((1, 3), np.int64), np.eye(3, dtype=np.int64),
                          -np.eye(3, dtype=np.int64)])  # centre, +x, +y, +z, -x, -y, -z
  out = np.zeros(pos.shape, np.float64)
  inv = np.zeros(len(pos), np.float32)
  for k, c in enumerate(pos):
    pts = np.clip(c + steps, 0, shape - 1)
    raw = p[pts[:, 0], pts[:, 1], pts[:, 2]].astype(np.float64)
    picked = raw
    if k:
      d2 = np.sum((pts[:, None, :] - pos[None, :k, :]).astype(np.float64) ** 2, axis=-1)
      picked = raw * np.prod(1.0 - np.exp(-d2 * inv[None, :k]), axis=1)
    sj = max(sigma, scale * d[tuple(c)])
    inv[k] = np.float32(1.0) / (np.float32(2.0) * sj * sj)
    for a in range(3):
      if not 0 < c[a] < shape[a] - 1:
        continue
      for v in (raw, picked):
        vertex = _log_parabola_vertex(v[4 + a], v[0], v[1 + a])
        if vertex is not None:
          out[k, a] = vertex
          break
  return out


def _log_parabola_vertex(cm: float, c0: float, cp: float) -> float | None:
  """The vertex, in [-0.5, 0.5], of the parabola through (-1, log cm), (0, log c0), (1, log cp);
  None unless the three are positive and c0 is their maximum with the parabola opening down."""
  if min(cm, c0, cp) <= 0:
    return None
  lm, l0, lp = np.log(cm), np.log(c0), np.log(cp)
  curv = lm - 2.0 * l0 + lp
  if curv < 0 and l0 >= max(lm, lp):
    return float(np.clip(0.5 * (lm - lp) / curv, -0.5, 0.5))
  return None
