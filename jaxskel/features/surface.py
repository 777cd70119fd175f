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

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial

from jaxskel import aot
from jaxskel.features import geometry
from jaxskel.features.volume import FeatureConfig, Grid


class SurfaceSamples(NamedTuple):
  """points (S × 3, normalised units), normals (S × 3, unit, outward), face (S,) the face each
  sample lies on, voxel (S,) the flat index of the voxel containing it, rand (S × 3) uniform
  numbers drawn with the sample, which every later random choice about it uses (so that those
  choices follow the sample under a rigid motion of the mesh; the samples added at voxel
  centres have rand = 1: never thinned into the curvature support, cone phase 0)."""

  points: np.ndarray
  normals: np.ndarray
  face: np.ndarray
  voxel: np.ndarray
  rand: np.ndarray


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Unit face normals (right-hand rule) and face areas."""
  v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
  cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
  norm = np.linalg.norm(cr, axis=1)
  return cr / np.where(norm > 0, norm, 1)[:, None], norm / 2


def mean_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
  """Mean length of the mesh's unique edges."""
  f = np.asarray(faces, np.int64)
  v = np.asarray(vertices, np.float64)
  pairs = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
  lo, hi = pairs.min(axis=1), pairs.max(axis=1)
  key = np.unique(lo * len(v) + hi)
  a, b = key // len(v), key % len(v)
  return float(np.linalg.norm(v[a] - v[b], axis=1).mean())


def sample_surface(vertices: np.ndarray, faces: np.ndarray, *, grid: Grid, distance,
                   cfg: FeatureConfig, rng: np.random.Generator) -> SurfaceSamples:
  """Uniform random samples, ``1 / (sample_spacing_voxels · voxel_size)²`` per unit area
  (per-face counts by stochastic rounding, so sampling is unbiased), with outward normals.
  `distance` is the `DistanceField` of the mesh on `grid`.

  Every voxel whose centre lies within half a voxel of the surface (so the surface crosses it)
  and that got no random sample gets one at the surface point nearest its centre, so the
  surface voxels (those with samples) include all of those.

  Normals are the face normals of the cleaned mesh (`prepare_mesh` makes the winding consistent
  and closed components outward), which the curvature sign and the inward rays rely on.
  """
  v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
  normals, area = face_normals(v, f)
  h = grid.voxel_size
  density = 1.0 / (cfg.sample_spacing_voxels * h) ** 2
  expected = area * density
  count = np.floor(expected + rng.random(len(f))).astype(np.int64)
  face = np.repeat(np.arange(len(f)), count)
  r1, r2 = rng.random(len(face)), rng.random(len(face))
  rand = rng.random((len(face), 3))
  s1 = np.sqrt(r1)
  w0, w1, w2 = 1 - s1, s1 * (1 - r2), s1 * r2
  tri = v[f[face]]
  pts = w0[:, None] * tri[:, 0] + w1[:, None] * tri[:, 1] + w2[:, None] * tri[:, 2]
  n = grid.resolution
  flat = _flat_voxel(grid, pts)
  # voxels the surface crosses near their centre but no random sample landed in
  sdf = distance.sdf
  crossed = (np.abs(sdf.reshape(-1)) <= 0.5 * h) & (distance.nearest_face.reshape(-1) >= 0)
  crossed[flat] = False
  extra = np.flatnonzero(crossed)
  if len(extra):
    ef = distance.nearest_face.reshape(-1)[extra].astype(np.int64)
    centres = grid.index_to_point(np.stack(np.unravel_index(extra, (n, n, n)), 1))
    ep = geometry.closest_points(centres, v[f[ef]])
    pts = np.concatenate([pts, ep])
    face = np.concatenate([face, ef])
    flat = np.concatenate([flat, extra])
    rand = np.concatenate([rand, np.ones((len(extra), 3))])
  return SurfaceSamples(pts, normals[face], face, flat, rand)


def _flat_voxel(grid: Grid, points: np.ndarray) -> np.ndarray:
  vox = grid.voxel_of(points)
  n = grid.resolution
  return (vox[:, 0] * n + vox[:, 1]) * n + vox[:, 2]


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


def fit_patch(p, n, q, qn, cos_max):
  """One quadratic patch fit.  p, n (3,): the sample and its unit outward normal; q, qn (K, 3):
  its neighbours and their normals.  Returns (k1, k2, ok): the principal curvatures of the fitted
  height field w(u, v) = a u² + b uv + c v² + d u + e v + f at the sample (positive where
  convex) and whether the fit had at least 6 weighted neighbours."""
  t1, t2 = geometry.orthonormal_frames(n, xp=jnp)
  d = q - p
  dist = jnp.linalg.norm(d, axis=-1)
  r = jnp.max(dist) * 1.0001 + 1e-12  # coordinates scaled to the patch: well conditioned
  u, v, w = d @ t1 / r, d @ t2 / r, d @ n / r
  wt = jnp.clip(1 - (dist / r) ** 2, 0, 1) ** 2 * (qn @ n > cos_max)
  A = jnp.stack([u * u, u * v, v * v, u, v, jnp.ones_like(u)], axis=-1)  # (K, 6)
  M = (A * wt[:, None]).T @ A
  M = M + 1e-6 * (jnp.trace(M) / 6 + 1e-12) * jnp.eye(6)
  x = jnp.linalg.solve(M, (A * wt[:, None]).T @ w)
  fuu, fuv, fvv, fu, fv = 2 * x[0] / r, x[1] / r, 2 * x[2] / r, x[3], x[4]
  sw = jnp.sqrt(1 + fu * fu + fv * fv)
  E, F, G = 1 + fu * fu, fu * fv, 1 + fv * fv  # first fundamental form
  L, Mm, N = fuu / sw, fuv / sw, fvv / sw  # second (normal +w)
  det = E * G - F * F
  K = (L * N - Mm * Mm) / det
  H = -(E * N - 2 * F * Mm + G * L) / (2 * det)  # minus: positive where convex
  disc = jnp.sqrt(jnp.maximum(H * H - K, 0))
  k1, k2 = H + disc, H - disc
  ok = (jnp.sum(wt > 0) >= 6) & jnp.isfinite(k1) & jnp.isfinite(k2)
  return jnp.where(ok, k1, 0), jnp.where(ok, k2, 0), ok


@aot.jit(static_argnames=("cos_max",))
def _fit_curvatures(p, n, q, qn, *, cos_max):
  """`fit_patch` over a batch: p, n (S, 3); q, qn (S, K, 3)."""
  return jax.vmap(fit_patch, in_axes=(0, 0, 0, 0, None))(p, n, q, qn, cos_max)


def choose_samples(voxel: np.ndarray, per_voxel: int, rand: np.ndarray) -> np.ndarray:
  """Indices of at most `per_voxel` samples in every voxel: those with the smallest `rand`."""
  order = np.lexsort((rand, voxel))
  v = voxel[order]
  first = np.searchsorted(v, v, side="left")
  rank = np.arange(len(v)) - first
  return order[rank < per_voxel]


def sample_curvatures(samples: SurfaceSamples, *, grid: Grid, cfg: FeatureConfig,
                      query: np.ndarray | None = None, batch: int = 1 << 14
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Principal curvatures (k1 >= k2, 1/normalised units) at the samples `query` (indices;
  default all), and a validity flag.

  The neighbourhood: the `curvature_neighbours` nearest support samples, where the support is
  the sampling thinned so that this many of them cover `curvature_radius_voxels`.
  """
  pts = samples.points
  s = len(pts)
  query = np.arange(s) if query is None else np.asarray(query)
  k = cfg.curvature_neighbours
  if s < 8:
    z = np.zeros(len(query), np.float32)
    return z, z, np.zeros(len(query), bool)
  radius = cfg.curvature_radius_voxels * grid.voxel_size
  density = 1.0 / (cfg.sample_spacing_voxels * grid.voxel_size) ** 2
  keep = min(1.0, k / (np.pi * radius ** 2 * density))
  support = np.flatnonzero(samples.rand[:, 0] < keep)
  if len(support) < k + 1:
    support = np.arange(s)
  k = min(k, len(support))
  tree = scipy.spatial.cKDTree(pts[support])
  qp = pts[query]
  _, nb = tree.query(qp, k=k, workers=-1)
  nb = support[nb.reshape(len(query), k)]
  cos_max = float(np.cos(np.radians(cfg.curvature_max_normal_angle_deg)))
  nq = len(query)
  k1 = np.zeros(nq, np.float32)
  k2 = np.zeros(nq, np.float32)
  ok = np.zeros(nq, bool)
  qn_all = samples.normals[query]
  # coordinates relative to each query sample, in float32 (well conditioned fits)
  for start in range(0, nq, batch):
    stop = min(start + batch, nq)
    m = stop - start
    size = batch  # one shape: the jitted fit compiles once per process
    sl = slice(start, stop)
    p = np.zeros((size, 3), np.float32)
    nrm = np.zeros((size, 3), np.float32)
    nrm[:, 2] = 1
    q = np.zeros((size, k, 3), np.float32)
    qn = np.zeros((size, k, 3), np.float32)
    base = qp[sl]
    nrm[:m] = qn_all[sl]
    q[:m] = pts[nb[sl]] - base[:, None, :]
    qn[:m] = samples.normals[nb[sl]]
    a, b, c = _fit_curvatures(p, nrm, q, qn, cos_max=cos_max)
    k1[sl], k2[sl], ok[sl] = np.asarray(a)[:m], np.asarray(b)[:m], np.asarray(c)[:m]
  return k1, k2, ok


def principal_curvatures(samples: SurfaceSamples, *, grid: Grid, cfg: FeatureConfig
                         ) -> tuple[np.ndarray, np.ndarray]:
  """The k1 and k2 channels: per surface voxel, the mean over `curvature_samples_per_voxel` of
  its samples (0 elsewhere)."""
  query = choose_samples(samples.voxel, cfg.curvature_samples_per_voxel, samples.rand[:, 1])
  k1, k2, ok = sample_curvatures(samples, grid=grid, cfg=cfg, query=query)
  vox = samples.voxel[query]
  return (voxel_mean(k1, vox, grid=grid, valid=ok), voxel_mean(k2, vox, grid=grid, valid=ok))
