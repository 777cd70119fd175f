"""The host MST: exact voxel traversal, Prim against brute force over all trees, symmetry."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from jaxskel import mst
from jaxskel.io.rig import tree_problem


def segment_hits_voxel(a, b, v):
  """Slab test: does segment a-b intersect the closed cube [v-½, v+½]?"""
  t0, t1 = 0.0, 1.0
  d = b - a
  for ax in range(3):
    lo, hi = v[ax] - 0.5, v[ax] + 0.5
    if abs(d[ax]) < 1e-15:
      if not lo <= a[ax] <= hi:
        return False
      continue
    ta, tb = sorted(((lo - a[ax]) / d[ax], (hi - a[ax]) / d[ax]))
    t0, t1 = max(t0, ta), min(t1, tb)
    if t0 > t1:
      return False
  return t1 - t0 > 1e-9  # a positive length inside (touching a corner does not count)


@pytest.mark.parametrize("seed", range(20))
def test_traversal_is_exact(seed):
  rng = np.random.default_rng(seed)
  shape = (12, 12, 12)
  a, b = rng.uniform(0, 11, 3), rng.uniform(0, 11, 3)
  if seed % 4 == 0:
    b[1] = a[1]  # axis-aligned in one coordinate
  got = mst.traverse(a, b, shape)
  # Consecutive voxels are face neighbours, and the list is exactly the voxels hit.
  assert np.all(np.abs(np.diff(got, axis=0)).sum(1) == 1)
  lo = np.floor(np.minimum(a, b)).astype(int) - 1
  hi = np.ceil(np.maximum(a, b)).astype(int) + 1
  ref = {tuple(v) for v in itertools.product(*[range(l, h + 1) for l, h in zip(lo, hi)])
         if segment_hits_voxel(a, b, np.array(v))}
  assert {tuple(v) for v in got} == ref


def all_trees(n):
  """Every labelled tree on n nodes (Prüfer sequences) as edge lists."""
  for seq in itertools.product(range(n), repeat=n - 2):
    degree = [1] * n
    for s in seq:
      degree[s] += 1
    edges = []
    seq = list(seq)
    for s in seq:
      leaf = min(i for i in range(n) if degree[i] == 1)
      edges.append((leaf, s))
      degree[leaf] -= 1
      degree[s] -= 1
    u, v = [i for i in range(n) if degree[i] == 1]
    edges.append((u, v))
    yield edges


@pytest.mark.parametrize("seed", range(8))
def test_prim_is_a_minimum_over_all_trees(seed):
  rng = np.random.default_rng(seed)
  n = int(rng.integers(2, 7))
  c = rng.uniform(0, 10, (n, n))
  cost = np.triu(c, 1) + np.triu(c, 1).T
  np.fill_diagonal(cost, np.inf)
  root = int(rng.integers(0, n))
  parents = mst.prim(cost, root)
  assert parents[root] == -1 and tree_problem(parents, n) == ""
  best = min(sum(cost[u, v] for u, v in edges) for edges in all_trees(n))
  assert mst.tree_cost(parents, cost) == pytest.approx(best)


def test_bone_probabilities_and_outside_cost_choose_the_bones():
  """Three joints on a line; the bone map connects 0-1 and 1-2, not 0-2."""
  shape = (30, 10, 10)
  prob = np.full(shape, 1e-3)
  prob[5:26, 5, 5] = 0.9
  inside = np.zeros(shape, bool)
  inside[3:28, 3:8, 3:8] = True
  joints = np.array([[5.0, 5, 5], [15, 5, 5], [25, 5, 5], [15, 5, 7]])
  parents, root = mst.build_tree(joints, prob, inside, centroid=np.array([15.0, 5, 5]))
  assert root == 1
  assert parents.tolist() == [1, -1, 1, 1]
  # A joint outside the shape pays the outside cost; the Euclidean ablation ignores P_bone.
  c = mst.edge_costs(joints, prob, inside)
  inside2 = inside.copy()
  inside2[15, 5, 6:8] = False
  c2 = mst.edge_costs(joints, prob, inside2)
  assert c2[1, 3] - c[1, 3] == pytest.approx(2e5)
  e = mst.edge_costs(joints, prob, inside, cfg=mst.MSTConfig(cost="euclidean"))
  assert e[0, 2] == pytest.approx(20)


def test_mirrored_joints_get_mirrored_bones():
  shape = (21, 21, 5)
  rng = np.random.default_rng(0)
  prob = rng.uniform(0.01, 1, shape)
  prob = (prob + prob[::-1]) / 2  # symmetric about x = 10
  inside = np.ones(shape, bool)
  joints = np.array([[10.0, 10, 2], [6, 14, 2], [14, 14, 2], [3, 5, 2], [17, 5, 2]])
  mirror = np.array([0, 2, 1, 4, 3])
  parents, _ = mst.build_tree(joints, prob, inside, centroid=np.array([10.0, 10, 2]),
                                   mirror=mirror)
  for c, p in enumerate(parents):
    if p >= 0:
      assert parents[mirror[c]] == mirror[p]


def test_a_joint_without_a_partner_keeps_its_own_edge_costs():
  """Shoulders paired across the plane, one hand joint on the right whose reflection matched
  nothing (-1): it must hang from the right shoulder.  Averaging its edges with the mirror
  image's made the far shoulder exactly as cheap, and the tie sent a bone across the body."""
  # 0: spine (on the plane), 1: left shoulder, 2: right shoulder, 3: right hand (unpaired)
  cost = np.array([[0, 1, 1, 9], [1, 0, 2, 50], [1, 2, 0, 3], [9, 50, 3, 0.]])
  mirror = np.array([0, 2, 1, -1])
  sym = mst.symmetrize_costs(cost, mirror)
  np.testing.assert_allclose(sym, sym.T)
  assert sym[3, 2] == 3 and sym[3, 1] == 50 and sym[3, 0] == 9  # kept: 3 has no partner
  assert sym[0, 1] == sym[0, 2] == 1
  parents = mst.prim(sym, 0)
  assert parents.tolist() == [-1, 0, 0, 2]
