"""Skin binding: per-vertex weights for a skeleton by bone heat diffusion.

`bind_skin` implements Baran & Popović 2007 ("Automatic rigging and animation of 3D characters",
the method behind Blender's "With Automatic Weights").  For every joint j the *bone* of j is the
set of segments from j to each of its children (the glTF convention: a joint's transform moves
the bone that starts at it); a leaf joint's bone is the point at the joint.  Each vertex i is
attached to its nearest bone among those it can *see* (the segment from the vertex to its closest
point on the bone does not cross the mesh), at distance d_i, with heat H_ii = c / d_i² and
p_i = 1 for that bone (an equal share when several bones tie, except that the tie beyond a
chain's end between the parent's bone and the leaf's point goes to the leaf: see
`BindConfig.leaf_tips`).  The weights w_j of every joint
solve the screened Poisson problem

    (L + M H) w_j = M H p_j

with L the cotangent stiffness matrix (negative edge weights clamped to 0, so the matrix is an
M-matrix and the weights stay in [0, 1] and sum to 1) and M the lumped (barycentric) vertex
areas.  The matrix is factored once and all J right-hand sides solved together.  Tiny weights
are then pruned and each vertex keeps its `max_influences` largest weights, renormalised.

`nearest_bone_weights` is the one-hot nearest-bone binding, a baseline for tests and benchmarks.

Real meshes are handled as follows: coincident vertices are welded (results are mapped back to
the input's vertices), duplicate faces and faces with a repeated vertex are dropped, zero-area
triangles contribute neither cotangents, area nor occlusion, a vertex in no usable triangle gets
its nearest-bone weights, and a connected component in which no vertex sees any bone falls back
to nearest-bone heat (visibility ignored) for that component.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from jaxskel.errors import InputError
from jaxskel.io.meshes import weld
from jaxskel.io.rig import Skeleton


@dataclasses.dataclass(frozen=True)
class BindConfig:
  """Settings of `bind_skin`.

  max_influences: at most this many non-zero weights per vertex (the largest are kept, then the
    row is renormalised).  4 is what glTF's JOINTS_0/WEIGHTS_0 hold and what game engines expect.
  heat: Baran's constant c in H_ii = c / d_i²; larger binds vertices more rigidly to their
    nearest visible bone, smaller spreads the weights further.  Baran and Blender use 1.
  visibility: attach a vertex only to bones it can see (the segment from the vertex to its
    closest point on the bone crosses no triangle).  False attaches to the nearest bone.
  visibility_candidates: how many of a vertex's nearest bones (by distance) are tested for
    visibility; the nearest visible one among them is used.  A vertex that sees none of them gets
    H = 0 and its weights by diffusion alone.
  visibility_tolerance: as a fraction of the mesh's bounding-box diagonal: triangle hits closer
    than this to either end of a visibility segment are ignored (so a bone lying on or just
    outside the surface is still seen, and grazing hits next to the vertex do not block it); the
    vertex's own triangles never block.
  visibility_engine: "exact" (`_SegmentTester`: float64 Möller–Trumbore on the triangles of a
    cell grid, bit for bit reproducible), "embree" (Embree's float32 occlusion query on the
    segment shortened by the tolerance at both ends, ~10x faster; a vertex's own triangles meet
    such a segment only where it lies in their plane) or "auto" (Embree where embreex imports).
  tie_tolerance: bones whose distance is within this relative tolerance of the nearest visible
    bone's share p_i equally (a vertex nearest to a joint is equidistant to the bone ending there
    and the bone starting there).
  leaf_tips: a leaf joint's bone is only a point, so every vertex beyond a chain's end is as near
    to the parent's bone (at its end) as to the leaf; Baran's equal share would give the parent
    half of the leaf's territory (half a fingertip, half the top of the head).  True gives such
    ties to the leaf alone; False keeps the equal share.
  min_weight: weights below this are set to 0 before renormalising (the largest weight of a row
    is always kept).
  chunk_elements: bound on the size of the vertex × segment arrays built at once (memory).
  """

  max_influences: int = 4
  heat: float = 1.0
  visibility: bool = True
  visibility_candidates: int = 4
  visibility_tolerance: float = 1e-3
  visibility_engine: str = "auto"
  tie_tolerance: float = 1e-4
  leaf_tips: bool = True
  min_weight: float = 0.01
  chunk_elements: int = 1 << 20

  def __post_init__(self):
    if int(self.max_influences) < 1:
      raise InputError(None, f"max_influences must be at least 1, got {self.max_influences}")
    if not (np.isfinite(self.heat) and self.heat > 0):
      raise InputError(None, f"heat must be a positive number, got {self.heat}")
    if int(self.visibility_candidates) < 1:
      raise InputError(None, "visibility_candidates must be at least 1, "
                       f"got {self.visibility_candidates}")
    if not (0 <= self.visibility_tolerance < 0.5):
      raise InputError(None, "visibility_tolerance must be in [0, 0.5), "
                       f"got {self.visibility_tolerance}")
    if self.visibility_engine not in ("auto", "embree", "exact"):
      raise InputError(None, "visibility_engine must be 'auto', 'embree' or 'exact', "
                       f"got {self.visibility_engine!r}")
    if not (0 <= self.tie_tolerance < 1):
      raise InputError(None, f"tie_tolerance must be in [0, 1), got {self.tie_tolerance}")
    if not (0 <= self.min_weight < 1):
      raise InputError(None, f"min_weight must be in [0, 1), got {self.min_weight}")
    if int(self.chunk_elements) < 1:
      raise InputError(None, f"chunk_elements must be positive, got {self.chunk_elements}")


# ------------------------------------------------------------------------------------- public


def bind_skin(vertices: np.ndarray, faces: np.ndarray, skeleton: Skeleton, *,
              cfg: BindConfig = BindConfig()) -> np.ndarray:
  """Bone-heat skin weights: an N × J float64 array (N input vertices, J joints).

  Every row is non-negative, sums to 1 and has at most ``cfg.max_influences`` non-zero entries.
  The mesh may be an unwelded triangle soup, have several components, degenerate or duplicate
  triangles and unreferenced vertices.  Raises `InputError` for unusable input.
  """
  v_in, f_in = _check_mesh(vertices, faces)
  if not isinstance(skeleton, Skeleton):
    raise InputError(None, f"bind_skin needs a Skeleton, got {type(skeleton).__name__}")
  num_joints = skeleton.num_joints
  if len(v_in) == 0:
    return np.zeros((0, num_joints))
  if num_joints == 1:
    return np.ones((len(v_in), 1))

  v, f, index = weld(v_in, f_in)
  f = _clean_faces(f)
  diag = _diagonal(v, skeleton.joints)
  bones = _bone_segments(skeleton)
  k = min(int(cfg.visibility_candidates), num_joints)
  cand, cand_d, cand_q = _nearest_bones(v, bones, k, int(cfg.chunk_elements))

  tips = (_leaves(skeleton)[cand], cand_q) if cfg.leaf_tips else None
  # Nearest-bone ties (visibility ignored), used by the fallbacks.
  near_share = _tie_shares(cand_d, np.ones_like(cand_d, bool), cfg.tie_tolerance, diag, tips)
  if cfg.visibility:
    visible = _visible_candidates(v, f, cand_d, cand_q, cfg, diag)
  else:
    visible = np.ones_like(cand_d, bool)
  share = _tie_shares(cand_d, visible, cfg.tie_tolerance, diag, tips)
  seen = share.sum(1) > 0
  d = np.where(seen, np.where(visible, cand_d, np.inf).min(1, initial=np.inf), 0.0)

  stiffness, area = _cotan_system(v, f, diag)
  # Components (of the graph the stiffness matrix couples) where no vertex sees a bone fall back
  # to the nearest bone regardless of visibility; otherwise their system would be singular.
  _, comp = csgraph.connected_components(stiffness, directed=False)
  comp_seen = np.bincount(comp, weights=seen.astype(np.float64), minlength=comp.max() + 1) > 0
  blind = ~comp_seen[comp]
  share[blind] = near_share[blind]
  d[blind] = cand_d[blind, 0]
  seen |= blind

  floor = 1e-6 * diag
  heat = np.where(seen, cfg.heat / np.maximum(d, floor) ** 2, 0.0)
  mh = area * heat
  rhs = np.zeros((len(v), num_joints))
  np.add.at(rhs, (np.repeat(np.arange(len(v)), k), cand.reshape(-1)),
            (mh[:, None] * share).reshape(-1))
  # A vertex in no usable triangle (zero area, no edges) has an empty row: pin it to its
  # nearest bone.
  lonely = (area <= 0) & (np.diff(stiffness.indptr) == 0)
  pinned = np.where(lonely, 1.0, mh)
  rhs[lonely] = 0.0
  np.add.at(rhs, (np.repeat(np.flatnonzero(lonely), k), cand[lonely].reshape(-1)),
            near_share[lonely].reshape(-1))

  weights = _diffuse(stiffness, pinned, rhs)
  return _sparsify(weights, int(cfg.max_influences), float(cfg.min_weight))[index]


def nearest_bone_weights(vertices: np.ndarray, skeleton: Skeleton, *,
                         leaf_tips: bool = True) -> np.ndarray:
  """One-hot N × J weights: each vertex fully bound to the joint whose bone is nearest.

  Bones are as in `bind_skin`; with ``leaf_tips`` a vertex beyond a chain's end (equally near
  the parent's bone end and the leaf's point) goes to the leaf, other exact ties to the joint
  listed first by distance then index.  A baseline for comparisons, not a binding an artist
  would want.
  """
  v, _ = _check_mesh(vertices, np.zeros((0, 3), np.int64))
  if not isinstance(skeleton, Skeleton):
    raise InputError(None, f"nearest_bone_weights needs a Skeleton, got {type(skeleton).__name__}")
  out = np.zeros((len(v), skeleton.num_joints))
  if len(v) == 0:
    return out
  k = min(BindConfig.visibility_candidates, skeleton.num_joints)
  cand, cand_d, cand_q = _nearest_bones(v, _bone_segments(skeleton), k,
                                        BindConfig.chunk_elements)
  tips = (_leaves(skeleton)[cand], cand_q) if leaf_tips else None
  share = _tie_shares(cand_d, np.ones_like(cand_d, bool), BindConfig.tie_tolerance,
                      _diagonal(v, skeleton.joints), tips)
  out[np.arange(len(v)), cand[np.arange(len(v)), np.argmax(share > 0, axis=1)]] = 1.0
  return out


def _leaves(sk: Skeleton) -> np.ndarray:
  is_leaf = np.ones(sk.num_joints, bool)
  is_leaf[sk.parents[sk.parents >= 0]] = False
  return is_leaf


# ----------------------------------------------------------------------------------- geometry


def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
  v = np.asarray(vertices, np.float64)
  if v.ndim != 2 or v.shape[1] != 3:
    raise InputError(None, f"vertices must be an N × 3 array, got shape {v.shape}")
  if not np.all(np.isfinite(v)):
    raise InputError(None, "vertices contain NaN or infinite coordinates")
  f = np.asarray(faces)
  if f.size == 0:
    f = np.zeros((0, 3), np.int64)
  if f.ndim != 2 or f.shape[1] != 3:
    raise InputError(None, f"faces must be an M × 3 array of triangles, got shape {f.shape}")
  if not np.issubdtype(f.dtype, np.integer):
    if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
      raise InputError(None, "faces must hold integer vertex indices")
  f = f.astype(np.int64)
  if len(f) and (f.min() < 0 or f.max() >= len(v)):
    raise InputError(None, f"a face index is out of range for {len(v)} vertices")
  return v, f


def _clean_faces(f: np.ndarray) -> np.ndarray:
  """Drops faces with a repeated vertex and duplicate faces (same vertex set, any order)."""
  if len(f) == 0:
    return f
  s = np.sort(f, axis=1)
  proper = (s[:, 0] != s[:, 1]) & (s[:, 1] != s[:, 2])
  f, s = f[proper], s[proper]
  if len(f) == 0:
    return f
  _, first = np.unique(s, axis=0, return_index=True)
  return f[np.sort(first)]


def _diagonal(v: np.ndarray, joints: np.ndarray) -> float:
  diag = float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 0.0
  if not diag > 0:
    pts = np.concatenate([v, joints])
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
  return diag if diag > 0 else 1.0


def _bone_segments(sk: Skeleton) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """Segments (a, b) of every joint's bone, grouped by owner joint in index order.

  Returns (a, b, owner, starts): S × 3 ends, the owning joint of each segment and the first
  segment of each joint (every joint owns at least one segment; a leaf's is a point).
  """
  bones = sk.bones
  has_child = np.zeros(sk.num_joints, bool)
  has_child[bones[:, 0]] = True
  leaves = np.flatnonzero(~has_child)
  owner = np.concatenate([bones[:, 0], leaves])
  end = np.concatenate([bones[:, 1], leaves])
  order = np.argsort(owner, kind="stable")
  owner, end = owner[order], end[order]
  starts = np.searchsorted(owner, np.arange(sk.num_joints))
  return sk.joints[owner], sk.joints[end], owner, starts


def _nearest_bones(v: np.ndarray, bones, k: int, chunk_elements: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """The k nearest joints' bones of every vertex, nearest first.

  Returns (joint, distance, closest point): N × k, N × k and N × k × 3.
  """
  a, b, owner, starts = bones
  ab = b - a
  denom = np.einsum("ij,ij->i", ab, ab)
  inv = np.divide(1.0, denom, out=np.zeros_like(denom), where=denom > 0)
  num_seg = len(a)
  n = len(v)
  cand = np.empty((n, k), np.int64)
  cand_d = np.empty((n, k))
  cand_q = np.empty((n, k, 3))
  step = max(1, chunk_elements // (3 * num_seg))
  seg_ids = np.arange(num_seg)
  for lo in range(0, n, step):
    x = v[lo:lo + step]
    t = np.clip(np.einsum("nsj,sj->ns", x[:, None, :] - a[None], ab) * inv, 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]                                # chunk × S × 3
    d2 = np.einsum("nsj,nsj->ns", x[:, None, :] - q, x[:, None, :] - q)  # chunk × S
    dj = np.minimum.reduceat(d2, starts, axis=1)                         # chunk × J
    # The first segment attaining each joint's minimum.
    seg = np.minimum.reduceat(np.where(d2 <= dj[:, owner], seg_ids, num_seg), starts, axis=1)
    if k < dj.shape[1]:
      top = np.argpartition(dj, k - 1, axis=1)[:, :k]
    else:
      top = np.broadcast_to(np.arange(dj.shape[1]), dj.shape)
    top_d = np.take_along_axis(dj, top, 1)
    order = _argsort_rows(top_d, top)
    top = np.take_along_axis(top, order, 1)
    rows = np.arange(len(x))[:, None]
    cand[lo:lo + step] = top
    cand_d[lo:lo + step] = np.sqrt(dj[rows, top])
    cand_q[lo:lo + step] = q[rows, seg[rows, top]]
  return cand, cand_d, cand_q


def _argsort_rows(dist: np.ndarray, joint: np.ndarray) -> np.ndarray:
  """Per-row order by distance, ties broken by joint index (deterministic)."""
  order = np.argsort(joint, axis=1, kind="stable")
  by_d = np.argsort(np.take_along_axis(dist, order, 1), axis=1, kind="stable")
  return np.take_along_axis(order, by_d, 1)


def _tie_shares(cand_d: np.ndarray, ok: np.ndarray, tol: float, diag: float,
                tips: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
  """N × k shares of p_i over the candidates: equal among the usable candidates within `tol`
  (relative) of the nearest usable one; rows without a usable candidate are all 0.

  With ``tips = (is_leaf, closest)`` (N × k booleans, N × k × 3 points), a tied leaf joint takes
  the tie from the tied bones whose closest point is that leaf's own position (the parent's bone
  clamped at its end).
  """
  dmin = np.where(ok, cand_d, np.inf).min(1, initial=np.inf)
  tie = ok & (cand_d <= dmin[:, None] * (1 + tol) + 1e-12 * diag)
  if tips is not None:
    is_leaf, closest = tips
    leaf_tie = tie & is_leaf
    lose = np.zeros_like(tie)
    for a in range(tie.shape[1]):
      for b in range(tie.shape[1]):
        if a != b:
          same = np.abs(closest[:, a] - closest[:, b]).max(1) <= 1e-9 * diag
          lose[:, b] |= leaf_tie[:, a] & ~is_leaf[:, b] & same
    tie &= ~lose
  count = tie.sum(1, keepdims=True)
  return np.divide(tie, count, out=np.zeros(tie.shape), where=count > 0)


# --------------------------------------------------------------------------------- visibility


def _visible_candidates(v: np.ndarray, f: np.ndarray, cand_d: np.ndarray, cand_q: np.ndarray,
                        cfg: BindConfig, diag: float) -> np.ndarray:
  """N × k booleans: whether each vertex sees its closest point on each candidate bone.

  Candidates are tested in order of distance; once a vertex has found a visible bone only the
  candidates that tie with it are tested further.  A candidate whose closest point coincides
  with an already tested one (bones meeting at a joint) reuses that answer.
  """
  n, k = cand_d.shape
  visible = np.zeros((n, k), bool)
  tester = _tester(v, f, diag, cfg.visibility_engine)
  dmin = np.full(n, np.inf)
  tol_abs = cfg.visibility_tolerance * diag
  same = 1e-9 * diag
  for r in range(k):
    need = ~np.isfinite(dmin) | (cand_d[:, r] <= dmin * (1 + cfg.tie_tolerance) + 1e-12 * diag)
    idx = np.flatnonzero(need)
    if len(idx) == 0:
      break
    known = np.zeros(len(idx), bool)
    for s in range(r):
      match = ~known & (np.abs(cand_q[idx, r] - cand_q[idx, s]).max(1) <= same)
      visible[idx[match], r] = visible[idx[match], s]
      known |= match
    todo = idx[~known]
    visible[todo, r] = ~tester.blocked(todo, cand_q[todo, r], tol_abs)
    found = idx[visible[idx, r] & ~np.isfinite(dmin[idx])]
    dmin[found] = cand_d[found, r]
  return visible


def _worker_threads() -> int:
  """Threads for the visibility batches: the CPUs this process may use (at most 8)."""
  import os

  try:
    n = len(os.sched_getaffinity(0))
  except (AttributeError, OSError):
    n = os.cpu_count() or 1
  return max(1, min(8, n))


def _tester(v: np.ndarray, f: np.ndarray, diag: float, engine: str):
  from jaxskel.ops import rays

  available = rays.embree_available()
  if engine == "embree" and not available:
    raise InputError(None, "visibility_engine='embree' needs the embreex package "
                     "(pip install embreex)")
  if engine == "exact" or not available:
    return _SegmentTester(v, f, diag)
  return _EmbreeTester(v, f, diag)


class _EmbreeTester:
  """`_SegmentTester`'s question asked of Embree: whether the segment from a vertex to a point,
  less `tol_abs` at each end, crosses a triangle.

  Embree's test is watertight on edges that two triangles share, but a segment that runs along
  an edge with one triangle only (an open boundary: the rim of a sleeve) may pass it where the
  exact test's edge margin blocks it.  So the segments Embree lets through are tested again,
  exactly, against the triangles with a boundary edge alone (few: the exact test's cost is in
  the number of triangles near each segment).  A vertex's own triangles cannot block the
  shortened segment unless it lies in their plane.  On the tests' shapes the answers are the
  exact test's; on the README mesh and real-dev characters the weights were the same bits
  (docs/LOG.md, issue 16, session 8)."""

  def __init__(self, v: np.ndarray, f: np.ndarray, diag: float):
    from jaxskel.ops.rays import RayScene

    self.v = v
    self.scene = RayScene(v, f)
    from jaxskel.features.geometry import edge_face_counts

    rim = (edge_face_counts(f, len(v)).reshape(3, -1) == 1).any(0)  # a boundary edge
    self.rim = _SegmentTester(v, f[rim], diag) if rim.any() else None

  def blocked(self, vid: np.ndarray, target: np.ndarray, tol_abs: float) -> np.ndarray:
    origin = self.v[vid]
    dvec = target - origin
    length = np.linalg.norm(dvec, axis=1)
    live = np.flatnonzero(length > 2 * tol_abs)  # a vertex (almost) on the bone sees it
    out = np.zeros(len(vid), bool)
    if len(live) == 0:
      return out
    step = dvec[live] * (tol_abs / length[live])[:, None]
    out[live] = self.scene.occluded(origin[live] + step, target[live] - step)
    if self.rim is not None:
      again = np.flatnonzero(~out)
      out[again] = self.rim.blocked(vid[again], target[again], tol_abs)
    return out


def _cross3(a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """a × b of vectors given as their (x, y, z) component arrays."""
  return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot3(a, b) -> np.ndarray:
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class _SegmentTester:
  """Whether segments from mesh vertices to points cross the mesh's triangles.

  A uniform grid of cells about as wide as the median triangle lists the triangles whose bounding
  box overlaps each cell.  A segment is cut into pieces no longer than a cell, so each piece's
  bounding box covers at most 2 × 2 × 2 cells; the triangles listed there are the candidates for
  an exact, vectorised Möller–Trumbore test.  Triangles incident to a segment's vertex never
  block it.  (trimesh's pure-numpy ray intersector clips infinite rays to the mesh bounds, and an
  r-tree query costs tens of microseconds; both were several times slower on 20k faces.)
  """

  _CHUNK = 16384  # segment pieces per batch
  _TABLE_CELLS = 1 << 24  # grids up to this many cells get a lookup table (64 MiB)

  def __init__(self, v: np.ndarray, f: np.ndarray, diag: float):
    self.v = v
    self.cells = None
    tri = v[f] if len(f) else np.zeros((0, 3, 3))
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    ok = np.linalg.norm(np.stack(_cross3(e1.T, e2.T), axis=1), axis=1) > 1e-12 * diag * diag
    self.f = f[ok]
    self.scale = np.linalg.norm(e1[ok], axis=1) * np.linalg.norm(e2[ok], axis=1)
    # x, y and z apart (contiguous): the test gathers them for millions of (segment, triangle)
    # pairs, and column gathers of N × 3 arrays cost several times more.
    self.p0, self.e1, self.e2 = (tuple(np.ascontiguousarray(a[:, i]) for i in range(3))
                                 for a in (tri[ok, 0], e1[ok], e2[ok]))
    tri = tri[ok]
    if len(tri) == 0:
      return
    self.pad = 1e-9 * diag
    lo, hi = tri.min(1) - self.pad, tri.max(1) + self.pad
    self.origin = lo.min(0)
    h = max(float(np.median((hi - lo).max(1))), 1e-5 * diag)
    while True:  # coarser cells when big triangles would be listed in too many
      i0 = np.floor((lo - self.origin) / h).astype(np.int64)
      i1 = np.floor((hi - self.origin) / h).astype(np.int64)
      span = i1 - i0 + 1
      count = span.prod(1)
      if count.sum() <= 32 * len(tri):
        break
      h *= 1.5
    self.h = h
    self.dims = i1.max(0) + 1
    tri_of = np.repeat(np.arange(len(tri)), count)
    local = np.arange(len(tri_of)) - np.repeat(np.cumsum(count) - count, count)
    sx, sy = span[tri_of, 0], span[tri_of, 1]
    cell = self._linear(i0[tri_of] + np.stack([local % sx, (local // sx) % sy, local // (sx * sy)],
                                              axis=1))
    order = np.argsort(cell, kind="stable")
    self.tris = tri_of[order]
    self.cells, self.starts, self.counts = np.unique(cell[order], return_index=True,
                                                     return_counts=True)
    # Each cell's position in `cells` (-1: no triangle), as a table when the grid is small
    # enough (a lookup instead of a binary search for every cell of every segment piece).
    self.slot = None
    if self.dims.prod() <= self._TABLE_CELLS:
      self.slot = np.full(int(self.dims.prod()), -1, np.int32)
      self.slot[self.cells] = np.arange(len(self.cells))

  def _linear(self, c: np.ndarray) -> np.ndarray:
    return (c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2]

  def _slots(self, cell: np.ndarray) -> np.ndarray:
    """The position of each (linear) cell in `cells`, -1 where no triangle is listed."""
    if self.slot is not None:
      return self.slot[cell]
    pos = np.minimum(np.searchsorted(self.cells, cell), len(self.cells) - 1)
    return np.where(self.cells[pos] == cell, pos, -1)

  def blocked(self, vid: np.ndarray, target: np.ndarray, tol_abs: float) -> np.ndarray:
    out = np.zeros(len(vid), bool)
    if self.cells is None or len(vid) == 0:
      return out
    origin = self.v[vid]
    dvec = target - origin
    # Only the part of a segment inside the grid's box can meet a triangle.
    box_lo = self.origin - self.pad
    box_hi = self.origin + self.dims * self.h + self.pad
    with np.errstate(divide="ignore", invalid="ignore"):
      ta, tb = (box_lo - origin) / dvec, (box_hi - origin) / dvec
    flat = dvec == 0
    within = (origin >= box_lo) & (origin <= box_hi)
    t_in = np.where(flat, np.where(within, -np.inf, np.inf), np.minimum(ta, tb)).max(1)
    t_out = np.where(flat, np.where(within, np.inf, -np.inf), np.maximum(ta, tb)).min(1)
    t0, t1 = np.maximum(t_in, 0.0), np.minimum(t_out, 1.0)
    span = (t1 - t0) * np.linalg.norm(dvec, axis=1)
    pieces = np.where(t1 >= t0, np.maximum(np.ceil(span / self.h), 1), 0).astype(np.int64)
    ends = np.cumsum(pieces)
    parts, lo = [], 0
    while lo < len(vid):  # batches of about _CHUNK pieces
      hi = max(lo + 1, int(np.searchsorted(ends, ends[lo] - pieces[lo] + self._CHUNK, "right")))
      parts.append(slice(lo, hi))
      lo = hi

    def run(part):
      out[part] = self._blocked(vid[part], target[part], t0[part], t1[part], pieces[part],
                                tol_abs)

    threads = min(len(parts), _worker_threads())
    if threads <= 1:
      for part in parts:
        run(part)
    else:  # numpy releases the GIL in the array operations: the batches run side by side
      from concurrent.futures import ThreadPoolExecutor

      with ThreadPoolExecutor(threads) as pool:
        for _ in pool.map(run, parts):
          pass
    return out

  def _blocked(self, vid, target, t0, t1, pieces, tol_abs):
    origin = self.v[vid]
    dvec = target - origin
    length = np.linalg.norm(dvec, axis=1)
    live = length > 2 * tol_abs  # a vertex (almost) on the bone sees it
    rel = np.divide(tol_abs, length, out=np.ones_like(length), where=live)
    if pieces.sum() == 0:
      return np.zeros(len(vid), bool)
    # Cells under each piece's (padded) bounding box; pieces split [t0, t1] evenly.
    seg = np.repeat(np.arange(len(vid)), pieces)
    k = np.arange(len(seg)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    step = ((t1 - t0) / np.maximum(pieces, 1))[seg]
    a = origin[seg] + dvec[seg] * (t0[seg] + k * step)[:, None]
    b = origin[seg] + dvec[seg] * (t0[seg] + (k + 1) * step)[:, None]
    c0 = np.floor((np.minimum(a, b) - self.pad - self.origin) / self.h).astype(np.int64)
    c1 = np.floor((np.maximum(a, b) + self.pad - self.origin) / self.h).astype(np.int64)
    # The 2 × 2 × 2 cells from c0 on: along each axis c0 and c0 + 1, where within c1 and the grid.
    c = c0[:, :, None] + np.arange(2)                                         # P × 3 × 2
    ok = (c <= c1[:, :, None]) & (c >= 0) & (c < self.dims[:, None])
    inside = ok[:, 0, :, None, None] & ok[:, 1, None, :, None] & ok[:, 2, None, None, :]
    cell = ((c[:, 0, :, None, None] * self.dims[1] + c[:, 1, None, :, None]) * self.dims[2]
            + c[:, 2, None, None, :])                                         # P × 2 × 2 × 2
    ray = np.broadcast_to(seg[:, None, None, None], inside.shape)[inside]
    pos = self._slots(cell[inside])
    listed = pos >= 0
    key = np.unique(ray[listed] * len(self.cells) + pos[listed])  # each (segment, cell) once
    ray, pos = key // len(self.cells), key % len(self.cells)
    count = self.counts[pos]
    ray = np.repeat(ray, count)
    ids = self.tris[np.repeat(self.starts[pos] - (np.cumsum(count) - count), count)
                    + np.arange(len(ray))]
    sel = np.flatnonzero(live[ray])
    ids, ray = ids[sel], ray[sel]
    if len(ids) == 0:
      return np.zeros(len(vid), bool)
    # Möller–Trumbore with the segment origin + t · dvec, t in (rel, 1 - rel), in two stages:
    # the u test leaves about a sixth of the pairs (27k faces), and the rest of the test runs
    # on those only.  Each value is computed by the same operations in the same order as in
    # one pass over all pairs, so the answers are the same bits.
    d = tuple(dvec[:, i][ray] for i in range(3))
    e1 = tuple(c[ids] for c in self.e1)
    e2 = tuple(c[ids] for c in self.e2)
    pvec = _cross3(d, e2)
    det = _dot3(e1, pvec)
    ok = np.abs(det) > 1e-12 * length[ray] * self.scale[ids]  # not parallel to the plane
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = tuple(origin[:, i][ray] - self.p0[i][ids] for i in range(3))
    u = _dot3(s, pvec) * inv
    eps = 1e-9
    # u > 1 + 3 eps fails u + w <= 1 + eps for every w >= -eps (a margin of 1e-9 against
    # rounding errors of 1e-16).
    sel = np.flatnonzero(ok & (u >= -eps) & (u <= 1 + 3 * eps))
    ids, ray, u, inv = ids[sel], ray[sel], u[sel], inv[sel]
    s, e1, d, e2 = ([c[sel] for c in x] for x in (s, e1, d, e2))
    qvec = _cross3(s, e1)
    w = _dot3(d, qvec) * inv
    t = _dot3(e2, qvec) * inv
    r = rel[ray]
    hit = ((w >= -eps) & (u + w <= 1 + eps) & (t > r) & (t < 1 - r)
           & ~np.any(self.f[ids] == vid[ray, None], axis=1))
    return np.bincount(ray[hit], minlength=len(vid)) > 0


# -------------------------------------------------------------------------------------- solve


def _cotan_system(v: np.ndarray, f: np.ndarray, diag: float) -> tuple[sp.csr_matrix, np.ndarray]:
  """(W, M): the symmetric cotangent edge weights (negative ones clamped to 0, zero entries
  removed; the stiffness matrix is L = diag(W 1) - W) and the lumped barycentric vertex areas."""
  n = len(v)
  if len(f) == 0:
    return sp.csr_matrix((n, n)), np.zeros(n)
  p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
  area2 = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
  ok = area2 > 1e-12 * diag * diag  # zero-area triangles carry no cotangents and no area
  f, p0, p1, p2, area2 = f[ok], p0[ok], p1[ok], p2[ok], area2[ok]
  if len(f) == 0:
    return sp.csr_matrix((n, n)), np.zeros(n)

  def cot(a, b, c):  # cotangent of the angle at a
    return np.clip(np.einsum("ij,ij->i", b - a, c - a) / area2, -1e6, 1e6)

  rows = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
  cols = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
  vals = 0.5 * np.concatenate([cot(p0, p1, p2), cot(p1, p2, p0), cot(p2, p0, p1)])
  w = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
  w = (w + w.T).tocsr()
  w.data = np.maximum(w.data, 0.0)
  w.eliminate_zeros()
  area = np.bincount(f.reshape(-1), weights=np.repeat(area2 / 6.0, 3), minlength=n)
  return w, area


def _diffuse(w: sp.csr_matrix, diagonal: np.ndarray, rhs: np.ndarray) -> np.ndarray:
  """Solves (diag(W 1) - W + diag(diagonal)) X = rhs, factoring once for all columns."""
  a = sp.diags(np.asarray(w.sum(axis=1)).reshape(-1) + diagonal) - w
  lu = spla.splu(a.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                 options=dict(SymmetricMode=True))
  return lu.solve(np.asfortranarray(rhs))


def _sparsify(w: np.ndarray, max_influences: int, min_weight: float) -> np.ndarray:
  """Clips to ≥ 0, zeroes weights below `min_weight`, keeps the `max_influences` largest of each
  row (the largest always) and renormalises rows to sum to 1."""
  w = np.maximum(np.nan_to_num(w, nan=0.0), 0.0)
  n, j = w.shape
  keep = w >= min_weight
  if max_influences < j:
    top = np.argpartition(-w, max_influences - 1, axis=1)[:, :max_influences]
    in_top = np.zeros_like(keep)
    np.put_along_axis(in_top, top, True, axis=1)
    keep &= in_top
  keep[np.arange(n), np.argmax(w, axis=1)] = True
  w = np.where(keep, w, 0.0)
  total = w.sum(1, keepdims=True)
  bad = ~(total[:, 0] > 0)
  if bad.any():  # cannot happen for a solved system; a safe answer anyway
    w[bad] = 0.0
    w[bad, 0] = 1.0
    total[bad] = 1.0
  return w / total
