"""From joints and a bone probability volume to a skeleton tree (host side, numpy).

Edge cost between joints i and j: the sum over the voxels the segment i-j traverses (exact 3D
voxel traversal, Amanatides & Woo) of ``-log P_bone``, plus ``outside_cost`` for each traversed
voxel outside the shape (the paper: 10⁵; the authors' code: 500).  Prim's algorithm grows the
minimum spanning tree from the root: the joint nearest the shape's centroid (or nearest the
symmetry plane).  With a symmetry pairing, each edge cost is averaged with its mirror image's,
so mirrored joints get mirrored bones.  The result is always a tree.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxskel.io.rig import Skeleton


@dataclasses.dataclass(frozen=True)
class MSTConfig:
  """outside_cost: cost per traversed voxel outside the shape.  eps: P_bone floor inside the
  log.  root: "centroid" (paper) or "symmetry" (nearest the symmetry plane, then the centroid).
  cost: "bone" (−Σ log P_bone, paper) or "euclidean" (the supplementary ablation)."""

  outside_cost: float = 1e5
  eps: float = 1e-6
  root: str = "centroid"
  cost: str = "bone"


def traverse(a: np.ndarray, b: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
  """Voxels (K, 3) that the segment a→b passes through, in order (voxel k spans [k-½, k+½]).

  The segment is cut at every crossing of a voxel boundary plane; the midpoint of each piece
  names its voxel, so the list is exact (no voxel skipped at corners).  Clipped to the grid."""
  a = np.asarray(a, np.float64)
  b = np.asarray(b, np.float64)
  d = b - a
  ts = [np.array([0.0, 1.0])]
  for ax in range(3):
    if d[ax] != 0:
      lo, hi = sorted((a[ax], b[ax]))
      planes = np.arange(np.ceil(lo - 0.5), np.floor(hi - 0.5) + 1) + 0.5
      ts.append((planes - a[ax]) / d[ax])
  t = np.unique(np.clip(np.concatenate(ts), 0.0, 1.0))
  mids = (t[:-1] + t[1:]) / 2 if len(t) > 1 else np.array([0.0])
  if len(t) > 1:
    keep = (t[1:] - t[:-1]) > 1e-12
    mids = mids[keep] if keep.any() else np.array([0.0])
  pts = a + mids[:, None] * d
  vox = np.clip(np.floor(pts + 0.5).astype(np.int64), 0, np.asarray(shape) - 1)
  # Merge repeats (a piece of zero length at a clipped end).
  change = np.ones(len(vox), bool)
  change[1:] = np.any(vox[1:] != vox[:-1], axis=1)
  return vox[change]


def edge_costs(joints: np.ndarray, bone_prob: np.ndarray, inside: np.ndarray, *,
               cfg: MSTConfig = MSTConfig()) -> np.ndarray:
  """Symmetric (J, J) cost matrix (diagonal inf) for joints in voxel coordinates."""
  n = len(joints)
  cost = np.full((n, n), np.inf)
  if cfg.cost == "euclidean":
    d = np.linalg.norm(joints[:, None] - joints[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d
  neglog = -np.log(np.clip(np.asarray(bone_prob, np.float64), cfg.eps, 1.0))
  penalty = np.where(np.asarray(inside, bool), 0.0, cfg.outside_cost)
  per_voxel = neglog + penalty
  for i in range(n):
    for j in range(i + 1, n):
      v = traverse(joints[i], joints[j], bone_prob.shape)
      c = float(per_voxel[v[:, 0], v[:, 1], v[:, 2]].sum())
      cost[i, j] = cost[j, i] = c
  return cost


def symmetrize_costs(cost: np.ndarray, mirror: np.ndarray) -> np.ndarray:
  """Averages cost[i, j] with cost[mirror[i], mirror[j]] where both joints have a partner
  (mirror[i] = i on the plane).  An edge at a joint without one (-1: off the plane, its
  reflection matched no joint) keeps its own cost: averaged with the edge to the other end's
  partner, a one-sided hand joint was exactly as close to the far shoulder as to its own, and
  the tie sent a bone across the body."""
  mirror = np.asarray(mirror)
  m = np.where(mirror >= 0, mirror, np.arange(len(mirror)))
  paired = mirror >= 0
  return np.where(paired[:, None] & paired[None, :], (cost + cost[np.ix_(m, m)]) / 2, cost)


def prim(cost: np.ndarray, root: int) -> np.ndarray:
  """Minimum spanning tree by Prim's algorithm; returns parents (root: -1).  Ties go to the
  lower joint index, so the result is deterministic."""
  n = len(cost)
  parents = np.full(n, -1, np.int64)
  in_tree = np.zeros(n, bool)
  in_tree[root] = True
  best = cost[root].astype(np.float64).copy()
  best_from = np.full(n, root, np.int64)
  best[root] = np.inf
  for _ in range(n - 1):
    cand = np.where(in_tree, np.inf, best)
    j = int(np.argmin(cand))
    if not np.isfinite(cand[j]):  # disconnected (all costs inf): attach to the nearest in tree
      j = int(np.flatnonzero(~in_tree)[0])
    parents[j] = best_from[j]
    in_tree[j] = True
    better = (cost[j] < best) & ~in_tree
    best = np.where(better, cost[j], best)
    best_from = np.where(better, j, best_from)
  return parents


def choose_root(joints: np.ndarray, centroid: np.ndarray, *, cfg: MSTConfig = MSTConfig(),
                plane: tuple[np.ndarray, float] | None = None) -> int:
  d = np.linalg.norm(joints - centroid, axis=1)
  if cfg.root == "symmetry" and plane is not None:
    normal, offset = plane
    dp = np.abs(joints @ normal - offset)
    near = dp <= dp.min() + 1.0  # within a voxel of the plane
    return int(np.flatnonzero(near)[np.argmin(d[near])])
  return int(np.argmin(d))


def build_tree(joints: np.ndarray, bone_prob: np.ndarray, inside: np.ndarray, *,
               centroid: np.ndarray, mirror: np.ndarray | None = None,
               plane: tuple[np.ndarray, float] | None = None,
               cfg: MSTConfig = MSTConfig()) -> tuple[np.ndarray, int]:
  """(parents, root) of the skeleton tree over `joints` (voxel coordinates)."""
  joints = np.asarray(joints, np.float64)
  if len(joints) == 1:
    return np.array([-1]), 0
  cost = edge_costs(joints, bone_prob, inside, cfg=cfg)
  if mirror is not None:
    cost = symmetrize_costs(cost, mirror)
  root = choose_root(joints, centroid, cfg=cfg, plane=plane)
  return prim(cost, root), root


def tree_cost(parents: np.ndarray, cost: np.ndarray) -> float:
  return float(sum(cost[p, c] for c, p in enumerate(parents) if p >= 0))


def make_skeleton(joints: np.ndarray, parents: np.ndarray, scores: np.ndarray | None = None
                  ) -> Skeleton:
  names = tuple(f"joint_{i}" for i in range(len(joints)))
  return Skeleton(joints, parents, names, scores)
