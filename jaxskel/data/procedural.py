"""Procedural rigged creatures: seeded characters with an exact skeleton, a mesh and skin weights.

The paper trained on 3,193 artist-rigged characters that cannot be downloaded here; this module
makes stand-ins.  `generate(seed)` builds one character of one of `CATEGORIES` and is a pure
function of (seed, category, config): the same arguments give the same arrays and, through
`write_character`, byte-identical files (on one platform; see `ProceduralConfig`).

How a character is made
-----------------------
1. **Skeleton and parts.**  A category builder draws proportions, thickness profiles, bone counts
   and optional parts from ``np.random.default_rng([seed, category])`` and places joints (y up,
   facing +z, the character's left on +x).  Every piece of geometry is a *part* owned by one
   joint: a round cone (tapered capsule) along each bone, owned by the bone's parent joint (the
   joint whose rotation moves it); ellipsoids for heads, torsos, muscles, fins, ears and wing
   membranes; and, for robots, toys, eyes and horns, rigid closed meshes (rounded boxes,
   spheres, tubes) that stay separate components.  Paired parts are built for the left side and
   mirrored to x < 0; each side is shifted by a small random offset, its radii scaled by a small
   random factor and each of its joints jittered a little more (`ProceduralConfig.asymmetry`),
   and its joints are named ``NAME.L`` / ``NAME.R`` as artists do; centre joints lie exactly on
   x = 0.  End joints sit inside the tips, about 1.5 radii from the end.
2. **Surface.**  The implicit parts are smoothly unioned (polynomial smooth minimum, starting
   from the nearest part, with width ``blend`` × the thinner part's radius, so distant parts
   change nothing) into one signed distance field sampled on a grid of ``resolution`` cells
   along the longest side.  Sampling is hierarchical: 16³-node superblocks, then 4³-node blocks
   near the surface, each evaluated with only the parts that can reach it.  Parts thinner than
   ``min_radius_cells`` cells are thickened.  Marching cubes (scikit-image) gives a closed
   surface; quadric decimation (fast-simplification) brings it to the face budget (drawn
   log-uniformly in ``faces``, at least 70 faces a joint); the rare edges where decimation
   pinches two sheets together are split again, so every component is closed and
   edge-manifold.
3. **Remeshing.**  ``remesh="adaptive"`` (the default) mimics artists' edge loops: after
   Delaunay edge flips (which remove decimation slivers without moving vertices), faces within
   ``joint_zone`` limb radii (at most 40 % of the adjacent bones) of each articulated joint are
   split 1:4 by red-green refinement, the new vertices projected onto the implicit surface; the
   decimation budget is lowered so that the total stays near the target.  Edges near joints
   are then about two thirds as long as elsewhere.  ``remesh="uniform"`` skips the refinement
   and relaxes the mesh tangentially instead (tips kept), so density carries no joint cue.
4. **Skin weights.**  For each vertex of the implicit surface every part's distance d_i is
   computed; a part weighs ``(1 - (d_i - d_min) / tau)²`` (zero beyond tau), with tau =
   ``weight_blend`` × the smaller of the part's and the nearest part's radius, and only parts
   whose owner is the nearest part's owner, its parent or a child may weigh (so fingers, legs
   and a hanging arm do not bleed into their neighbours).  Part weights are summed per owner
   joint, smoothed twice over the mesh edges, cut to ``max_influences`` per vertex (weights
   under 0.01 dropped) and renormalised: the surface near a joint blends its two bones over
   about one limb radius, as linear blend skinning needs.  Rigid components are weighted 1 to
   their owner (a rigged horn blends between its two segments).
5. **Placement.**  The character is scaled to a typical size for its category (× 0.7–1.4),
   its lowest vertex moved to y = 0 and its z extent centred on 0 (x is left alone: the
   symmetry plane stays x = 0).

Granularity varies: fine parts (fingers, toes, ears, horns, tail tips, wing tips, antennae,
fins, beaks, eyes...) are absent, present as geometry only (weighted to the parent), or present
and rigged, at random (`fine_prob`, `fine_rigged_prob`); a character has end joints or not
(`end_joint_prob`); spine, neck, tail and finger bone counts are drawn.
``Character.meta["fine_parts"]`` records the choices and ``meta["bone_radius_p05"]`` the fifth
percentile of the bones' radii as a fraction of the longest side (a proxy of the paper's
granularity parameter, which is the fifth percentile of the shape diameter near the bones).

Game-character traits (`jaxskel.data.procedural_traits`, ``meta["traits"]``, drawn from their
own random stream at per-category rates): chibi proportions, wings on non-birds, branching
antlers, floating eyes / hands / feet (separate components with their joints inside), props
held in a hand (closed shells overlapping it, skinned to the hand or to one joint inside the
grip) and clothes (skirt, robe, cape, hood: open shells with weights copied from the nearest
body vertices).  ``meta["shells"]`` lists every shell other than the body with its vertex and
face ranges and whether it is closed; `closed_mesh` drops the open ones (the joints lie inside
the closed shells).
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
from jaxskel.data.character import Character
from jaxskel.data import procedural_traits as _traits

GENERATOR_VERSION = "1.1"

CATEGORIES: tuple[str, ...] = ("humanoid", "biped", "quadruped", "bird", "fish", "snake",
                               "insect", "fantasy", "robot", "blob")

# How often each category is drawn when `generate` is given no category (humanoids dominate
# collections of rigged characters; the paper's own dataset is mostly humanoids and bipeds).
DEFAULT_CATEGORY_WEIGHTS: tuple[float, ...] = (0.18, 0.14, 0.14, 0.07, 0.07, 0.07, 0.08, 0.10,
                                               0.09, 0.06)

REMESH_MODES = ("adaptive", "uniform")


@dataclasses.dataclass(frozen=True)
class ProceduralConfig:
  """Settings of the generator (all characters of a data set should share one; the whole
  config is recorded in each character's JSON).  Files are byte-identical for the same seed and
  config on one platform; another CPU or BLAS build may change the last digits of a few
  coordinates.

  resolution: grid cells along the longest side of the implicit surface (marching cubes).
  faces: (low, high) target face count, drawn log-uniformly per character (characters with
    many joints get at least 70 faces a joint; rigid robots land near the range).
  remesh: "adaptive" (denser near articulated joints, as artists model) or "uniform".
  joint_zone: radius of the adaptive refinement around a joint, in limb radii (capped at 40 %
    of the adjacent bones).
  fine_prob: probability that each kind of fine part (fingers, ears, tail tip...) is present.
  fine_rigged_prob: probability that a present fine part has its own joints.
  end_joint_prob: probability that a character has end (leaf) joints at its extremities.
  asymmetry: standard deviation of each side's random offset, as a fraction of the height
    (joints get a further 0.3× jitter); each side's radii are scaled by 1 ± 6× this fraction.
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
  joint_zone: float = 1.6
  fine_prob: float = 0.55
  fine_rigged_prob: float = 0.6
  end_joint_prob: float = 0.6
  asymmetry: float = 0.004
  blend: float = 0.6
  weight_blend: float = 1.0
  max_influences: int = 4
  min_radius_cells: float = 2.0
  category_weights: tuple[float, ...] | None = None

  def __post_init__(self):
    if self.remesh not in REMESH_MODES:
      raise InputError(None, f"remesh must be one of {', '.join(REMESH_MODES)}, "
                       f"got {self.remesh!r}")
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


def _end_point(a, tip, r: float) -> np.ndarray:
  """Where an end joint goes on segment a→tip: inside the tip by 1.5 radii, or by a fifth of
  the segment if that is more (at most 60 % of it)."""
  a, tip = np.asarray(a, np.float64), np.asarray(tip, np.float64)
  seg = tip - a
  n = float(np.linalg.norm(seg))
  back = min(max(0.2 * n, 1.5 * r), 0.6 * n)
  return tip - seg / max(n, 1e-12) * back


def _dir(yaw: float, pitch: float) -> np.ndarray:
  """Unit vector: yaw about +y from +x toward +z... measured in degrees; pitch up from the x-z
  plane.  _dir(0, 0) = +x, _dir(90, 0) = +z, _dir(0, -90) = -y."""
  a, b = math.radians(yaw), math.radians(pitch)
  return np.array([math.cos(b) * math.cos(a), math.sin(b), math.cos(b) * math.sin(a)])


# ==================================================================== implicit surface field


def _smin(d: np.ndarray, k: np.ndarray) -> np.ndarray:
  """Smooth union over the last axis: starting from the nearest part, every other part is
  blended in (polynomial smooth minimum) with width min(k_nearest, k_part).  A part farther
  than the nearest by more than its k changes nothing, which makes pruning distant parts
  exact."""
  if d.shape[-1] == 1:
    return d[..., 0]
  kb = np.broadcast_to(k, d.shape)
  i0 = np.argmin(d, axis=-1)[..., None]
  acc = np.take_along_axis(d, i0, -1)[..., 0]
  k0 = np.take_along_axis(kb, i0, -1)[..., 0]
  i0 = i0[..., 0]
  for t in range(d.shape[-1]):
    kt = np.minimum(kb[..., t], k0)
    h = np.maximum(kt - np.abs(acc - d[..., t]), 0.0) / kt
    h[i0 == t] = 0.0
    acc = acc - h * h * kt * 0.25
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
    # q = R^T (p - c) per part, kept as three (..., n, K) arrays
    K = c.shape[-2]
    M = np.swapaxes(R, -1, -2).reshape(R.shape[:-3] + (K * 3, 3))  # rows: axis vectors
    q = pts @ np.swapaxes(M, -1, -2)
    off = np.einsum("...kij,...ki->...kj", R, c)
    r = r[..., None, :, :]
    k0 = np.zeros(q.shape[:-1] + (K,))
    k1 = np.zeros_like(k0)
    for a in range(3):
      qa = q[..., a::3] - off[..., None, :, a]
      qa /= r[..., a]
      k0 += qa * qa
      qa /= r[..., a]
      k1 += qa * qa
    np.sqrt(k0, out=k0)
    np.sqrt(k1, out=k1)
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
    return _smin(self.distances(pts), self.k)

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

  def _padded(self):
    """Parameter arrays with one far-away dummy part appended to each kind."""
    if not hasattr(self, "_pad"):
      far = np.full((1, 3), 1e4)
      C = self.num_cones
      self._pad = (np.concatenate([self.ca, far]), np.concatenate([self.cb, far + 1e-3]),
                   np.concatenate([self.cra, [1e-4]]), np.concatenate([self.crb, [1e-4]]),
                   np.concatenate([self.ec, far]), np.concatenate([self.eR, np.eye(3)[None]]),
                   np.concatenate([self.er, np.full((1, 3), 1e-4)]),
                   np.concatenate([self.k[:C], [1e-4]]), np.concatenate([self.k[C:], [1e-4]]))
    return self._pad

  def _grouped(self, pts: np.ndarray, rel: np.ndarray, budget: int = 1_500_000):
    """For points pts (B, m, 3) in B blocks and the parts `rel` (B, P) that may matter to each
    block, yields (sel, index, d, k): blocks `sel`, their parts' indices (len(sel), K; P for
    padding), distances (len(sel), m, K) and blend widths (len(sel), 1, K)."""
    C, E = self.num_cones, len(self.ec)
    P = C + E
    ca, cb, cra, crb, ec, eR, er, kc, ke = self._padded()
    rc, re_ = rel[:, :C], rel[:, C:]
    nc, ne = rc.sum(1), re_.sum(1)
    keys = nc * (E + 1) + ne
    order = np.argsort(keys, kind="stable")
    bounds = np.flatnonzero(np.diff(keys[order])) + 1
    for members in np.split(order, bounds):
      Kc, Ke = max(int(nc[members[0]]), 1), max(int(ne[members[0]]), 1)
      step = max(1, budget // (pts.shape[1] * (Kc + Ke)))
      for s0 in range(0, len(members), step):
        sel = members[s0:s0 + step]
        ic = np.argsort(~rc[sel], axis=1, kind="stable")[:, :Kc]
        ic = np.where(np.take_along_axis(rc[sel], ic, 1), ic, C)
        ie = np.argsort(~re_[sel], axis=1, kind="stable")[:, :Ke]
        ie = np.where(np.take_along_axis(re_[sel], ie, 1), ie, E)
        p = pts[sel]
        d = np.concatenate([self._cone_d(p, ca[ic], cb[ic], cra[ic], crb[ic]),
                            self._ell_d(p, ec[ie], eR[ie], er[ie])], -1)
        index = np.concatenate([np.where(ic < C, ic, P), np.where(ie < E, C + ie, P)], 1)
        k = np.concatenate([kc[ic], ke[ie]], -1)[:, None, :]
        yield sel, index, d, k

  def sample_grid(self, origin: np.ndarray, h: float, shape: tuple[int, int, int],
                  block: int = 4, group: int = 4) -> np.ndarray:
    """Field values on the grid origin + h·(i, j, k) (`shape` a multiple of block·group).

    Exact in blocks of block³ nodes near the surface, each evaluated with only the parts that
    can reach it; elsewhere a value of the right sign (the nearest part's distance at the
    centre of the block, or of its superblock of group³ blocks when far from the surface).
    Distances are treated as 1.5-Lipschitz (ellipsoid distances are estimates)."""
    P = len(self.owner)
    kq = 0.25 * float(self.k.max(initial=0.0))
    S = block * group
    ng = [s // S for s in shape]
    nb = [n * group for n in ng]
    ii = [np.arange(n) * S + (S - 1) / 2 for n in ng]
    cA = origin + h * np.stack(np.meshgrid(*ii, indexing="ij"), -1).reshape(-1, 3)
    rhoA = 1.5 * math.sqrt(3) * (S - 1) / 2 * h
    dA = self.distances(cA)
    mA = dA.min(1)
    # the volume is kept as (blocks, block³ nodes) and reordered at the end
    bval = np.repeat(np.repeat(np.repeat(mA.reshape(ng), group, 0), group, 1), group, 2)
    vb = np.repeat(bval.reshape(-1, 1), block ** 3, axis=1)
    candA = np.flatnonzero((mA >= -(rhoA + 2 * h)) & (mA <= rhoA + 2 * h + kq))

    def finish() -> np.ndarray:
      return vb.reshape(nb + [block] * 3).transpose(0, 3, 1, 4, 2, 5).reshape(shape)

    if len(candA) == 0:
      return finish()
    relA = dA[candA] <= mA[candA, None] + 2 * rhoA + self.k[None, :]
    # level B: the centres of the blocks inside candidate superblocks
    sub = np.stack(np.meshgrid(*[np.arange(group)] * 3, indexing="ij"), -1).reshape(-1, 3)
    ga = np.stack(np.unravel_index(candA, ng), -1)
    bidx = (ga[:, None, :] * group + sub[None]).reshape(-1, 3)
    bflat = np.ravel_multi_index(tuple(bidx.T), nb)
    relB = np.repeat(relA, len(sub), axis=0)
    cB = (origin + h * (bidx * block + (block - 1) / 2))[:, None, :]
    dB = np.full((len(bidx), P + 1), np.inf)
    for sel, index, d, _ in self._grouped(cB, relB):
      dB[sel[:, None], index] = d[:, 0, :]
    dB = dB[:, :P]
    mB = dB.min(1)
    rho = 1.5 * math.sqrt(3) * (block - 1) / 2 * h
    is_surf = (mB >= -(rho + 2 * h)) & (mB <= rho + 2 * h + kq)
    vb[bflat[~is_surf]] = mB[~is_surf, None]
    surface = np.flatnonzero(is_surf)
    if len(surface) == 0:
      return finish()
    relC = dB[surface] <= mB[surface, None] + 2 * rho + self.k[None, :]
    local = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = origin + h * (bidx[surface][:, None, :] * block + local[None])
    sflat = bflat[surface]
    for sel, _, d, k in self._grouped(pts, relC):
      vb[sflat[sel]] = _smin(d, k)
    return finish()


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
  # quadric decimation occasionally leaves a pair of coincident faces (a zero-volume fin);
  # dropping both keeps the surface closed
  _, inv, cnt = np.unique(np.sort(f, 1), axis=0, return_inverse=True, return_counts=True)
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
    exist = {(int(p), int(q)) for p, q in edges}
    fresh = np.array([(int(p), int(q)) not in exist for p, q in key_new], bool)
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
    self.rigid_kind: list[str] = []  # per rigid mesh: "body", "eye", "prop", "antler"
    self.shell_kind = "body"
    self.traits: dict = {}           # game-character traits (`procedural_traits.draw`)
    self.trng = np.random.default_rng(0)  # the traits' own random stream
    self.prop_joint = False
    self.hands: list[dict] = []      # hands seen by `_arm` (for props)
    self.body: dict = {}             # torso / head measures (for clothes)
    self.asymmetric: list[str] = []  # joints with no mirror (props)
    self.seed = 0
    self.category_index = 0
    self.bone_radii: list[float] = []
    self.fine: dict[str, str] = {}
    self.ends = bool(rng.random() < cfg.end_joint_prob)
    self.variant = ""
    self.forward: tuple[str, str] | None = None
    self.rigid_only = False
    self.box_n = 4                   # subdivisions of a rigid box's side (set from the budget)
    self._side = 0
    self._rfac = 1.0
    self._off = np.zeros(3)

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
    """Builds one side: left-frame coordinates are mirrored for s = -1, and the whole side is
    shifted by a small random offset and its radii scaled by a small random factor (the
    character's asymmetries); each joint gets a further, smaller jitter."""
    prev = self._side, self._rfac, self._off
    a = self.cfg.asymmetry
    self._side = s
    self._rfac = 1.0 + float(np.clip(self.rng.normal(0.0, 6 * a), -15 * a, 15 * a))
    self._off = np.clip(self.rng.normal(0.0, a, 3), -2.5 * a, 2.5 * a)
    try:
      yield
    finally:
      self._side, self._rfac, self._off = prev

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
    """Current (left) frame to world."""
    p = np.array(p, np.float64)
    if self._side:
      if self._side < 0:
        p[..., 0] = -p[..., 0]
      p = p + self._off
    return p

  def L(self, j: int) -> np.ndarray:
    """Joint position in the current (left) frame (the inverse of `M`)."""
    p = np.array(self.pos[j], np.float64)
    if self._side:
      p = p - self._off
      if self._side < 0:
        p[0] = -p[0]
    return p

  def r(self, radius: float) -> float:
    return float(radius) * self._rfac

  # ---- joints
  def joint(self, name: str, parent: int | None, p, radius: float = 0.0) -> int:
    p = self.M(p)
    if self._side:
      name = name + _SIDE_SUFFIX[self._side]
      a = self.cfg.asymmetry * 0.3
      p = p + np.clip(self.rng.normal(0.0, a, 3), -2.5 * a, 2.5 * a)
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
  def rigid_mesh(self, owner: int | dict, v, f, kind: str | None = None) -> None:
    self.rigid_kind.append(kind or self.shell_kind)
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
    # the end joint sits a little inside the tip, as artists place it
    tip = (self.end(f"{name}_end", js[-1], _end_point(pts[-2], pts[-1], radii[-1])) if end
           else None)
    for i in range(len(js)):
      if i + 1 < len(js):
        self.bone(js[i], js[i + 1], radii[i], radii[i + 1])
      else:
        self.cone(js[i], self.L(js[i]), pts[i + 1], radii[i], radii[i + 1])
        self._touch(js[i], self.r(radii[i]))
        self.bone_radii.append(self.r(min(radii[i], radii[i + 1])))
        if tip is not None:
          self._touch(tip, self.r(radii[i + 1]))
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


def _flat_chain(b: _Builder, name: str, parent: int, pts, widths, thick, *, rigged: bool,
                owner: int, normal=(0.0, 0.0, 1.0)) -> list[int]:
  """A flattened appendage (ear, fin, crest): ellipsoids along `pts`, thin along `normal`,
  with a thin bone chain inside when rigged."""
  pts = [np.asarray(p, np.float64) for p in pts]
  js = b.chain(name, parent, pts, [0.6 * x for x in thick]) if rigged else []
  for i in range(len(pts) - 1):
    lat = np.cross(pts[i + 1] - pts[i], normal)
    o = js[i] if rigged else owner
    b.ell_seg(o, pts[i], pts[i + 1], 0.5 * (widths[i] + widths[i + 1]),
              0.5 * (thick[i] + thick[i + 1]), lateral=lat, extend=1.25)
  return js


def _bent_points(start, d, length: float, n: int, axis, bend_deg: float) -> list[np.ndarray]:
  """n + 1 points from `start` along `d`, turning by bend_deg about `axis` in total."""
  R = _rot(axis, math.radians(bend_deg) / max(n, 1))
  pts, p, d = [np.asarray(start, np.float64)], np.asarray(start, np.float64), _unit(d)
  for _ in range(n):
    p = p + d * length / n
    pts.append(p)
    d = R @ d
  return pts


def _ear_pair(b: _Builder, head: int, origin, base, d, *, length: float, width: float, n: int,
              droop: float, state: str, normal=(0.0, 0.0, 1.0)) -> None:
  """Ears at origin + base (base and d given for the left ear), bending `droop` degrees out."""
  if state == "absent":
    return
  origin, base, d = (np.asarray(x, np.float64) for x in (origin, base, d))

  def ear(sx: float, tag: str) -> None:
    flip = np.array([sx, 1.0, 1.0])
    pts = _bent_points(origin + base * flip, d * flip, length, n, (0.0, 0.0, 1.0), -sx * droop)
    widths = [width * (1.0 - 0.55 * i / n) for i in range(n + 1)]
    thick = [max(0.28 * w, 0.004) for w in widths]
    _flat_chain(b, "ear" + tag, head, pts, widths, thick, rigged=state == "rigged", owner=head,
                normal=normal)

  b.pair(ear)


def _horn_pair(b: _Builder, head: int, origin, base, d, *, length: float, radius: float,
               curl: float, state: str) -> None:
  """Curved horns: separate closed tubes; when rigged, two joints blended along the horn."""
  if state == "absent":
    return
  origin, base, d = np.asarray(origin, np.float64), np.asarray(base, np.float64), _unit(d)

  def horn(sx: float, tag: str) -> None:
    flip = np.array([sx, 1.0, 1.0])
    dd = d * flip
    pts = _bent_points(origin + base * flip - dd * radius, dd, length, 9, (1.0, 0.0, 0.0), -curl)
    radii = np.linspace(radius, radius * 0.12, len(pts))
    v, f, arc = _tube(np.asarray(pts), radii, sections=12)
    if state == "rigged":
      h1 = b.joint("horn1" + tag, head, pts[1])
      h2 = b.joint("horn2" + tag, h1, pts[5])
      b.end("horn_end" + tag, h2, pts[8])
      w2 = np.clip((arc - 0.35) / 0.2, 0.0, 1.0)
      owner = {h1: 1.0 - w2, h2: w2}
      b._touch(h1, radius)
      b._touch(h2, radius * 0.6)
    else:
      owner = head
    b.rigid_mesh(owner, v, f)

  b.pair(horn)


def _eye_pair(b: _Builder, head: int, origin, centre, radius: float, state: str) -> None:
  """Eyeballs: separate spheres (as in most game characters), rigged or weighted to the head."""
  floating = bool(b.traits.get("floating_eyes"))
  if floating and state == "absent":
    state = b.fine["eyes"] = "geometry"
  if state == "absent":
    return
  origin, centre = np.asarray(origin, np.float64), np.asarray(centre, np.float64)

  def eye(sx: float, tag: str) -> None:
    c = origin + centre * np.array([sx, 1.0, 1.0])
    if floating:  # a separate shell in front of the head, clear of it
      c = _traits.float_eye(b, c, radius)
    owner = head
    if state == "rigged":
      owner = b.joint("eye" + tag, head, c)
      c = b.L(owner)
    b.sphere(owner, c, radius, n=8)
    b.rigid_kind[-1] = "eye"

  b.pair(eye)


def _head_up(b: _Builder, parent: int, base, P: dict, tag: str = "") -> int:
  """An upright head (humanoids, bipeds): the skull sits above the head joint at `base`."""
  head_h, hw, hd, human = P["head_h"], P["hw"], P["hd"], P["human"]
  head = b.joint("head" + tag, parent, base)
  c = b.L(head) + np.array([0.0, head_h * 0.5, head_h * 0.04])
  b.ell(head, c, (hw, head_h * 0.5, hd))
  if not tag and b._side == 0:
    b.body["head_c"], b.body["head_r"] = b.M(c), (hw, head_h * 0.5, hd)
  b._touch(head, 0.5 * hw)
  b.end("head_end" + tag, head, c + (0.0, head_h * 0.36, 0.0))
  if P["jaw"]:
    jaw = b.joint("jaw" + tag, head, c + (0.0, -head_h * 0.12, -hd * 0.15))
    b.ell(jaw, c + (0.0, -head_h * 0.3, hd * 0.3), (hw * 0.72, head_h * 0.2, hd * 0.68))
    b.end("jaw_end" + tag, jaw, c + (0.0, -head_h * 0.34, hd * 0.72))
  if P["nose"]:
    nx, ny, nz = P["nose_size"]
    b.ell(head, c + (0.0, -head_h * 0.04, hd * 0.92), (hw * nx, head_h * ny, hd * nz))
  a = math.radians(P["ear_alpha"])
  _ear_pair(b, head, c, (hw * 0.75, head_h * (0.08 if human else 0.28), -hd * 0.15),
            (math.sin(a), math.cos(a), -0.15), length=P["ear_len"],
            width=P["ear_len"] * P["ear_width"], n=P["ear_segments"], droop=P["ear_droop"],
            state=P["ears"])
  horns = _traits.antler_pair if b.traits.get("antlers") else _horn_pair
  horns(b, head, c, (hw * 0.45, head_h * 0.36, -hd * 0.05), (P["horn_out"], 1.0, 0.1),
             length=P["horn_len"], radius=P["horn_r"], curl=P["horn_curl"], state=P["horns"])
  x, y = hw * 0.42, head_h * 0.08
  zs = hd * math.sqrt(max(0.05, 1 - (x / hw) ** 2 - (y / (head_h / 2)) ** 2))
  _eye_pair(b, head, c, (x, y, zs - P["eye_r"] * 0.45), P["eye_r"], P["eyes"])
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
  d = _dir(P["phi"], -P["theta"])
  side_axis = _unit(np.cross(d, (0.0, 1.0, 0.0)))
  d2 = _rot(np.cross(d, side_axis), math.radians(P["bend"])) @ d
  if d2[2] < d[2]:
    d2 = _rot(np.cross(d, side_axis), -math.radians(P["bend"])) @ d
  if P.get("floating"):  # a floating hand (no arm): its own component, clear of the body
    w = sh + d * P["ua"] + d2 * P["fa"]
    reach = P["palm_len"] + 0.1 * P["hs"]
    axis_pts = w[None] + d2[None] * np.linspace(-0.2, 1.0, 6)[:, None] * reach
    w = w + _traits.clear_of_body(b, axis_pts, 1.3 * P["palm_w"] + 0.03, (1.0, -0.25, 0.0))
    wr = b.joint(prefix + "hand", parent, w)
  else:
    if P["clavicle"]:
      par = b.joint(prefix + "clavicle", parent, (0.03, sh[1] + 0.005, sh[2] + 0.01))
    else:
      par = parent
    shj = b.joint(prefix + "shoulder", par, sh)
    if P["clavicle"]:
      b.bone(par, shj, P["ra"] * 0.9, P["ra"])
    elbow_p = b.L(shj) + d * P["ua"]
    el = b.joint(prefix + "elbow", shj, elbow_p)
    b.bone(shj, el, P["ra"], P["rf"])
    if P["muscle"]:
      b.ell_seg(shj, b.L(shj) + d * P["ua"] * 0.2, b.L(shj) + d * P["ua"] * 0.75,
                P["ra"] * 1.15, P["ra"] * 1.05, lateral=(0.0, 0.0, 1.0))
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
  if not prefix:
    _traits.record_hand(b, wr, w0 + d2 * pl * 0.5, d2, s, n, length=pl, width=pw, thick=thick)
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


def _foot(b: _Builder, an: int, toe: int, ax: float, foot_h: float, fl: float, P: dict) -> None:
  """A foot: heel to the ball (on the ankle or floating foot joint), then the toes."""
  b.ell(an, (ax, foot_h * 0.55, fl * 0.12), (P["foot_w"], foot_h * 0.55, fl * 0.45))
  tip = (ax, foot_h * 0.45, fl * 0.85)
  te = b.end("toe_end", toe, tip)
  if te is None:
    b.cone(toe, b.L(toe), tip, foot_h * 0.5, foot_h * 0.42)
    b._touch(toe, foot_h * 0.5)
  else:
    b.bone(toe, te, foot_h * 0.5, foot_h * 0.42)
  b.ell(toe, (ax, foot_h * 0.45, fl * 0.68), (P["foot_w"] * 1.05, foot_h * 0.45, fl * 0.2))


def _leg(b: _Builder, hips: int, P: dict) -> None:
  hx, hy, fl = P["hip_x"], P["hip_y"], P["foot_len"]
  ax = hx + P["splay"]
  foot_h = max(P["ra"] * 1.1, 0.025)
  if P.get("floating"):  # a floating foot (no leg), its joint inside the heel
    an = b.joint("foot", hips, (ax, foot_h * 0.6, fl * 0.1))
    toe = b.joint("toe", an, (ax, foot_h * 0.55, fl * 0.55))
    b._touch(an, foot_h * 0.5)
    _foot(b, an, toe, ax, foot_h, fl, P)
    return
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
  _foot(b, an, toe, ax, foot_h, fl, P)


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


# ============================================================================= categories


def _upper(b: _Builder, base: int, P: dict, spine_name: str = "spine") -> int:
  """Torso from joint `base` up to the chest, then arms, neck(s), head(s) and wings."""
  t, human = P["t"], P["human"]
  b0 = b.L(base)
  head_base = P["top"] - P["head_h"]
  neck_base = head_base - P["neck_len"]
  torso = neck_base - b0[1]
  chest_y = b0[1] + torso * b.u(0.6, 0.72)
  cw, cd, ww, hw = P["cw"], P["cd"], P["ww"], P["hw"]
  n_sp = b.randint(1, 3)
  seq = [base]
  for i, y in enumerate(np.linspace(b0[1], chest_y, n_sp + 2)[1:-1]):
    seq.append(b.joint(f"{spine_name}{i + 1}", seq[-1], (0.0, y, b0[2] + 0.004 * (i + 1))))
  chest = b.joint("chest", seq[-1], (0.0, chest_y, b0[2] + 0.008))
  seq.append(chest)
  # torso: one ellipsoid a segment, hips → waist → chest widths
  for k in range(len(seq) - 1):
    f = (k + 0.5) / (len(seq) - 1)
    w = np.interp(f, [0.0, 0.45, 1.0], [hw, ww, cw * 0.95])
    d = np.interp(f, [0.0, 0.45, 1.0], [cd, cd * 0.9, cd])
    b.ell_seg(seq[k], b.L(seq[k]), b.L(seq[k + 1]), w, d, extend=1.7)
    b._touch(seq[k], max(w, d))
  if P["belly"] > 0.15:
    owner = seq[1] if len(seq) > 2 else base
    y = b0[1] + (chest_y - b0[1]) * 0.4
    b.ell(owner, (0.0, y, b0[2] + cd * 0.25 * P["belly"]),
          (ww * (0.95 + 0.2 * P["belly"]), (chest_y - b0[1]) * 0.45, cd * (1 + 0.45 * P["belly"])))
  b.ell(chest, (0.0, (chest_y + neck_base) / 2, b0[2]),
        (cw, (neck_base - chest_y) * 0.62 + 0.02, cd * 1.1))
  b._touch(chest, cw)
  # arms
  sh_y = neck_base - 0.012 - cd * 0.25
  for k, AP in enumerate(P["arms"]):
    prefix = "" if k == 0 else f"arm{k + 1}_"
    y = sh_y - k * P["arm_drop"]
    parent = chest if y > chest_y - 0.03 or len(seq) < 3 else seq[-2]
    shoulder = (cw * 0.95, y, b0[2])
    b.pair(lambda sx, tag, AP=AP, prefix=prefix, parent=parent, shoulder=shoulder:
           _arm(b, parent, shoulder, AP, prefix))
  # wings
  if P["wings"] is not None:
    WP = P["wings"]
    root = (cw * 0.35, chest_y + 0.03, b0[2] - cd * 0.8)
    wing = _bat_wing if WP["kind"] == "bat" else _traits.feather_wing
    b.pair(lambda sx, tag: wing(b, chest, root, WP))
  if "hips_y" in b.body:
    b.body.update(chest_y=chest_y, neck_y=neck_base)
  # neck(s) and head(s)
  nr = (0.032 if human else 0.045) * t
  HP = P["headp"]
  heads = P["heads"]

  def neck_head(x0: float, lean: float, tag: str = "") -> None:
    d = _unit((math.sin(math.radians(lean)), math.cos(math.radians(lean)), 0.02))
    start = np.array([x0, neck_base - 0.01, b0[2]])
    length = head_base - neck_base + 0.01 + (0.04 if x0 else 0.0)
    n = P["neck_n"]
    js = []
    prev = chest
    for i in range(n):
      prev = b.joint(f"neck{i + 1}{tag}", prev,
                     start + d * length * i / n)
      js.append(prev)
    b.bone(chest, js[0], nr * 1.15, nr * 1.05)
    head = _head_up(b, js[-1], start + d * length, HP, tag)
    for i in range(n):
      nxt = js[i + 1] if i + 1 < n else head
      b.bone(js[i], nxt, nr, nr * 0.95)

  if heads % 2 == 1:
    neck_head(0.0, 0.0)
  if heads >= 2:
    b.pair(lambda sx, tag: neck_head(cw * 0.55, P["head_lean"], "_side"))
  return chest


def _upright(b: _Builder, style: str, *, arm_pairs: int = 1, heads: int = 1, wings: bool = False,
             lower: str = "legs") -> None:
  """Humanoids ("human") and bipedal creatures ("creature"), and the fantasy variants."""
  human = style == "human"
  T = b.traits
  if lower != "legs":  # chibi proportions and floating limbs need legs
    for k in ("chibi", "floating_hands", "floating_feet", "clothes"):
      T.pop(k, None)
  chibi = bool(T.get("chibi"))
  t = b.u(0.85, 1.25) if human else b.u(1.0, 1.7)
  head_h = (b.u(0.12, 0.145) if human else b.u(0.17, 0.28)) * (0.8 if heads > 1 else 1.0)
  if chibi:  # a big head on a small body: the head 1/3 to 1/2 of the height, stubby limbs
    t *= b.trng.uniform(1.05, 1.3)
    head_h = b.trng.uniform(0.33, 0.5) * (0.8 if heads > 1 else 1.0)
  cw = b.u(0.085, 0.115) * t
  P = dict(t=t, human=human, top=1.0, head_h=head_h,
           neck_len=b.u(0.025, 0.045) if human else b.u(0.005, 0.03),
           cw=cw, cd=b.u(0.055, 0.07) * t, ww=cw * b.u(0.7, 0.9), hw=cw * b.u(0.75, 1.0),
           belly=b.u(0.0, 0.3) if human else b.u(0.2, 1.0), heads=heads,
           head_lean=b.u(15, 35), neck_n=b.randint(1, 2), arm_drop=b.u(0.06, 0.09))
  arm_scale = 1.0 if human else b.u(0.8, 1.2)
  if chibi:
    arm_scale *= b.trng.uniform(0.5, 0.7)
    P["neck_len"] *= 0.4
  P["arms"] = [_arm_params(b, t, human, arm_scale * (1 - 0.1 * k)) for k in range(arm_pairs)]
  for AP in P["arms"][1:]:  # extra arms: fingers modelled at most, not rigged
    AP["fingers"] = "geometry" if AP["fingers"] == "rigged" else AP["fingers"]
  if T.get("floating_hands"):
    for AP in P["arms"]:
      AP["floating"] = True
      AP["theta"] = min(AP["theta"], 35.0)
  P["wings"] = _wing_params(b, b.u(0.45, 0.8), "bat") if wings else None
  if T.get("wings") and P["wings"] is None:
    P["wings"] = _wing_params(b, b.trng.uniform(0.45, 0.8), T["wings"])
  elif wings and b.trng.random() < 0.4:  # the winged variant: sometimes feathered
    P["wings"]["kind"] = "feather"
  P["headp"] = _head_params(b, head_h, human)
  if lower == "legs":
    leg = b.u(0.44, 0.5) if human else b.u(0.2, 0.38)
    if chibi:
      leg = b.trng.uniform(0.15, 0.24)
    hips = b.joint("hips", None, (0.0, leg + 0.03, 0.0))
    LP = _leg_params(b, t, human, leg, P["hw"] * 0.58)
    if T.get("floating_feet"):
      LP["floating"] = True
    b.body.update(hips_y=leg + 0.03, leg=leg, hw=P["hw"], cd=P["cd"], ww=P["ww"], cw=P["cw"],
                  z=0.0)
    b.ell(hips, (0.0, leg + 0.02, 0.0), (P["hw"] * 1.05, 0.06 * t, P["cd"] * 1.05))
    b.pair(lambda sx, tag: _leg(b, hips, LP))
    b.forward = ("foot.L", "toe.L") if LP.get("floating") else ("ankle.L", "toe.L")
    if b.chance(0.08 if human else 0.5):
      TP = _tail_params(b, n=(2, 8), length=(0.25, 0.7), r0=0.045 * t)
      _tail(b, hips, (0.0, leg - 0.01, -P["cd"] * 0.8), TP)
    _upper(b, hips, P)
  elif lower == "snake":  # naga: a snake's body instead of legs
    hy = b.u(0.25, 0.35)
    hips = b.joint("hips", None, (0.0, hy, 0.0))
    r0 = P["hw"] * 1.05
    b.ell(hips, (0.0, hy, 0.0), (r0, 0.07 * t, P["cd"] * 1.05))
    n = b.randint(6, 14)
    length = b.u(0.9, 1.4)
    s = np.linspace(0.0, 1.0, n + 1)
    ground = np.clip(s / 0.25, 0.0, 1.0)
    pts = [(0.0, hy * (1 - g) + r0 * 0.8 * g * (1 - 0.7 * si), -length * si * (1 - 0.2 * (1 - g)))
           for si, g in zip(s, ground)]
    radii = list(r0 * (1.0 - 0.75 * s ** 1.3))
    js = b.chain("tail", hips, pts[1:], radii[1:])
    b.bone(hips, js[0], r0, r0)
    b.forward = ("tail2", "hips")
    _upper(b, hips, P)
  elif lower == "horse":  # centaur: a quadruped body, the human torso rising from its withers
    Q = _quad_params(b, "upright", scale=0.75)
    hips, withers = _quad_body(b, Q, names=("hips", "back", "withers"))
    P["cw"] = min(P["cw"], Q["rc"] * 0.95)
    b.forward = ("hips", "withers")
    _upper(b, withers, P, spine_name="waist")
  else:
    raise AssertionError(lower)


def _quad_params(b: _Builder, variant: str, scale: float = 1.0) -> dict:
  t = {"upright": b.u(0.8, 1.2), "heavy": b.u(1.4, 1.9), "sprawl": b.u(0.8, 1.1)}[variant]
  lh = {"upright": b.u(0.3, 0.55), "heavy": b.u(0.25, 0.4), "sprawl": b.u(0.05, 0.1)}[variant]
  rc = 0.085 * t * scale
  Q = dict(variant=variant, t=t, L=b.u(0.35, 0.55) * scale, lh=lh * scale, rc=rc,
           rh=rc * b.u(0.8, 1.0), arch=b.u(-0.02, 0.05) * scale, n_sp=b.randint(1, 3),
           scapula=b.chance(0.5), toe=b.chance(0.6), belly=b.u(0.0, 0.4),
           leg_r=b.u(0.3, 0.4) * (1.3 if variant == "heavy" else 1.0),
           splay=b.u(0.0, 0.03) * scale, toes=b.fine_state("toes", 0.6 if variant == "sprawl"
                                                             else 0.0))
  Q["body_y"] = Q["lh"] + rc * (0.6 if variant != "sprawl" else 1.1)
  return Q


def _quad_body(b: _Builder, Q: dict, names=("hips", "spine", "chest")) -> tuple[int, int]:
  """Horizontal body from the hips (root, at -z) to the chest (+z), with four legs."""
  L, rc, rh, y = Q["L"], Q["rc"], Q["rh"], Q["body_y"]
  hips = b.joint(names[0], None, (0.0, y, -L / 2))
  seq = [hips]
  for i in range(Q["n_sp"]):
    f = (i + 1) / (Q["n_sp"] + 1)
    seq.append(b.joint(f"{names[1]}{i + 1}", seq[-1],
                       (0.0, y + Q["arch"] * math.sin(math.pi * f), -L / 2 + L * f)))
  chest = b.joint(names[2], seq[-1], (0.0, y + Q["arch"] * 0.3, L / 2))
  seq.append(chest)
  for k in range(len(seq) - 1):
    f = (k + 0.5) / (len(seq) - 1)
    r = rh + (rc - rh) * f
    b.ell_seg(seq[k], b.L(seq[k]), b.L(seq[k + 1]), r * 0.95, r * (1.02 + 0.15 * Q["belly"]),
              extend=1.7, offset=(0.0, -r * 0.1 * Q["belly"], 0.0))
    b._touch(seq[k], r)
  b.ell(hips, b.L(hips) + (0.0, 0.0, -rh * 0.2), (rh * 0.95, rh, rh * 1.25))
  b.ell(chest, b.L(chest) + (0.0, -rc * 0.1, 0.0), (rc * 0.92, rc * 1.1, rc * 1.2))
  b._touch(chest, rc)
  b._touch(hips, rh)
  b.pair(lambda sx, tag: _quad_leg(b, chest, "front", Q))
  b.pair(lambda sx, tag: _quad_leg(b, hips, "back", Q))
  return hips, chest


def _quad_leg(b: _Builder, parent: int, kind: str, Q: dict) -> None:
  front = kind == "front"
  rc = Q["rc"] if front else Q["rh"]
  top = b.L(parent)
  lh, r0 = Q["lh"], Q["leg_r"] * rc
  z = top[2] + (-0.1 * rc if front else 0.15 * rc)
  x = rc * 0.55 + Q["splay"]
  name = lambda s: f"{kind}_{s}"  # noqa: E731
  par = parent
  if Q["scapula"] and front:
    par = b.joint(name("shoulder"), parent, (x * 0.6, top[1] + rc * 0.25, z + 0.02))
  if Q["variant"] == "sprawl":
    up = b.joint(name("upperleg"), par, (rc * 0.7, top[1] - rc * 0.1, z))
    lo = b.joint(name("lowerleg"), up, (rc * 0.7 + 0.11, top[1] - rc * 0.05,
                                         z + (0.03 if front else -0.02)))
    ft = b.joint(name("foot"), lo, (rc * 0.7 + 0.14, max(r0 * 0.6, 0.02),
                                     z + (0.06 if front else -0.01)))
    r_up, r_lo, r_ft = r0 * 1.1, r0 * 0.8, r0 * 0.6
  else:
    up = b.joint(name("upperleg"), par, (x, top[1] - rc * 0.35, z))
    knee_z = z + (0.02 if front else 0.06)
    lo = b.joint(name("lowerleg"), up, (x, lh * 0.55, knee_z))
    ft = b.joint(name("foot"), lo, (x, lh * (0.12 if front else 0.28),
                                     knee_z + (0.01 if front else -0.09)))
    r_up, r_lo, r_ft = r0, r0 * 0.62, r0 * 0.48
  if par != parent:
    b.bone(par, up, r_up * 0.9, r_up)
  b.bone(up, lo, r_up, r_lo)
  b.bone(lo, ft, r_lo, r_ft)
  # thigh / haunch mass
  b.ell_seg(up, b.L(up) + (0.0, 0.02, 0.0), b.L(up) + (b.L(lo) - b.L(up)) * 0.6,
            r_up * (1.25 if not front else 1.1), r_up * (1.45 if not front else 1.15),
            lateral=(1.0, 0.0, 0.0), extend=1.2)
  foot_y = max(r_ft * 0.8, 0.015)
  paw = np.array([b.L(ft)[0], foot_y, b.L(ft)[2] + r_ft * 1.2])
  if Q["toes"] in ("rigged", "geometry") and Q["variant"] == "sprawl":
    for k, yaw in enumerate((35, 65, 95)):
      d = _dir(yaw, -5)
      pts = [b.L(ft), b.L(ft) * (1, 0, 1) + (0, foot_y, 0) + d * 0.04,
             b.L(ft) * (1, 0, 1) + (0, foot_y * 0.8, 0) + d * 0.075]
      rr = [r_ft * 0.55, r_ft * 0.45, r_ft * 0.35]
      if Q["toes"] == "rigged":
        b.chain(name(f"toe{k + 1}"), ft, pts, rr)
      else:
        b.chain("x", None, pts, rr, rigged=False, owner=ft)
    return
  if Q["toe"]:
    toe = b.joint(name("toe"), ft, paw)
    b.bone(ft, toe, r_ft, r_ft * 0.9)
    b.end(name("toe_end"), toe, paw + (0.0, 0.0, r_ft * 0.9))
    b.ell(toe, paw + (0.0, 0.0, r_ft * 0.2), (r_ft * 1.15, foot_y, r_ft * 1.6))
  else:
    b.cone(ft, b.L(ft), paw, r_ft, r_ft * 0.9)
    b.ell(ft, paw + (0.0, 0.0, r_ft * 0.2), (r_ft * 1.15, foot_y, r_ft * 1.6))
    b.end(name("foot_end"), ft, paw + (0.0, 0.0, r_ft * 0.6))


def _animal_head(b: _Builder, parent: int, pos, d, P: dict) -> int:
  """A head extending forward along `d` from the head joint (quadrupeds, snakes...)."""
  pos = np.asarray(pos, np.float64)
  d = _unit(d)
  F = _frame(d, (1.0, 0.0, 0.0))
  up = F[:, 1]
  hl, hw, hh = P["hl"], P["hw"], P["hh"]
  head = b.joint("head", parent, pos)
  b.ell(head, pos + d * hl * 0.3 + up * hh * 0.15, (hw, hh, hl * 0.42), F)
  b._touch(head, hh)
  b.cone(head, pos + d * hl * 0.4, pos + d * hl * 0.92 - up * hh * 0.1, hh * 0.72 * P["snout"],
         hh * 0.48 * P["snout"])
  b.end("head_end", head, pos + d * hl * 0.78)
  if P["jaw"]:
    jaw = b.joint("jaw", head, pos + d * hl * 0.15 - up * hh * 0.3)
    b.ell_seg(jaw, b.L(jaw) + d * hl * 0.1, pos + d * hl * 0.88 - up * hh * 0.5,
              hw * 0.55, hh * 0.32 * P["snout"], lateral=F[:, 0], extend=1.1)
    b.end("jaw_end", jaw, pos + d * hl * 0.75 - up * hh * 0.45)
  top = pos + d * hl * 0.12 + up * hh * 0.75
  ea = math.radians(P["ear_alpha"])
  _ear_pair(b, head, top, (hw * 0.55, 0.0, 0.0), (math.sin(ea), math.cos(ea), -0.3),
            length=P["ear_len"], width=P["ear_len"] * P["ear_width"], n=P["ear_segments"],
            droop=P["ear_droop"], state=P["ears"], normal=d)
  horns = _traits.antler_pair if b.traits.get("antlers") else _horn_pair
  horns(b, head, top, (hw * 0.35, 0.0, hl * 0.1), (0.6, 1.0, -0.2), length=P["horn_len"],
             radius=P["horn_r"], curl=P["horn_curl"], state=P["horns"])
  eye_c = d * hl * 0.42 + up * hh * 0.4 + F[:, 0] * hw * 0.72
  _eye_pair(b, head, pos, eye_c, P["eye_r"], P["eyes"])
  return head


def _animal_head_params(b: _Builder, scale: float) -> dict:
  hl = b.u(0.14, 0.24) * scale
  return dict(hl=hl, hw=hl * b.u(0.3, 0.42), hh=hl * b.u(0.28, 0.38), snout=b.u(0.8, 1.1),
              jaw=b.chance(0.4), ears=b.fine_state("ears", 0.75),
              ear_len=hl * b.u(0.25, 0.7), ear_width=b.u(0.3, 0.5), ear_alpha=b.u(10, 60),
              ear_droop=b.pick((0.0, 0.0, b.u(40, 110))), ear_segments=b.randint(1, 3),
              horns=b.fine_state("horns", 0.3, 0.35), horn_len=hl * b.u(0.4, 1.2),
              horn_r=hl * b.u(0.07, 0.12), horn_curl=b.u(-30, 90),
              eyes=b.fine_state("eyes", 0.5, 0.25), eye_r=hl * b.u(0.08, 0.13))


def _build_humanoid(b: _Builder) -> None:
  b.variant = "human"
  _upright(b, "human")


def _build_biped(b: _Builder) -> None:
  b.variant = "creature"
  _upright(b, "creature")


def _build_quadruped(b: _Builder) -> None:
  variant = b.pick(("upright", "upright", "heavy", "sprawl"))
  b.variant = variant
  Q = _quad_params(b, variant)
  H = _animal_head_params(b, 1.0 if variant != "heavy" else 1.2)
  hips, chest = _quad_body(b, Q)
  rc = Q["rc"]
  n = b.randint(1, 4)
  alpha = b.u(15, 60) if variant != "sprawl" else b.u(0, 20)
  length = b.u(0.1, 0.3) * (2.0 if b.chance(0.08) else 1.0)
  d = (0.0, math.sin(math.radians(alpha)), math.cos(math.radians(alpha)))
  base = b.L(chest) + (0.0, rc * 0.45, rc * 0.55)
  pts = _bent_points(base, d, length, n, (1.0, 0.0, 0.0), b.u(0, 30))
  radii = list(np.linspace(rc * 0.58, rc * 0.42, n + 1))
  necks = b.chain("neck", chest, pts, radii, end=False)
  b.bone(chest, necks[0], rc * 0.7, radii[0])
  hd = _unit((0.0, -math.sin(math.radians(b.u(0, 40))), 1.0))
  head = _animal_head(b, necks[-1], pts[-1], hd, H)
  b.bone(necks[-1], head, radii[-2], radii[-1])
  if b.chance(0.85):
    long = variant == "sprawl"
    TP = _tail_params(b, n=(2, 9), length=(0.5, 1.0) if long else (0.15, 0.7),
                      r0=Q["rh"] * (0.6 if long else 0.4), pitch0=(-30, 10),
                      bend=(-3, 3) if long else (-5, 12))
    _tail(b, hips, b.L(hips) + (0.0, Q["rh"] * 0.2, -Q["rh"] * 1.0), TP)
  if b.traits.get("wings"):  # a pegasus / a dragon
    _traits.add_wings(b, chest, b.L(chest) + (rc * 0.3, rc * 0.75, -rc * 0.3), b.traits["wings"],
                      b.trng.uniform(0.5, 0.9))
  b.forward = ("hips", "head")


def _build_bird(b: _Builder) -> None:
  leg_h = b.u(0.12, 0.3)
  bz = b.u(0.2, 0.28)
  by = bz * b.u(0.6, 0.8)
  bw = by * b.u(0.75, 0.95)
  tilt = math.radians(b.u(10, 45))
  a = np.array([0.0, math.sin(tilt), math.cos(tilt)])
  upv = np.array([0.0, math.cos(tilt), -math.sin(tilt)])
  bc = np.array([0.0, leg_h + by * 0.9, 0.0])
  F = _frame(a, (1.0, 0.0, 0.0))
  spread = b.chance(0.55)
  b.variant = "spread" if spread else "folded"
  hips = b.joint("hips", None, bc - a * bz * 0.3 - upv * by * 0.15)
  prev = hips
  if b.chance(0.5):
    prev = b.joint("spine1", hips, bc + a * bz * 0.08)
  chest = b.joint("chest", prev, bc + a * bz * 0.45 + upv * by * 0.1)
  b.ell(hips, bc - a * bz * 0.25, (bw, by, bz * 0.8), F)
  b.ell(chest, bc + a * bz * 0.25, (bw * 0.95, by * 0.92, bz * 0.75), F)
  if prev != hips:
    b.ell(prev, bc, (bw * 0.98, by * 0.98, bz * 0.5), F)
  b._touch(hips, by)
  b._touch(chest, by)
  # neck and head
  n = b.randint(1, 4)
  nl = b.u(0.1, 0.28) * (1.8 if b.chance(0.15) else 1.0)
  base = bc + a * bz * 0.7 + upv * by * 0.35
  pts = _bent_points(base, (0.0, 0.85, 0.5), nl, n, (1.0, 0.0, 0.0), b.u(-40, 10))
  rn = by * b.u(0.28, 0.38)
  radii = list(np.linspace(rn * 1.2, rn * 0.8, n + 1))
  necks = b.chain("neck", chest, pts, radii, end=False)
  b.bone(chest, necks[0], rn * 1.4, radii[0])
  hr = b.u(0.055, 0.085)
  hpos = pts[-1]
  head = b.joint("head", necks[-1], hpos)
  b.bone(necks[-1], head, radii[-2], radii[-1])
  fwd = _unit((0.0, -0.15, 1.0))
  hc = hpos + fwd * hr * 0.4 + np.array([0.0, hr * 0.3, 0.0])
  b.ell(head, hc, (hr * 0.85, hr * 0.9, hr * 1.05))
  b._touch(head, hr * 0.6)
  b.end("head_end", head, hc + (0.0, hr * 0.5, 0.0))
  bl = b.u(0.05, 0.18)
  beak_a = hc + fwd * hr * 0.8
  beak_b = hc + fwd * (hr + bl) + np.array([0.0, -bl * b.u(0.0, 0.3), 0.0])
  if b.fine_state("beak", 0.4, 1.0) == "rigged":
    beak = b.joint("beak", head, beak_a)
    te = b.end("beak_end", beak, beak_a + (beak_b - beak_a) * 0.8)
    if te is None:
      b.cone(beak, beak_a, beak_b, hr * 0.42, hr * 0.07)
    else:
      b.bone(beak, te, hr * 0.42, hr * 0.1)
      b.cone(te, b.L(te), beak_b, hr * 0.1, hr * 0.07)
  else:
    b.cone(head, beak_a, beak_b, hr * 0.42, hr * 0.07)
  if b.chance(0.2):
    b.ell_seg(head, hc + (0.0, hr * 0.7, hr * 0.2), hc + (0.0, hr * 1.2, -hr * 0.6), hr * 0.5,
              hr * 0.12, lateral=(0.0, 0.0, 1.0))
  _eye_pair(b, head, hc, (hr * 0.72, hr * 0.2, hr * 0.45), hr * 0.22,
            b.fine_state("eyes", 0.5, 0.25))
  # legs and toes
  toes = b.fine_state("toes", 0.7)
  tl = b.u(0.08, 0.13)
  hallux = b.chance(0.8)
  rl = b.u(0.012, 0.02)

  def leg(sx: float, tag: str) -> None:
    x = bw * 0.42
    hip = b.joint("hip", hips, (x, leg_h + by * 0.55, bc[2] - bz * 0.1))
    knee = b.joint("knee", hip, (x, leg_h + by * 0.2, bc[2] + bz * 0.12))
    ankle = b.joint("ankle", knee, (x, leg_h * 0.5, bc[2] - bz * 0.08))
    foot = b.joint("foot", ankle, (x, max(rl, 0.015), bc[2]))
    b.bone(hip, knee, by * 0.3, rl * 1.8)
    b.bone(knee, ankle, rl * 1.6, rl)
    b.bone(ankle, foot, rl, rl * 0.9)
    fp = b.L(foot)
    if toes == "absent":
      b.ell(foot, fp + (0.0, 0.0, tl * 0.4), (tl * 0.35, max(rl, 0.012), tl * 0.6))
      b.end("foot_end", foot, fp + (0.0, 0.0, tl * 0.5))
      return
    specs = [("toe_outer", 60.0, 1.0), ("toe_mid", 90.0, 1.1), ("toe_inner", 120.0, 0.95)]
    if hallux:
      specs.append(("toe_back", -90.0, 0.6))
    for nm, yaw, k in specs:
      d = _dir(yaw, -2)
      p0 = fp + d * rl * 0.8
      pts = [p0, p0 + d * tl * k * 0.5, p0 + d * tl * k]
      rr = [rl * 0.9, rl * 0.8, rl * 0.7]
      if toes == "rigged":
        b.chain(nm, foot, pts, rr)
      else:
        b.chain(nm, None, pts, rr, rigged=False, owner=foot)

  b.pair(leg)
  # wings
  span = b.u(0.4, 0.8)
  tip = b.fine_state("wing_tip", 0.7)
  chords = (0.16 * span, 0.24 * span, 0.32 * span)
  thick = max(0.012, by * 0.08)
  rw = max(0.014, by * 0.12)
  sh_p = b.L(chest) + np.array([bw * 0.8, by * 0.25, -bz * 0.05])
  lift = b.u(-0.1, 0.25)

  def wing(sx: float, tag: str) -> None:
    sh = b.joint("shoulder", chest, sh_p)
    if spread:
      el = b.joint("elbow", sh, b.L(sh) + np.array([0.3, 0.02 + lift * 0.3, -0.06]) * span)
      wr = b.joint("wrist", el, b.L(el) + np.array([0.33, lift * 0.2, 0.06]) * span)
      end_p = b.L(wr) + np.array([0.37, -0.03, -0.08]) * span
      lat = (0.0, 0.0, 1.0)
      offs = [np.array([0.0, 0.0, -c * 0.42]) for c in chords]
    else:  # folded along the body's side, the tip toward the tail
      el = b.joint("elbow", sh, b.L(sh) - a * bz * 0.45 - upv * by * 0.3 + (0.01, 0.0, 0.0))
      wr = b.joint("wrist", el, b.L(el) + a * bz * 0.2 + upv * by * 0.12)
      end_p = b.L(wr) - a * bz * 1.35 - upv * by * 0.05 + (0.01, 0.0, 0.0)
      lat = upv
      offs = [np.zeros(3)] * 3
    b.bone(sh, el, rw, rw * 0.85)
    b.bone(el, wr, rw * 0.85, rw * 0.7)
    js = [sh, el, wr]
    if tip == "rigged":
      mid = b.joint("wingtip", wr, b.L(wr) + (end_p - b.L(wr)) * 0.5)
      b.end("wingtip_end", mid, b.L(mid) + (end_p - b.L(mid)) * 0.8)
      b.bone(wr, mid, rw * 0.7, rw * 0.55)
      b.cone(mid, b.L(mid), end_p, rw * 0.55, rw * 0.4)
    else:
      b.cone(wr, b.L(wr), end_p, rw * 0.7, rw * 0.4)
      b.end("wing_end", wr, b.L(wr) + (end_p - b.L(wr)) * 0.85)
    pts = [b.L(sh), b.L(el), b.L(wr), end_p]
    if spread:
      for k in range(3):
        b.ell_seg(js[k], pts[k], pts[k + 1], chords[k] * 0.5, thick, lateral=lat, extend=1.15,
                  offset=offs[k])
    else:
      b.ell_seg(wr, pts[0] - a * bz * 0.1, end_p, by * 0.45, thick * 1.3, lateral=lat,
                extend=1.05, offset=upv * by * 0.05)

  b.pair(wing)
  # tail with a fan of feathers
  nt = b.randint(1, 3)
  fan = b.u(0.1, 0.3)
  start = bc - a * bz * 0.7 + upv * by * 0.1
  d = _unit(-a - upv * b.u(0.0, 0.5))
  pts = [start + d * 0.035 * i for i in range(nt + 1)]
  js = b.chain("tail", hips, pts, [by * 0.3] * (nt + 1), end=False)
  b.bone(hips, js[0], by * 0.4, by * 0.3)
  fan_end = pts[-1] + d * fan
  te = b.end("tail_end", js[-1], pts[-1] + d * fan * 0.6)
  if te is not None:
    b.bone(js[-1], te, by * 0.25, by * 0.15)
  b.ell_seg(js[-1], pts[-1] - d * 0.02, fan_end, fan * b.u(0.3, 0.6), max(0.01, by * 0.06),
            lateral=(1.0, 0.0, 0.0))
  b.forward = ("hips", "head")


def _build_fish(b: _Builder) -> None:
  hmax = b.u(0.1, 0.25)
  wmax = hmax * b.u(0.35, 0.65)
  yc = hmax * 1.05
  z_tip, z_ped = 0.45, -0.28
  b.variant = b.pick(("forked", "rounded"))

  def prof(z: float) -> float:
    s = (z_tip - z) / (z_tip - z_ped)
    return max(0.16, math.sin(math.pi * min(max(s, 0.0), 1.0) ** 0.62) ** 0.7)

  body = b.joint("body", None, (0.0, yc, 0.08))
  head = b.joint("head", body, (0.0, yc, 0.26))
  tip_p = np.array([0.0, yc, 0.41])
  b.end("head_end", head, tip_p)
  n = b.randint(3, 7)
  zs = np.linspace(0.08, z_ped, n + 1)[1:]
  spine, prev = [], body
  for i, z in enumerate(zs):
    prev = b.joint(f"spine{i + 1}", prev, (0.0, yc, z))
    spine.append(prev)
  # body volume: ellipsoids a segment, with the profile's height and width
  segs = [(body, b.L(body), b.L(head)), (head, b.L(head), tip_p)]
  prev = body
  for j in spine:
    segs.append((prev, b.L(prev), b.L(j)))
    prev = j
  for owner, pa, pc in segs:
    zm = 0.5 * (pa[2] + pc[2])
    b.ell_seg(owner, pa, pc, wmax * prof(zm), hmax * prof(zm), extend=2.0)
    b._touch(owner, hmax * prof(zm) * 0.6)
  # tail fin
  ped = b.L(spine[-1])
  fin_state = b.fine_state("tail_fin", 1.0, 0.5)
  fl, fh = b.u(0.14, 0.24), b.u(0.1, 0.2) + hmax * 0.4
  thin = 0.008
  owner = spine[-1]
  if fin_state == "rigged":
    owner = b.joint("tailfin", spine[-1], ped + (0.0, 0.0, -0.05))
    b.end("tailfin_end", owner, ped + (0.0, 0.0, -0.03 - fl * 0.3))
    b._touch(owner, hmax * 0.2)
  fin0 = ped + (0.0, 0.0, -0.03)
  b.ell(owner, fin0 + (0.0, 0.0, -fl * 0.25), (thin * 1.5, fh * 0.3, fl * 0.32))
  if b.variant == "forked":
    for sgn in (1.0, -1.0):
      b.ell_seg(owner, fin0, fin0 + (0.0, sgn * fh, -fl), fl * 0.2, thin,
                lateral=(0.0, -sgn * fl, -fh), extend=1.1)
  else:
    b.ell(owner, fin0 + (0.0, 0.0, -fl * 0.5), (thin, fh * 0.75, fl * 0.6))
  b.ell_seg(owner, ped + (0.0, 0.0, 0.02), fin0 + (0.0, 0.0, -0.04), hmax * 0.12, hmax * 0.22,
            extend=1.4)
  # dorsal, pectoral and pelvic fins
  fins = b.fine_state("fins", 0.9)
  if fins != "absent":
    zd = b.u(-0.1, 0.05)
    under = min(spine, key=lambda j: abs(b.L(j)[2] - zd))
    top = np.array([0.0, yc + hmax * prof(zd) * 0.8, zd])
    dh, dl = b.u(0.05, 0.12), b.u(0.1, 0.22)
    _flat_chain(b, "dorsal", under, [top, top + (0.0, dh * 0.7, -dl * 0.5), top + (0.0, dh, -dl)],
                [dl * 0.6, dl * 0.45, dl * 0.2], [thin] * 3, rigged=fins == "rigged",
                owner=under, normal=(1.0, 0.0, 0.0))
    pl = b.u(0.08, 0.16)
    zp = 0.17
    base = np.array([wmax * prof(zp) * 0.7, yc - hmax * prof(zp) * 0.35, zp])
    dp = _unit((0.55, -0.35, -0.75))
    pelvic = b.chance(0.5)

    def pectoral(sx: float, tag: str) -> None:
      pts = [base, base + dp * pl * 0.5, base + dp * pl]
      _flat_chain(b, "pectoral", body, pts, [pl * 0.35, pl * 0.3, pl * 0.15], [thin] * 3,
                  rigged=fins == "rigged", owner=body, normal=(0.3, 1.0, 0.0))
      if pelvic:
        pz = -0.02
        pb = np.array([wmax * prof(pz) * 0.4, yc - hmax * prof(pz) * 0.85, pz])
        b.ell_seg(body if not spine else spine[0], pb, pb + (0.04, -0.04, -0.06), 0.025, thin,
                  lateral=(0.0, 1.0, -1.0))

    b.pair(pectoral)
  if b.chance(0.3):
    jaw = b.joint("jaw", head, (0.0, yc - hmax * 0.2, 0.28))
    b.ell_seg(jaw, b.L(jaw), tip_p + (0.0, -hmax * 0.35, -0.02), wmax * 0.45, hmax * 0.25,
              extend=1.2)
  zc = 0.33
  ex = wmax * prof(zc) * 0.78
  _eye_pair(b, head, (0.0, 0.0, 0.0), (ex, yc + hmax * prof(zc) * 0.25, zc),
            max(0.012, hmax * 0.12), b.fine_state("eyes", 0.6, 0.25))
  b.forward = ("body", "head")


def _build_snake(b: _Builder) -> None:
  variant = b.pick(("snake", "snake", "cobra", "worm", "caterpillar"))
  b.variant = variant
  worm = variant in ("worm", "caterpillar")
  n = b.randint(8, 20) if not worm else b.randint(5, 14)
  rmax = b.u(0.025, 0.045) if not worm else b.u(0.04, 0.07)
  rise = b.u(0.15, 0.35) if variant == "cobra" else 0.0
  hump_a = b.u(0.0, 0.05) if b.chance(0.5) else 0.0
  hump_f, hump_p = b.u(1.0, 3.0), b.u(0.0, 2 * math.pi)

  def radius(s: float) -> float:
    if worm:
      return rmax * (1.0 - 0.45 * abs(2 * s - 1) ** 6)
    return rmax * (0.22 + 0.78 * math.sin(math.pi * min(1.0, (s + 0.08) / 1.05)) ** 0.6)

  def centre(s: float) -> np.ndarray:
    y = radius(s) + hump_a * max(0.0, math.sin(2 * math.pi * hump_f * s + hump_p))
    if rise:
      y += rise * max(0.0, 1.0 - s / 0.35) ** 2
    return np.array([0.0, y, 0.5 - s])

  s_head, s0 = 0.04, 0.1
  ss = np.linspace(s0, 0.98, n)
  spine = b.chain("spine", None, [centre(s) for s in ss] + [centre(1.0)],
                  [radius(s) for s in ss] + [radius(1.0) * 0.8])
  hp = centre(s_head) + ((0.0, 0.0, 0.0) if not rise else (0.0, 0.0, 0.0))
  if rise:
    hp = np.array([0.0, centre(s0)[1] + 0.01, centre(s0)[2] + 0.06])
  head = b.joint("head", spine[0], hp)
  b.bone(spine[0], head, radius(s0), radius(s_head))
  if worm:
    b.end("head_end", head, hp + (0.0, 0.0, radius(0.0) * 0.6))
    b.ell(head, hp, (radius(0.0) * 1.05, radius(0.0) * 1.0, radius(0.0) * 1.1))
    for j in spine:
      r = radius(0.5 - b.L(j)[2])
      b.ell(j, b.L(j), (r * 1.1, r * 1.08, (0.88 / n) * 0.45))
    if variant == "caterpillar":
      legs = [j for k, j in enumerate(spine[:-1]) if k < 3 or k >= len(spine) - 4]

      def stubs(sx: float, tag: str) -> None:
        for j in legs:
          p = b.L(j)
          r = radius(0.5 - p[2])
          b.cone(j, p + (r * 0.5, -r * 0.3, 0.0), (r * 0.7, 0.008, p[2]), r * 0.28, r * 0.2)

      b.pair(stubs)
  else:
    hr = rmax * b.u(1.1, 1.5)
    fwd = np.array([0.0, 0.0, 1.0])
    hc = hp + fwd * hr * 0.5
    b.ell(head, hc, (hr, hr * 0.7, hr * 1.6))
    b._touch(head, hr * 0.7)
    b.end("head_end", head, hc + fwd * hr * 1.1)
    if b.chance(0.35):
      jaw = b.joint("jaw", head, hp + (0.0, -hr * 0.25, 0.0))
      b.ell(jaw, hc + (0.0, -hr * 0.3, hr * 0.2), (hr * 0.8, hr * 0.35, hr * 1.35))
    if variant == "cobra":
      k = min(range(len(spine)), key=lambda i: abs(ss[i] - 0.16))
      p = b.L(spine[k])
      b.ell(spine[k], p + (0.0, 0.0, -0.01), (rmax * 2.6, rmax * 2.2, rmax * 0.5),
            _frame((0.0, 0.3, 1.0)))
    _eye_pair(b, head, hc, (hr * 0.7, hr * 0.35, hr * 0.6), max(0.008, hr * 0.22),
              b.fine_state("eyes", 0.5, 0.2))
  b.forward = ("spine1", "head")


def _build_insect(b: _Builder) -> None:
  spider = b.chance(0.4)
  b.variant = "spider" if spider else "insect"
  body_y = b.u(0.12, 0.22)
  rf = b.u(0.012, 0.02)
  if spider:
    cl = b.u(0.08, 0.12)
    cw, ch = cl * b.u(0.75, 0.95), cl * b.u(0.55, 0.75)
    root = b.joint("body", None, (0.0, body_y, 0.0))
    b.ell(root, (0.0, body_y, 0.0), (cw, ch, cl))
    b._touch(root, ch)
    head = b.joint("head", root, (0.0, body_y + ch * 0.15, cl * 0.7))
    b.ell(head, (0.0, body_y + ch * 0.1, cl * 0.85), (cw * 0.6, ch * 0.7, cl * 0.4))
    b.end("head_end", head, (0.0, body_y + ch * 0.1, cl * 1.05))
    al = b.u(0.12, 0.22)
    ab = b.joint("abdomen", root, (0.0, body_y + 0.01, -cl * 0.85))
    ac = np.array([0.0, body_y + al * 0.35, -cl - al * 0.8])
    b.ell(ab, ac, (al * b.u(0.7, 0.9), al * b.u(0.65, 0.85), al))
    b.bone(root, ab, ch * 0.5, ch * 0.4)
    b._touch(ab, al * 0.5)
    b.end("abdomen_end", ab, ac + (0.0, 0.0, -al * 0.7))
    yaws = [b.u(55, 70), b.u(20, 35), b.u(-25, -10), b.u(-65, -45)]
    zs = [cl * 0.6, cl * 0.2, -cl * 0.2, -cl * 0.6]
    knee_up, femur = b.u(0.1, 0.22), b.u(0.16, 0.26)
    hw = cw
    palps = b.fine_state("palps", 0.6)
    if palps != "absent":
      pb = np.array([cw * 0.3, body_y - ch * 0.2, cl * 1.0])

      def palp(sx: float, tag: str) -> None:
        pts = [pb, pb + (0.02, 0.02, 0.05), pb + (0.03, -0.02, 0.09)]
        b.chain("palp", head, pts, [rf * 0.8] * 3, rigged=palps == "rigged", owner=head)

      b.pair(palp)
  else:
    tl = b.u(0.06, 0.1)
    tw, th = tl * b.u(0.6, 0.9), tl * b.u(0.55, 0.8)
    root = b.joint("thorax", None, (0.0, body_y, 0.0))
    b.ell(root, (0.0, body_y, 0.0), (tw, th, tl))
    b._touch(root, th)
    hr = b.u(0.04, 0.065)
    head = b.joint("head", root, (0.0, body_y + 0.01, tl + hr * 0.3))
    hc = np.array([0.0, body_y + 0.01, tl + hr * 1.0])
    b.ell(head, hc, (hr * 0.95, hr * 0.85, hr))
    b.bone(root, head, th * 0.5, hr * 0.5)
    b.end("head_end", head, hc + (0.0, 0.0, hr * 0.6))
    n_ab = b.randint(1, 3)
    al, aw = b.u(0.12, 0.25), b.u(0.06, 0.1)
    a0 = np.array([0.0, body_y, -tl * 0.9])
    pts = [a0 + (0.0, al * 0.15 * i / n_ab, -al * 1.6 * i / n_ab) for i in range(n_ab + 1)]
    radii = [aw * (1.0 - 0.35 * (i / n_ab) ** 2) for i in range(n_ab + 1)]
    abd = b.chain("abdomen", root, pts, [r * 0.5 for r in radii])
    b.bone(root, abd[0], th * 0.5, radii[0] * 0.5)
    for i in range(n_ab):
      b.ell_seg(abd[i], pts[i], pts[i + 1], radii[i], radii[i] * 0.85, extend=1.35)
    antennae = b.fine_state("antennae", 0.75)
    alen = b.u(0.1, 0.25)
    nseg = b.randint(2, 3)
    if antennae != "absent":
      ab0 = hc + np.array([hr * 0.35, hr * 0.55, hr * 0.6])

      def antenna(sx: float, tag: str) -> None:
        pts = _bent_points(ab0, (0.35, 0.6, 0.7), alen, nseg, (1.0, 0.0, 0.0), 30)
        b.chain("antenna", head, pts, [rf * 0.55] * (nseg + 1), rigged=antennae == "rigged",
                owner=head)

      b.pair(antenna)
    _eye_pair(b, head, hc, (hr * 0.65, hr * 0.3, hr * 0.5), hr * 0.35,
              b.fine_state("eyes", 0.6, 0.0))
    yaws = [b.u(35, 55), b.u(-5, 10), b.u(-55, -35)]
    zs = [tl * 0.6, 0.0, -tl * 0.6]
    knee_up, femur = b.u(0.03, 0.12), b.u(0.12, 0.2)
    hw = tw
  tibia = femur * b.u(1.0, 1.4)
  tarsus = femur * b.u(0.3, 0.6)
  for i, (yaw, z) in enumerate(zip(yaws, zs)):
    def leg(sx: float, tag: str, yaw=yaw, z=z, i=i) -> None:
      h = _dir(yaw, 0.0)
      p0 = np.array([hw * 0.7, body_y - 0.01, z])
      hip = b.joint(f"leg{i + 1}_hip", root, p0)
      kn = b.joint(f"leg{i + 1}_knee", hip, p0 + h * femur * 0.8 + (0.0, knee_up, 0.0))
      an_p = b.L(kn) + h * tibia * 0.45
      an_p[1] = rf * 2.5
      an = b.joint(f"leg{i + 1}_ankle", kn, an_p)
      tip = b.L(an) + h * tarsus
      tip[1] = rf * 0.8
      b.bone(hip, kn, rf * 1.2, rf)
      b.bone(kn, an, rf, rf * 0.8)
      b.end(f"leg{i + 1}_end", an, _end_point(b.L(an), tip, rf * 0.7))
      b.cone(an, b.L(an), tip, rf * 0.85, rf * 0.7)

    b.pair(leg)
  b.forward = (b.names[0], "head")


def _build_fantasy(b: _Builder) -> None:
  variant = b.pick(("multi_arm", "multi_head", "winged", "centaur", "naga"))
  b.variant = variant
  style = b.pick(("human", "creature"))
  if variant == "multi_arm":
    _upright(b, style, arm_pairs=b.randint(2, 3))
  elif variant == "multi_head":
    _upright(b, style, heads=b.randint(2, 3))
  elif variant == "winged":
    _upright(b, style, wings=True)
  elif variant == "centaur":
    _upright(b, "human", lower="horse")
  else:
    _upright(b, style, lower="snake")


def _build_robot(b: _Builder) -> None:
  """Robots and toys: rigid parts (rounded boxes, balls at the joints), one component each."""
  variant = b.pick(("biped", "biped", "toy", "quadruped", "hexapod"))
  b.variant = variant
  b.rigid_only = True
  n = b.box_n
  toy = variant == "toy"
  rnd = b.u(0.5, 0.8) if toy else b.u(0.08, 0.35)
  t = b.u(0.8, 1.3) * (1.2 if toy else 1.0)
  sn = max(6, n + 3)

  def ball(j: int, r: float) -> None:
    b.sphere(j, b.L(j), r, n=sn)

  def limb(j: int, k: int, w: float, lateral=(0.0, 0.0, 1.0), overlap: float = 0.0) -> None:
    b.box_seg(j, b.L(j), b.L(k), w, w * b_ratio, lateral=lateral, overlap=overlap,
              rounding=rnd, n=n)

  b_ratio = b.u(0.7, 1.0)
  if variant in ("biped", "toy"):
    leg = b.u(0.32, 0.45) if not toy else b.u(0.25, 0.35)
    head_h = b.u(0.12, 0.18) if not toy else b.u(0.2, 0.28)
    hw, cw, cd = 0.09 * t, b.u(0.1, 0.15) * t, b.u(0.06, 0.09) * t
    hips = b.joint("hips", None, (0.0, leg + 0.05, 0.0))
    b.box(hips, b.L(hips), (hw, 0.045 * t, cd * 0.8), rounding=rnd, n=n)
    top = 1.0 - head_h
    chest_y = leg + 0.05 + (top - leg - 0.05) * b.u(0.5, 0.65)
    prev = hips
    if b.chance(0.6):
      prev = b.joint("spine1", hips, (0.0, (leg + chest_y) / 2 + 0.02, 0.0))
      b.box(hips, (b.L(hips) + b.L(prev)) / 2, (hw * 0.7, (chest_y - leg) * 0.3, cd * 0.6),
            rounding=rnd, n=n)
    chest = b.joint("chest", prev, (0.0, chest_y, 0.0))
    ch = (top - 0.03 - chest_y)
    b.box(prev, (b.L(prev) + b.L(chest)) / 2, (hw * 0.6, np.linalg.norm(b.L(chest) - b.L(prev))
                                               * 0.5, cd * 0.55), rounding=rnd, n=n)
    b.box(chest, b.L(chest) + (0.0, ch * 0.45, 0.0), (cw, ch * 0.6, cd), rounding=rnd, n=n)
    neck = b.joint("neck", chest, (0.0, top - 0.03, 0.0))
    head = b.joint("head", neck, (0.0, top, 0.0))
    b.box_seg(neck, b.L(neck) - (0.0, 0.02, 0.0), b.L(head) + (0.0, 0.01, 0.0), 0.025 * t,
              0.025 * t, rounding=0.5, n=max(2, n - 1))
    hw2, hd2 = head_h * b.u(0.4, 0.6), head_h * b.u(0.35, 0.5)
    hc = b.L(head) + (0.0, head_h * 0.5, 0.0)
    if toy and b.chance(0.5):
      b.sphere(head, hc, head_h * 0.5, n=sn + 4, radii=(hw2, head_h * 0.5, hd2))
    else:
      b.box(head, hc, (hw2, head_h * 0.5, hd2), rounding=rnd, n=n)
    b.box(head, hc + (0.0, head_h * 0.08, hd2 * 0.95), (hw2 * 0.7, head_h * 0.12, hd2 * 0.12),
          rounding=0.4, n=max(2, n - 1))  # visor: the face is at +z
    b.end("head_end", head, hc + (0.0, head_h * 0.3, 0.0))
    ant = b.fine_state("antenna", 0.5)
    if ant != "absent":
      a0 = hc + (0.0, head_h * 0.45, 0.0)
      a1 = a0 + (0.0, head_h * 0.5, -head_h * 0.1)
      owner = head
      if ant == "rigged":
        owner = b.joint("antenna1", head, a0 + (0.0, head_h * 0.03, 0.0))
        b.end("antenna_end", owner, a1)
      b.box_seg(owner, a0 - (0.0, head_h * 0.05, 0.0), a1, 0.008, 0.008, rounding=0.5, n=2)
      b.sphere(owner, a1, 0.02, n=sn)
    # arms
    ua, fa = b.u(0.14, 0.18), b.u(0.13, 0.17)
    theta = b.u(10, 60)
    aw = 0.03 * t
    claws = b.fine_state("fingers", 0.6)
    ncl = b.randint(2, 3)

    def arm(sx: float, tag: str) -> None:
      sh = b.joint("shoulder", chest, (cw + aw * 0.8, chest_y + ch * 0.85, 0.0))
      d = _dir(0.0, -theta)
      el = b.joint("elbow", sh, b.L(sh) + d * ua)
      wr = b.joint("wrist", el, b.L(el) + _dir(8.0, -theta - 10) * fa)
      ball(sh, aw * 1.5)
      limb(sh, el, aw)
      ball(el, aw * 1.15)
      limb(el, wr, aw * 0.9)
      dh = _unit(b.L(wr) - b.L(el))
      hand_c = b.L(wr) + dh * 0.03
      b.box_seg(wr, b.L(wr) - dh * 0.01, b.L(wr) + dh * 0.06, aw * 1.1, aw * 0.7,
                lateral=(0.0, 0.0, 1.0), rounding=rnd, n=n)
      HF = _frame(dh, (0.0, 0.0, 1.0))
      _traits.record_hand(b, wr, b.L(wr) + dh * 0.025, dh, HF[:, 0], HF[:, 1], length=0.07,
                          width=aw * 1.1, thick=aw * 0.7)
      if claws == "absent":
        b.end("hand_end", wr, hand_c + dh * 0.02)
        return
      for k in range(ncl):
        off = (k - (ncl - 1) / 2) * aw * 0.8
        c0 = b.L(wr) + dh * 0.06 + np.array([0.0, 0.0, off])
        c1 = c0 + dh * 0.04
        c2 = c1 + _unit(dh + (0.0, -0.3, 0.0)) * 0.03
        if claws == "rigged":
          j1 = b.joint(f"claw{k + 1}_1", wr, c0)
          j2 = b.joint(f"claw{k + 1}_2", j1, c1)
          b.end(f"claw{k + 1}_end", j2, c1 + (c2 - c1) * 0.7)
          o1, o2 = j1, j2
          c0, c1 = b.L(j1), b.L(j2)
        else:
          o1 = o2 = wr
        b.box_seg(o1, c0 - dh * 0.008, c1, aw * 0.28, aw * 0.28, rounding=0.4, n=2,
                  overlap=aw * 0.15)
        b.box_seg(o2, c1, c2, aw * 0.24, aw * 0.24, rounding=0.4, n=2, overlap=aw * 0.1)

    b.pair(arm)
    lw = 0.04 * t
    fl = b.u(0.1, 0.16)

    def legf(sx: float, tag: str) -> None:
      x = hw * 0.6
      hip = b.joint("hip", hips, (x, leg, 0.0))
      kn = b.joint("knee", hip, (x, leg * 0.52, 0.015))
      an = b.joint("ankle", kn, (x, 0.05, 0.0))
      toe = b.joint("toe", an, (x, 0.025, fl * 0.6))
      ball(hip, lw * 1.2)
      limb(hip, kn, lw)
      ball(kn, lw * 1.05)
      limb(kn, an, lw * 0.9)
      ball(an, lw * 0.8)
      b.box(an, (x, 0.028, fl * 0.15), (lw * 1.1, 0.028, fl * 0.4), rounding=rnd, n=n)
      b.box(toe, (x, 0.022, fl * 0.72), (lw * 1.05, 0.022, fl * 0.22), rounding=rnd, n=n)
      b.end("toe_end", toe, (x, 0.022, fl * 0.85))

    b.pair(legf)
    b.forward = ("ankle.L", "toe.L")
    return
  # four or six legs: a horizontal body
  L = b.u(0.4, 0.6)
  lh = b.u(0.25, 0.4)
  bw, bh = b.u(0.1, 0.15) * t, b.u(0.07, 0.11) * t
  y = lh + bh * 0.5
  if variant == "quadruped":
    root = b.joint("hips", None, (0.0, y, -L / 2))
    prev = root
    if b.chance(0.5):
      prev = b.joint("spine1", root, (0.0, y, 0.0))
    chest = b.joint("chest", prev, (0.0, y, L / 2))
    b.box(root, (0.0, y, -L / 4 - 0.01), (bw, bh, L / 4 + 0.05), rounding=rnd, n=n)
    b.box(chest if prev == root else prev, (0.0, y, L / 4 + 0.01), (bw, bh, L / 4 + 0.05),
          rounding=rnd, n=n)
    neck = b.joint("neck", chest, (0.0, y + bh * 0.8, L / 2 + 0.03))
    head = b.joint("head", neck, (0.0, y + bh * 0.8 + 0.08, L / 2 + 0.08))
    b.box_seg(neck, b.L(neck), b.L(head), 0.03, 0.03, rounding=0.5, n=max(2, n - 1))
    hs = b.u(0.06, 0.09)
    b.box(head, b.L(head) + (0.0, 0.0, hs * 0.8), (hs * 0.9, hs * 0.8, hs * 1.3), rounding=rnd, n=n)
    b.box(head, b.L(head) + (0.0, hs * 0.2, hs * 2.1), (hs * 0.6, hs * 0.15, hs * 0.05),
          rounding=0.4, n=2)
    b.end("head_end", head, b.L(head) + (0.0, 0.0, hs * 1.6))
    mounts = [(chest, "front", L / 2 - 0.04), (root, "back", -L / 2 + 0.04)]
    if b.chance(0.5):
      t1 = b.joint("tail1", root, (0.0, y + bh * 0.5, -L / 2 - 0.04))
      t2 = b.joint("tail2", t1, (0.0, y + bh * 0.5 + 0.06, -L / 2 - 0.12))
      b.end("tail_end", t2, (0.0, y + bh * 0.5 + 0.09, -L / 2 - 0.18))
      b.box_seg(t1, b.L(t1), b.L(t2), 0.015, 0.015, rounding=0.5, n=2, overlap=0.01)
      b.box_seg(t2, b.L(t2), b.L(t2) + (0.0, 0.04, -0.08), 0.012, 0.012, rounding=0.5, n=2)
  else:
    root = b.joint("body", None, (0.0, y, 0.0))
    b.box(root, (0.0, y, 0.0), (bw, bh, L / 2), rounding=rnd, n=n)
    head = b.joint("head", root, (0.0, y + bh * 0.3, L / 2))
    hs = b.u(0.05, 0.08)
    b.box(head, b.L(head) + (0.0, 0.0, hs * 0.6), (hs * 1.2, hs * 0.7, hs), rounding=rnd, n=n)
    b.end("head_end", head, b.L(head) + (0.0, 0.0, hs * 1.2))
    mounts = [(root, "leg1", L * 0.35), (root, "leg2", 0.0), (root, "leg3", -L * 0.35)]
  lw = 0.025 * t
  six = variant == "hexapod"

  for parent, nm, z in mounts:
    def legf(sx: float, tag: str, parent=parent, nm=nm, z=z) -> None:
      x = bw + lw
      hip = b.joint(f"{nm}_hip", parent, (x, y - bh * 0.3, z))
      if six:
        kn = b.joint(f"{nm}_knee", hip, (x + 0.12, y + 0.06, z + z * 0.2))
        ft = b.joint(f"{nm}_foot", kn, (x + 0.2, 0.03, z + z * 0.3))
      else:
        kn = b.joint(f"{nm}_knee", hip, (x, lh * 0.5, z + (0.03 if nm == "back" else -0.02)))
        ft = b.joint(f"{nm}_foot", kn, (x, 0.03, z))
      ball(hip, lw * 1.4)
      limb(hip, kn, lw, lateral=(1.0, 0.0, 0.0))
      ball(kn, lw * 1.1)
      limb(kn, ft, lw * 0.85, lateral=(1.0, 0.0, 0.0))
      b.box(ft, b.L(ft) + (0.0, -0.005, 0.01), (lw * 1.2, 0.025, lw * 1.6), rounding=rnd, n=n)
      b.end(f"{nm}_end", ft, b.L(ft) + (0.0, -0.005, lw * 1.2))

    b.pair(legf)
  b.forward = (b.names[0], "head")


def _build_blob(b: _Builder) -> None:
  """Blobs rigged with a vertical chain of 2-4 joints (as several real game characters are)."""
  n = b.randint(2, 4)
  shape = b.pick(("pear", "round", "tall", "mushroom"))
  b.variant = shape
  w0 = b.u(0.28, 0.45)
  prof = {"pear": [1.0, 0.8, 0.65, 0.55], "round": [0.9, 1.0, 0.95, 0.8],
          "tall": [0.7, 0.68, 0.66, 0.64], "mushroom": [0.55, 0.6, 1.1, 1.25]}[shape]
  widths = np.interp(np.linspace(0, 3, n), range(4), prof) * w0 * np.array(
      [b.u(0.9, 1.1) for _ in range(n)])
  edges = np.linspace(0.0, 1.0, n + 1)
  bh = 1.0 / n
  names = ("body", "head", "head2", "head3")
  depth = b.u(0.75, 1.0)
  js, prev = [], None
  for i in range(n):
    prev = b.joint(names[i], prev, (0.0, edges[i] + bh * (0.35 if i else 0.25), 0.0))
    js.append(prev)
    b.ell(prev, (0.0, edges[i] + bh * 0.5, 0.0), (widths[i], bh * 0.72, widths[i] * depth))
    b._touch(prev, widths[i] * 0.5)
  b.end("top", js[-1], (0.0, 1.0 - bh * 0.2, 0.0))
  top = js[-1]
  eye_y = 0.55 if n > 2 else 0.6
  owner = js[min(n - 1, int(eye_y / bh))]
  wy = float(np.interp(eye_y, edges[:-1] + bh * 0.5, widths))
  er = w0 * b.u(0.12, 0.22)
  x = wy * 0.35
  zs = wy * depth * math.sqrt(max(0.05, 1 - 0.35 ** 2 - ((eye_y - (int(eye_y / bh) + 0.5) * bh)
                                                         / (bh * 0.72)) ** 2))
  _eye_pair(b, owner, (0.0, 0.0, 0.0), (x, eye_y, zs - er * 0.3), er, b.fine_state("eyes", 0.75,
                                                                                    0.0))
  if b.chance(0.6):  # a mouth or nose bump at the front
    b.ell(owner, (0.0, eye_y - 0.12, wy * depth * 0.85), (wy * 0.25, 0.04, wy * 0.2))
  if b.chance(0.5):  # stubby feet, unrigged
    fw = w0 * b.u(0.2, 0.3)

    def foot(sx: float, tag: str) -> None:
      b.ell(js[0], (widths[0] * 0.45, fw * 0.45, widths[0] * 0.35), (fw, fw * 0.5, fw * 1.3))

    b.pair(foot)
  if b.chance(0.4) and n >= 2:  # little arms
    mid = js[n // 2 - (1 if n == 2 else 0)]
    y = b.L(mid)[1]
    wm = float(np.interp(y, edges[:-1] + bh * 0.5, widths))
    al = w0 * b.u(0.3, 0.6)

    def arm(sx: float, tag: str) -> None:
      p0 = np.array([wm * 0.8, y, 0.0])
      b.cone(mid, p0, p0 + np.array([al, -al * 0.6, al * 0.2]), w0 * 0.1, w0 * 0.08)

    b.pair(arm)
  if b.chance(0.4):  # ears or antennae on top, unrigged
    el = b.u(0.1, 0.25)

    def ear(sx: float, tag: str) -> None:
      p0 = np.array([widths[-1] * 0.4, 1.0 - bh * 0.25, 0.0])
      b.ell_seg(top, p0, p0 + np.array([el * 0.4, el, -0.02]), el * 0.25, el * 0.1, extend=1.2)

    b.pair(ear)
  b.forward = None


_BUILDERS = {"humanoid": _build_humanoid, "biped": _build_biped, "quadruped": _build_quadruped,
             "bird": _build_bird, "fish": _build_fish, "snake": _build_snake,
             "insect": _build_insect, "fantasy": _build_fantasy, "robot": _build_robot,
             "blob": _build_blob}


# ============================================================================== meshing


_TYPICAL_SIZE = {"humanoid": 1.75, "biped": 1.2, "quadruped": 1.2, "bird": 0.5, "fish": 0.6,
                 "snake": 1.5, "insect": 0.2, "fantasy": 2.0, "robot": 1.5, "blob": 0.8}


def raw_parts(b: _Builder, blend: float) -> _Parts:
  """The builder's implicit parts as arrays, unit sizes, not thickened."""
  C, E = len(b.cones), len(b.ells)
  ca = np.array([c[1] for c in b.cones]).reshape(C, 3)
  cb = np.array([c[2] for c in b.cones]).reshape(C, 3)
  cra = np.array([c[3] for c in b.cones], np.float64)
  crb = np.array([c[4] for c in b.cones], np.float64)
  ec = np.array([e[1] for e in b.ells]).reshape(E, 3)
  eR = np.array([e[2] for e in b.ells]).reshape(E, 3, 3)
  er = np.array([e[3] for e in b.ells]).reshape(E, 3)
  owner = np.array([c[0] for c in b.cones] + [e[0] for e in b.ells], np.int64)
  return _Parts(ca, cb, cra, crb, ec, eR, er, owner, np.ones(C + E), blend)


def _pack(b: _Builder, cfg: ProceduralConfig) -> tuple[_Parts, float]:
  """Packs the implicit parts, thickening those thinner than `min_radius_cells` grid cells;
  returns the parts and the grid spacing."""
  C, E = len(b.cones), len(b.ells)
  probe = raw_parts(b, cfg.blend)
  ca, cb, cra, crb, ec, eR, er, owner = (probe.ca, probe.cb, probe.cra, probe.crb, probe.ec,
                                         probe.eR, probe.er, probe.owner)
  lo, hi = probe.bounds()
  h = float(np.max(hi - lo)) / cfg.resolution
  rmin = cfg.min_radius_cells * h
  cra, crb = np.maximum(cra, rmin), np.maximum(crb, rmin)
  er = np.maximum(er, rmin)
  size = np.concatenate([0.5 * (cra + crb), np.median(er, axis=1) if E else np.zeros(0)])
  if E:  # a flat part (fin, ear, membrane) blends at the scale of its thickness, not its span
    size[C:] = np.minimum(size[C:], 2.5 * er.min(1))
  return _Parts(ca, cb, cra, crb, ec, eR, er, owner, size, cfg.blend), h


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
  _, cnt = np.unique(e, axis=0, return_counts=True)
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
  uniq, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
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


def _skin(parts: _Parts, v: np.ndarray, f: np.ndarray, parents: np.ndarray,
          cfg: ProceduralConfig) -> np.ndarray:
  """Skin weights of the implicit surface's vertices (see the module docstring)."""
  J = len(parents)
  D = parts.distances(v)
  near = np.argmin(D, axis=1)
  dmin = D[np.arange(len(v)), near]
  size = parts.size
  tau = cfg.weight_blend * np.minimum(size[None, :], size[near][:, None])
  w = np.clip(1.0 - (D - dmin[:, None]) / tau, 0.0, 1.0) ** 2
  adj = np.eye(J, dtype=bool)
  child = np.flatnonzero(parents >= 0)
  adj[child, parents[child]] = True
  adj[parents[child], child] = True
  owner = parts.owner
  w *= adj[owner[near]][:, owner]
  onehot = np.zeros((len(owner), J))
  onehot[np.arange(len(owner)), owner] = 1.0
  W = w @ onehot
  A = _adjacency(f, len(v))
  for _ in range(2):
    W = 0.5 * W + 0.5 * (A @ W)
  return W


def _limit_influences(W: np.ndarray, k: int, floor: float = 0.01) -> np.ndarray:
  W = W / np.maximum(W.sum(1, keepdims=True), 1e-30)
  if W.shape[1] > k:
    kth = -np.partition(-W, k - 1, axis=1)[:, k - 1:k]
    # ties at the k-th value: keep the first k by index
    keep = W > kth
    short = k - keep.sum(1)
    tie = (W == kth) & ~keep
    order = np.cumsum(tie, axis=1)
    keep |= tie & (order <= short[:, None])
    W = np.where(keep, W, 0.0)
  W = np.where(W >= floor, W, 0.0)
  top = np.argmax(W, axis=1)
  empty = W.sum(1) <= 0
  W[empty, top[empty]] = 1.0
  return W / W.sum(1, keepdims=True)


def _components(f: np.ndarray, n: int) -> int:
  import scipy.sparse as sp
  from scipy.sparse.csgraph import connected_components

  e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
  A = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
  return int(connected_components(A, directed=False)[0])


def _mesh_character(b: _Builder, cfg: ProceduralConfig, target: int) -> tuple[
    np.ndarray, np.ndarray, np.ndarray, dict]:
  J = len(b.names)
  parents = np.asarray(b.parents, np.int64)
  joints = np.asarray(b.pos)
  verts, faces, weights = [], [], []
  kinds: list[tuple[str, bool]] = []   # (kind, closed) per shell group
  info: dict = {}
  rigid_faces = sum(len(r[1]) for r in b.rigid)
  if b.cones or b.ells:
    parts, h = _pack(b, cfg)
    v, f = _implicit_surface(parts, h)
    info["marching_cubes_faces"] = int(len(f))
    # characters with many (fine) joints get more faces, as artists' meshes do
    budget = max(600, target - rigid_faces, 70 * J)
    project = lambda x: parts.project(x, 0.5 * h, iterations=1)  # noqa: E731
    if cfg.remesh == "adaptive":
      has_child = np.zeros(J, bool)
      has_child[parents[parents >= 0]] = True
      jr = np.asarray(b.jrad)
      zj = np.flatnonzero(has_child & (jr > 0))
      centres = joints[zj]
      # zone: joint_zone limb radii, but at most 40 % of the shortest adjacent bone
      blen = np.full(J, np.inf)
      child = np.flatnonzero(parents >= 0)
      lens = np.linalg.norm(joints[child] - joints[parents[child]], axis=1)
      np.minimum.at(blen, child, lens)
      np.minimum.at(blen, parents[child], lens)
      radii = np.maximum(np.minimum(cfg.joint_zone * jr[zj], 0.4 * blen[zj]), 2.5 * h)
      if len(zj):
        sample = np.arange(0, len(f), max(1, len(f) // 20_000))
        frac = float(_zone_faces(v, f[sample], centres, radii).mean())
      else:
        frac = 0.0
      v, f = _decimate(v, f, max(400, int(budget / (1.0 + 3.3 * frac))))
      f = _flip_edges(v, f)
      if len(zj):
        v, f = _refine(v, f, _zone_faces(v, f, centres, radii),
                       lambda x: parts.project(x, 0.5 * h, iterations=2))
    else:
      v, f = _decimate(v, f, budget)
      f = _flip_edges(v, f)
      v = _relax(v, f, project, iterations=2, keep=_near_tips(v, joints, parents, b.jrad, h))
    v, f = _clean(v, f)
    verts.append(v)
    faces.append(f)
    weights.append(_skin(parts, v, f, parents, cfg))
    kinds.append(("body", True))
    info["bone_radii"] = np.maximum(np.asarray(b.bone_radii), cfg.min_radius_cells * h)
  else:
    info["bone_radii"] = np.asarray(b.bone_radii)
  for (v, f, owner), kind in zip(b.rigid, b.rigid_kind):
    W = np.zeros((len(v), J))
    for j, w in owner.items():
      W[:, j] += w
    verts.append(np.asarray(v, np.float64))
    faces.append(np.asarray(f, np.int64))
    weights.append(W)
    kinds.append((kind, True))
  if b.traits.get("clothes") and b.cones:
    rows = int(np.clip(round(math.sqrt(target) / 4), 14, 26))
    body_v = verts[0]
    Wb = weights[0] / np.maximum(weights[0].sum(1, keepdims=True), 1e-30)
    from scipy.spatial import cKDTree

    tree = cKDTree(body_v)
    for kind, v, f in _traits.cloth_shells(b, parts, rows):
      dist, idx = tree.query(v, k=4)
      iw = 1.0 / np.maximum(dist, 1e-6)
      W = np.einsum("nk,nkj->nj", iw / iw.sum(1, keepdims=True), Wb[idx])
      verts.append(np.asarray(v, np.float64))
      faces.append(np.asarray(f, np.int64))
      weights.append(W)
      kinds.append((kind, False))
  offsets = np.cumsum([0] + [len(v) for v in verts[:-1]])
  V = np.concatenate(verts)
  F = np.concatenate([f + o for f, o in zip(faces, offsets)])
  W = _limit_influences(np.concatenate(weights), cfg.max_influences)
  # the shells other than the body's, grouped by kind (vertex and face ranges are contiguous)
  foffsets = np.cumsum([0] + [len(f) for f in faces[:-1]])
  shells: list[dict] = []
  for i, (kind, closed) in enumerate(kinds):
    if kind == "body":
      continue
    last = shells[-1] if shells else None
    if (last is not None and last["kind"] == kind and last["closed"] == closed and
        last["vertices"][0] + last["vertices"][1] == offsets[i] and kinds[i - 1][0] == kind):
      last["vertices"][1] += len(verts[i])
      last["faces"][1] += len(faces[i])
      last["pieces"] += 1
    else:
      shells.append({"kind": kind, "closed": closed, "pieces": 1,
                     "vertices": [int(offsets[i]), len(verts[i])],
                     "faces": [int(foffsets[i]), len(faces[i])]})
  for sh in shells:  # "prop/sword" → kind "prop", name "sword"
    kind, _, name = sh["kind"].partition("/")
    sh["kind"] = kind
    if name:
      sh["name"] = name
  info["shells"] = shells
  return V, F, W, info


def closed_mesh(character: Character) -> Mesh:
  """The character's closed shells (the body and every closed part), without the open shells
  (clothes, capes) listed in ``meta["shells"]``: the surface joints lie inside."""
  f = character.mesh.faces
  keep = np.ones(len(f), bool)
  for sh in character.meta.get("shells", []):
    if not sh["closed"]:
      s0, n = sh["faces"]
      keep[s0:s0 + n] = False
  return Mesh(character.mesh.vertices, f[keep])


def winding_numbers(mesh: Mesh, points: np.ndarray, chunk: int = 2_000_000) -> np.ndarray:
  """Generalised winding number of each point with respect to the mesh (Jacobson et al.): 1
  inside a closed, outward-oriented component, 0 outside, k inside k overlapping components.
  Robust to overlapping parts and small defects; O(points × faces)."""
  p = np.asarray(points, np.float64).reshape(-1, 3)
  tri = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces, np.int64)]
  out = np.zeros(len(p))
  step = max(1, chunk // max(1, len(tri)))
  for s in range(0, len(p), step):
    d = tri[None] - p[s:s + step, None, None, :]          # (n, F, 3, 3)
    a, b, c = d[:, :, 0], d[:, :, 1], d[:, :, 2]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc +
           np.einsum("nfi,nfi->nf", b, c) * la + np.einsum("nfi,nfi->nf", c, a) * lb)
    out[s:s + step] = np.arctan2(det, den).sum(1) / (2 * np.pi)
  return out


# ================================================================================ the API


def derive_seed(seed: int, index: int) -> int:
  """The seed of character `index` of a run started with `seed` (readable: seed·10⁶ + index)."""
  if index < 0 or index >= 1_000_000:
    raise InputError(None, f"character index {index} outside 0..999999")
  return int(seed) * 1_000_000 + int(index)


def pick_category(seed: int, cfg: ProceduralConfig = ProceduralConfig()) -> str:
  """The category `generate(seed)` makes when it is given none."""
  w = np.asarray(cfg.category_weights or DEFAULT_CATEGORY_WEIGHTS, np.float64)
  rng = np.random.default_rng([int(seed), 0xCA7])
  return CATEGORIES[int(rng.choice(len(CATEGORIES), p=w / w.sum()))]


def character_name(seed: int, category: str | None = None,
                   cfg: ProceduralConfig = ProceduralConfig()) -> str:
  category = pick_category(seed, cfg) if category is None else category
  return f"{category}_{int(seed):06d}"


def _check_args(seed: int, category: str | None, cfg: ProceduralConfig) -> str:
  if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
    raise InputError(None, f"seed must be a non-negative integer, got {seed!r}")
  if category is None:
    return pick_category(seed, cfg)
  if category not in CATEGORIES:
    raise InputError(None, f"unknown category {category!r}; choose from {', '.join(CATEGORIES)}")
  return category


def _build(seed: int, category: str, cfg: ProceduralConfig) -> tuple[_Builder, int]:
  rng = np.random.default_rng([int(seed), CATEGORIES.index(category)])
  lo, hi = cfg.faces
  target = int(round(math.exp(rng.uniform(math.log(lo), math.log(hi)))))
  b = _Builder(rng, cfg)
  b.box_n = int(np.clip(round(math.sqrt(target / 30 / 12)), 2, 8))
  b.seed, b.category_index = int(seed), CATEGORIES.index(category)
  b.trng = np.random.default_rng([int(seed), CATEGORIES.index(category), 0x7EA17])
  b.traits = _traits.draw(b, category)
  _BUILDERS[category](b)
  _traits.finish(b)
  return b, target


def sample_traits(seed: int, *, category: str | None = None,
                  cfg: ProceduralConfig = ProceduralConfig()) -> dict:
  """The game-character traits `generate` would give (``meta["traits"]``), without meshing."""
  category = _check_args(seed, category, cfg)
  b, _ = _build(seed, category, cfg)
  return dict(b.traits)


def sample_skeleton(seed: int, *, category: str | None = None,
                    cfg: ProceduralConfig = ProceduralConfig()) -> Skeleton:
  """The skeleton `generate` would make (same joints and hierarchy), without meshing; in the
  builder's unit frame (before the character's scale and placement).  Fast: for statistics."""
  category = _check_args(seed, category, cfg)
  b, _ = _build(seed, category, cfg)
  return Skeleton(np.asarray(b.pos), np.asarray(b.parents), tuple(b.names))


def generate(seed: int, *, category: str | None = None,
             cfg: ProceduralConfig = ProceduralConfig()) -> Character:
  """One character, a pure function of (seed, category, cfg).  `category` None picks one from
  the seed (`pick_category`)."""
  category = _check_args(seed, category, cfg)
  b, target = _build(seed, category, cfg)
  scale = _TYPICAL_SIZE[category] * float(b.rng.uniform(0.7, 1.4))
  V, F, W, info = _mesh_character(b, cfg, target)
  joints = np.asarray(b.pos) * scale
  V = V * scale
  shift = np.array([0.0, -V[:, 1].min(), -0.5 * (V[:, 2].min() + V[:, 2].max())])
  V = V + shift
  joints = joints + shift
  skeleton = Skeleton(joints, np.asarray(b.parents), tuple(b.names))
  rig = Rig(skeleton, W)
  extent = float(np.max(V.max(0) - V.min(0)))
  br = info["bone_radii"] * scale
  name = character_name(seed, category)
  meta = {
      "name": name, "category": category, "seed": int(seed), "variant": b.variant,
      "generator": "jaxskel.data.procedural", "generator_version": GENERATOR_VERSION,
      "num_joints": int(skeleton.num_joints), "num_vertices": int(len(V)),
      "num_faces": int(len(F)), "num_components": _components(F, len(V)),
      "target_faces": int(target), "remesh": cfg.remesh, "end_joints": bool(b.ends),
      "fine_parts": dict(sorted(b.fine.items())),
      "traits": dict(sorted(b.traits.items())),
      "shells": info["shells"],
      "open_shells": sum(1 for sh in info["shells"] if not sh["closed"]),
      "asymmetric_joints": sorted(b.asymmetric),
      "forward": list(b.forward) if b.forward else None,
      "bone_radius_p05": float(np.percentile(br, 5) / extent) if len(br) else None,
      "height": float(V[:, 1].max()), "extent": extent,
      "config": {k: (list(v) if isinstance(v, tuple) else v)
                 for k, v in dataclasses.asdict(cfg).items()},
  }
  if "marching_cubes_faces" in info:
    meta["marching_cubes_faces"] = info["marching_cubes_faces"]
  return Character(name, category, int(seed), Mesh(V, F), rig, meta)


def character_paths(out_dir: str | os.PathLike, name: str) -> list[Path]:
  """The three files of a character: NAME.obj, NAME_rig.txt, NAME.json."""
  out = Path(out_dir)
  return [out / f"{name}.obj", out / f"{name}_rig.txt", out / f"{name}.json"]


def write_character(character: Character, out_dir: str | os.PathLike) -> list[Path]:
  """Writes NAME.obj, NAME_rig.txt (rig_info with skin lines) and NAME.json (metadata), each
  atomically; the JSON last, so its presence marks a complete character."""
  obj, rig, meta = character_paths(out_dir, character.name)
  atomic.write_text(obj, format_obj(character.mesh.vertices, character.mesh.faces))
  atomic.write_text(rig, format_rig_info(character.rig))
  atomic.write_text(meta, json.dumps(character.meta, indent=2, sort_keys=True) + "\n")
  return [obj, rig, meta]


def generate_many(n: int, seed: int, *, category: str | None = None,
                  out_dir: str | os.PathLike,
                  cfg: ProceduralConfig = ProceduralConfig(),
                  progress: Callable[[int, Character | None, list[Path]], None] | None = None
                  ) -> list[Path]:
  """Generates characters 0..n-1 of run `seed` (character i uses ``derive_seed(seed, i)``)
  into `out_dir` and returns their files, three per character in order.  Characters whose
  three files already exist are skipped, so an interrupted run resumes where it stopped.
  `progress(i, character or None if skipped, paths)` is called after each one."""
  if n < 0 or n > 1_000_000:
    raise InputError(None, f"n must be in 0..1000000, got {n}")
  if category is not None and category not in CATEGORIES:
    raise InputError(None, f"unknown category {category!r}; choose from {', '.join(CATEGORIES)}")
  out: list[Path] = []
  for i in range(n):
    s = derive_seed(seed, i)
    cat = category or pick_category(s, cfg)
    paths = character_paths(out_dir, character_name(s, cat))
    if all(p.is_file() for p in paths):
      ch = None
    else:
      ch = generate(s, category=cat, cfg=cfg)
      paths = write_character(ch, out_dir)
    out += paths
    if progress is not None:
      progress(i, ch, paths)
  return out
