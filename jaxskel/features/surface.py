"""Dense surface sampling, surface voxels, and the principal curvatures k1 >= k2.

Curvatures come from quadratic patch fitting (Hameiri & Shimshoni 2003; Goldfeather & Interrante
2004): around each sample, in the tangent frame of its (outward) normal, the height of the
neighbouring samples is fitted by w = a u² + b uv + c v² + d u + e v + f (weighted least
squares, batched and `jax.vmap`-free: every sample's 6 × 6 normal equations are solved in one
`jnp.linalg.solve`), and the principal curvatures of that height field at the sample follow from
its first and second fundamental forms.  Sign: positive where the surface is convex (a sphere of
radius r gives k1 = k2 = +1/r with outward normals).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.ndimage
import scipy.spatial

from jaxskel.features import geometry
from jaxskel.features.volume import FeatureConfig, Grid


class SurfaceSamples(NamedTuple):
  """points (S × 3, normalised units), normals (S × 3, unit, outward), face (S,) the face each
  sample lies on, voxel (S,) the flat index of the voxel containing it."""

  points: np.ndarray
  normals: np.ndarray
  face: np.ndarray
  voxel: np.ndarray


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Unit face normals (right-hand rule) and face areas."""
  v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
  cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
  norm = np.linalg.norm(cr, axis=1)
  return cr / np.where(norm > 0, norm, 1)[:, None], norm / 2


def mean_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
  """Mean length of the mesh's unique edges."""
  f = np.asarray(faces, np.int64)
  e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1),
                axis=0)
  v = np.asarray(vertices, np.float64)
  return float(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1).mean())


def trilinear(volume: np.ndarray, grid: Grid, points: np.ndarray) -> np.ndarray:
  """Trilinear interpolation of a grid volume at normalised points (nearest value outside)."""
  idx = grid.point_to_index(points).T
  return scipy.ndimage.map_coordinates(np.asarray(volume, np.float64), idx, order=1,
                                       mode="nearest")


def sample_surface(vertices: np.ndarray, faces: np.ndarray, *, grid: Grid, sdf: np.ndarray,
                   cfg: FeatureConfig, rng: np.random.Generator) -> SurfaceSamples:
  """Uniform random samples, ``1 / (sample_spacing_voxels · voxel_size)²`` per unit area
  (per-face counts by stochastic rounding, so sampling is unbiased), with outward normals.

  Normals are the face normals, flipped where the SDF says a face is inside out (the point one
  voxel along the normal is inside and the point one voxel against it outside), so that an
  isolated flipped face still gets outward normals, inward shape-diameter rays and the right
  curvature sign.
  """
  v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
  normals, area = face_normals(v, f)
  h = grid.voxel_size
  density = 1.0 / (cfg.sample_spacing_voxels * h) ** 2
  expected = area * density
  count = np.floor(expected + rng.random(len(f))).astype(np.int64)
  face = np.repeat(np.arange(len(f)), count)
  r1, r2 = rng.random(len(face)), rng.random(len(face))
  s1 = np.sqrt(r1)
  w0, w1, w2 = 1 - s1, s1 * (1 - r2), s1 * r2
  tri = v[f[face]]
  pts = w0[:, None] * tri[:, 0] + w1[:, None] * tri[:, 1] + w2[:, None] * tri[:, 2]
  # orientation check per face, at its centroid
  cen = v[f].mean(axis=1)
  out = trilinear(sdf, grid, cen + h * normals)
  inn = trilinear(sdf, grid, cen - h * normals)
  flip = (out < 0) & (inn > 0)
  normals = np.where(flip[:, None], -normals, normals)
  vox = grid.voxel_of(pts)
  n = grid.resolution
  flat = (vox[:, 0] * n + vox[:, 1]) * n + vox[:, 2]
  return SurfaceSamples(pts, normals[face], face, flat)


def surface_voxels(samples: SurfaceSamples, *, grid: Grid) -> np.ndarray:
  """(N, N, N) bool: voxels that contain at least one surface sample."""
  n = grid.resolution
  return (np.bincount(samples.voxel, minlength=n ** 3) > 0).reshape(n, n, n)


def voxel_mean(values: np.ndarray, voxel: np.ndarray, *, grid: Grid,
               valid: np.ndarray | None = None) -> np.ndarray:
  """Mean of per-sample values over the samples in each voxel; 0 where there are none."""
  n = grid.resolution
  w = np.ones(len(values)) if valid is None else valid.astype(np.float64)
  vals = np.where(w > 0, values, 0.0)
  s = np.bincount(voxel, weights=vals * w, minlength=n ** 3)
  c = np.bincount(voxel, weights=w, minlength=n ** 3)
  return np.where(c > 0, s / np.where(c > 0, c, 1), 0.0).reshape(n, n, n).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("cos_max",))
def _fit_curvatures(p, n, q, qn, *, cos_max):
  """Batched quadratic patch fits.  p, n: (S, 3) sample and unit outward normal; q, qn: (S, K, 3)
  its neighbours and their normals.  Returns (k1, k2, ok) of shape (S,)."""
  t1, t2 = geometry.orthonormal_frames(n, xp=jnp)
  d = q - p[:, None, :]
  dist = jnp.linalg.norm(d, axis=-1)
  r = jnp.max(dist, axis=1) * 1.0001 + 1e-12
  u = jnp.einsum("skc,sc->sk", d, t1) / r[:, None]
  v = jnp.einsum("skc,sc->sk", d, t2) / r[:, None]
  w = jnp.einsum("skc,sc->sk", d, n) / r[:, None]
  wt = jnp.clip(1 - (dist / r[:, None]) ** 2, 0, 1) ** 2
  wt = wt * (jnp.einsum("skc,sc->sk", qn, n) > cos_max)
  A = jnp.stack([u * u, u * v, v * v, u, v, jnp.ones_like(u)], axis=-1)  # (S, K, 6)
  M = jnp.einsum("ski,sk,skj->sij", A, wt, A)
  rhs = jnp.einsum("ski,sk,sk->si", A, wt, w)
  lam = 1e-6 * (jnp.trace(M, axis1=1, axis2=2) / 6 + 1e-12)
  M = M + lam[:, None, None] * jnp.eye(6)
  x = jnp.linalg.solve(M, rhs[..., None])[..., 0]
  fuu, fuv, fvv = 2 * x[:, 0] / r, x[:, 1] / r, 2 * x[:, 2] / r
  fu, fv = x[:, 3], x[:, 4]
  W = 1 + fu * fu + fv * fv
  sw = jnp.sqrt(W)
  E, F, G = 1 + fu * fu, fu * fv, 1 + fv * fv
  L, Mm, N = fuu / sw, fuv / sw, fvv / sw
  det = E * G - F * F
  K = (L * N - Mm * Mm) / det
  H = -(E * N - 2 * F * Mm + G * L) / (2 * det)  # minus: positive where convex
  disc = jnp.sqrt(jnp.maximum(H * H - K, 0))
  k1, k2 = H + disc, H - disc
  ok = (jnp.sum(wt > 0, axis=1) >= 6) & jnp.isfinite(k1) & jnp.isfinite(k2)
  return jnp.where(ok, k1, 0), jnp.where(ok, k2, 0), ok


def _bucket(size: int, quantum: int = 4096) -> int:
  """Pads batch sizes to a few shapes (powers of two times `quantum`'s multiples), so the jitted
  fit compiles a handful of times per process, not once per mesh."""
  if size <= quantum:
    return quantum
  return int(2 ** np.ceil(np.log2(size / quantum))) * quantum


def sample_curvatures(samples: SurfaceSamples, *, grid: Grid, mean_edge: float,
                      cfg: FeatureConfig, rng: np.random.Generator,
                      batch: int = 1 << 15) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Principal curvatures (k1 >= k2, 1/normalised units) at every sample, and a validity flag.

  The neighbourhood: the `curvature_neighbours` nearest support samples, where the support is
  the sampling thinned so that this many of them cover the radius
  max(curvature_radius_voxels · voxel_size, curvature_radius_edges · mean edge length).
  """
  pts = samples.points
  s = len(pts)
  k = cfg.curvature_neighbours
  if s < 8:
    z = np.zeros(s, np.float32)
    return z, z, np.zeros(s, bool)
  radius = max(cfg.curvature_radius_voxels * grid.voxel_size,
               cfg.curvature_radius_edges * mean_edge)
  density = 1.0 / (cfg.sample_spacing_voxels * grid.voxel_size) ** 2
  keep = min(1.0, k / (np.pi * radius ** 2 * density))
  support = np.flatnonzero(rng.random(s) < keep)
  if len(support) < k + 1:
    support = np.arange(s)
  k = min(k, len(support))
  tree = scipy.spatial.cKDTree(pts[support])
  _, nb = tree.query(pts, k=k, workers=-1)
  nb = support[nb.reshape(s, k)]
  cos_max = float(np.cos(np.radians(cfg.curvature_max_normal_angle_deg)))
  k1 = np.zeros(s, np.float32)
  k2 = np.zeros(s, np.float32)
  ok = np.zeros(s, bool)
  # centre the coordinates per batch in float32 to keep the fits well conditioned
  for start in range(0, s, batch):
    stop = min(start + batch, s)
    m = stop - start
    size = _bucket(m)
    sl = slice(start, stop)
    p = np.zeros((size, 3), np.float32)
    nrm = np.zeros((size, 3), np.float32)
    nrm[:, 2] = 1
    q = np.zeros((size, k, 3), np.float32)
    qn = np.zeros((size, k, 3), np.float32)
    base = pts[sl]
    p[:m] = 0
    nrm[:m] = samples.normals[sl]
    q[:m] = pts[nb[sl]] - base[:, None, :]
    qn[:m] = samples.normals[nb[sl]]
    a, b, c = _fit_curvatures(p, nrm, q, qn, cos_max=cos_max)
    k1[sl], k2[sl], ok[sl] = np.asarray(a)[:m], np.asarray(b)[:m], np.asarray(c)[:m]
  return k1, k2, ok


def principal_curvatures(samples: SurfaceSamples, *, grid: Grid, mean_edge: float,
                         cfg: FeatureConfig, rng: np.random.Generator
                         ) -> tuple[np.ndarray, np.ndarray]:
  """The k1 and k2 channels: per surface voxel, the mean over its samples (0 elsewhere)."""
  k1, k2, ok = sample_curvatures(samples, grid=grid, mean_edge=mean_edge, cfg=cfg, rng=rng)
  return (voxel_mean(k1, samples.voxel, grid=grid, valid=ok),
          voxel_mean(k2, samples.voxel, grid=grid, valid=ok))
