"""Local shape diameter (Shapira, Shamir & Cohen-Or 2008), recorded on surface voxels.

From each chosen surface sample, `lsd_rays` rays are cast into the shape in a cone of full
opening `lsd_cone_angle_deg` around the inward normal (a Fibonacci pattern on the spherical cap,
turned by a random angle per sample).  The sample's diameter is Shapira et al.'s robust average of
the first-hit distances: the hits within one standard deviation of their median, averaged.
Rays that hit nothing (open surfaces) are ignored; a sample none of whose rays hits has no
diameter, and a voxel none of whose samples has one records 0.

Ray engines: Embree (``embreex`` installed) or the built-in caster, exact in
float64: a voxel walk that tests, in every voxel whose cube may touch the surface, the ray's piece
inside it against the triangles that may touch the cube (Möller-Trumbore), and skips empty space
by sphere tracing on the distance field's guaranteed lower bound.
"""

from __future__ import annotations

import warnings

import numpy as np

from jaxskel.errors import InputError
from jaxskel.features import geometry
from jaxskel.features.sdf import DistanceField
from jaxskel.features.surface import SurfaceSamples, choose_samples, voxel_mean
from jaxskel.features.volume import FeatureConfig, Grid
from jaxskel.ops.rays import RayScene, embree_available  # noqa: F401  (re-exported)

GOLDEN_ANGLE = np.pi * (3 - np.sqrt(5))
MIN_HIT_VOXELS = 0.01  # hits closer than this (coincident faces) are ignored
CUBE_RADIUS = float(np.sqrt(3) / 2) + 1e-3  # margin for the float32 distance kernel


def cone_directions(normals_in: np.ndarray, *, rays: int, cone_angle_deg: float,
                    phase: np.ndarray) -> np.ndarray:
  """(S, R, 3) unit directions in a cone around each (unit) direction in `normals_in`, the
  pattern turned about it by 2π·phase (S,)."""
  half = np.radians(cone_angle_deg) / 2
  i = np.arange(rays) + 0.5
  cos_t = 1 - (1 - np.cos(half)) * i / rays if rays > 1 else np.ones(1)
  sin_t = np.sqrt(np.maximum(0, 1 - cos_t ** 2))
  phi = GOLDEN_ANGLE * np.arange(rays)[None, :] + np.asarray(phase)[:, None] * 2 * np.pi
  t1, t2 = geometry.orthonormal_frames(normals_in)
  d = ((sin_t * np.cos(phi))[..., None] * t1[:, None]
       + (sin_t * np.sin(phi))[..., None] * t2[:, None])
  d = d + cos_t[None, :, None] * normals_in[:, None]
  return d / np.linalg.norm(d, axis=-1, keepdims=True)


def robust_average(t: np.ndarray) -> np.ndarray:
  """Per row of hit distances (inf = miss): mean of the hits within one standard deviation of
  the median; NaN where a row has no hit."""
  hit = np.isfinite(t)
  x = np.where(hit, t, np.nan)
  with np.errstate(invalid="ignore"), warnings.catch_warnings():
    warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
    med = np.nanmedian(x, axis=1)
    sd = np.nanstd(x, axis=1)
    keep = hit & (np.abs(x - med[:, None]) <= sd[:, None] + 1e-12 * np.abs(med[:, None]))
    return np.nanmean(np.where(keep, x, np.nan), axis=1)


def _cast_embree(vertices, faces, origins, dirs):
  tri = RayScene(vertices, faces).first_hits(origins, dirs)
  t = np.full(len(origins), np.inf)
  hit = tri >= 0
  if hit.any():
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # per face, once
    ht = tri[hit]
    nrm, a = normals[ht], v[f[ht, 0]]
    den = np.einsum("ij,ij->i", nrm, dirs[hit])
    num = np.einsum("ij,ij->i", nrm, a - origins[hit])
    with np.errstate(divide="ignore", invalid="ignore"):
      th = num / den
    t[hit] = np.where(np.isfinite(th) & (th > 0), th, np.inf)
  return t


def _cast_builtin(tris_vox, origins, dirs, source, *, n, lower, lists, batch=1 << 16):
  """First hits (voxel units, inf where none) of rays given in voxel coordinates, in batches
  of rays small enough for numpy's temporaries to stay in cache (see `_cast_batch`)."""
  table = geometry.TriangleTable(tris_vox)
  lower_flat = lower.reshape(-1).astype(np.float64)
  counts = np.diff(lists[0])
  return np.concatenate([
      _cast_batch(table, origins[s:s + batch], dirs[s:s + batch], source[s:s + batch], n=n,
                  lower_flat=lower_flat, counts=counts, lists=lists)
      for s in range(0, len(origins), batch)]) if len(origins) else np.zeros(0)


def _cast_batch(table, origins, dirs, source, *, n, lower_flat, counts, lists, max_steps=None):
  """First hits (voxel units, inf where none) of rays given in voxel coordinates.

  Each step is one of: in a voxel whose cube may touch the surface (it has a triangle list),
  test the ray's piece inside that cube against the list, then move to the next voxel; in an
  empty voxel, a sphere-tracing step of the distance field's lower bound when that is long,
  else move to the next voxel.  Every piece of the ray is either tested against every triangle
  that can touch it or lies in a ball that no triangle enters, so the first hit is exact."""
  offsets, tri_ids = lists
  m = len(origins)
  t = np.zeros(m)
  hit_t = np.full(m, np.inf)
  alive = np.arange(m)
  max_steps = max_steps or 64 * n
  with np.errstate(divide="ignore", invalid="ignore"):
    inv_d = 1.0 / dirs
  for _ in range(max_steps):
    if len(alive) == 0:
      break
    p = origins[alive] + t[alive, None] * dirs[alive]
    v = np.rint(p)
    inside = np.all((v >= 0) & (v <= n - 1), axis=1)
    alive, p, v = alive[inside], p[inside], v[inside].astype(np.int64)
    if len(alive) == 0:
      break
    flat = (v[:, 0] * n + v[:, 1]) * n + v[:, 2]
    # where the ray leaves the current voxel's cube
    d = dirs[alive]
    bound = v + 0.5 * np.sign(d)
    with np.errstate(invalid="ignore"):
      te = np.where(d != 0, (bound - origins[alive]) * inv_d[alive], np.inf).min(axis=1)
    t_exit = np.maximum(te, t[alive]) + 1e-7
    cnt = counts[flat]
    near = cnt > 0
    step = lower_flat[flat] - np.linalg.norm(p - v, axis=1)
    jump = ~near & (step > 0.5)
    t[alive[jump]] += step[jump]
    walk = ~near & ~jump
    t[alive[walk]] = t_exit[walk]
    nb = np.flatnonzero(near)
    if len(nb):
      rays = alive[nb]
      c = cnt[nb]
      rr = np.repeat(np.arange(len(nb)), c)
      start = np.repeat(offsets[flat[nb]], c)
      local = np.arange(len(rr)) - np.repeat(np.cumsum(c) - c, c)
      tri = tri_ids[start + local]
      ray = rays[rr]
      th = geometry.ray_triangle(origins[ray], dirs[ray], table, tri)
      ok = (tri != source[ray]) & (th > MIN_HIT_VOXELS) & (th <= t_exit[nb][rr])
      best = np.full(len(nb), np.inf)
      np.minimum.at(best, rr[ok], th[ok])
      found = np.isfinite(best)
      hit_t[rays[found]] = best[found]
      t[rays[~found]] = t_exit[nb][~found]
      keep = np.ones(len(alive), bool)
      keep[nb[found]] = False
      alive = alive[keep]
  return hit_t


def shape_diameter(vertices: np.ndarray, faces: np.ndarray, samples: SurfaceSamples, *,
                   grid: Grid, distance: DistanceField, cfg: FeatureConfig
                   ) -> tuple[np.ndarray, str]:
  """The lsd channel (normalised units) and the name of the ray engine used."""
  engine = cfg.lsd_engine
  if engine == "auto":
    engine = "embree" if embree_available() else "builtin"
  elif engine == "embree" and not embree_available():
    raise InputError(None, "lsd_engine='embree' needs the embreex package (pip install embreex)")
  n = grid.resolution
  h = grid.voxel_size
  chosen = choose_samples(samples.voxel, cfg.lsd_samples_per_voxel, samples.rand[:, 1])
  if len(chosen) == 0:
    return np.zeros((n, n, n), np.float32), engine
  inward = -samples.normals[chosen]
  dirs = cone_directions(inward, rays=cfg.lsd_rays, cone_angle_deg=cfg.lsd_cone_angle_deg,
                         phase=np.where(samples.rand[chosen, 2] < 1, samples.rand[chosen, 2], 0))
  r = cfg.lsd_rays
  d = dirs.reshape(-1, 3)
  src_face = np.repeat(samples.face[chosen], r)
  if engine == "embree":
    eps = MIN_HIT_VOXELS * h
    o = np.repeat(samples.points[chosen], r, axis=0) + eps * d
    t = _cast_embree(vertices, faces, o, d) + eps
  else:
    tris_vox = grid.point_to_index(np.asarray(vertices, np.float64)[np.asarray(faces)])
    # every triangle that can touch a voxel's cube lies within √3/2 of its centre
    lists = geometry.band_triangle_lists(tris_vox, n=n, band=CUBE_RADIUS)
    o = np.repeat(grid.point_to_index(samples.points[chosen]), r, axis=0)
    t = _cast_builtin(tris_vox, o, d, src_face, n=n, lower=distance.lower_bound,
                      lists=lists) * h
  per_sample = robust_average(t.reshape(-1, r))
  valid = np.isfinite(per_sample)
  return voxel_mean(np.where(valid, per_sample, 0.0), samples.voxel[chosen], grid=grid,
                    valid=valid), engine
