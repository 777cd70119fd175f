"""Training-set augmentation (the paper's two kinds): anisotropic scaling and random joint
rotations applied to the mesh by linear blend skinning, with bilateral pairs rotated alike.

Pure functions of arrays and a `numpy.random.Generator` (host-side: augmentation changes the
mesh, so the features are recomputed for every variant when a dataset is built).  `variants`
makes up to ``cfg.num_variants`` per character, deterministic per (seed, index), and rejects
poses with severe self-penetration by the test in `self_penetration`.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Rig, Skeleton


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
  """scale_range: per-axis scale factors U(low, high) (the paper: 0.5–1.5).
  angle_range: joint rotation angles in degrees (the paper: 30–50).
  joint_fraction: probability that a non-root joint is rotated in a pose variant.
  num_variants: variants per training character (the paper: up to 5).
  max_penetration: reject a pose when the fraction of surface samples that end up inside another
    part grows by more than this over the rest pose (see `self_penetration`).
  samples: surface samples for the penetration test.  max_tries: attempts per pose variant.
  mirror_tolerance: two joints are a bilateral pair when one's reflection across the symmetry
    plane x = 0 lands within this fraction of the skeleton's extent of the other (names with
    .L/.R, _l/_r, Left/Right are paired first).
  """

  scale_range: tuple[float, float] = (0.5, 1.5)
  angle_range: tuple[float, float] = (30.0, 50.0)
  joint_fraction: float = 0.3
  num_variants: int = 5
  max_penetration: float = 0.02
  samples: int = 1000
  max_tries: int = 8
  mirror_tolerance: float = 0.02


# ------------------------------------------------------------------------------------ scaling


def anisotropic_scale(mesh: Mesh, skeleton: Skeleton, factors: np.ndarray
                      ) -> tuple[Mesh, Skeleton]:
  """Scales x, y, z by `factors` about the origin (callers normalise afterwards)."""
  f = np.asarray(factors, np.float64).reshape(3)
  return (Mesh(mesh.vertices * f, mesh.faces),
          dataclasses.replace(skeleton, joints=skeleton.joints * f))


# ------------------------------------------------------------------------------ bilateral pairs

_SIDE = [(re.compile(p), r) for p, r in [
    (r"\.L$", ".R"), (r"\.R$", ".L"), (r"\.l$", ".r"), (r"\.r$", ".l"),
    (r"_L$", "_R"), (r"_R$", "_L"), (r"_l$", "_r"), (r"_r$", "_l"),
    (r"Left", "Right"), (r"Right", "Left"), (r"left", "right"), (r"right", "left"),
    (r"^L_", "R_"), (r"^R_", "L_"), (r"^l_", "r_"), (r"^r_", "l_")]]


def mirror_pairs(skeleton: Skeleton, *, tolerance: float = 0.02) -> np.ndarray:
  """mirror[j] = the joint that is j's bilateral partner (j itself on the midline, -1 if none).

  Names first (``hand.L`` ↔ ``hand.R``), then geometry: the reflection of j across x = 0 lies
  within ``tolerance`` × the skeleton's extent of its partner.
  """
  names = skeleton.names
  index = {n: i for i, n in enumerate(names)}
  mirror = np.full(skeleton.num_joints, -1, np.int64)
  for j, n in enumerate(names):
    for pattern, repl in _SIDE:
      if pattern.search(n):
        other = pattern.sub(repl, n, count=1)
        if other in index:
          mirror[j] = index[other]
          break
  p = skeleton.joints
  extent = float(np.max(p.max(0) - p.min(0))) or 1.0
  reflected = p * [-1.0, 1.0, 1.0]
  d = np.linalg.norm(reflected[:, None] - p[None], axis=-1)
  for j in np.flatnonzero(mirror < 0):
    k = int(np.argmin(d[j]))
    if d[j, k] <= tolerance * extent and (mirror[k] < 0 or mirror[k] == j):
      mirror[j], mirror[k] = k, j
  return mirror


# ------------------------------------------------------------------------------------ posing


def rotation_matrix(axis: np.ndarray, degrees: float) -> np.ndarray:
  a = np.asarray(axis, np.float64)
  a = a / np.linalg.norm(a)
  t = np.deg2rad(degrees)
  k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
  return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def forward_kinematics(skeleton: Skeleton, local_rotations: np.ndarray) -> np.ndarray:
  """World transforms (J, 4, 4), rest → posed, for per-joint rotations about each joint.

  Joint j's transform moves the bones that start at j (the glTF convention): G_j =
  G_parent(j) · T(p_j) · R_j · T(-p_j).
  """
  p = skeleton.joints
  g = np.zeros((skeleton.num_joints, 4, 4))
  for j in skeleton.depth_first_order():
    local = np.eye(4)
    local[:3, :3] = local_rotations[j]
    local[:3, 3] = p[j] - local_rotations[j] @ p[j]
    parent = skeleton.parents[j]
    g[j] = local if parent < 0 else g[parent] @ local
  return g


def linear_blend_skinning(vertices: np.ndarray, weights: np.ndarray, transforms: np.ndarray
                          ) -> np.ndarray:
  """v' = Σ_k w_k G_k v, with the weights of each vertex normalised to sum 1; a vertex with no
  weight at all (game assets have a few) stays where it is."""
  w = np.asarray(weights, np.float64)
  total = w.sum(1, keepdims=True)
  w = np.where(total > 0, w / np.where(total > 0, total, 1.0), 0.0)
  blended = np.einsum("nk,kij->nij", w, transforms[:, :3, :])  # (N, 3, 4)
  out = np.einsum("nij,nj->ni", blended[:, :, :3], vertices) + blended[:, :, 3]
  return np.where(total > 0, out, vertices)


def pose(mesh: Mesh, rig: Rig, rotations: np.ndarray) -> tuple[Mesh, Skeleton]:
  """Applies per-joint local rotations (J, 3, 3) by LBS; returns the posed mesh and skeleton."""
  sk = rig.skeleton
  g = forward_kinematics(sk, rotations)
  vertices = linear_blend_skinning(mesh.vertices, rig.weights, g)
  heads = np.einsum("jab,jb->ja", g[np.maximum(sk.parents, 0), :3, :3], sk.joints) + g[
      np.maximum(sk.parents, 0), :3, 3]
  joints = np.where((sk.parents >= 0)[:, None], heads, sk.joints)
  return Mesh(vertices, mesh.faces), dataclasses.replace(sk, joints=joints)


def random_rotations(skeleton: Skeleton, rng: np.random.Generator, *, cfg: AugmentConfig,
                     mirror: np.ndarray | None = None) -> np.ndarray:
  """Random local rotations: each non-root joint with probability ``joint_fraction`` turns by
  U(angle_range) degrees about a random axis; its bilateral partner gets the mirrored rotation
  (S R S with S the reflection x → -x)."""
  mirror = mirror_pairs(skeleton, tolerance=cfg.mirror_tolerance) if mirror is None else mirror
  rots = np.broadcast_to(np.eye(3), (skeleton.num_joints, 3, 3)).copy()
  done = np.zeros(skeleton.num_joints, bool)
  s = np.diag([-1.0, 1.0, 1.0])
  for j in range(skeleton.num_joints):
    if done[j] or skeleton.parents[j] < 0:
      continue
    done[j] = True
    if rng.uniform() >= cfg.joint_fraction:
      if mirror[j] >= 0:
        done[mirror[j]] = True
      continue
    axis = rng.normal(size=3)
    r = rotation_matrix(axis, rng.uniform(*cfg.angle_range))
    rots[j] = r
    k = mirror[j]
    if k >= 0 and k != j:
      rots[k] = s @ r @ s
      done[k] = True
  return rots


# ------------------------------------------------------------------------- self-penetration


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    chunk: int = 256) -> np.ndarray:
  """Generalised winding number of each point (Jacobson et al. 2013; the solid angle of each
  triangle by van Oosterom–Strackee, summed over the mesh, over 4π).  Exact, O(points × faces),
  jit-compiled so that no (points × faces × 3) temporaries are materialised.

  The triangles go in as nine rows of coordinates, `_FACE_BLOCK` faces at a time, so each
  chunk of points against a block is one fused elementwise loop over (chunk, block) and one
  sum (the (faces, 3, 3) layout's length-3 reductions made it ~5× slower, and the penetration
  test was the largest share of a dataset build); a fixed block (the last one masked) means
  one compiled program for every mesh instead of one per face count (~0.4 s each).  The
  blocks' sums add up in float64."""
  dtype = np.float64 if jax.config.jax_enable_x64 else np.float32
  tri = np.asarray(vertices)[np.asarray(faces)]
  f = len(tri)
  rows = np.zeros((3, 3, max(-(-f // _FACE_BLOCK), 1) * _FACE_BLOCK), dtype)
  rows[:, :, :f] = tri.transpose(1, 2, 0)
  pts = np.asarray(points, np.float64)
  n = len(pts)
  padded = np.zeros((-(-n // chunk) * chunk, 3))
  padded[:n] = pts
  chunks = jnp.asarray(padded.reshape(-1, chunk, 3), dtype)
  parts = [_winding_chunks(chunks, jnp.asarray(rows[:, :, s:s + _FACE_BLOCK]),
                           jnp.int32(min(f - s, _FACE_BLOCK)))
           for s in range(0, rows.shape[-1], _FACE_BLOCK)]
  total = np.sum([np.asarray(p, np.float64) for p in parts], axis=0)
  return total.reshape(-1)[:n] / (2 * np.pi)


_FACE_BLOCK = 4096


@jax.jit
def _winding_chunks(chunks, rows, count):
  """Σ atan2(det, den), half the solid angle, of the first `count` triangles of `rows`
  (vertex, coordinate, face) at each point of `chunks` (chunk count, chunk, 3)."""
  valid = jnp.arange(rows.shape[-1]) < count

  def one(p):
    px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
    ax, ay, az = rows[0, 0] - px, rows[0, 1] - py, rows[0, 2] - pz
    bx, by, bz = rows[1, 0] - px, rows[1, 1] - py, rows[1, 2] - pz
    cx, cy, cz = rows[2, 0] - px, rows[2, 1] - py, rows[2, 2] - pz
    la = jnp.sqrt(ax * ax + ay * ay + az * az)
    lb = jnp.sqrt(bx * bx + by * by + bz * bz)
    lc = jnp.sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc
           + (bx * cx + by * cy + bz * cz) * la + (cx * ax + cy * ay + cz * az) * lb)
    return jnp.sum(jnp.where(valid, jnp.arctan2(det, den), 0), axis=1)

  return jax.lax.map(one, chunks)


def self_penetration(mesh: Mesh, rng: np.random.Generator, *, samples: int = 2000,
                     offset: float = 1e-3) -> float:
  """The fraction of surface samples that lie inside another part of the shape.

  Points are sampled uniformly on the surface (area-weighted) and moved inward by ``offset`` ×
  the bounding-box diagonal along the face normal.  On a shape without interpenetration every
  such point has winding number ≈ 1; where one part has pushed into another it is ≈ 2 or more.
  Returns the fraction with winding number > 1.5.  Overlapping components of a game asset score
  > 0 even at rest, so `variants` compares a pose with the rest pose.
  """
  v, f = mesh.vertices, mesh.faces
  tri = v[f]
  n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
  area = np.linalg.norm(n, axis=1)
  keep = area > 0
  face = rng.choice(np.flatnonzero(keep), size=samples, p=area[keep] / area[keep].sum())
  r1, r2 = rng.uniform(size=(2, samples))
  s = np.sqrt(r1)
  bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
  pts = np.einsum("pk,pki->pi", bary, tri[face])
  diag = float(np.linalg.norm(v.max(0) - v.min(0)))
  pts -= offset * diag * n[face] / area[face, None]
  return float(np.mean(winding_numbers(pts, v, f) > 1.5))


# ------------------------------------------------------------------------------------ variants


# ------------------------------------------------------------------------------ coarsening


def coarsen(skeleton: Skeleton, bone_diameters: np.ndarray, rng: np.random.Generator, *,
            mirror: np.ndarray | None = None, keep_range: tuple[float, float] = (0.25, 0.8),
            min_joints: int = 3) -> tuple[np.ndarray, float] | None:
  """A coarser rig of the same shape, in the sense of the paper's granularity: every subtree
  whose bones all run through parts no thicker than a threshold τ is removed (fingers, ear
  and tail tips, thin fins first; a thin bone with a thick part below it stays); bilateral
  partners (`mirror`) go together; the root stays.

  `bone_diameters`: (bones, samples) local shape diameters along each bone, in
  ``skeleton.bones`` order (`jaxskel.data.dataset.bone_diameters`); a bone's diameter is their
  median.  τ is drawn among the values that keep between ``keep_range`` of the joints (and at
  least `min_joints`).  Returns (kept joint indices in increasing order, τ), or None when no τ
  gives such a rig (a chain whose bones are all alike, a tiny rig)."""
  n = skeleton.num_joints
  bones = skeleton.bones
  if n < min_joints + 1 or len(bones) == 0 or len(bone_diameters) != len(bones):
    return None
  diam = np.full(n, np.inf)
  diam[bones[:, 1]] = np.median(bone_diameters, axis=1)
  if mirror is not None:
    m = np.asarray(mirror)
    partner = np.where(m >= 0, m, np.arange(n))
    diam = np.minimum(diam, diam[partner])
  order = skeleton.depth_first_order()
  submax = diam.copy()  # the thickest bone in each joint's subtree (its own bone included)
  for j in order[::-1]:
    p = skeleton.parents[j]
    if p >= 0:
      submax[p] = max(submax[p], submax[j])
  candidates = np.unique(submax[np.isfinite(submax)])
  options = []
  for tau in candidates:
    removed = np.zeros(n, bool)
    for j in order:
      p = skeleton.parents[j]
      removed[j] = p >= 0 and (removed[p] or submax[j] <= tau)
    kept = int((~removed).sum())
    if kept >= min_joints and keep_range[0] * n <= kept <= keep_range[1] * n:
      options.append((np.flatnonzero(~removed), float(tau)))
  if not options:
    return None
  keep, tau = options[int(rng.integers(len(options)))]
  return keep, tau


@dataclasses.dataclass(frozen=True)
class Variant:
  mesh: Mesh
  skeleton: Skeleton
  kind: str  # "scale" or "pose"
  params: dict


def variants(mesh: Mesh, rig: Rig, *, seed: int, index: int, cfg: AugmentConfig = AugmentConfig()
             ) -> list[Variant]:
  """Up to ``cfg.num_variants`` augmented copies of one character, alternating pose and scale
  variants, deterministic per (seed, index).  Pose variants whose self-penetration grows by more
  than ``cfg.max_penetration`` over the rest pose are re-drawn up to ``max_tries`` times, then
  dropped (so fewer variants may come back)."""
  if rig.weights is None:
    raise ValueError("pose augmentation needs skin weights")
  rng = np.random.default_rng([seed, index, 0x5EED])
  mirror = mirror_pairs(rig.skeleton, tolerance=cfg.mirror_tolerance)
  rest = None
  out: list[Variant] = []
  for k in range(cfg.num_variants):
    if k % 2 == 1:
      factors = rng.uniform(*cfg.scale_range, size=3)
      m, s = anisotropic_scale(mesh, rig.skeleton, factors)
      out.append(Variant(m, s, "scale", {"factors": factors.tolist()}))
      continue
    for attempt in range(cfg.max_tries):
      rots = random_rotations(rig.skeleton, rng, cfg=cfg, mirror=mirror)
      m, s = pose(mesh, rig, rots)
      if rest is None:
        rest = self_penetration(mesh, np.random.default_rng([seed, index, 1]),
                                samples=cfg.samples)
      pen = self_penetration(m, np.random.default_rng([seed, index, 2, k, attempt]),
                             samples=cfg.samples)
      if pen - rest <= cfg.max_penetration:
        rotated = [int(j) for j in np.flatnonzero(np.abs(rots - np.eye(3)).sum((1, 2)) > 1e-9)]
        out.append(Variant(m, s, "pose", {"rotated_joints": rotated, "penetration": pen,
                                          "rest_penetration": rest, "attempt": attempt}))
        break
  return out
