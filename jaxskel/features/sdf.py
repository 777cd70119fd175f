"""Signed distance on the grid.

Magnitude: exact point-to-triangle distances for every voxel centre within `band_voxels` of the
surface (a jitted JAX kernel over each triangle's neighbourhood box, large triangles split so the
boxes stay small); further out, closest-point propagation: each voxel takes the exact closest
surface point of its nearest band voxel (scipy's Euclidean distance transform gives that voxel)
and of that voxel's 26 neighbours, and measures its own distance to the nearest of them.  That is
an upper bound of the true distance, exact on planes, spheres seen from outside and the boxes
of the tests, and within ~1e-3 voxels on the real meshes (see BUILD_NOTES).

Sign: a six-direction generalised-winding-number vote.  Along every grid line parallel to x, y
and z, the signed crossings of the surface are counted (+1 leaving along the face normal, -1
entering), which gives, for each voxel centre, the winding number seen along the six rays +x, -x,
+y, -y, +z, -z.  The centre is inside when their mean exceeds 1/2.  On closed, consistently
oriented meshes, including several overlapping or nested components, all six agree and the
result is exact; a hole or an isolated flipped face corrupts only the rays through it, which the
vote outweighs.  Duplicate faces are removed and inside-out closed components flipped first
(`jaxskel.features.geometry`).  Crossings exactly on an edge or a vertex are counted once by a
consistent tie rule (a symbolic perturbation of the ray), so no ray leaks between two triangles.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.ndimage

from jaxskel.features import geometry
from jaxskel.features.volume import FeatureConfig, Grid

SQRT3_2 = float(np.sqrt(3.0) / 2)


class DistanceField(NamedTuple):
  """sdf: (N, N, N) float32 signed distance (normalised units, < 0 inside).
  inside: bool, voxel centre inside (the vote).  winding: float32, the mean of the six
  directional winding numbers.  band: bool, voxels whose distance is an exact point-triangle
  distance <= band_voxels.  nearest_face: int32, the nearest face of band voxels (-1 elsewhere).
  lower_bound: float32, a lower bound of the unsigned distance in voxel units (exact in the
  band), for sphere tracing."""

  sdf: np.ndarray
  inside: np.ndarray
  winding: np.ndarray
  band: np.ndarray
  nearest_face: np.ndarray
  lower_bound: np.ndarray


def _lex_less(p, q):
  return (p[..., 0] < q[..., 0]) | ((p[..., 0] == q[..., 0]) & (p[..., 1] < q[..., 1]))


def _axis_crossings(pv: np.ndarray, faces: np.ndarray, axis: int, n: int,
                    max_pairs: int = 1 << 22) -> np.ndarray:
  """Signed crossing histogram along grid lines parallel to `axis`: H[j, k, b] is the sum of the
  crossing signs of the hits between voxel centres b-1 and b on line (j, k)."""
  ax_b, ax_c = (axis + 1) % 3, (axis + 2) % 3
  q = pv[:, [ax_b, ax_c]]
  depth = pv[:, axis]
  A, B, C = q[faces[:, 0]], q[faces[:, 1]], q[faces[:, 2]]
  area2 = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0])
  keep = area2 != 0
  sign = np.where(area2 > 0, 1, -1)[keep]
  f = faces[keep]
  # counter-clockwise order in the (b, c) plane
  swap = area2[keep] < 0
  i0, i1, i2 = f[:, 0], np.where(swap, f[:, 2], f[:, 1]), np.where(swap, f[:, 1], f[:, 2])
  tri = np.stack([i0, i1, i2], 1)
  lo = np.maximum(np.ceil(q[tri].min(axis=1)).astype(np.int64), 0)
  hi = np.minimum(np.floor(q[tri].max(axis=1)).astype(np.int64), n - 1)
  nj, nk = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
  counts = nj * nk
  hist = np.zeros(n * n * (n + 1), np.int64)
  cum = np.cumsum(counts)
  start = 0
  while start < len(tri):
    # a chunk of triangles with at most max_pairs candidate lattice points (at least one triangle)
    base = cum[start - 1] if start else 0
    stop = max(int(np.searchsorted(cum, base + max_pairs, side="right")), start + 1)
    c = counts[start:stop]
    t_idx = np.repeat(np.arange(start, stop), c)
    if len(t_idx):
      local = np.arange(len(t_idx)) - np.repeat(np.cumsum(c) - c, c)
      pj = lo[t_idx, 0] + local // nk[t_idx]
      pk = lo[t_idx, 1] + local % nk[t_idx]
      p = np.stack([pj, pk], 1).astype(np.float64)
      tv = tri[t_idx]
      e = []
      for s in range(3):
        P, Q = q[tv[:, s]], q[tv[:, (s + 1) % 3]]
        canon = _lex_less(P, Q)
        P0 = np.where(canon[:, None], P, Q)
        Q0 = np.where(canon[:, None], Q, P)
        ec = (Q0[:, 0] - P0[:, 0]) * (p[:, 1] - P0[:, 1]) - (Q0[:, 1] - P0[:, 1]) * (p[:, 0] - P0[:, 0])
        et = np.where(canon, ec, -ec)
        e.append((et, (et > 0) | ((et == 0) & canon)))
      inside = e[0][1] & e[1][1] & e[2][1]
      if inside.any():
        tv, ti, pj, pk = tv[inside], t_idx[inside], pj[inside], pk[inside]
        # barycentric weights: the edge function of the opposite edge
        w0, w1, w2 = e[1][0][inside], e[2][0][inside], e[0][0][inside]
        tot = w0 + w1 + w2
        tot = np.where(tot == 0, 1.0, tot)
        t = (w0 * depth[tv[:, 0]] + w1 * depth[tv[:, 1]] + w2 * depth[tv[:, 2]]) / tot
        b = np.clip(np.ceil(t), 0, n).astype(np.int64)
        np.add.at(hist, (pj * n + pk) * (n + 1) + b, sign[ti])
    start = stop
  return hist.reshape(n, n, n + 1)


def winding_vote(vertices: np.ndarray, faces: np.ndarray, *, grid: Grid) -> np.ndarray:
  """Mean of the winding numbers along the six axis rays from every voxel centre
  ((N, N, N) float32, [x, y, z]).  1 inside a closed outward-oriented surface, 0 outside."""
  n = grid.resolution
  pv = grid.point_to_index(vertices)
  f = np.asarray(faces, np.int64)
  total = np.zeros((n, n, n), np.float64)
  back = {0: (2, 0, 1), 1: (1, 2, 0), 2: (0, 1, 2)}
  for axis in range(3):
    hist = _axis_crossings(pv, f, axis, n)
    cum = np.cumsum(hist, axis=-1)[..., :n]
    both = hist.sum(axis=-1, keepdims=True) - 2 * cum  # (+axis ray) + (-axis ray)
    total += np.transpose(both, back[axis])
  return (total / 6.0).astype(np.float32)


def unsigned_distance(vertices: np.ndarray, faces: np.ndarray, *, grid: Grid, band_voxels: float,
                      sweep_rounds: int = 1
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """Unsigned distance in voxel units ((N, N, N) float64), the band mask, the nearest face of
  band voxels (int32, -1 elsewhere) and a lower bound of the distance (float32, voxel units)."""
  n = grid.resolution
  shape = (n, n, n)
  pv = grid.point_to_index(vertices)
  tris = pv[np.asarray(faces, np.int64)]
  d2, tri = geometry.band_distances(tris, n=n, band=band_voxels)
  band = d2 <= band_voxels ** 2
  bidx = np.flatnonzero(band)
  nearest = np.where(band, tri, -1).astype(np.int32).reshape(shape)
  band3 = band.reshape(shape)
  # exact closest points of the band voxels (float64)
  centres = np.stack(np.unravel_index(bidx, shape), 1).astype(np.float64)
  cp = geometry.closest_points(centres, tris[tri[bidx]])
  # closest-point propagation: nearest band voxel's foot point (EDT), refined by sweeps
  edt, inds = scipy.ndimage.distance_transform_edt(~band3, return_indices=True)
  lookup = np.zeros(n ** 3, np.int64)
  lookup[bidx] = np.arange(len(bidx))
  src = lookup[np.ravel_multi_index(tuple(inds.reshape(3, -1)), shape)]
  feet = np.empty((4, n ** 3), np.float32)
  feet[:3] = cp[src].T
  feet[3] = tri[bidx][src]
  feet = geometry.sweep_closest_points(feet.reshape(4, n, n, n), n=n, rounds=sweep_rounds)
  # each voxel outside the band: exact distance to the triangle its foot point came from
  out = np.flatnonzero(~band)
  src_tri = feet[3].reshape(-1)[out].astype(np.int64)
  oc = np.stack(np.unravel_index(out, shape), 1).astype(np.float64)
  dist = np.empty(n ** 3)
  dist[out] = np.linalg.norm(oc - geometry.closest_points(oc, tris[src_tri]), axis=1)
  dist[bidx] = np.linalg.norm(centres - cp, axis=1)
  lower = np.maximum(edt.reshape(-1) - SQRT3_2, band_voxels)
  lower[bidx] = dist[bidx]
  return dist.reshape(shape), band3, nearest, lower.reshape(shape).astype(np.float32)


def signed_distance(vertices: np.ndarray, faces: np.ndarray, *, grid: Grid,
                    cfg: FeatureConfig) -> DistanceField:
  """The SDF channel for a cleaned, normalised mesh (see the module docstring)."""
  dist, band, nearest, lower = unsigned_distance(vertices, faces, grid=grid,
                                                 band_voxels=cfg.band_voxels)
  w = winding_vote(vertices, faces, grid=grid)
  inside = w > 0.5
  sdf = np.where(inside, -dist, dist) * grid.voxel_size
  return DistanceField(sdf.astype(np.float32), inside, w, band, nearest, lower)
