"""Geometric kernels shared by the channels: mesh clean-up for feature extraction, triangle
subdivision, point-triangle distances (a jitted JAX kernel), ray-triangle tests, tangent frames."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from jaxskel import aot


def dedupe_faces(faces: np.ndarray) -> np.ndarray:
  """Drops faces that repeat another face's vertex set (either orientation), keeping the first."""
  f = np.asarray(faces, np.int64)
  if len(f) == 0:
    return f
  s = np.sort(f, axis=1)
  m = int(f.max()) + 1
  key = (s[:, 0] * m + s[:, 1]) * m + s[:, 2] if m < 2 ** 21 else None
  if key is None:
    _, first = np.unique(s, axis=0, return_index=True)
  else:
    _, first = np.unique(key, return_index=True)
  return f[np.sort(first)]


def _edge_keys(pairs: np.ndarray, num_vertices: int) -> np.ndarray:
  """One int64 per undirected edge (vertex pairs, either order)."""
  lo, hi = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
  return lo * num_vertices + hi


def edge_face_counts(faces: np.ndarray, num_vertices: int) -> np.ndarray:
  """For every half-edge, in the order of ``concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2,
  0]]])`` (3F,), how many half-edges of the mesh lie on its undirected edge (1: a boundary
  edge, 2: a manifold one)."""
  f = np.asarray(faces, np.int64)
  edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
  _, inv, counts = np.unique(_edge_keys(edges, num_vertices), return_inverse=True,
                             return_counts=True)
  return counts[inv.reshape(-1)]


def face_components(faces: np.ndarray, num_vertices: int) -> np.ndarray:
  """Connected component of each face (faces that share a vertex are connected)."""
  f = np.asarray(faces, np.int64)
  m = len(f)
  rows = np.repeat(np.arange(m), 3)
  graph = scipy.sparse.coo_matrix((np.ones(3 * m, np.int8), (rows, f.reshape(-1))),
                                  shape=(m, num_vertices)).tocsr()
  # faces × vertices bipartite graph: components of faces through shared vertices
  adj = scipy.sparse.bmat([[None, graph], [graph.T, None]], format="csr")
  _, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
  _, comp = np.unique(labels[:m], return_inverse=True)
  return comp.reshape(-1)


def make_winding_consistent(faces: np.ndarray) -> tuple[np.ndarray, int]:
  """Flips faces so that every manifold edge (shared by exactly two faces) is traversed in
  opposite directions by its two faces, keeping in each orientable patch the orientation that
  most of its faces already have.  Non-orientable patches are left alone.

  A graph on (face, flipped?) pairs links the states that agree across each manifold edge; its
  connected components come in mirror pairs, one per patch, and the larger-by-unflipped-faces
  member of each pair is kept.  Returns (faces, number of faces flipped)."""
  f = np.asarray(faces, np.int64)
  m = len(f)
  directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
  owner = np.tile(np.arange(m), 3)
  nv = int(f.max()) + 1 if m else 1
  _, inv, counts = np.unique(_edge_keys(directed, nv), return_inverse=True, return_counts=True)
  inv = inv.reshape(-1)
  manifold = counts[inv] == 2
  order = np.argsort(inv, kind="stable")
  order = order[manifold[order]]
  a, b = order[0::2], order[1::2]  # the two half-edges of each manifold edge
  fa, fb = owner[a], owner[b]
  same_dir = directed[a, 0] == directed[b, 0]  # same direction: inconsistent
  ok = fa != fb
  fa, fb, same_dir = fa[ok], fb[ok], same_dir[ok]
  # node 2i: face i as is; node 2i + 1: face i flipped
  src = np.concatenate([2 * fa, 2 * fa + 1])
  dst = np.concatenate([2 * fb + same_dir, 2 * fb + 1 - same_dir])
  g = scipy.sparse.coo_matrix((np.ones(len(src), np.int8), (src, dst)), shape=(2 * m, 2 * m))
  _, labels = scipy.sparse.csgraph.connected_components(g, directed=False)
  l0, l1 = labels[0::2], labels[1::2]
  keep_count = np.bincount(l0, minlength=labels.max() + 1)
  score0 = keep_count[l0] * (2 * m + 1) - l0
  score1 = keep_count[l1] * (2 * m + 1) - l1
  flip = (l0 != l1) & (score1 > score0)
  out = f.copy()
  out[flip] = out[flip][:, ::-1]
  return out, int(flip.sum())


def orient_closed_components(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
  """Flips every closed component (each edge in exactly two of its faces) whose signed volume is
  negative, i.e. that is inside out.  Open components are left alone: their volume has no sign.

  Returns (faces, number of components flipped).  A closed inner shell meant as a cavity is
  flipped too: the features treat every closed component as solid.
  """
  v = np.asarray(vertices, np.float64)
  f = np.asarray(faces, np.int64)
  comp = face_components(f, len(v))
  ncomp = int(comp.max()) + 1
  ecomp = np.tile(comp, 3)
  edge_ok = edge_face_counts(f, len(v)) == 2
  closed = np.bincount(ecomp, weights=~edge_ok, minlength=ncomp) == 0
  centre = v.mean(0)
  a, b, c = (v[f[:, i]] - centre for i in range(3))
  vol = np.bincount(comp, weights=np.einsum("ij,ij->i", a, np.cross(b, c)), minlength=ncomp)
  flip = closed & (vol < 0)
  if not flip.any():
    return f, 0
  out = f.copy()
  sel = flip[comp]
  out[sel] = out[sel][:, ::-1]
  return out, int(flip.sum())


def subdivide_to_edge(tris: np.ndarray, ids: np.ndarray, max_edge: float,
                      max_levels: int = 64) -> tuple[np.ndarray, np.ndarray]:
  """Splits triangles (T × 3 × 3) by longest-edge bisection until no edge is longer than
  `max_edge` (slivers get O(length) pieces, not O(length²)).  Returns the pieces and, for each,
  the index of the triangle it came from.  The pieces cover the original triangles, so
  distances to them are distances to the mesh."""
  done_t, done_i = [], []
  t, i = np.asarray(tris), np.asarray(ids)
  for _ in range(max_levels):
    e = np.linalg.norm(t - t[:, [1, 2, 0]], axis=2)  # edge s: vertex s -> s + 1
    small = e.max(axis=1) <= max_edge
    done_t.append(t[small])
    done_i.append(i[small])
    t, i, e = t[~small], i[~small], e[~small]
    if len(t) == 0:
      break
    s = np.argmax(e, axis=1)  # rotate so that the longest edge is v0 -> v1
    rot = (np.arange(3)[None, :] + s[:, None]) % 3
    t = np.take_along_axis(t, rot[:, :, None], axis=1)
    m = (t[:, 0] + t[:, 1]) / 2
    t = np.concatenate([np.stack([t[:, 0], m, t[:, 2]], 1), np.stack([m, t[:, 1], t[:, 2]], 1)])
    i = np.tile(i, 2)
  done_t.append(t)
  done_i.append(i)
  return np.concatenate(done_t), np.concatenate(done_i)


def closest_point_triangle(p, a, b, c, xp=jnp):
  """Closest points on triangles (a, b, c) to points p, Ericson's Voronoi-region tests.

  Structure of arrays: p, a, b, c are each a 3-tuple (x, y, z) of broadcasting arrays (XLA
  vectorises this layout ~10x better than a trailing axis of 3).  `xp` is jax.numpy or numpy.
  Returns the closest point as a 3-tuple.
  """
  sub = lambda u, v: (u[0] - v[0], u[1] - v[1], u[2] - v[2])
  dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
  ab, ac = sub(b, a), sub(c, a)
  ap, bp, cp = sub(p, a), sub(p, b), sub(p, c)
  d1, d2 = dot(ab, ap), dot(ac, ap)
  d3, d4 = dot(ab, bp), dot(ac, bp)
  d5, d6 = dot(ab, cp), dot(ac, cp)
  va = d3 * d6 - d5 * d4
  vb = d5 * d2 - d1 * d6
  vc = d1 * d4 - d3 * d2

  def safe(x):
    return xp.where(x == 0, 1, x)

  # the closest point is a + s·ab + t·ac; regions from lowest to highest priority, so that
  # the result follows Ericson's order of tests (a, b, ab, c, ac, bc, face)
  denom = safe(va + vb + vc)
  s, t = vb / denom, vc / denom  # face interior
  t_bc = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
  m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)  # edge bc
  s, t = xp.where(m, 1 - t_bc, s), xp.where(m, t_bc, t)
  t_ac = d2 / safe(d2 - d6)
  m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)  # edge ac
  s, t = xp.where(m, 0, s), xp.where(m, t_ac, t)
  m = (d6 >= 0) & (d5 <= d6)  # vertex c
  s, t = xp.where(m, 0, s), xp.where(m, 1, t)
  t_ab = d1 / safe(d1 - d3)
  m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)  # edge ab
  s, t = xp.where(m, t_ab, s), xp.where(m, 0, t)
  m = (d3 >= 0) & (d4 <= d3)  # vertex b
  s, t = xp.where(m, 1, s), xp.where(m, 0, t)
  m = (d1 <= 0) & (d2 <= 0)  # vertex a
  s, t = xp.where(m, 0, s), xp.where(m, 0, t)
  return tuple(a[i] + s * ab[i] + t * ac[i] for i in range(3))


def closest_points(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
  """numpy: closest points (M × 3) on triangles tris (M × 3 × 3) to points (M × 3)."""
  p = tuple(points[:, i] for i in range(3))
  a, b, c = (tuple(tris[:, j, i] for i in range(3)) for j in range(3))
  return np.stack(closest_point_triangle(p, a, b, c, xp=np), axis=1)


@functools.lru_cache(maxsize=None)
def _box_offsets(k: int) -> np.ndarray:
  r = np.arange(k, dtype=np.int32)
  return np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


def _box_distances(tris, lo, ids, *, k, n, band):
  """For each triangle of a chunk (C × 3 × 3, voxel units), the k³ voxel centres from `lo`:
  their indices (3 arrays C × k³), squared distances to the triangle, and whether each voxel is
  in the grid and within `band` voxels of a real (non-padding) triangle."""
  off = _box_offsets(k)
  idx = tuple(lo[:, i:i + 1] + off[None, :, i] for i in range(3))  # (C, k³) each
  ok = (ids[:, None] >= 0)
  for x in idx:
    ok = ok & (x >= 0) & (x < n)
  p = tuple(x.astype(jnp.float32) for x in idx)
  a, b, c = (tuple(tris[:, j, i:i + 1] for i in range(3)) for j in range(3))
  q = closest_point_triangle(p, a, b, c)
  d2 = (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2
  return idx, d2, ok & (d2 <= band * band)


@aot.jit(static_argnames=("k", "n", "band"))
def _band_chunk(tris, lo, ids, best_d2, best_id, *, k, n, band):
  """One chunk of the narrow band: returns the running (min squared distance, argmin triangle)
  per voxel."""
  idx, d2, ok = _box_distances(tris, lo, ids, k=k, n=n, band=band)
  d2, ok = d2.reshape(-1), ok.reshape(-1)
  flat = jnp.where(ok, ((idx[0] * n + idx[1]) * n + idx[2]).reshape(-1), n ** 3)
  tid = jnp.broadcast_to(ids[:, None], idx[0].shape).reshape(-1)
  cmin = jnp.full(n ** 3, jnp.inf, jnp.float32).at[flat].min(d2, mode="drop")
  big = jnp.iinfo(jnp.int32).max
  cand = jnp.where(d2 <= cmin[jnp.minimum(flat, n ** 3 - 1)], tid, big)
  carg = jnp.full(n ** 3, big, jnp.int32).at[flat].min(cand, mode="drop")
  better = cmin < best_d2
  return jnp.where(better, cmin, best_d2), jnp.where(better, carg, best_id)


@aot.jit(static_argnames=("n", "band"))
def _band_pairs(tris, vox, best_d2, best_id, *, n, band):
  """Explicit (voxel, triangle) pairs: tris (9, P) corners, vox (4, P) int32: voxel x, y, z and
  the triangle id (-1 = padding).  Same running (min, argmin) update as `_band_chunk`."""
  p = tuple(vox[i].astype(jnp.float32) for i in range(3))
  a, b, c = (tuple(tris[3 * j + k] for k in range(3)) for j in range(3))
  q = closest_point_triangle(p, a, b, c)
  d2 = (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2
  ok = (vox[3] >= 0) & (d2 <= band * band)
  for i in range(3):
    ok = ok & (vox[i] >= 0) & (vox[i] < n)
  flat = jnp.where(ok, (vox[0] * n + vox[1]) * n + vox[2], n ** 3)
  cmin = jnp.full(n ** 3, jnp.inf, jnp.float32).at[flat].min(d2, mode="drop")
  big = jnp.iinfo(jnp.int32).max
  cand = jnp.where(d2 <= cmin[jnp.minimum(flat, n ** 3 - 1)], vox[3], big)
  carg = jnp.full(n ** 3, big, jnp.int32).at[flat].min(cand, mode="drop")
  better = cmin < best_d2
  return jnp.where(better, cmin, best_d2), jnp.where(better, carg, best_id)


def slab_pairs(tris_vox: np.ndarray, ids: np.ndarray, *, n: int, band: float,
               max_pairs: int = 1 << 20):
  """Yields (voxel (P × 3) int64, triangle id (P,)) chunks: for each triangle, the voxel centres
  within `band` of its plane above its bounding box grown by `band` (along the normal's
  dominant axis), a superset of the voxels within `band` of the triangle.  For large triangles
  this is far smaller than boxes around subdivided pieces."""
  t = np.asarray(tris_vox, np.float64)
  nrm = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
  nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
  w_ax = np.argmax(np.abs(nrm), axis=1)
  u_ax, v_ax = (w_ax + 1) % 3, (w_ax + 2) % 3
  r = np.arange(len(t))
  lo = np.maximum(np.ceil(t.min(axis=1) - band), 0).astype(np.int64)
  hi = np.minimum(np.floor(t.max(axis=1) + band), n - 1).astype(np.int64)
  nu = np.maximum(hi[r, u_ax] - lo[r, u_ax] + 1, 0)
  nv = np.maximum(hi[r, v_ax] - lo[r, v_ax] + 1, 0)
  nw_abs = np.abs(nrm[r, w_ax])
  half = band / nw_abs  # half-thickness of the slab along w
  depth = (np.floor(2 * half) + 1).astype(np.int64) + 1
  per_tri = nu * nv * depth
  cum = np.cumsum(per_tri)
  start = 0
  while start < len(t):
    base = cum[start - 1] if start else 0
    stop = max(int(np.searchsorted(cum, base + max_pairs, side="right")), start + 1)
    cols = nu[start:stop] * nv[start:stop]
    ti = np.repeat(np.arange(start, stop), cols)
    if len(ti):
      local = np.arange(len(ti)) - np.repeat(np.cumsum(cols) - cols, cols)
      cu = lo[ti, u_ax[ti]] + local // nv[ti]
      cv = lo[ti, v_ax[ti]] + local % nv[ti]
      # plane: n · (x - a) = 0  ->  w at column (cu, cv)
      a = t[ti, 0]
      nt = nrm[ti]
      wu, wv, ww = (np.take_along_axis(nt, ax[ti][:, None], 1)[:, 0]
                    for ax in (u_ax, v_ax, w_ax))
      au, av, aw = (np.take_along_axis(a, ax[ti][:, None], 1)[:, 0]
                    for ax in (u_ax, v_ax, w_ax))
      w_plane = aw - (wu * (cu - au) + wv * (cv - av)) / ww
      w0 = np.ceil(w_plane - half[ti]).astype(np.int64)
      w0 = np.maximum(w0, lo[ti, w_ax[ti]])
      dep = depth[ti]
      tj = np.repeat(np.arange(len(ti)), dep)
      k = np.arange(len(tj)) - np.repeat(np.cumsum(dep) - dep, dep)
      w = w0[tj] + k
      keep = w <= hi[ti[tj], w_ax[ti[tj]]]
      tj, w = tj[keep], w[keep]
      vox = np.empty((len(tj), 3), np.int64)
      tt = ti[tj]
      vox[np.arange(len(tj)), u_ax[tt]] = cu[tj]
      vox[np.arange(len(tj)), v_ax[tt]] = cv[tj]
      vox[np.arange(len(tj)), w_ax[tt]] = w
      yield vox, ids[tt]
    start = stop


def band_distances(tris_vox: np.ndarray, *, n: int, band: float, small_extent: float = 0.999,
                   chunk: int = 4096, pair_chunk: int = 1 << 18) -> tuple[np.ndarray, np.ndarray]:
  """Exact squared distances (voxel units) from voxel centres to the nearest triangle, for every
  voxel within `band` voxels of the surface, and that triangle's index.

  tris_vox: T × 3 × 3 triangle corners in voxel coordinates (voxel centres at integers).
  Triangles whose bounding box is under a voxel wide get a fixed box of voxels (one jitted
  kernel over many triangles); larger ones their slab of voxels near their plane
  (`slab_pairs`).  Returns (d2, tri) of shape (n³,): d2 is exact where d2 <= band², inf
  elsewhere; tri is the nearest triangle's index (int32) where d2 is finite.
  """
  t = np.asarray(tris_vox, np.float64)
  ids = np.arange(len(t), dtype=np.int32)
  extent = (t.max(axis=1) - t.min(axis=1)).max(axis=1)
  small = extent <= small_extent
  # numpy in and out of every chunk: one program for every call (a jax array passed back in
  # would make its second call compile another).
  best_d2 = np.full(n ** 3, np.inf, np.float32)
  best_id = np.full(n ** 3, -1, np.int32)
  st, sid = t[small].astype(np.float32), ids[small]
  k = int(np.floor(small_extent + 2 * band)) + 1
  lo = np.ceil(st.min(axis=1) - band).astype(np.int32) if len(st) else np.zeros((0, 3), np.int32)
  for s in range(0, len(st), chunk):
    e = min(s + chunk, len(st))
    tri_c = np.zeros((chunk, 3, 3), np.float32)
    lo_c = np.zeros((chunk, 3), np.int32)
    id_c = np.full(chunk, -1, np.int32)
    tri_c[: e - s], lo_c[: e - s], id_c[: e - s] = st[s:e], lo[s:e], sid[s:e]
    best_d2, best_id = (np.asarray(x) for x in _band_chunk(tri_c, lo_c, id_c, best_d2, best_id,
                                                           k=k, n=n, band=float(band)))
  big = ~small
  if big.any():
    table = triangle_table(t)
    for vox, tid in slab_pairs(t[big], ids[big], n=n, band=band, max_pairs=pair_chunk):
      for s in range(0, len(tid), pair_chunk):
        e = min(s + pair_chunk, len(tid))
        vx = np.full((4, pair_chunk), -1, np.int32)
        vx[:3, : e - s] = vox[s:e].T
        vx[3, : e - s] = tid[s:e]
        tr = np.zeros((9, pair_chunk), np.float32)
        tr[:, : e - s] = np.take(table, tid[s:e], axis=1)
        best_d2, best_id = (np.asarray(x) for x in _band_pairs(tr, vx, best_d2, best_id, n=n,
                                                               band=float(band)))
  return np.asarray(best_d2), np.asarray(best_id)


def orthonormal_frames(n: np.ndarray, xp=np):
  """Two unit tangents (t1, t2) completing unit normals n (... × 3) to right-handed frames
  (Duff et al. 2017, branchless)."""
  x, y, z = n[..., 0], n[..., 1], n[..., 2]
  sign = xp.where(z >= 0, 1.0, -1.0)
  a = -1.0 / (sign + z)
  b = x * y * a
  t1 = xp.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=-1)
  t2 = xp.stack([b, sign + y * y * a, -y], axis=-1)
  return t1, t2


class TriangleTable:
  """Per-triangle corner a and edges e1 = b - a, e2 = c - a as separate float64 columns, for
  fast gathers in `ray_triangle`."""

  def __init__(self, tris: np.ndarray):
    t = np.asarray(tris, np.float64)
    self.a = [np.ascontiguousarray(t[:, 0, i]) for i in range(3)]
    self.e1 = [np.ascontiguousarray(t[:, 1, i] - t[:, 0, i]) for i in range(3)]
    self.e2 = [np.ascontiguousarray(t[:, 2, i] - t[:, 0, i]) for i in range(3)]


def ray_triangle(origins: np.ndarray, dirs: np.ndarray, table: TriangleTable, tri: np.ndarray,
                 eps: float = 1e-9) -> np.ndarray:
  """Möller-Trumbore in float64: distance t along each ray (origins, dirs: M × 3) to triangle
  `tri` (M,) of `table`; inf where it misses or t <= 0.  Triangles are closed and widened by
  `eps` in barycentric terms, so that a ray through a shared edge or vertex hits at least one of
  the triangles there (a double hit is harmless to a first-hit query).  Works in cache-sized
  blocks (numpy temporaries of a few million elements are memory-bound)."""
  block = 1 << 15
  if len(tri) > block:
    return np.concatenate([ray_triangle(origins[s:s + block], dirs[s:s + block], table,
                                        tri[s:s + block], eps)
                           for s in range(0, len(tri), block)])
  ox, oy, oz = origins[:, 0], origins[:, 1], origins[:, 2]
  dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
  e1x, e1y, e1z = (c[tri] for c in table.e1)
  e2x, e2y, e2z = (c[tri] for c in table.e2)
  px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
  det = e1x * px + e1y * py + e1z * pz
  ok = det != 0
  inv = 1.0 / np.where(ok, det, 1.0)
  tx, ty, tz = (o - c[tri] for o, c in zip((ox, oy, oz), table.a))
  u = (tx * px + ty * py + tz * pz) * inv
  qx, qy, qz = ty * e1z - tz * e1y, tz * e1x - tx * e1z, tx * e1y - ty * e1x
  v = (dx * qx + dy * qy + dz * qz) * inv
  t = (e2x * qx + e2y * qy + e2z * qz) * inv
  hit = ok & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t > 0)
  return np.where(hit, t, np.inf)


@aot.jit(static_argnames=("n",))
def _sweep_x(feet, *, n: int):
  """Closest-point sweeps along +x then -x: every voxel takes the best of its own foot point and
  those of the 9 voxels of the previous x slice (3 × 3 around it).  feet: (4, N, N, N),
  channels x, y, z (voxel units) and the source triangle (carried along)."""
  jj, kk = jnp.meshgrid(jnp.arange(n, dtype=jnp.float32), jnp.arange(n, dtype=jnp.float32),
                        indexing="ij")

  def step(prev, inp):
    cur, i = inp
    i = i.astype(jnp.float32)
    bd = (cur[0] - i) ** 2 + (cur[1] - jj) ** 2 + (cur[2] - kk) ** 2
    best = cur
    padded = jnp.pad(prev, ((0, 0), (1, 1), (1, 1)), constant_values=jnp.inf)
    for dj in range(3):
      for dk in range(3):
        cand = padded[:, dj:dj + n, dk:dk + n]
        d = (cand[0] - i) ** 2 + (cand[1] - jj) ** 2 + (cand[2] - kk) ** 2
        better = d < bd
        best = jnp.where(better[None], cand, best)
        bd = jnp.where(better, d, bd)
    return best, best

  init = jnp.full((4, n, n), jnp.inf, jnp.float32)
  xs = (jnp.moveaxis(feet, 1, 0), jnp.arange(n))
  _, out = jax.lax.scan(step, init, xs)
  _, out = jax.lax.scan(step, init, (out, jnp.arange(n)), reverse=True)
  return jnp.moveaxis(out, 0, 1)


def sweep_closest_points(feet: np.ndarray, *, n: int, rounds: int = 1) -> np.ndarray:
  """Refines per-voxel closest surface points by `rounds` of six directional sweeps (vector
  propagation in the manner of Danielsson's EDT).  feet: (4, N, N, N) float32: x, y, z of the
  foot point in voxel units (inf = unknown) and its triangle index.  One compiled function
  sweeps x both ways; the volume is permuted so that each axis takes its turn as x."""
  f = np.asarray(feet, np.float32)
  for _ in range(rounds):
    for axis in range(3):
      perm = [axis] + [a for a in range(3) if a != axis]
      inv = list(np.argsort(perm))
      g = np.ascontiguousarray(np.transpose(f, [0] + [1 + a for a in perm])[perm + [3]])
      g = np.asarray(_sweep_x(g, n=n))
      f = np.ascontiguousarray(np.transpose(g[inv + [3]], [0] + [1 + a for a in inv]))
  return f


@aot.jit(static_argnames=("k", "n", "band"))
def _pair_chunk(tris, lo, ids, *, k, n, band):
  """(flat voxel index or n³, triangle id) of the pairs of a chunk within `band` voxels."""
  idx, _, ok = _box_distances(tris, lo, ids, k=k, n=n, band=band)
  flat = jnp.where(ok, (idx[0] * n + idx[1]) * n + idx[2], n ** 3)
  return flat.reshape(-1), jnp.broadcast_to(ids[:, None], flat.shape).reshape(-1)


def band_triangle_lists(tris_vox: np.ndarray, *, n: int, band: float,
                        small_extent: float = 0.999, chunk: int = 4096
                        ) -> tuple[np.ndarray, np.ndarray]:
  """For every voxel, the triangles within `band` voxels of its centre, as CSR
  (offsets (n³ + 1,), triangle ids).  Used by the built-in ray caster."""
  t = np.asarray(tris_vox, np.float64)
  ids = np.arange(len(t), dtype=np.int32)
  extent = (t.max(axis=1) - t.min(axis=1)).max(axis=1)
  small = extent <= small_extent
  st, sid = t[small].astype(np.float32), ids[small]
  k = int(np.floor(small_extent + 2 * band)) + 1
  lo = np.ceil(st.min(axis=1) - band).astype(np.int32) if len(st) else np.zeros((0, 3), np.int32)
  keys = [np.zeros(0, np.int64)]
  for s in range(0, len(st), chunk):
    e = min(s + chunk, len(st))
    tri_c = np.zeros((chunk, 3, 3), np.float32)
    lo_c = np.zeros((chunk, 3), np.int32)
    id_c = np.full(chunk, -1, np.int32)
    tri_c[: e - s], lo_c[: e - s], id_c[: e - s] = st[s:e], lo[s:e], sid[s:e]
    flat, tid = (np.asarray(x) for x in _pair_chunk(tri_c, lo_c, id_c, k=k, n=n,
                                                    band=float(band)))
    sel = flat < n ** 3
    keys.append(flat[sel].astype(np.int64) * len(t) + tid[sel])
  if (~small).any():
    for vox, tid in slab_pairs(t[~small], ids[~small], n=n, band=band):
      ok = np.all((vox >= 0) & (vox < n), axis=1)
      vox, tid = vox[ok], tid[ok]
      q = closest_points(vox.astype(np.float64), t[tid])
      near = np.sum((q - vox) ** 2, axis=1) <= band * band
      flat = (vox[near, 0] * n + vox[near, 1]) * n + vox[near, 2]
      keys.append(flat * len(t) + tid[near])
  key = np.unique(np.concatenate(keys))
  vox, tri = key // len(t), (key % len(t)).astype(np.int32)
  offsets = np.searchsorted(vox, np.arange(n ** 3 + 1))
  return offsets, tri


@aot.jit(static_argnames=("n",))
def _grid_to_triangles(tris, *, n: int):
  """For every voxel centre (voxel units) and one triangle per voxel (9 × n³ float32: corners
  a, b, c), the distance and the closest point (4 × n³)."""
  r = jnp.arange(n, dtype=jnp.float32)
  p = (r[:, None, None], r[None, :, None], r[None, None, :])  # broadcasting, no integer division
  t = tris.reshape(9, n, n, n)
  a, b, c = (tuple(t[3 * j + k] for k in range(3)) for j in range(3))
  q = closest_point_triangle(p, a, b, c)
  d = jnp.sqrt((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2)
  return jnp.stack([d, q[0], q[1], q[2]]).reshape(4, n ** 3)


def triangle_table(tris_vox: np.ndarray) -> np.ndarray:
  """(9, T) float32, contiguous: corners a, b, c of each triangle, component by component."""
  return np.ascontiguousarray(np.asarray(tris_vox, np.float32).reshape(-1, 9).T)


def grid_to_triangles(table: np.ndarray, tri_of_voxel: np.ndarray, *, n: int) -> np.ndarray:
  """(4, n³): distance from each voxel centre to the triangle `tri_of_voxel` names for it
  (voxel units) and the closest point on it.  table: `triangle_table`.  Voxels with index -1
  get triangle 0."""
  t = np.take(table, np.maximum(np.asarray(tri_of_voxel).reshape(-1), 0), axis=1)
  return np.asarray(_grid_to_triangles(t, n=n))
