"""Geometric kernels shared by the channels: mesh clean-up for feature extraction, triangle
subdivision, point-triangle distances (a jitted JAX kernel), ray-triangle tests, tangent frames."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph


def dedupe_faces(faces: np.ndarray) -> np.ndarray:
  """Drops faces that repeat another face's vertex set (either orientation), keeping the first."""
  f = np.asarray(faces, np.int64)
  _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
  return f[np.sort(first)]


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
  edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
  ecomp = np.tile(comp, 3)
  _, inv, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
  edge_ok = counts[inv.reshape(-1)] == 2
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
                      max_levels: int = 12) -> tuple[np.ndarray, np.ndarray]:
  """Splits triangles (T × 3 × 3) into four at their edge midpoints until no edge is longer than
  `max_edge`.  Returns the pieces and, for each, the index of the triangle it came from.  The
  pieces cover the original triangles, so distances to them are distances to the mesh."""
  done_t, done_i = [], []
  t, i = np.asarray(tris), np.asarray(ids)
  for _ in range(max_levels):
    e = np.max(np.linalg.norm(t - t[:, [1, 2, 0]], axis=2), axis=1)
    small = e <= max_edge
    done_t.append(t[small])
    done_i.append(i[small])
    t, i = t[~small], i[~small]
    if len(t) == 0:
      break
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
    t = np.concatenate([np.stack(s, 1) for s in ((a, ab, ca), (ab, b, bc), (ca, bc, c),
                                                 (ab, bc, ca))])
    i = np.tile(i, 4)
  done_t.append(t)
  done_i.append(i)
  return np.concatenate(done_t), np.concatenate(done_i)


def closest_point_triangle(p, a, b, c, xp=jnp):
  """Closest points on triangles (a, b, c) to points p (broadcasting ... × 3), Ericson's
  region tests.  `xp` is jax.numpy or numpy."""
  dot = lambda u, v: xp.sum(u * v, axis=-1)
  ab, ac, ap = b - a, c - a, p - a
  d1, d2 = dot(ab, ap), dot(ac, ap)
  bp = p - b
  d3, d4 = dot(ab, bp), dot(ac, bp)
  cp = p - c
  d5, d6 = dot(ab, cp), dot(ac, cp)
  va = d3 * d6 - d5 * d4
  vb = d5 * d2 - d1 * d6
  vc = d1 * d4 - d3 * d2

  def safe(x):
    return xp.where(x == 0, 1, x)

  # face interior
  denom = safe(va + vb + vc)
  v, w = vb / denom, vc / denom
  q = a + ab * v[..., None] + ac * w[..., None]
  # edge bc
  t_bc = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
  q = xp.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[..., None],
               b + (c - b) * t_bc[..., None], q)
  # edge ac
  t_ac = d2 / safe(d2 - d6)
  q = xp.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], a + ac * t_ac[..., None], q)
  # vertex c
  q = xp.where(((d6 >= 0) & (d5 <= d6))[..., None], c, q)
  # edge ab
  t_ab = d1 / safe(d1 - d3)
  q = xp.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], a + ab * t_ab[..., None], q)
  # vertices b, a (Ericson's order of tests: a, b, ab, c, ac, bc, face)
  q = xp.where(((d3 >= 0) & (d4 <= d3))[..., None], b, q)
  q = xp.where(((d1 <= 0) & (d2 <= 0))[..., None], a, q)
  return q


@functools.lru_cache(maxsize=None)
def _box_offsets(k: int) -> np.ndarray:
  r = np.arange(k, dtype=np.int32)
  return np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


@functools.partial(jax.jit, static_argnames=("k", "n"))
def _band_chunk(tris, lo, ids, best_d2, best_id, *, k, n):
  """One chunk of the narrow band: for each triangle (C × 3 × 3, voxel units) the k³ voxel
  centres from `lo`; returns the running (min squared distance, argmin triangle) per voxel."""
  off = jnp.asarray(_box_offsets(k))
  idx = lo[:, None, :] + off[None]
  ok = jnp.all((idx >= 0) & (idx < n), axis=-1) & (ids[:, None] >= 0)
  p = idx.astype(jnp.float32)
  a, b, c = tris[:, None, 0], tris[:, None, 1], tris[:, None, 2]
  q = closest_point_triangle(p, a, b, c)
  d2 = jnp.sum((p - q) ** 2, axis=-1)
  flat = jnp.where(ok, (idx[..., 0] * n + idx[..., 1]) * n + idx[..., 2], n ** 3).reshape(-1)
  d2 = d2.reshape(-1)
  tid = jnp.broadcast_to(ids[:, None], ok.shape).reshape(-1)
  cmin = jnp.full(n ** 3, jnp.inf, jnp.float32).at[flat].min(d2, mode="drop")
  big = jnp.iinfo(jnp.int32).max
  cand = jnp.where(d2 <= cmin[jnp.minimum(flat, n ** 3 - 1)], tid, big)
  carg = jnp.full(n ** 3, big, jnp.int32).at[flat].min(cand, mode="drop")
  better = cmin < best_d2
  return jnp.where(better, cmin, best_d2), jnp.where(better, carg, best_id)


def band_distances(tris_vox: np.ndarray, *, n: int, band: float, max_edge: float = 1.5,
                   chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
  """Exact squared distances (voxel units) from voxel centres to the nearest triangle, for every
  voxel within `band` voxels of the surface, and that triangle's index.

  tris_vox: T × 3 × 3 triangle corners in voxel coordinates (voxel centres at integers).
  Returns (d2, tri) of shape (n³,): d2 is exact where d2 <= band², an upper bound (the distance
  to some triangle) or inf elsewhere; tri is the triangle index (int32, meaningful where d2 is
  finite).
  """
  t = np.asarray(tris_vox, np.float64)
  sub, ids = subdivide_to_edge(t, np.arange(len(t), dtype=np.int32), max_edge)
  k = int(np.floor(max_edge + 2 * band)) + 1
  lo = np.ceil(sub.min(axis=1) - band).astype(np.int32)
  best_d2 = jnp.full(n ** 3, jnp.inf, jnp.float32)
  best_id = jnp.full(n ** 3, -1, jnp.int32)
  sub32 = sub.astype(np.float32)
  for s in range(0, len(sub), chunk):
    e = min(s + chunk, len(sub))
    tri_c = np.zeros((chunk, 3, 3), np.float32)
    lo_c = np.zeros((chunk, 3), np.int32)
    id_c = np.full(chunk, -1, np.int32)
    tri_c[: e - s], lo_c[: e - s], id_c[: e - s] = sub32[s:e], lo[s:e], ids[s:e]
    best_d2, best_id = _band_chunk(tri_c, lo_c, id_c, best_d2, best_id, k=k, n=n)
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


def ray_triangle(origins, dirs, a, b, c, eps=1e-12):
  """Möller-Trumbore: distance t along each ray (origins, dirs) to triangle (a, b, c), all
  (M × 3) numpy; inf where there is no hit with t > 0.  Edges count as hits (closed triangles)."""
  e1, e2 = b - a, c - a
  pv = np.cross(dirs, e2)
  det = np.einsum("ij,ij->i", e1, pv)
  ok = np.abs(det) > eps * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
  inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
  tv = origins - a
  u = np.einsum("ij,ij->i", tv, pv) * inv
  qv = np.cross(tv, e1)
  v = np.einsum("ij,ij->i", dirs, qv) * inv
  t = np.einsum("ij,ij->i", e2, qv) * inv
  hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
  return np.where(hit, t, np.inf)
