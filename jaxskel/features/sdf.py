"""Signed distance on the grid.

Magnitude: exact point-to-triangle distances for every voxel centre within `band_voxels` of the
surface (jitted JAX kernels: small triangles over a fixed box of voxels, large ones over the
slab of voxels near their plane).  Further out, closest-point propagation: every voxel starts
from the foot point of its nearest band voxel (scipy's Euclidean distance transform), six
directional sweeps (Danielsson-style vector propagation) pass better foot points on, and the
voxel finally takes its exact distance to the triangle its foot point lies on.  The result is an
upper bound of the true distance that is exact wherever the propagated triangle is the nearest
one (planar faces, boxes) and otherwise off by a few hundredths of a voxel (measured: at most
0.09 voxels on a sphere and the real-dev meshes, against exact closest points).

Sign: ray voting that estimates the generalised winding number (Jacobson et al. 2013), which is
the average over all ray directions of the signed crossing count.  Along every lattice line of
the grid in a direction d, the signed crossings of the surface are counted (+1 leaving along the
face normal, -1 entering) by a scan-line pass, which gives every voxel centre on the line the
winding number seen along +d and -d.  The six axis rays come first; where they agree about the
side of 1/2 that is the answer (on closed, consistently oriented meshes, including overlapping
and nested components, every ray gives the exact winding number); where they disagree (holes,
open parts) the 26-direction Lebedev quadrature over axes and face and body diagonals decides.
The centre is inside when the estimate exceeds 1/2.  Beforehand duplicate faces are removed,
winding made consistent across each component's manifold edges, and inside-out closed
components flipped (`jaxskel.features.geometry`).  A crossing exactly on an edge or a vertex is
counted once, by a consistent tie rule (a symbolic perturbation of the ray), so no ray leaks
between two triangles.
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


def _line_crossings(q3: np.ndarray, faces: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    lines: np.ndarray | None = None, max_pairs: int = 1 << 22) -> np.ndarray:
  """Signed crossing histogram along the lattice lines parallel to the third axis of the
  (transformed) vertex coordinates q3.  Lines are the integer (u, v) in [lo, hi] of the first two
  axes; H[u, v, b] sums the crossing signs (+1 where the face normal has a positive third
  component) of the hits between lattice positions lo_w + b - 1 and lo_w + b.  With `lines` (a
  bool (nu, nv) mask) only those lines are traced."""
  nu, nv, nw = (hi - lo + 1).astype(np.int64)
  q = q3[:, :2] - lo[:2]
  depth = q3[:, 2] - lo[2]
  A, B, C = q[faces[:, 0]], q[faces[:, 1]], q[faces[:, 2]]
  area2 = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0])
  keep = area2 != 0
  sign = np.where(area2 > 0, 1, -1)[keep]
  f = faces[keep]
  swap = area2[keep] < 0  # make every projected triangle counter-clockwise
  tri = np.stack([f[:, 0], np.where(swap, f[:, 2], f[:, 1]), np.where(swap, f[:, 1], f[:, 2])], 1)
  qt = q[tri]
  blo = np.maximum(np.ceil(qt.min(axis=1)).astype(np.int64), 0)
  bhi = np.minimum(np.floor(qt.max(axis=1)).astype(np.int64), [nu - 1, nv - 1])
  cj, ck = np.maximum(bhi[:, 0] - blo[:, 0] + 1, 0), np.maximum(bhi[:, 1] - blo[:, 1] + 1, 0)
  if lines is not None:
    # only triangles whose lattice box holds a wanted line (2-D prefix sums)
    ps = np.zeros((nu + 1, nv + 1), np.int64)
    ps[1:, 1:] = np.cumsum(np.cumsum(lines, 0), 1)
    ok = (cj > 0) & (ck > 0)
    a0, b0 = blo[:, 0], blo[:, 1]
    a1, b1 = np.maximum(bhi[:, 0] + 1, a0), np.maximum(bhi[:, 1] + 1, b0)
    hits = ps[a1, b1] - ps[a0, b1] - ps[a1, b0] + ps[a0, b0]
    sel = ok & (hits > 0)
    tri, sign, blo, cj, ck = tri[sel], sign[sel], blo[sel], cj[sel], ck[sel]
  counts = cj * ck
  if lines is None:
    line_id = None
    hist = np.zeros(nu * nv * (nw + 1), np.int64)
  else:  # compact histogram: wanted lines only
    line_id = np.full((nu, nv), -1, np.int64)
    line_id[lines] = np.arange(int(lines.sum()))
    hist = np.zeros(int(lines.sum()) * (nw + 1), np.int64)
  cum = np.cumsum(counts)
  start = 0
  while start < len(tri):
    base = cum[start - 1] if start else 0
    stop = max(int(np.searchsorted(cum, base + max_pairs, side="right")), start + 1)
    c = counts[start:stop]
    t_idx = np.repeat(np.arange(start, stop), c)
    if len(t_idx):
      local = np.arange(len(t_idx)) - np.repeat(np.cumsum(c) - c, c)
      pj = blo[t_idx, 0] + local // ck[t_idx]
      pk = blo[t_idx, 1] + local % ck[t_idx]
      if lines is not None:
        want = lines[pj, pk]
        t_idx, pj, pk = t_idx[want], pj[want], pk[want]
      tv = tri[t_idx]
      e = []
      for s in range(3):
        P, Q = q[tv[:, s]], q[tv[:, (s + 1) % 3]]
        canon = _lex_less(P, Q)
        P0 = np.where(canon[:, None], P, Q)
        Q0 = np.where(canon[:, None], Q, P)
        ec = (Q0[:, 0] - P0[:, 0]) * (pk - P0[:, 1]) - (Q0[:, 1] - P0[:, 1]) * (pj - P0[:, 0])
        et = np.where(canon, ec, -ec)
        e.append((et, (et > 0) | ((et == 0) & canon)))
      inside = e[0][1] & e[1][1] & e[2][1]
      if inside.any():
        tv, ti, pj, pk = tv[inside], t_idx[inside], pj[inside], pk[inside]
        w0, w1, w2 = e[1][0][inside], e[2][0][inside], e[0][0][inside]  # opposite edges
        tot = w0 + w1 + w2
        tot = np.where(tot == 0, 1.0, tot)
        t = (w0 * depth[tv[:, 0]] + w1 * depth[tv[:, 1]] + w2 * depth[tv[:, 2]]) / tot
        b = np.clip(np.ceil(t), 0, nw).astype(np.int64)
        row = pj * nv + pk if line_id is None else line_id[pj, pk]
        np.add.at(hist, row * (nw + 1) + b, sign[ti])
    start = stop
  return hist.reshape(nu, nv, nw + 1) if line_id is None else (hist.reshape(-1, nw + 1), line_id)


# Lattice directions of the 26-point Lebedev rule (exact for spherical polynomials of degree 7)
# and, for each line family d, a unimodular matrix M with M d = e_z (lattice lines along d become
# lines along z).  Weights are per direction (+d and -d alike).
_FACE, _EDGE, _CORNER = 1 / 21, 4 / 105, 9 / 280
_FAMILIES = (
    ((1, 0, 0), ((0, 1, 0), (0, 0, 1), (1, 0, 0)), _FACE),
    ((0, 1, 0), ((0, 0, 1), (1, 0, 0), (0, 1, 0)), _FACE),
    ((0, 0, 1), ((1, 0, 0), (0, 1, 0), (0, 0, 1)), _FACE),
    ((1, 1, 0), ((1, -1, 0), (0, 0, 1), (0, 1, 0)), _EDGE),
    ((1, -1, 0), ((1, 1, 0), (0, 0, 1), (0, -1, 0)), _EDGE),
    ((1, 0, 1), ((1, 0, -1), (0, 1, 0), (0, 0, 1)), _EDGE),
    ((1, 0, -1), ((1, 0, 1), (0, 1, 0), (0, 0, -1)), _EDGE),
    ((0, 1, 1), ((1, 0, 0), (0, 1, -1), (0, 0, 1)), _EDGE),
    ((0, 1, -1), ((1, 0, 0), (0, 1, 1), (0, 0, -1)), _EDGE),
    ((1, 1, 1), ((1, 0, -1), (0, 1, -1), (0, 0, 1)), _CORNER),
    ((1, 1, -1), ((1, 0, 1), (0, 1, 1), (0, 0, -1)), _CORNER),
    ((1, -1, 1), ((1, 0, -1), (0, 1, 1), (0, 0, 1)), _CORNER),
    ((-1, 1, 1), ((1, 0, 1), (0, 1, -1), (0, 0, 1)), _CORNER),
)


def directional_winding(pv: np.ndarray, faces: np.ndarray, family: int, n: int,
                        voxels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
  """The winding numbers along the rays +d and -d of line family `family` from every voxel
  centre ((N, N, N) int arrays each), or only from `voxels` (K × 3 indices; then (K,) arrays):
  the signed count of the crossings ahead of the voxel, +1 where the ray leaves through a face
  (along its normal)."""
  d, rows, _ = _FAMILIES[family]
  M = np.asarray(rows, np.int64)
  assert np.array_equal(M @ np.asarray(d), [0, 0, 1])
  det = int(round(np.linalg.det(M)))
  corners = np.array([[a, b, c] for a in (0, n - 1) for b in (0, n - 1) for c in (0, n - 1)])
  cm = corners @ M.T
  lo, hi = cm.min(0), cm.max(0)
  if voxels is None:
    ijk = np.indices((n, n, n)).reshape(3, -1)
  else:
    ijk = np.asarray(voxels, np.int64).T
  uvw = M @ ijk - lo[:, None]
  lines = None
  if voxels is not None:
    lines = np.zeros((hi[0] - lo[0] + 1, hi[1] - lo[1] + 1), bool)
    lines[uvw[0], uvw[1]] = True
  if voxels is not None:
    hist, line_id = _line_crossings(pv @ M.T.astype(np.float64), faces, lo, hi, lines)
    cum = np.cumsum(hist * det, axis=-1)
    row = line_id[uvw[0], uvw[1]]
    c = cum[row, uvw[2]]
    return cum[row, -1] - c, -c
  hist = _line_crossings(pv @ M.T.astype(np.float64), faces, lo, hi) * det
  cum = np.cumsum(hist, axis=-1)
  total = cum[..., -1]
  if voxels is None and np.array_equal(np.abs(M).sum(0), [1, 1, 1]) and (M >= 0).all():
    # an axis family: the histogram is the grid, permuted
    perm = np.argmax(M, axis=1)  # row r of M picks voxel axis perm[r]
    inv = np.argsort(perm)
    minus = -np.transpose(cum[..., :n], inv)
    plus = np.transpose(total[..., None] - cum[..., :n], inv)
    return plus, minus
  c = cum[uvw[0], uvw[1], uvw[2]]
  minus = -c  # the -d ray crosses the hits before the voxel, against their sign
  plus = total[uvw[0], uvw[1]] - c
  return plus.reshape(n, n, n), minus.reshape(n, n, n)


def winding_vote(vertices: np.ndarray, faces: np.ndarray, *, grid: Grid) -> np.ndarray:
  """A generalised-winding-number estimate at every voxel centre ((N, N, N) float32, [x, y, z]):
  1 inside a closed outward-oriented surface, 0 outside.

  First the six axis rays; where they all agree on the side of 1/2 (everywhere for closed,
  consistently oriented meshes) their mean is the answer.  Where they do not, the estimate is
  the 26-direction Lebedev quadrature of the ray winding numbers (axes, face and body diagonals
  of the lattice), traced for those voxels only."""
  n = grid.resolution
  pv = grid.point_to_index(vertices)
  f = np.asarray(faces, np.int64)
  axis_counts = []
  for fam in range(3):
    axis_counts.extend(directional_winding(pv, f, fam, n))
  counts = np.stack(axis_counts)
  w = counts.mean(axis=0)
  yes = counts > 0.5
  disputed = yes.any(axis=0) & ~yes.all(axis=0)
  if disputed.any():
    vox = np.argwhere(disputed)
    sel = tuple(vox.T)
    est = counts[(slice(None),) + sel].sum(axis=0) * _FACE
    for fam in range(3, len(_FAMILIES)):
      plus, minus = directional_winding(pv, f, fam, n, voxels=vox)
      est = est + _FAMILIES[fam][2] * (plus + minus)
    w[sel] = est
  return w.astype(np.float32)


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
  nearest = np.where(band, tri, -1).astype(np.int32)
  band3 = band.reshape(shape)
  # closest points of the band voxels (float32 in voxel units: ~1e-5 voxels)
  table = geometry.triangle_table(tris)
  near = geometry.grid_to_triangles(table, nearest, n=n)
  # closest-point propagation: the nearest band voxel's foot point (EDT), refined by sweeps
  edt, inds = scipy.ndimage.distance_transform_edt(~band3, return_indices=True)
  src = np.ravel_multi_index(tuple(inds.reshape(3, -1)), shape)
  feet = np.empty((4, n ** 3), np.float32)
  feet[:3] = near[1:4, src]
  feet[3] = nearest[src]
  feet = geometry.sweep_closest_points(feet.reshape(4, n, n, n), n=n, rounds=sweep_rounds)
  # every voxel: exact distance to the triangle of its foot point (in the band: its nearest)
  prop = feet[3].reshape(-1).astype(np.int32)
  prop[bidx] = nearest[bidx]
  dist = geometry.grid_to_triangles(table, prop, n=n)[0].astype(np.float64)
  lower = np.maximum(edt.reshape(-1) - SQRT3_2, band_voxels)
  lower[bidx] = dist[bidx]
  return (dist.reshape(shape), band3, nearest.reshape(shape),
          lower.reshape(shape).astype(np.float32))


def signed_distance(vertices: np.ndarray, faces: np.ndarray, *, grid: Grid,
                    cfg: FeatureConfig) -> DistanceField:
  """The SDF channel for a cleaned, normalised mesh (see the module docstring)."""
  dist, band, nearest, lower = unsigned_distance(vertices, faces, grid=grid,
                                                 band_voxels=cfg.band_voxels)
  w = winding_vote(vertices, faces, grid=grid)
  inside = w > 0.5
  sdf = np.where(inside, -dist, dist) * grid.voxel_size
  return DistanceField(sdf.astype(np.float32), inside, w, band, nearest, lower)
