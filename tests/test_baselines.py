"""The geometric curve-skeleton baseline against shapes whose skeleton is known analytically."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from jaxskel import baselines, examples, metrics
from jaxskel.errors import InputError, JaxskelError
from jaxskel.io.meshes import Mesh

pytest.importorskip("skeletor", reason="the geometric baseline needs skeletor "
                    "(pip install 'jaxskel[baselines]')")


def tube(a, b, radius: float, *, sections: int = 16) -> "trimesh.Trimesh":  # noqa: F821
  """A capsule from a to b (axis end points) with a ring of vertices every `radius` along its
  body, as a modelled mesh has (trimesh's own capsule has vertices only in its caps)."""
  import trimesh

  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  length = float(np.linalg.norm(b - a))
  cap = np.linspace(-np.pi / 2, 0, 6)
  profile = [(radius * np.cos(t), radius * np.sin(t)) for t in cap]
  profile += [(radius, z) for z in np.linspace(0, length, int(np.ceil(length / radius)) + 1)[1:-1]]
  profile += [(radius * np.cos(t), length - radius * np.sin(t)) for t in cap[::-1]]
  profile = np.array(profile)
  profile[[0, -1], 0] = 0.0
  m = trimesh.creation.revolve(profile, sections=sections)
  m.merge_vertices()
  z = (b - a) / length
  x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
  x /= np.linalg.norm(x)
  m.vertices = np.asarray(m.vertices) @ np.stack([x, np.cross(z, x), z], axis=1).T + a
  return m


def union(*parts) -> Mesh:
  import trimesh

  m = trimesh.util.concatenate(list(parts))  # overlapping components, as in game assets
  return Mesh(np.asarray(m.vertices), np.asarray(m.faces, np.int64))


def degrees(sk) -> np.ndarray:
  return np.bincount(sk.bones.ravel(), minlength=sk.num_joints)


def point_to_segment(p, a, b) -> float:
  p, a, b = (np.asarray(x, np.float64)[None] for x in (p, a, b))
  return float(metrics.point_segment_distance(p, a, b)[0, 0])


def test_capsule_gives_a_chain_along_its_axis():
  r = 0.08
  sk = baselines.geometric_skeleton(union(tube([0, 0, 0], [0, 2, 0], r)))
  deg = degrees(sk)
  assert deg.max() <= 2 and np.sum(deg == 1) == 2  # a chain
  assert 5 <= sk.num_joints <= 30
  off_axis = np.linalg.norm(sk.joints[:, [0, 2]], axis=1)
  assert off_axis.max() < r / 4, off_axis.max()  # measured 0.007 (r = 0.08)
  assert np.all((sk.joints[:, 1] > -r) & (sk.joints[:, 1] < 2 + r))
  assert np.ptp(sk.joints[:, 1]) > 0.9 * 2.0  # spans most of the axis (measured 2.09)
  # consecutive joints along the chain about min_segment (0.1 of the 2.16 extent) apart
  bone = np.linalg.norm(sk.joints[sk.bones[:, 0]] - sk.joints[sk.bones[:, 1]], axis=1)
  assert np.all((bone > 0.1) & (bone < 0.35)), bone


JUNCTION = np.array([0.0, 1.0, 0.0])
SHAPES = {
    # name: (axis segments, their radii, tips)
    "T": ([([-1, 1, 0], [1, 1, 0]), ([0, 0, 0], [0, 1, 0])], [0.08, 0.08],
          [[-1, 1, 0], [1, 1, 0], [0, 0, 0]]),
    "T-split-bar": ([([-1, 1, 0], [0, 1, 0]), ([0, 1, 0], [1, 1, 0]), ([0, 0, 0], [0, 1, 0])],
                    [0.08] * 3, [[-1, 1, 0], [1, 1, 0], [0, 0, 0]]),
    "Y": ([([0, 0, 0], [0, 1, 0]), ([0, 1, 0], [-0.7, 1.7, 0]), ([0, 1, 0], [0.7, 1.7, 0])],
          [0.08] * 3, [[-0.7, 1.7, 0], [0.7, 1.7, 0], [0, 0, 0]]),
    "Y-thick-stem": ([([0, 0, 0], [0, 1, 0]), ([0, 1, 0], [-0.7, 1.7, 0]),
                      ([0, 1, 0], [0.7, 1.7, 0])], [0.15, 0.1, 0.1],
                     [[-0.7, 1.7, 0], [0.7, 1.7, 0], [0, 0, 0]]),
}


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_three_armed_shapes_have_one_branch_at_the_junction_and_three_tips(name):
  segments, radii, tips = SHAPES[name]
  mesh = union(*(tube(a, b, r) for (a, b), r in zip(segments, radii)))
  sk = baselines.geometric_skeleton(mesh)
  deg = degrees(sk)
  branch = sk.joints[deg >= 3]
  assert len(branch) == 1 and deg.max() == 3, sk.joints[deg >= 3]
  assert np.linalg.norm(branch[0] - JUNCTION) < 0.12  # measured <= 0.085 (thick stem: r 0.15)
  ends = sk.joints[deg == 1]
  assert len(ends) == 3, ends
  d = np.linalg.norm(ends[:, None] - np.asarray(tips, float)[None], axis=-1)
  assert sorted(d.argmin(1)) == [0, 1, 2]  # one end per tip
  tip_radius = np.array([max(r for (a, b), r in zip(segments, radii)
                             if np.allclose(a, t) or np.allclose(b, t)) for t in tips])
  assert np.all(d.min(1) < tip_radius[d.argmin(1)]), d.min(1)  # inside the rounded end
  # every joint inside the shape, the joints along the chains nearer the axes
  rel = np.array([min(point_to_segment(p, a, b) / r for (a, b), r in zip(segments, radii))
                  for p in sk.joints])
  assert rel.max() < 0.85, rel.max()  # measured <= 0.73 (of the radius)
  assert rel[deg == 2].max() < 0.7, rel[deg == 2].max()  # measured <= 0.56


def test_split_contraction_gives_the_same_structure():
  segments, radii, tips = SHAPES["Y"]
  mesh = union(*(tube(a, b, r) for (a, b), r in zip(segments, radii)))
  sk = baselines.geometric_skeleton(mesh, cfg=baselines.GeometricConfig(split=True))
  deg = degrees(sk)
  assert np.sum(deg >= 3) == 1 and np.sum(deg == 1) == 3
  assert np.linalg.norm(sk.joints[deg >= 3][0] - JUNCTION) < 0.1


def test_capsule_humanoid_close_to_its_skeleton_and_in_input_coordinates():
  mesh, ref = examples.capsule_humanoid(sections=8)
  height = float(np.ptp(mesh.vertices[:, 1]))
  sk = baselines.geometric_skeleton(mesh)
  assert 10 <= sk.num_joints <= 60  # an animation-like count (measured 34; reference 17)
  cd = metrics.cd_joint2bone(sk, ref)
  assert cd < 0.025 * height, cd / height  # measured 0.012 of the height
  assert sk.root == int(np.argmin(np.linalg.norm(sk.joints - mesh.vertices.mean(0), axis=1)))
  assert sk.names[sk.root] == "root"
  # a scaled and shifted copy gives the same skeleton, scaled and shifted
  shift = np.array([10.0, -3.0, 7.0])
  moved = baselines.geometric_skeleton(Mesh(mesh.vertices * 2.5 + shift, mesh.faces))
  assert moved.num_joints == sk.num_joints
  np.testing.assert_array_equal(moved.parents, sk.parents)
  np.testing.assert_allclose(moved.joints, sk.joints * 2.5 + shift, atol=1e-8)


def test_skeletor_failure_falls_back_to_one_joint_with_a_warning():
  # one triangle: skeletor's mesh fixing removes it (a "winglet") and the contraction fails
  tri = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
  with pytest.warns(baselines.GeometricWarning, match="one-joint skeleton at the centroid"):
    sk = baselines.geometric_skeleton(tri)
  assert sk.num_joints == 1 and sk.parents.tolist() == [-1]
  np.testing.assert_allclose(sk.joints[0], [1 / 3, 1 / 3, 0])


def test_missing_skeletor_is_a_one_line_error(monkeypatch):
  import sys

  monkeypatch.setitem(sys.modules, "skeletor", None)  # import skeletor → ImportError
  with pytest.raises(JaxskelError, match=r"pip install 'jaxskel\[baselines\]'"):
    baselines.geometric_skeleton(union(tube([0, 0, 0], [0, 1, 0], 0.1)))


def test_bad_input_and_config():
  with pytest.raises(InputError, match="NaN"):
    baselines.geometric_skeleton(Mesh(np.array([[0.0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]),
                                      np.array([[0, 1, 2]])))
  with pytest.raises(InputError, match="method"):
    baselines.GeometricConfig(method="medial")
  with pytest.raises(InputError, match="min_segment"):
    baselines.GeometricConfig(min_segment=0)


# ------------------------------------------------------------------ the graph steps, exactly


def test_reduce_tree_spaces_joints_along_a_chain():
  pos = np.stack([np.zeros(101), np.linspace(0, 1, 101), np.zeros(101)], axis=1)
  edges = np.stack([np.arange(100), np.arange(1, 101)], axis=1)
  joints, bones = baselines.reduce_tree(pos, edges, prune=0.05, merge=0.05, min_segment=0.1)
  assert len(joints) == 11 and len(bones) == 10
  np.testing.assert_allclose(np.sort(joints[:, 1]), np.linspace(0, 1, 11), atol=1e-12)


def test_reduce_tree_prunes_short_twigs_and_merges_close_branch_points():
  # a path along y with a 0.03 twig at y = 0.5 and two long arms 0.02 apart at y = 0.8/0.82
  y = np.linspace(0, 1, 51)
  pos = [np.stack([np.zeros(51), y, np.zeros(51)], axis=1)]
  edges = [np.stack([np.arange(50), np.arange(1, 51)], axis=1)]

  def arm(at, direction, n, step):
    start = sum(len(p) for p in pos)
    pts = pos[0][at] + np.arange(1, n + 1)[:, None] * step * np.asarray(direction, float)
    pos.append(pts)
    chain = np.concatenate([[at], start + np.arange(n)])
    edges.append(np.stack([chain[:-1], chain[1:]], axis=1))

  arm(25, [1, 0, 0], 3, 0.01)   # twig of 0.03 < prune
  arm(40, [1, 0, 0], 20, 0.02)  # arm of 0.4 at y = 0.8
  arm(41, [-1, 0, 0], 20, 0.02)  # arm of 0.4 at y = 0.82
  pos, edges = np.concatenate(pos), np.concatenate(edges)
  joints, bones = baselines.reduce_tree(pos, edges, prune=0.05, merge=0.05, min_segment=0.1)
  deg = np.bincount(bones.ravel(), minlength=len(joints))
  assert len(bones) == len(joints) - 1
  assert np.sum(deg == 1) == 4 and np.sum(deg >= 3) == 1  # the twig went, the arms meet once
  np.testing.assert_allclose(joints[deg == 4][0], [0, 0.81, 0], atol=1e-12)
  assert not np.any(np.isclose(joints[:, 0], 0.03) & np.isclose(joints[:, 1], 0.5))


def test_covered_twigs_are_pruned():
  # a thick chain (radius 0.2) with a 0.15 twig that stays inside it, and a 0.6 arm that leaves
  y = np.linspace(0, 2, 41)
  pos = np.concatenate([np.stack([np.zeros(41), y, np.zeros(41)], axis=1),
                        [[0.05, 1.0, 0], [0.1, 1.0, 0], [0.15, 1.0, 0]],
                        np.stack([-0.1 * np.arange(1, 7), np.full(6, 1.5), np.zeros(6)], axis=1)])
  edges = np.concatenate([np.stack([np.arange(40), np.arange(1, 41)], axis=1),
                          [[20, 41], [41, 42], [42, 43]],
                          [[30, 44]], np.stack([np.arange(44, 49), np.arange(45, 50)], axis=1)])
  radius = np.full(len(pos), 0.2)
  kw = dict(prune=0.01, merge=0.01, min_segment=0.1, radius=radius)
  joints, bones = baselines.reduce_tree(pos, edges, cover=1.0, **kw)
  assert np.sum(np.bincount(bones.ravel()) == 1) == 3  # two chain ends and the arm
  joints, bones = baselines.reduce_tree(pos, edges, cover=0.0, **kw)
  assert np.sum(np.bincount(bones.ravel()) == 1) == 4  # without the test the twig stays


def test_max_ends_keeps_the_longest_twigs():
  pos = [np.array([[0.0, 0, 0]])]
  edges = []
  for k in range(6):  # a star of six arms of lengths 0.1 .. 0.6
    d = np.array([np.cos(k), np.sin(k), 0.0])
    start = sum(len(p) for p in pos)
    n = k + 1
    pos.append(np.arange(1, n + 1)[:, None] * 0.1 * d)
    chain = np.concatenate([[0], start + np.arange(n)])
    edges.append(np.stack([chain[:-1], chain[1:]], axis=1))
  pos, edges = np.concatenate(pos), np.concatenate(edges)
  joints, bones = baselines.reduce_tree(pos, edges, prune=0.0, merge=0.0, min_segment=1.0,
                                        max_ends=3)
  deg = np.bincount(bones.ravel(), minlength=len(joints))
  ends = joints[deg == 1]
  np.testing.assert_allclose(sorted(np.linalg.norm(ends, axis=1)), [0.4, 0.5, 0.6], atol=1e-12)


def test_join_components_makes_one_tree_through_the_nearest_nodes():
  a = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)], axis=1)
  b = np.stack([np.full(11, 0.42), 0.3 + np.linspace(0, 1, 11), np.zeros(11)], axis=1)
  c = a[:3] + [5.0, 0.0, 0.0]
  pos = np.concatenate([a, b, c])
  chain = lambda s, n: np.stack([s + np.arange(n - 1), s + np.arange(1, n)], axis=1)
  edges = np.concatenate([chain(0, 11), chain(11, 11), chain(22, 3)])
  joined = baselines.join_components(pos, edges)
  assert len(joined) == len(pos) - 1
  extra = {tuple(sorted(e)) for e in joined[len(edges):].tolist()}
  assert extra == {(4, 11), (10, 22)}  # b[0] to a[4]; c[0] to a's last node
  from jaxskel.io.rig import tree_problem
  assert tree_problem(baselines._orient(len(pos), joined, pos, 0), len(pos)) == ""
