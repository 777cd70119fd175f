"""Procedural rigged creatures: seeded characters with an exact skeleton, a mesh and skin weights.

The paper trained on 3,193 artist-rigged characters that cannot be downloaded here; this module
makes stand-ins.  `generate(seed)` builds one character of one of `CATEGORIES` and is a pure
function of (seed, category, config): the same arguments give the same arrays and, through
`write_character`, byte-identical files.

How a character is made
-----------------------
1. **Skeleton and parts.**  A category builder draws proportions, thickness profiles, bone counts
   and optional parts from ``np.random.default_rng(seed)`` and places joints (y up, facing +z,
   the character's left on +x).  Every piece of geometry is a *part* owned by one joint: a round
   cone (tapered capsule) along each bone, owned by the bone's parent joint (the joint whose
   rotation moves it), ellipsoids for heads, torsos, muscles, fins, ears and wing membranes, and,
   for robots, toys, eyes and horns, rigid closed meshes (rounded boxes, cylinders, spheres,
   tubes).  Paired parts are built for the left side and mirrored to x < 0 with small independent
   jitter of joint positions and radii (`ProceduralConfig.asymmetry`), and are named ``NAME.L`` /
   ``NAME.R`` as artists do; centre joints lie exactly on x = 0.
2. **Surface.**  The implicit parts are smoothly unioned (a polynomial smooth minimum whose width
   is ``blend`` times the thinner part's radius, applied over the parts sorted by distance so the
   result does not depend on part order) into one signed distance field, sampled on a grid of
   ``resolution`` cells along the longest side.  Only 8³-node blocks near the surface are
   evaluated, each with only the parts that can reach it.  Marching cubes (scikit-image) gives a
   closed surface, quadric decimation (fast-simplification) brings it to the face budget.
3. **Remeshing.**  ``remesh="adaptive"`` (the default) mimics artists' edge loops: faces within
   ``joint_zone`` limb radii of an articulated joint are split 1:4 (red-green refinement, new
   vertices projected back onto the implicit surface), the decimation budget being lowered so
   the total stays near the target; vertex density is then about four times higher around
   joints.  ``remesh="uniform"`` skips the refinement and instead relaxes the decimated mesh
   tangentially (vertices projected back onto the surface), so density carries no joint cue.
4. **Skin weights.**  For each vertex of the implicit surface every part's distance d_i is
   computed; a part weighs ``(1 - (d_i - d_min) / tau)²`` (zero beyond tau), with tau =
   ``weight_blend`` × the smaller of the part's and the nearest part's radius, and only parts
   whose owner is the nearest part's owner or its parent or child may weigh (so fingers,
   legs and a hanging arm do not bleed into their neighbours).  Part weights are summed per
   owner joint, smoothed twice over the mesh edges, cut to ``max_influences`` per vertex and
   renormalised: the surface near a joint blends its two bones over about one limb radius, as
   linear blend skinning needs.  Rigid components are weighted 1 to their owner (a rigged horn
   blends between its segments).
5. **Placement.**  The lowest vertex is moved to y = 0 and the z extent is centred on 0.

Granularity varies: fine parts (fingers, toes, ear tips, tail tips, antennae, fins, eyes...)
are absent, present as geometry only (weighted to the parent), or present and rigged, at random
(`fine_prob`, `fine_rigged_prob`), end joints are present per character or not, and spine, neck
and tail bone counts are drawn; `Character.meta["fine_parts"]` records the choices and
``meta["bone_radius_p05"]`` the fifth percentile of the rigged bones' radii (as a fraction of the
longest side), a proxy of the paper's granularity parameter.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from jaxskel.errors import InputError
from jaxskel.io import atomic
from jaxskel.io.meshes import Mesh, format_obj
from jaxskel.io.rig import Rig, Skeleton, format_rig_info

GENERATOR_VERSION = "1.0"

CATEGORIES: tuple[str, ...] = ("humanoid", "biped", "quadruped", "bird", "fish", "snake",
                               "insect", "fantasy", "robot", "blob")

# How often each category is drawn when `generate` is given no category (humanoids dominate
# collections of rigged characters; the paper's own dataset is mostly humanoids and bipeds).
DEFAULT_CATEGORY_WEIGHTS: tuple[float, ...] = (0.18, 0.14, 0.14, 0.07, 0.07, 0.07, 0.08, 0.10,
                                               0.09, 0.06)

REMESH_MODES = ("adaptive", "uniform")


@dataclasses.dataclass(frozen=True)
class ProceduralConfig:
  """Settings of the generator (all characters of a data set should share one).

  resolution: grid cells along the longest side of the implicit surface (marching cubes).
  faces: (low, high) target face count, drawn log-uniformly per character.
  remesh: "adaptive" (denser near articulated joints, as artists model) or "uniform".
  joint_zone: radius of the adaptive refinement around a joint, in limb radii.
  fine_prob: probability that each kind of fine part (fingers, ears, tail tip...) is present.
  fine_rigged_prob: probability that a present fine part has its own joints.
  end_joint_prob: probability that a character has end (leaf) joints at its extremities.
  asymmetry: standard deviation of the left/right joint jitter, as a fraction of the height;
    radii are jittered by 6 times this fraction.
  blend: smooth-union width, in radii of the thinner of two parts.
  weight_blend: skin-weight blend width, in radii (see the module docstring).
  max_influences: joints per vertex kept in the skin weights.
  min_radius_cells: parts thinner than this many grid cells are thickened (so marching cubes
    sees them).
  category_weights: probabilities of `CATEGORIES` when no category is given (None: defaults).
  """

  resolution: int = 144
  faces: tuple[int, int] = (3000, 12000)
  remesh: str = "adaptive"
  joint_zone: float = 1.3
  fine_prob: float = 0.55
  fine_rigged_prob: float = 0.6
  end_joint_prob: float = 0.6
  asymmetry: float = 0.004
  blend: float = 0.6
  weight_blend: float = 1.0
  max_influences: int = 4
  min_radius_cells: float = 1.6
  category_weights: tuple[float, ...] | None = None

  def __post_init__(self):
    if self.remesh not in REMESH_MODES:
      raise InputError(None, f"remesh must be one of {', '.join(REMESH_MODES)}, got {self.remesh!r}")
    if not 32 <= self.resolution <= 512:
      raise InputError(None, f"resolution {self.resolution} outside 32..512")
    lo, hi = self.faces
    if not 200 <= lo <= hi:
      raise InputError(None, f"faces range {self.faces} must satisfy 200 <= low <= high")
    if self.category_weights is not None and (
        len(self.category_weights) != len(CATEGORIES) or min(self.category_weights) < 0 or
        sum(self.category_weights) <= 0):
      raise InputError(None, f"category_weights needs {len(CATEGORIES)} non-negative numbers")
    if self.max_influences < 1:
      raise InputError(None, "max_influences must be at least 1")


@dataclasses.dataclass(frozen=True, eq=False)
class Character:
  """One generated character: mesh, rig (skeleton + N × J skin weights) and metadata."""

  name: str
  category: str
  seed: int
  mesh: Mesh
  rig: Rig
  meta: dict

  @property
  def skeleton(self) -> Skeleton:
    return self.rig.skeleton


# =============================================================================== small maths


def _unit(v) -> np.ndarray:
  v = np.asarray(v, np.float64)
  n = np.linalg.norm(v)
  return v / n if n > 0 else v


def _rot(axis, angle: float) -> np.ndarray:
  """Rotation matrix about `axis` by `angle` radians (Rodrigues)."""
  k = _unit(axis)
  K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
  return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _frame(axis, lateral=(1.0, 0.0, 0.0)) -> np.ndarray:
  """3 × 3 matrix with columns (u, v, axis): u is `lateral` made perpendicular to `axis`."""
  z = _unit(axis)
  for hint in (lateral, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
    u = np.asarray(hint, np.float64) - np.dot(hint, z) * z
    if np.linalg.norm(u) > 1e-6:
      break
  u = _unit(u)
  return np.stack([u, np.cross(z, u), z], axis=1)


def _dir(yaw: float, pitch: float) -> np.ndarray:
  """Unit vector: yaw about +y from +x toward +z... measured in degrees; pitch up from the x-z
  plane.  _dir(0, 0) = +x, _dir(90, 0) = +z, _dir(0, -90) = -y."""
  a, b = math.radians(yaw), math.radians(pitch)
  return np.array([math.cos(b) * math.cos(a), math.sin(b), math.cos(b) * math.sin(a)])


# ==================================================================== implicit surface field


def _smin_sorted(d: np.ndarray, k: np.ndarray) -> np.ndarray:
  """Smooth minimum over the last axis: parts sorted by distance, polynomial smin with width
  min(k_nearest, k_part).  Parts farther than the nearest by more than their k do not matter,
  which makes pruning distant parts exact."""
  if d.shape[-1] == 1:
    return d[..., 0]
  order = np.argsort(d, axis=-1, kind="stable")
  d = np.take_along_axis(d, order, -1)
  k = np.take_along_axis(np.broadcast_to(k, d.shape), order, -1)
  acc = d[..., 0].copy()
  k0 = k[..., 0]
  for t in range(1, d.shape[-1]):
    kt = np.minimum(k[..., t], k0)
    h = np.maximum(kt - np.abs(acc - d[..., t]), 0.0) / kt
    acc = np.minimum(acc, d[..., t]) - h * h * kt * 0.25
  return acc


@dataclasses.dataclass
class _Parts:
  """Implicit parts packed as arrays: round cones and oriented ellipsoids."""

  ca: np.ndarray      # (C, 3) cone start
  cb: np.ndarray      # (C, 3) cone end
  cra: np.ndarray     # (C,) radius at start
  crb: np.ndarray     # (C,) radius at end
  ec: np.ndarray      # (E, 3) ellipsoid centre
  eR: np.ndarray      # (E, 3, 3) columns: the ellipsoid's axes in world coordinates
  er: np.ndarray      # (E, 3) radii along those axes
  owner: np.ndarray   # (C + E,) joint owning each part (cones first)
  size: np.ndarray    # (C + E,) a radius for each part (blend and weight widths)
  blend: float

  @property
  def num_cones(self) -> int:
    return len(self.ca)

  @property
  def k(self) -> np.ndarray:
    return self.blend * self.size

  def bounds(self) -> tuple[np.ndarray, np.ndarray]:
    lo = [np.minimum(self.ca - self.cra[:, None], self.cb - self.crb[:, None]).min(0)] if len(
        self.ca) else []
    hi = [np.maximum(self.ca + self.cra[:, None], self.cb + self.crb[:, None]).max(0)] if len(
        self.ca) else []
    if len(self.ec):
      ext = np.abs(self.eR * self.er[:, None, :]).sum(2)  # half-extent of the rotated box
      lo.append((self.ec - ext).min(0))
      hi.append((self.ec + ext).max(0))
    return np.min(lo, axis=0), np.max(hi, axis=0)

  # ---- distances. pts (..., n, 3); parameter arrays with matching leading dims and K parts.

  @staticmethod
  def _cone_d(pts, a, b, ra, rb):
    ba = b - a
    l2 = np.maximum(np.sum(ba * ba, -1), 1e-18)
    rr = ra - rb
    a2 = np.maximum(l2 - rr * rr, 1e-18)
    il2 = 1.0 / l2
    pp = np.sum(pts * pts, -1)[..., None]
    y = pts @ np.swapaxes(ba, -1, -2) - np.sum(a * ba, -1)[..., None, :]
    pa2 = pp - 2.0 * (pts @ np.swapaxes(a, -1, -2)) + np.sum(a * a, -1)[..., None, :]
    l2 = l2[..., None, :]
    rr = rr[..., None, :]
    a2 = a2[..., None, :]
    il2 = il2[..., None, :]
    x2 = np.maximum(l2 * (l2 * pa2 - y * y), 0.0)
    z = y - l2
    y2 = y * y * l2
    z2 = z * z * l2
    kk = np.sign(rr) * rr * rr * x2
    d1 = np.sqrt(x2 + z2) * il2 - rb[..., None, :]
    d2 = np.sqrt(x2 + y2) * il2 - ra[..., None, :]
    d3 = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - ra[..., None, :]
    return np.where(np.sign(z) * a2 * z2 > kk, d1, np.where(np.sign(y) * a2 * y2 < kk, d2, d3))

  @staticmethod
  def _ell_d(pts, c, R, r):
    # q = R^T (p - c): (..., n, K, 3)
    K = c.shape[-2]
    M = np.swapaxes(R, -1, -2).reshape(R.shape[:-3] + (K * 3, 3))  # rows: axis vectors
    q = (pts @ np.swapaxes(M, -1, -2)).reshape(pts.shape[:-1] + (K, 3))
    q = q - np.einsum("...kij,...ki->...kj", R, c)[..., None, :, :]
    r = r[..., None, :, :]
    k0 = np.sqrt(np.sum((q / r) ** 2, -1))
    k1 = np.sqrt(np.sum((q / (r * r)) ** 2, -1))
    return np.where(k1 > 1e-12, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -r.min(-1))

  def distances(self, pts: np.ndarray) -> np.ndarray:
    """(N, C + E) distance estimate from each point to each part (negative inside)."""
    pts = np.asarray(pts, np.float64)
    out = np.empty((len(pts), len(self.owner)))
    step = max(1, 400_000 // max(1, len(self.owner)))
    C = self.num_cones
    for s in range(0, len(pts), step):
      p = pts[s:s + step]
      if C:
        out[s:s + step, :C] = self._cone_d(p, self.ca, self.cb, self.cra, self.crb)
      if len(self.ec):
        out[s:s + step, C:] = self._ell_d(p, self.ec, self.eR, self.er)
    return out

  def value(self, pts: np.ndarray) -> np.ndarray:
    return _smin_sorted(self.distances(pts), self.k)

  def gradient(self, pts: np.ndarray, eps: float) -> np.ndarray:
    g = np.empty((len(pts), 3))
    for a in range(3):
      e = np.zeros(3)
      e[a] = eps
      g[:, a] = (self.value(pts + e) - self.value(pts - e)) / (2 * eps)
    return g

  def project(self, pts: np.ndarray, eps: float, iterations: int = 2) -> np.ndarray:
    """Moves points onto the zero level set by Newton steps along the gradient."""
    x = np.asarray(pts, np.float64).copy()
    for _ in range(iterations):
      f = self.value(x)
      g = self.gradient(x, eps)
      g2 = np.maximum(np.sum(g * g, 1), 1e-12)
      step = (f / g2)[:, None] * g
      n = np.linalg.norm(step, axis=1, keepdims=True)
      x -= step * np.minimum(1.0, 2 * eps / np.maximum(n, 1e-30) * 4)  # at most 8 eps a step
    return x

  # ---- the sampled grid

  def sample_grid(self, origin: np.ndarray, h: float, shape: tuple[int, int, int],
                  block: int = 8) -> np.ndarray:
    """Field values on the grid origin + h·(i, j, k); exact near the surface, and elsewhere the
    block-centre value (whose sign is right for the whole block)."""
    nb = [s // block for s in shape]
    ii = [np.arange(n) * block + (block - 1) / 2 for n in nb]
    centres = origin + h * np.stack(np.meshgrid(*ii, indexing="ij"), -1).reshape(-1, 3)
    rho = 1.5 * math.sqrt(3) * (block - 1) / 2 * h  # block half-diagonal, with slack
    dc = self.distances(centres)
    fc = _smin_sorted(dc, self.k)
    vol = np.repeat(np.repeat(np.repeat(fc.reshape(nb), block, 0), block, 1), block, 2)
    surface = np.flatnonzero(np.abs(fc) <= rho + 2 * h)
    if len(surface) == 0:
      return vol
    C = self.num_cones
    E = len(self.ec)
    dmin = dc[surface].min(1, keepdims=True)
    relevant = dc[surface] <= dmin + 2 * rho + self.k[None, :]
    # padding parts far away so every block has the same number of parts within a chunk
    far = np.full(3, 1e4)
    ca = np.concatenate([self.ca, far[None]])
    cb = np.concatenate([self.cb, far[None] + 1e-3])
    cra = np.concatenate([self.cra, [1e-4]])
    crb = np.concatenate([self.crb, [1e-4]])
    ec = np.concatenate([self.ec, far[None]])
    eR = np.concatenate([self.eR, np.eye(3)[None]])
    er = np.concatenate([self.er, np.full((1, 3), 1e-4)])
    kc = np.concatenate([self.k[:C], [1e-4]])
    ke = np.concatenate([self.k[C:], [1e-4]])
    rc, re_ = relevant[:, :C], relevant[:, C:]
    nc, ne = rc.sum(1), re_.sum(1)
    order = np.argsort(nc + ne, kind="stable")
    local = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), -1).reshape(-1, 3)
    bidx = np.stack(np.unravel_index(surface, nb), -1)  # (S, 3) block coordinates
    pos = 0
    while pos < len(order):
      kmax = int(nc[order[pos]] + ne[order[pos]])
      chunk_len = max(1, 3_000_000 // (block ** 3 * max(kmax, 1) * 2))
      sel = order[pos:pos + chunk_len]
      pos += len(sel)
      Kc = max(1, int(nc[sel].max()))
      Ke = max(1, int(ne[sel].max()))
      ic = np.argsort(~rc[sel], axis=1, kind="stable")[:, :Kc]
      ic = np.where(np.take_along_axis(rc[sel], ic, 1), ic, C)
      ie = np.argsort(~re_[sel], axis=1, kind="stable")[:, :Ke]
      ie = np.where(np.take_along_axis(re_[sel], ie, 1), ie, E)
      nodes = bidx[sel][:, None, :] * block + local[None]  # (b, n, 3)
      pts = origin + h * nodes
      d = np.concatenate([self._cone_d(pts, ca[ic], cb[ic], cra[ic], crb[ic]),
                          self._ell_d(pts, ec[ie], eR[ie], er[ie])], -1)
      k = np.concatenate([kc[ic], ke[ie]], -1)[:, None, :]
      f = _smin_sorted(d, k)
      vol[nodes[..., 0], nodes[..., 1], nodes[..., 2]] = f
    return vol


# ======================================================================== mesh utilities


def _edges_unique(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Unique undirected edges (E, 2) and, per face, the index of edge k = (v_k, v_k+1)."""
  e = np.stack([faces, np.roll(faces, -1, axis=1)], -1).reshape(-1, 2)
  e = np.sort(e, 1)
  uniq, inv = np.unique(e, axis=0, return_inverse=True)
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
  used = np.zeros(len(v), bool)
  used[f.reshape(-1)] = True
  remap = np.cumsum(used) - 1
  return np.ascontiguousarray(v[used]), remap[f]


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
  return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)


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


def _relax(v: np.ndarray, f: np.ndarray, project: Callable[[np.ndarray], np.ndarray],
           iterations: int = 3) -> np.ndarray:
  """Tangential Laplacian relaxation (evens out edge lengths), projected back each time."""
  A = _adjacency(f, len(v))
  for _ in range(iterations):
    n = _vertex_normals(v, f)
    lap = A @ v - v
    lap -= np.sum(lap * n, 1, keepdims=True) * n
    v = project(v + 0.6 * lap)
  return v


# ------------------------------------------------------------------------ rigid primitives


def _grid_cube(n: int) -> tuple[np.ndarray, np.ndarray]:
  """Closed surface of [-1, 1]³, n × n quads a side, spaced densely toward the edges."""
  t = np.sin(np.linspace(-np.pi / 2, np.pi / 2, n + 1))
  verts, faces = [], []
  base = 0
  for axis in range(3):
    for sgn in (1.0, -1.0):
      u, w = np.meshgrid(t, t, indexing="ij")
      p = np.zeros(u.shape + (3,))
      a1, a2 = (axis + 1) % 3, (axis + 2) % 3
      p[..., axis] = sgn
      p[..., a1] = u
      p[..., a2] = w
      idx = base + np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
      q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
      tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
      if sgn < 0:
        tri = tri[:, ::-1]
      verts.append(p.reshape(-1, 3))
      faces.append(tri)
      base += (n + 1) ** 2
  v = np.concatenate(verts)
  f = np.concatenate(faces)
  _, first, inv = np.unique(np.round(v, 9), axis=0, return_index=True, return_inverse=True)
  order = np.argsort(first)
  rank = np.empty_like(order)
  rank[order] = np.arange(len(order))
  return v[first[order]], rank[inv.reshape(-1)][f]


def _rounded_box(center, R, half, radius: float, n: int) -> tuple[np.ndarray, np.ndarray]:
  half = np.asarray(half, np.float64)
  radius = float(min(radius, 0.95 * half.min()))
  v, f = _grid_cube(n)
  s = v * half
  inner = np.clip(s, -(half - radius), half - radius)
  d = s - inner
  dn = np.linalg.norm(d, axis=1, keepdims=True)
  s = inner + radius * d / np.maximum(dn, 1e-12)
  return s @ np.asarray(R).T + center, f


def _uv_sphere(center, radius, n: int = 12, radii=None, R=None) -> tuple[np.ndarray, np.ndarray]:
  lat = np.linspace(0, np.pi, n + 1)[1:-1]
  lon = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
  la, lo = np.meshgrid(lat, lon, indexing="ij")
  ring = np.stack([np.sin(la) * np.cos(lo), np.cos(la), np.sin(la) * np.sin(lo)], -1).reshape(-1, 3)
  v = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]])
  m = 2 * n
  faces = []
  for j in range(m):
    faces.append([0, 1 + (j + 1) % m, 1 + j])
  for i in range(n - 2):
    for j in range(m):
      a, b = 1 + i * m + j, 1 + i * m + (j + 1) % m
      c, d = a + m, b + m
      faces += [[a, b, d], [a, d, c]]
  last = len(v) - 1
  for j in range(m):
    a = 1 + (n - 2) * m + j
    faces.append([a, 1 + (n - 2) * m + (j + 1) % m, last])
  f = np.asarray(faces, np.int64)
  scale = np.asarray(radii if radii is not None else [radius] * 3, np.float64)
  v = v * scale
  if R is not None:
    v = v @ np.asarray(R).T
  if _signed_volume(v, f) < 0:
    f = f[:, ::-1]
  return v + center, f


def _tube(points, radii, sections: int = 12, caps: str = "round") -> tuple[np.ndarray, np.ndarray,
                                                                           np.ndarray]:
  """A closed tube along a polyline; returns vertices, faces and each vertex's arc parameter
  in [0, 1] (for weighting)."""
  P = np.asarray(points, np.float64)
  r = np.asarray(radii, np.float64)
  n = len(P)
  tang = np.gradient(P, axis=0)
  tang /= np.linalg.norm(tang, axis=1, keepdims=True)
  # parallel-transported frame
  u = _frame(tang[0])[:, 0]
  us = []
  for t in tang:
    u = u - np.dot(u, t) * t
    u = _unit(u) if np.linalg.norm(u) > 1e-9 else _frame(t)[:, 0]
    us.append(u)
  us = np.asarray(us)
  ws = np.cross(tang, us)
  ang = np.linspace(0, 2 * np.pi, sections, endpoint=False)
  ring = (np.cos(ang)[None, :, None] * us[:, None] + np.sin(ang)[None, :, None] * ws[:, None])
  v = (P[:, None] + r[:, None, None] * ring).reshape(-1, 3)
  seg = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
  arc = np.repeat(seg / max(seg[-1], 1e-12), sections)
  faces = []
  for i in range(n - 1):
    for j in range(sections):
      a, b = i * sections + j, i * sections + (j + 1) % sections
      c, d = a + sections, b + sections
      faces += [[a, c, d], [a, d, b]]
  start = len(v)
  tip0 = P[0] - tang[0] * (r[0] * 0.6 if caps == "round" else 0.0)
  tip1 = P[-1] + tang[-1] * (r[-1] * 0.6 if caps == "round" else 0.0)
  v = np.concatenate([v, [tip0, tip1]])
  arc = np.concatenate([arc, [0.0, 1.0]])
  for j in range(sections):
    faces.append([start, j, (j + 1) % sections])
    a, b = (n - 1) * sections + j, (n - 1) * sections + (j + 1) % sections
    faces.append([start + 1, b, a])
  f = np.asarray(faces, np.int64)
  if _signed_volume(v, f) < 0:
    f = f[:, ::-1]
  return v, f, arc


# ================================================================================ the builder


_SIDE_SUFFIX = {1: ".L", -1: ".R"}


class _Builder:
  """Collects joints and parts.  Inside `side(s)` coordinates are given for the left side
  (x > 0) and mirrored for s = -1; joints get the side suffix and a small random jitter."""

  def __init__(self, rng: np.random.Generator, cfg: ProceduralConfig):
    self.rng = rng
    self.cfg = cfg
    self.names: list[str] = []
    self.parents: list[int] = []
    self.pos: list[np.ndarray] = []
    self.jrad: list[float] = []
    self.cones: list[tuple] = []     # (owner, a, b, ra, rb)
    self.ells: list[tuple] = []      # (owner, c, R, radii)
    self.rigid: list[tuple] = []     # (vertices, faces, weights {joint: per-vertex array})
    self.bone_radii: list[float] = []
    self.fine: dict[str, str] = {}
    self.ends = bool(rng.random() < cfg.end_joint_prob)
    self.variant = ""
    self.forward: tuple[str, str] | None = None
    self.rigid_only = False
    self._side = 0
    self._rfac = 1.0

  # ---- random draws
  def u(self, lo: float, hi: float) -> float:
    return float(self.rng.uniform(lo, hi))

  def chance(self, p: float) -> bool:
    return bool(self.rng.random() < p)

  def randint(self, lo: int, hi: int) -> int:
    """Uniform integer in lo..hi inclusive."""
    return int(self.rng.integers(lo, hi + 1))

  def pick(self, options: Sequence):
    return options[int(self.rng.integers(len(options)))]

  def fine_state(self, kind: str, p_present: float | None = None,
                 p_rigged: float | None = None) -> str:
    """'absent', 'geometry' (modelled, weighted to the parent) or 'rigged'; drawn once a kind."""
    if kind not in self.fine:
      p = self.cfg.fine_prob if p_present is None else p_present
      q = self.cfg.fine_rigged_prob if p_rigged is None else p_rigged
      self.fine[kind] = ("absent" if not self.chance(p) else
                         "rigged" if self.chance(q) else "geometry")
    return self.fine[kind]

  # ---- sides
  @contextlib.contextmanager
  def side(self, s: int) -> Iterator[None]:
    prev = self._side, self._rfac
    self._side = s
    self._rfac = 1.0 + float(np.clip(self.rng.normal(0.0, 6 * self.cfg.asymmetry), -0.08, 0.08))
    try:
      yield
    finally:
      self._side, self._rfac = prev

  def pair(self, fn: Callable[[float, str], None]) -> None:
    """Builds a left/right pair: fn(sx, tag) draws the left one with x offsets multiplied by sx.
    At the centre the two sides are mirrored copies; on an already sided part (a side head)
    they are the outer and inner copies of that part."""
    if self._side == 0:
      for s in (1, -1):
        with self.side(s):
          fn(1.0, "")
    else:
      fn(1.0, "_out")
      fn(-1.0, "_in")

  def M(self, p) -> np.ndarray:
    p = np.array(p, np.float64)
    if self._side < 0:
      p[..., 0] = -p[..., 0]
    return p

  def r(self, radius: float) -> float:
    return float(radius) * self._rfac

  # ---- joints
  def joint(self, name: str, parent: int | None, p, radius: float = 0.0) -> int:
    p = self.M(p)
    if self._side:
      name = name + _SIDE_SUFFIX[self._side]
      p = p + self.rng.normal(0.0, self.cfg.asymmetry, 3)
    else:
      p[0] = 0.0 if abs(p[0]) < 1e-12 else p[0]
    if name in self.names:
      raise AssertionError(f"duplicate joint {name}")
    self.names.append(name)
    self.parents.append(-1 if parent is None else int(parent))
    self.pos.append(p)
    self.jrad.append(float(radius))
    return len(self.names) - 1

  def end(self, name: str, parent: int, p) -> int | None:
    return self.joint(name, parent, p) if self.ends else None

  def L(self, j: int) -> np.ndarray:
    """Joint position in the current (left) frame."""
    return self.M(self.pos[j])

  def _touch(self, j: int, r: float) -> None:
    self.jrad[j] = max(self.jrad[j], float(r))

  # ---- implicit parts (coordinates in the current frame)
  def cone(self, owner: int, a, b, ra: float, rb: float) -> None:
    self.cones.append((owner, self.M(a), self.M(b), self.r(ra), self.r(rb)))

  def bone(self, ja: int, jb: int, ra: float, rb: float, owner: int | None = None) -> None:
    """Round cone between two joints, owned by `ja` (the bone's joint) unless told."""
    self.cones.append((ja if owner is None else owner, self.pos[ja], self.pos[jb], self.r(ra),
                       self.r(rb)))
    self._touch(ja, self.r(ra))
    self._touch(jb, self.r(rb))
    self.bone_radii.append(self.r(min(ra, rb)))

  def ell(self, owner: int, c, radii, R=None) -> None:
    R = np.eye(3) if R is None else np.asarray(R, np.float64)
    if self._side < 0:
      R = R.copy()
      R[0, :] = -R[0, :]
    self.ells.append((owner, self.M(c), R, np.array([self.r(x) for x in radii])))

  def ell_seg(self, owner: int, a, b, rw: float, rt: float, *, lateral=(1.0, 0.0, 0.0),
              extend: float = 1.0, offset=(0.0, 0.0, 0.0)) -> None:
    """Ellipsoid along segment a→b (half-length |ab|/2·extend): radius rw along `lateral`
    (made perpendicular to the segment), rt along the third axis."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    F = _frame(b - a, lateral)
    half = max(np.linalg.norm(b - a) / 2 * extend, 1e-4)
    self.ell(owner, (a + b) / 2 + np.asarray(offset), (rw, rt, half), F)

  # ---- rigid parts (closed meshes; coordinates in the current frame)
  def rigid_mesh(self, owner: int | dict, v, f) -> None:
    v = self.M(v)
    f = np.asarray(f, np.int64)
    if self._side < 0:
      f = f[:, ::-1]
    if not isinstance(owner, dict):
      owner = {int(owner): np.ones(len(v))}
    self.rigid.append((v, f, owner))

  def box(self, owner, center, half, *, R=None, rounding: float = 0.3, n: int = 4) -> None:
    half = np.asarray([self.r(h) for h in half])
    v, f = _rounded_box(np.zeros(3), np.eye(3) if R is None else R, half,
                        rounding * float(half.min()), n)
    self.rigid_mesh(owner, v + np.asarray(center, np.float64), f)

  def box_seg(self, owner, a, b, w: float, d: float, *, lateral=(1.0, 0.0, 0.0),
              overlap: float = 0.0, rounding: float = 0.3, n: int = 4) -> None:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    F = _frame(b - a, lateral)
    half = (w, d, np.linalg.norm(b - a) / 2 + overlap)
    self.box(owner, (a + b) / 2, half, R=F, rounding=rounding, n=n)

  def sphere(self, owner, c, radius: float, n: int = 8, radii=None, R=None) -> None:
    v, f = _uv_sphere(np.zeros(3), self.r(radius), n,
                      None if radii is None else [self.r(x) for x in radii], R)
    self.rigid_mesh(owner, v + np.asarray(c, np.float64), f)

  # ---- helpers
  def chain(self, name: str, parent: int | None, pts, radii, *, rigged: bool = True,
            owner: int | None = None, first: int = 1, end: bool = True) -> list[int]:
    """Joints name{first}.. at pts[:-1], bones between consecutive points; pts[-1] is the
    tip (an end joint ``name_end`` when the character has end joints).  When not rigged the
    cones are owned by `owner` and no joint is made."""
    pts = [np.asarray(p, np.float64) for p in pts]
    if not rigged:
      for i in range(len(pts) - 1):
        self.cone(owner, pts[i], pts[i + 1], radii[i], radii[i + 1])
      return []
    js = []
    prev = parent
    sep = "_" if name[-1:].isdigit() else ""
    for i, p in enumerate(pts[:-1]):
      prev = self.joint(f"{name}{sep}{first + i}", prev, p)
      js.append(prev)
    tip = self.end(f"{name}_end", js[-1], pts[-1]) if end else None
    for i in range(len(js)):
      nxt = js[i + 1] if i + 1 < len(js) else tip
      if nxt is None:
        self.cone(js[i], self.L(js[i]), pts[i + 1], radii[i], radii[i + 1])
        self._touch(js[i], self.r(radii[i]))
        self.bone_radii.append(self.r(min(radii[i], radii[i + 1])))
      else:
        self.bone(js[i], nxt, radii[i], radii[i + 1])
    return js


# ============================================================================= body pieces
#
# Every `*_params` function draws all the random choices of a piece at the centre, so the
# builders that run inside `_Builder.pair` are deterministic and the two sides match (apart
# from the jitter `_Builder` adds on purpose).


def _head_params(b: _Builder, head_h: float, human: bool) -> dict:
  P = dict(head_h=head_h, human=human,
           hw=head_h * (b.u(0.36, 0.42) if human else b.u(0.42, 0.58)),
           hd=head_h * (b.u(0.42, 0.5) if human else b.u(0.40, 0.52)),
           jaw=b.chance(0.25 if human else 0.45),
           nose=b.chance(0.5 if human else 0.6),
           nose_size=(b.u(0.12, 0.22), b.u(0.08, 0.14), b.u(0.15, 0.35)))
  P["ears"] = b.fine_state("ears", 0.35 if human else 0.8)
  if human:
    P.update(ear_len=head_h * b.u(0.2, 0.3), ear_alpha=b.u(70, 95), ear_width=b.u(0.5, 0.7),
             ear_droop=0.0)
  else:
    P.update(ear_len=head_h * b.u(0.35, 1.4), ear_alpha=b.u(5, 80), ear_width=b.u(0.25, 0.45),
             ear_droop=b.u(-25, 25))
  P["ear_segments"] = b.randint(2, 3)
  P["horns"] = b.fine_state("horns", 0.1 if human else 0.35, 0.35)
  P.update(horn_len=head_h * b.u(0.3, 0.9), horn_r=head_h * b.u(0.06, 0.11),
           horn_curl=b.u(-60, 80), horn_out=b.u(0.2, 1.0))
  P["eyes"] = b.fine_state("eyes", 0.55, 0.3)
  P["eye_r"] = head_h * (b.u(0.07, 0.1) if human else b.u(0.08, 0.17))
  return P


def _head_up(b: _Builder, parent: int, base, P: dict, tag: str = "") -> int:
  """An upright head (humanoids, bipeds): the skull sits above the head joint at `base`."""
  head_h, hw, hd, human = P["head_h"], P["hw"], P["hd"], P["human"]
  head = b.joint("head" + tag, parent, base)
  c = b.L(head) + np.array([0.0, head_h * 0.5, head_h * 0.04])
  b.ell(head, c, (hw, head_h * 0.5, hd))
  b._touch(head, 0.5 * hw)
  b.end("head_end" + tag, head, c + (0.0, head_h * 0.36, 0.0))
  if P["jaw"]:
    jaw = b.joint("jaw" + tag, head, c + (0.0, -head_h * 0.12, -hd * 0.15))
    b.ell(jaw, c + (0.0, -head_h * 0.3, hd * 0.3), (hw * 0.72, head_h * 0.2, hd * 0.68))
    b.end("jaw_end" + tag, jaw, c + (0.0, -head_h * 0.34, hd * 0.72))
  if P["nose"]:
    nx, ny, nz = P["nose_size"]
    b.ell(head, c + (0.0, -head_h * 0.04, hd * 0.92), (hw * nx, head_h * ny, hd * nz))

  if P["ears"] != "absent":
    rigged = P["ears"] == "rigged"
    length, n = P["ear_len"], P["ear_segments"]
    width = length * P["ear_width"]

    def ear(sx: float, etag: str) -> None:
      base_e = c + (sx * hw * 0.75, head_h * (0.08 if human else 0.28), -hd * 0.15)
      a = math.radians(P["ear_alpha"])
      d = _unit((sx * math.sin(a), math.cos(a), -0.15))
      droop = _rot((0.0, 0.0, 1.0), -sx * math.radians(P["ear_droop"]) / n)
      pts, p = [base_e], base_e
      for _ in range(n):
        p = p + d * length / n
        pts.append(p)
        d = droop @ d
      widths = [width * (1.0 - 0.55 * i / n) for i in range(n + 1)]
      thick = [max(0.28 * w, 0.004) for w in widths]
      owners = (b.chain("ear" + etag, head, pts, [0.7 * x for x in thick]) if rigged else [])
      for i in range(n):
        o = owners[i] if rigged else head
        lat = np.cross(pts[i + 1] - pts[i], (0.0, 0.0, 1.0))
        b.ell_seg(o, pts[i], pts[i + 1], 0.5 * (widths[i] + widths[i + 1]),
                  0.5 * (thick[i] + thick[i + 1]), lateral=lat, extend=1.25)

    b.pair(ear)

  if P["horns"] != "absent":
    rigged = P["horns"] == "rigged"

    def horn(sx: float, htag: str) -> None:
      base_h = c + (sx * hw * 0.45, head_h * 0.36, -hd * 0.05)
      d = _unit((sx * P["horn_out"], 1.0, 0.1))
      curl = _rot((1.0, 0.0, 0.0), -math.radians(P["horn_curl"]) / 9)
      pts, p = [base_h - d * P["horn_r"]], base_h - d * P["horn_r"]
      for _ in range(9):
        p = p + d * P["horn_len"] / 9
        pts.append(p)
        d = curl @ d
      radii = np.linspace(P["horn_r"], P["horn_r"] * 0.12, len(pts))
      v, f, arc = _tube(np.asarray(pts), radii, sections=12)
      if rigged:
        h1 = b.joint("horn1" + htag, head, pts[1])
        h2 = b.joint("horn2" + htag, h1, pts[5])
        b.end("horn_end" + htag, h2, pts[8])
        w2 = np.clip((arc - 0.35) / 0.2, 0.0, 1.0)
        owner = {h1: 1.0 - w2, h2: w2}
        b._touch(h1, P["horn_r"])
        b._touch(h2, P["horn_r"] * 0.6)
      else:
        owner = head
      b.rigid_mesh(owner, v, f)

    b.pair(horn)

  if P["eyes"] != "absent":
    er = P["eye_r"]

    def eye(sx: float, etag: str) -> None:
      x, y = sx * hw * 0.42, head_h * 0.08
      zs = hd * math.sqrt(max(0.05, 1 - (x / hw) ** 2 - (y / (head_h / 2)) ** 2))
      centre = c + (x, y, zs - er * 0.45)
      owner = b.joint("eye" + etag, head, centre) if P["eyes"] == "rigged" else head
      b.sphere(owner, centre, er, n=8)

    b.pair(eye)
  return head


_FINGERS = {3: ("thumb", "index", "middle"), 4: ("thumb", "index", "middle", "pinky"),
            5: ("thumb", "index", "middle", "ring", "pinky")}


def _arm_params(b: _Builder, t: float, human: bool, scale: float = 1.0) -> dict:
  ua = b.u(0.15, 0.18) * scale
  hs = (b.u(0.9, 1.1) if human else b.u(1.0, 1.5)) * scale ** 0.5
  P = dict(clavicle=b.chance(0.7), ua=ua, fa=ua * b.u(0.85, 1.0),
           ra=0.036 * t * b.u(0.85, 1.15), rf=0.029 * t, rw=0.023 * t,
           theta=b.u(0, 50), phi=b.u(0, 12), bend=b.u(3, 20), muscle=b.chance(0.5),
           hs=hs, palm_len=0.065 * hs, palm_w=0.04 * hs * t ** 0.5,
           fingers=b.fine_state("fingers", 0.8 if human else 0.6),
           n_fingers=5 if human and b.chance(0.8) else b.randint(3, 5),
           n_seg=3 if human else b.randint(2, 3), curl=b.u(3, 15), spread=b.u(5, 14),
           finger_r=0.0105 * hs * t ** 0.5)
  P["finger_len"] = [b.u(0.9, 1.1) for _ in range(5)]
  return P


def _arm(b: _Builder, parent: int, shoulder, P: dict, prefix: str = "") -> None:
  """One arm from `shoulder` (left frame): clavicle, shoulder, elbow, wrist, hand, fingers."""
  sh = np.asarray(shoulder, np.float64)
  if P["clavicle"]:
    par = b.joint(prefix + "clavicle", parent, (0.03, sh[1] + 0.005, sh[2] + 0.01))
  else:
    par = parent
  shj = b.joint(prefix + "shoulder", par, sh)
  if P["clavicle"]:
    b.bone(par, shj, P["ra"] * 0.9, P["ra"])
  d = _dir(P["phi"], -P["theta"])
  elbow_p = b.L(shj) + d * P["ua"]
  el = b.joint(prefix + "elbow", shj, elbow_p)
  b.bone(shj, el, P["ra"], P["rf"])
  if P["muscle"]:
    b.ell_seg(shj, b.L(shj) + d * P["ua"] * 0.2, b.L(shj) + d * P["ua"] * 0.75, P["ra"] * 1.15,
              P["ra"] * 1.05, lateral=(0.0, 0.0, 1.0))
  side_axis = _unit(np.cross(d, (0.0, 1.0, 0.0)))
  d2 = _rot(np.cross(d, side_axis), math.radians(P["bend"])) @ d
  if d2[2] < d[2]:
    d2 = _rot(np.cross(d, side_axis), -math.radians(P["bend"])) @ d
  wr = b.joint(prefix + "wrist", el, b.L(el) + d2 * P["fa"])
  b.bone(el, wr, P["rf"], P["rw"])
  b.ell_seg(el, b.L(el) + d2 * P["fa"] * 0.1, b.L(el) + d2 * P["fa"] * 0.6, P["rf"] * 1.1,
            P["rf"] * 1.0, lateral=(0.0, 0.0, 1.0))
  # hand frame: d2 along the hand, s toward the thumb (front), n the back of the hand
  s = _unit(np.cross(d2, (0.0, 1.0, 0.0)))
  if s[2] < 0:
    s = -s
  n = _unit(np.cross(s, d2))
  w0 = b.L(wr)
  pl, pw = P["palm_len"], P["palm_w"]
  thick = max(0.45 * pw, 0.012)
  state = P["fingers"]
  R = np.stack([s, n, d2], 1)
  if state == "absent":  # mitten hand
    b.ell(wr, w0 + d2 * pl * 0.6, (pw * 1.1, thick * 1.2, pl * 0.85), R)
    b.end(prefix + "hand_end", wr, w0 + d2 * pl * 1.1)
    return
  b.ell(wr, w0 + d2 * pl * 0.5, (pw, thick, pl * 0.6), R)
  names = _FINGERS[P["n_fingers"]]
  rigged = state == "rigged"
  rf = P["finger_r"]
  base_lens = {"thumb": 0.028, "index": 0.03, "middle": 0.033, "ring": 0.031, "pinky": 0.025}
  others = [nm for nm in names if nm != "thumb"]
  offs = np.linspace(0.75, -0.75, len(others)) * pw
  for i, nm in enumerate(names):
    seglen = base_lens[nm] * P["hs"] * P["finger_len"][i]
    if nm == "thumb":
      start = w0 + d2 * pl * 0.2 + s * pw * 0.75 - n * thick * 0.3
      fd = _unit(d2 * 0.55 + s * 0.8 - n * 0.25)
      nseg = 2 if P["n_seg"] == 2 else 3
    else:
      start = w0 + d2 * pl * 0.95 + s * offs[i - 1]
      fd = _rot(n, math.radians(P["spread"]) * offs[i - 1] / pw) @ d2
      nseg = P["n_seg"]
    curl = _rot(s if nm != "thumb" else -n, -math.radians(P["curl"]))
    pts, p = [start], start
    for k in range(nseg):
      p = p + fd * seglen * (1.0 - 0.12 * k)
      pts.append(p)
      fd = curl @ fd
    radii = [rf * (1.0 - 0.1 * k) for k in range(nseg + 1)]
    if rigged:
      b.chain(prefix + nm, wr, pts, radii)
    else:
      b.chain(prefix + nm, wr, pts, radii, rigged=False, owner=wr)


def _leg_params(b: _Builder, t: float, human: bool, hip_y: float, hip_x: float) -> dict:
  return dict(hip_y=hip_y, hip_x=hip_x, digitigrade=(not human) and b.chance(0.3),
              splay=b.u(0.0, 0.02), knee_fwd=b.u(0.005, 0.03),
              foot_len=b.u(0.13, 0.16) if human else b.u(0.1, 0.2),
              rt=0.062 * t * b.u(0.9, 1.15), rk=0.042 * t, ra=0.03 * t,
              foot_w=0.035 * t ** 0.5, muscle=b.chance(0.6))


def _leg(b: _Builder, hips: int, P: dict) -> None:
  hx, hy, fl = P["hip_x"], P["hip_y"], P["foot_len"]
  ax = hx + P["splay"]
  foot_h = max(P["ra"] * 1.1, 0.025)
  hip = b.joint("hip", hips, (hx, hy, 0.0))
  b.bone(hips, hip, P["rt"] * 0.9, P["rt"])
  if P["digitigrade"]:
    kn = b.joint("knee", hip, (hx + P["splay"] * 0.5, hy * 0.6, 0.07))
    an = b.joint("ankle", kn, (ax, hy * 0.28, -0.05))
    toe = b.joint("toe", an, (ax, foot_h * 0.9, fl * 0.35))
    b.bone(hip, kn, P["rt"], P["rk"])
    b.bone(kn, an, P["rk"], P["ra"])
    b.bone(an, toe, P["ra"], P["ra"] * 0.9)
    tip = (ax, foot_h * 0.7, fl * 0.7)
    te = b.end("toe_end", toe, tip)
    if te is None:
      b.cone(toe, b.L(toe), tip, P["ra"], P["ra"] * 0.8)
    else:
      b.bone(toe, te, P["ra"], P["ra"] * 0.8)
    b.ell(toe, (ax, foot_h * 0.75, fl * 0.5), (P["foot_w"] * 1.3, foot_h * 0.75, fl * 0.32))
    return
  kn = b.joint("knee", hip, (hx + P["splay"] * 0.5, (hy + foot_h) * 0.5 + 0.01, P["knee_fwd"]))
  an = b.joint("ankle", kn, (ax, foot_h, -0.01))
  toe = b.joint("toe", an, (ax, foot_h * 0.55, fl * 0.55))
  b.bone(hip, kn, P["rt"], P["rk"])
  b.bone(kn, an, P["rk"], P["ra"])
  if P["muscle"]:
    b.ell_seg(hip, b.L(hip) * (1, 1, 0) + (0, -0.05, 0.01), b.L(kn) + (0, 0.08, 0),
              P["rt"] * 1.12, P["rt"] * 1.1)
    b.ell_seg(kn, b.L(kn) + (0, -0.04, -0.012), b.L(kn) + (0, -0.18, -0.01),
              P["rk"] * 1.15, P["rk"] * 1.2)
  # foot: heel to the ball, then the toes
  b.ell(an, (ax, foot_h * 0.55, fl * 0.12), (P["foot_w"], foot_h * 0.55, fl * 0.45))
  tip = (ax, foot_h * 0.45, fl * 0.85)
  te = b.end("toe_end", toe, tip)
  if te is None:
    b.cone(toe, b.L(toe), tip, foot_h * 0.5, foot_h * 0.42)
    b._touch(toe, foot_h * 0.5)
  else:
    b.bone(toe, te, foot_h * 0.5, foot_h * 0.42)
  b.ell(toe, (ax, foot_h * 0.45, fl * 0.68), (P["foot_w"] * 1.05, foot_h * 0.45, fl * 0.2))


def _tail_params(b: _Builder, *, n: tuple[int, int], length: tuple[float, float], r0: float,
                 pitch0: tuple[float, float] = (-40, -10),
                 bend: tuple[float, float] = (-5, 15)) -> dict:
  state = b.fine_state("tail_tip")
  return dict(n=b.randint(*n), length=b.u(*length), r0=r0, pitch0=b.u(*pitch0),
              bend=b.u(*bend), tip=state, tip_n=b.randint(1, 3), taper=b.u(0.15, 0.35))


def _tail(b: _Builder, parent: int, start, P: dict, name: str = "tail") -> list[int]:
  """A tail from `start` backwards (-z), bending up by P['bend'] degrees a segment."""
  n = P["n"]
  extra = P["tip_n"] if P["tip"] != "absent" else 0
  total = n + extra
  seg = P["length"] / total
  d = _unit((0.0, math.sin(math.radians(P["pitch0"])), -math.cos(math.radians(P["pitch0"]))))
  pts, p = [np.asarray(start, np.float64)], np.asarray(start, np.float64)
  for _ in range(total):
    p = p + d * seg
    pts.append(p)
    d = _rot((1.0, 0.0, 0.0), -math.radians(P["bend"])) @ d
  radii = list(P["r0"] * (1.0 - (1.0 - P["taper"]) * np.linspace(0, 1, total + 1) ** 0.8))
  if P["tip"] == "rigged" or extra == 0:
    js = b.chain(name, parent, pts, radii)
  else:
    js = b.chain(name, parent, pts[:n + 1], radii[:n + 1], end=False)
    b.chain(name, parent, pts[n:], radii[n:], rigged=False, owner=js[-1])
  return js


def _wing_params(b: _Builder, span: float, kind: str) -> dict:
  return dict(kind=kind, span=span, lift=b.u(0.0, 0.5), sweep=b.u(0.0, 0.3),
              chord=span * b.u(0.25, 0.4), r=max(0.012, span * 0.03),
              tip=b.fine_state("wing_tip"), fingers=b.randint(2, 3))


def _bat_wing(b: _Builder, parent: int, root, P: dict) -> None:
  """A membrane wing (bat, dragon, demon): up-out from the back, membrane hanging below."""
  s, r = P["span"], P["r"]
  root = np.asarray(root, np.float64)
  w1 = b.joint("wing1", parent, root)
  p2 = root + np.array([0.28, 0.2 + 0.2 * P["lift"], -0.12 - 0.1 * P["sweep"]]) * s
  w2 = b.joint("wing2", w1, p2)
  p3 = p2 + np.array([0.38, 0.06 + 0.1 * P["lift"], -0.05 - 0.1 * P["sweep"]]) * s
  w3 = b.joint("wing3", w2, p3)
  b.bone(w1, w2, r * 1.2, r)
  b.bone(w2, w3, r, r * 0.8)
  down = np.array([0.0, -1.0, -0.2])
  b.ell_seg(w1, b.L(w1), b.L(w2), P["chord"] * 0.35, max(r * 0.45, 0.006), lateral=down,
            extend=1.1, offset=down * P["chord"] * 0.3)
  # wing fingers fan out from the wrist with the membrane between them
  rigged = P["tip"] == "rigged"
  for k in range(P["fingers"]):
    ang = math.radians(-15 - 55 * k / max(1, P["fingers"] - 1))
    fd = _unit(np.array([math.cos(ang), math.sin(ang), -0.15]))
    tip = b.L(w3) + fd * s * (0.45 - 0.08 * k)
    pts = [b.L(w3), b.L(w3) + (tip - b.L(w3)) * 0.55, tip]
    if rigged:
      js = b.chain(f"wingfinger{k + 1}", w3, pts, [r * 0.8, r * 0.6, r * 0.45])
      owners = js + [js[-1]]
    else:
      b.chain("x", None, pts, [r * 0.8, r * 0.6, r * 0.45], rigged=False, owner=w3)
      owners = [w3, w3]
    mid = b.L(w3) + (tip - b.L(w3)) * 0.5 + down * P["chord"] * 0.22
    b.ell_seg(owners[0], b.L(w3) + down * P["chord"] * 0.1, tip, P["chord"] * 0.42,
              max(r * 0.4, 0.006), lateral=down, extend=0.55,
              offset=(mid - (b.L(w3) + tip) / 2) * 0.6)
  b.ell_seg(w2, b.L(w2), b.L(w3), P["chord"] * 0.45, max(r * 0.45, 0.006), lateral=down,
            extend=1.05, offset=down * P["chord"] * 0.4)
