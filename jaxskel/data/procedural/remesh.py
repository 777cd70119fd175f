"""From the implicit parts to a clean triangle mesh: marching cubes, quadric decimation with
pinch repair, Delaunay edge flips, red-green refinement near joints, tangential relaxation and
the small mesh utilities they share."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from jaxskel.data.procedural.parts import _Parts, _frame, _signed_volume, _unit


# ======================================================================== mesh utilities


def _unique_rows(a: np.ndarray, *, return_inverse: bool = False, return_counts: bool = False):
  """``np.unique(a, axis=0, ...)`` for rows of non-negative integers (vertex indices): the same
  sorted rows, inverse and counts, through one integer key per row (lexicographic row order is
  the keys' order).  numpy sorts rows as a structured view, about 10× slower: this was a
  sixth of generating a character.  Falls back to numpy when a key could overflow."""
  a = np.asarray(a)
  m = int(a.max()) + 1 if a.size else 0
  if a.ndim != 2 or a.dtype.kind not in "iu" or not a.size or a.min() < 0 or (
      m ** a.shape[1] >= 2 ** 62):
    return np.unique(a, axis=0, return_inverse=return_inverse, return_counts=return_counts)
  key = a[:, 0].astype(np.int64)
  for c in range(1, a.shape[1]):
    key = key * m + a[:, c].astype(np.int64)
  _, first, *rest = np.unique(key, return_index=True, return_inverse=return_inverse,
                              return_counts=return_counts)
  return (a[first], *rest) if rest else a[first]


def _edges_unique(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Unique undirected edges (E, 2) and, per face, the index of edge k = (v_k, v_k+1)."""
  e = np.stack([faces, np.roll(faces, -1, axis=1)], -1).reshape(-1, 2)
  e = np.sort(e, 1)
  uniq, inv = _unique_rows(e, return_inverse=True)
  return uniq, inv.reshape(-1, 3)


def _adjacency(faces: np.ndarray, n: int):
  """Row-normalised vertex adjacency (scipy CSR)."""
  import scipy.sparse as sp

  e, _ = _edges_unique(faces)
  rows = np.concatenate([e[:, 0], e[:, 1]])
  cols = np.concatenate([e[:, 1], e[:, 0]])
  A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
  deg = np.asarray(A.sum(1)).reshape(-1)
  return sp.diags(1.0 / np.maximum(deg, 1)) @ A


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
  fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
  n = np.zeros_like(v)
  for k in range(3):
    np.add.at(n, f[:, k], fn)
  return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _clean(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Drops degenerate faces and unreferenced vertices (keeping vertex order)."""
  f = np.asarray(f, np.int64)
  ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
  area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
  f = f[ok & (area > 1e-14)]
  # quadric decimation occasionally leaves a pair of coincident faces (a zero-volume fin);
  # dropping both keeps the surface closed
  _, inv, cnt = _unique_rows(np.sort(f, 1), return_inverse=True, return_counts=True)
  inv = inv.reshape(-1)
  if (cnt > 1).any():
    first = np.zeros(len(cnt), bool)
    keep = np.ones(len(f), bool)
    for i in np.flatnonzero(cnt[inv] > 1):
      g = inv[i]
      if cnt[g] % 2 == 0 or first[g]:
        keep[i] = False
      first[g] = True
    f = f[keep]
  used = np.zeros(len(v), bool)
  used[f.reshape(-1)] = True
  remap = np.cumsum(used) - 1
  return np.ascontiguousarray(v[used]), remap[f]


def _refine(v: np.ndarray, f: np.ndarray, zone: np.ndarray,
            project: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  """Red-green refinement: faces in `zone` split 1:4, their neighbours 1:2 or 1:3 so the mesh
  stays conforming; new midpoints are projected with `project`."""
  edges, fe = _edges_unique(f)
  marked = np.zeros(len(edges), bool)
  marked[fe[zone].reshape(-1)] = True
  if not marked.any():
    return v, f
  mid_index = np.full(len(edges), -1, np.int64)
  mid_index[marked] = len(v) + np.arange(int(marked.sum()))
  mids = project(0.5 * (v[edges[marked, 0]] + v[edges[marked, 1]]))
  v = np.concatenate([v, mids])
  m = marked[fe]  # (F, 3) edge k marked
  count = m.sum(1)
  out = [f[count == 0]]
  rows = np.arange(len(f))
  # canonical rotation s: vertices (s, s+1, s+2); edges rotate with them
  for c in (1, 2, 3):
    sel = np.flatnonzero(count == c)
    if not len(sel):
      continue
    mm = m[sel]
    if c == 1:
      s = np.argmax(mm, 1)                       # marked edge becomes edge 0
    elif c == 2:
      s = (np.argmin(mm, 1) + 1) % 3             # unmarked edge becomes edge 2
    else:
      s = np.zeros(len(sel), np.int64)
    cols = (np.arange(3)[None] + s[:, None]) % 3
    a, b, cc = (f[sel[:, None], cols]).T
    e0, e1, e2 = (mid_index[fe[sel[:, None], cols]]).T
    if c == 1:
      out += [np.stack([a, e0, cc], 1), np.stack([e0, b, cc], 1)]
    elif c == 2:
      out += [np.stack([e0, b, e1], 1), np.stack([a, e0, e1], 1), np.stack([a, e1, cc], 1)]
    else:
      out += [np.stack([a, e0, e2], 1), np.stack([e0, b, e1], 1), np.stack([e2, e1, cc], 1),
              np.stack([e0, e1, e2], 1)]
  del rows
  return v, np.concatenate(out)


def _flip_edges(v: np.ndarray, f: np.ndarray, passes: int = 6,
                max_dihedral_deg: float = 12.0) -> np.ndarray:
  """Delaunay edge flips between nearly coplanar faces: replaces the slivers quadric
  decimation leaves by better-shaped triangles without moving any vertex (so thin tips keep
  their length).  Flips are applied in independent sets, a few passes."""
  cos_max = math.cos(math.radians(max_dihedral_deg))
  f = f.copy()
  for _ in range(passes):
    edges, fe = _edges_unique(f)
    E = len(edges)
    # the two faces of each edge and the position of the edge in them
    owner = np.full((E, 2), -1, np.int64)
    slot = np.zeros((E, 2), np.int64)
    flat = fe.reshape(-1)
    order = np.argsort(flat, kind="stable")
    cnt = np.bincount(flat, minlength=E)
    if np.any(cnt != 2):
      ok_e = cnt == 2
    else:
      ok_e = np.ones(E, bool)
    start = np.concatenate([[0], np.cumsum(cnt)])
    first = order[start[:-1]]
    second = order[np.minimum(start[:-1] + 1, len(order) - 1)]
    owner[:, 0], slot[:, 0] = first // 3, first % 3
    owner[:, 1], slot[:, 1] = second // 3, second % 3
    f0, k0 = owner[:, 0], slot[:, 0]
    f1, k1 = owner[:, 1], slot[:, 1]
    a = f[f0, k0]
    b = f[f0, (k0 + 1) % 3]
    c = f[f0, (k0 + 2) % 3]
    d = f[f1, (k1 + 2) % 3]
    pa, pb, pc, pd = v[a], v[b], v[c], v[d]

    def angle(p, q, r):  # angle at p of triangle p q r
      u, w = q - p, r - p
      cosv = np.einsum("ij,ij->i", u, w) / np.maximum(
          np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1), 1e-30)
      return np.arccos(np.clip(cosv, -1.0, 1.0))

    n0 = np.cross(pb - pa, pc - pa)
    n1 = np.cross(pa - pb, pd - pb)
    coplanar = np.einsum("ij,ij->i", n0, n1) > cos_max * np.maximum(
        np.linalg.norm(n0, axis=1) * np.linalg.norm(n1, axis=1), 1e-30)
    excess = angle(pc, pa, pb) + angle(pd, pb, pa) - math.pi
    # the flipped faces (a, d, c) and (d, b, c) must keep the orientation
    m0 = np.cross(pd - pa, pc - pa)
    m1 = np.cross(pb - pd, pc - pd)
    keeps = (np.einsum("ij,ij->i", m0, n0 + n1) > 0) & (np.einsum("ij,ij->i", m1, n0 + n1) > 0)
    cand = ok_e & coplanar & keeps & (excess > 1e-3) & (c != d) & (f0 != f1)
    if not cand.any():
      break
    # the new edge c-d must not exist already
    ce = np.flatnonzero(cand)
    key_new = np.sort(np.stack([c[ce], d[ce]], 1), 1)
    m = len(v)
    fresh = ~np.isin(key_new[:, 0] * m + key_new[:, 1], edges[:, 0] * m + edges[:, 1])
    ce = ce[fresh]
    if not len(ce):
      break
    # independent set: an edge flips when it is the worst edge of both its faces
    score = np.full(len(f), -np.inf)
    np.maximum.at(score, f0[ce], excess[ce])
    np.maximum.at(score, f1[ce], excess[ce])
    win = ce[(excess[ce] >= score[f0[ce]]) & (excess[ce] >= score[f1[ce]])]
    claimed = np.zeros(len(f), bool)
    chosen = []
    for e in win:  # ties: first come
      if not claimed[f0[e]] and not claimed[f1[e]]:
        claimed[f0[e]] = claimed[f1[e]] = True
        chosen.append(e)
    chosen = np.asarray(chosen, np.int64)
    if not len(chosen):
      break
    f[f0[chosen]] = np.stack([a[chosen], d[chosen], c[chosen]], 1)
    f[f1[chosen]] = np.stack([d[chosen], b[chosen], c[chosen]], 1)
  return f


def _relax(v: np.ndarray, f: np.ndarray, project: Callable[[np.ndarray], np.ndarray],
           iterations: int = 3, keep: np.ndarray | None = None) -> np.ndarray:
  """Tangential Laplacian relaxation (evens out the slivers quadric decimation leaves),
  projected back onto the surface each time.  Vertices flagged in `keep` (tips) stay put, and
  a step is at most a quarter of the vertex's mean edge length, so thin tips do not shrink."""
  A = _adjacency(f, len(v))
  e, _ = _edges_unique(f)
  elen = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
  deg = np.bincount(e.reshape(-1), minlength=len(v))
  mean_len = np.bincount(e.reshape(-1), np.repeat(elen, 2), minlength=len(v)) / np.maximum(deg, 1)
  for _ in range(iterations):
    n = _vertex_normals(v, f)
    lap = A @ v - v
    lap -= np.sum(lap * n, 1, keepdims=True) * n
    step = 0.5 * lap
    norm = np.linalg.norm(step, axis=1, keepdims=True)
    step *= np.minimum(1.0, 0.25 * mean_len[:, None] / np.maximum(norm, 1e-30))
    if keep is not None:
      step[keep] = 0.0
    v = project(v + step)
  return v
# ========================================================================= the surface


def _implicit_surface(parts: _Parts, h: float) -> tuple[np.ndarray, np.ndarray]:
  from skimage.measure import marching_cubes

  lo, hi = parts.bounds()
  pad = 3 * h + float(parts.k.max(initial=0.0))
  lo, hi = lo - pad, hi + pad
  S = 16  # block (4) x group (4)
  shape = tuple(int(math.ceil((hi[a] - lo[a]) / h / S)) * S for a in range(3))
  vol = parts.sample_grid(lo, h, shape, 4, 4)
  v, f, _, _ = marching_cubes(vol, 0.0, spacing=(h, h, h), allow_degenerate=False)
  v = v.astype(np.float64) + lo
  f = f.astype(np.int64)
  if _signed_volume(v, f) < 0:
    f = f[:, ::-1]
  return v, f


def _open_edges(f: np.ndarray) -> int:
  """Number of edges not shared by exactly two faces."""
  e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
  _, cnt = _unique_rows(e, return_counts=True)
  return int((cnt != 2).sum())


def _split_pinches(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Repairs places where two sheets of the surface touch along an edge (quadric decimation
  rarely collapses a thin bridge into such a pinch).  The faces at each edge shared by 2k
  faces are paired into sheets: by connectivity through ordinary edges around an end of the
  edge where that decides it, else by the solid wedge they bound (angle around the edge).
  Every vertex of such an edge then gets a copy per extra fan of faces, so the surface is
  closed and edge-manifold again (the sheets touching, no longer sharing edges)."""
  d = np.stack([f, np.roll(f, -1, axis=1)], -1).reshape(-1, 2)
  key = np.sort(d, 1)
  uniq, inv, cnt = _unique_rows(key, return_inverse=True, return_counts=True)
  inv = inv.reshape(-1)
  bad = np.flatnonzero((cnt > 2) & (cnt % 2 == 0))
  if len(bad) == 0:
    return v, f
  fid = np.arange(len(d)) // 3
  order = np.argsort(inv, kind="stable")
  start = np.concatenate([[0], np.cumsum(cnt)])
  faces_of = lambda e: [int(g) for g in fid[order[start[e]:start[e + 1]]]]  # noqa: E731
  edge_id = {(int(p), int(q)): i for i, (p, q) in enumerate(uniq)}
  eid = lambda p, q: edge_id[(min(p, q), max(p, q))]  # noqa: E731

  def half_fans(c: int) -> dict[int, int]:
    """Faces around vertex c, labelled by component through ordinary (two-face) edges."""
    around = [int(g) for g in np.flatnonzero((f == c).any(1))]
    root = {g: g for g in around}

    def find(x: int) -> int:
      while root[x] != x:
        root[x] = root[root[x]]
        x = root[x]
      return x

    for g in around:
      for x in f[g]:
        if int(x) != c:
          e = eid(c, int(x))
          if cnt[e] == 2:
            for h in faces_of(e):
              if h != g and h in root:
                root[find(g)] = find(h)
    return {g: find(g) for g in around}

  fans_at = {int(c): half_fans(int(c)) for c in np.unique(uniq[bad])}
  pairs: dict[int, list[tuple[int, int]]] = {}
  for e in bad:
    a, b = (int(x) for x in uniq[e])
    fs = faces_of(e)
    fwd = {g: any(f[g][k] == a and f[g][(k + 1) % 3] == b for k in range(3)) for g in fs}
    if sum(fwd.values()) * 2 != len(fs):
      continue
    chosen = None
    for c in (a, b):  # connectivity around an end decides, when it matches faces one to one
      lab = fans_at[c]
      pp = [(g, h) for g in fs if not fwd[g] for h in fs if fwd[h] and lab[g] == lab[h]]
      if len(pp) * 2 == len(fs) and len({g for g, _ in pp} | {h for _, h in pp}) == len(fs):
        chosen = pp
        break
    if chosen is None:  # by angle: a face running b→a pairs with the next a→b face
      axis = _unit(v[b] - v[a])
      ref = _frame(axis)[:, 0]
      third = np.array([[x for x in f[g] if x != a and x != b][0] for g in fs])
      dv = v[third] - v[a]
      ang = np.arctan2(dv @ np.cross(axis, ref), dv @ ref)
      srt = [fs[i] for i in np.argsort(ang, kind="stable")]
      taken: set[int] = set()
      chosen = []
      for k, g in enumerate(srt):
        if not fwd[g]:
          for m in range(1, len(srt)):
            h = srt[(k + m) % len(srt)]
            if fwd[h] and h not in taken:
              taken.add(h)
              chosen.append((g, h))
              break
    pairs[int(e)] = chosen
  out = f.copy()
  verts = list(v)
  for c, lab in fans_at.items():
    root = dict(lab)

    def find(x: int) -> int:
      while root[x] != x:
        root[x] = root[root[x]]
        x = root[x]
      return x

    for g in list(root):
      root[g] = lab[g]
    for g0 in lab.values():
      root.setdefault(g0, g0)
    for e, pp in pairs.items():
      if c in uniq[e]:
        for g, h in pp:
          root[find(g)] = find(h)
    fans: dict[int, list[int]] = {}
    for g in lab:
      fans.setdefault(find(g), []).append(g)
    for fan in list(fans.values())[1:]:
      verts.append(v[c])
      for g in fan:
        out[g][f[g] == c] = len(verts) - 1
  return np.asarray(verts), out


def _decimate(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
  """Quadric decimation to about `target` faces (fast-simplification), cleaned and repaired."""
  import fast_simplification

  if len(f) > target:
    v, f = fast_simplification.simplify(v, f.astype(np.int32), target_count=int(target))
  v, f = _clean(np.asarray(v, np.float64), np.asarray(f, np.int64))
  return _split_pinches(v, f)


def _near_tips(v: np.ndarray, joints: np.ndarray, parents: np.ndarray, jrad, h: float
               ) -> np.ndarray:
  """Vertices within a few radii of a leaf joint (fingertips, tail tips, leg ends)."""
  leaf = np.ones(len(joints), bool)
  leaf[parents[parents >= 0]] = False
  leaf &= parents >= 0
  if not leaf.any():
    return np.zeros(len(v), bool)
  r = np.maximum(3.0 * np.asarray(jrad)[leaf], 6.0 * h)
  return _zone_faces(v, np.arange(len(v))[:, None], joints[leaf], r)


def _zone_faces(v: np.ndarray, f: np.ndarray, centres: np.ndarray,
                radii: np.ndarray) -> np.ndarray:
  """Faces whose centroid lies within radii[j] of some centres[j]."""
  c = v[f].mean(1)
  out = np.zeros(len(f), bool)
  cc = np.sum(centres * centres, 1)[None, :]
  r2 = (radii * radii)[None, :]
  for s in range(0, len(c), 20_000):
    x = c[s:s + 20_000]
    d2 = np.sum(x * x, 1)[:, None] - 2.0 * (x @ centres.T) + cc
    out[s:s + 20_000] = np.any(d2 < r2, axis=1)
  return out


def _components(f: np.ndarray, n: int) -> int:
  import scipy.sparse as sp
  from scipy.sparse.csgraph import connected_components

  e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
  A = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
  return int(connected_components(A, directed=False)[0])
