"""Augmentation: LBS posing against rigid-body references, mirrored pairs, the penetration test."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from jaxskel import augment
from jaxskel.augment import AugmentConfig
from jaxskel.examples import capsule_humanoid
from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Rig, Skeleton


def chain_rig():
  """A tube along +x with joints at x = 0, 1, 2; vertices bound one-hot by x."""
  tube = trimesh.creation.cylinder(radius=0.2, height=2.0, sections=16)
  v, f = trimesh.remesh.subdivide_to_size(tube.vertices, tube.faces, max_edge=0.1)
  tube = trimesh.Trimesh(v, f)
  tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
  tube.apply_translation([1.0, 0, 0])
  v = np.asarray(tube.vertices)
  sk = Skeleton(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.]]), [-1, 0, 1], ("a", "b", "c"))
  w = np.zeros((len(v), 3))
  w[v[:, 0] < 1, 0] = 1
  w[v[:, 0] >= 1, 1] = 1
  return Mesh(v, np.asarray(tube.faces)), Rig(sk, w)


def test_pose_is_rigid_per_part():
  mesh, rig = chain_rig()
  rots = np.broadcast_to(np.eye(3), (3, 3, 3)).copy()
  same, sk_same = augment.pose(mesh, rig, rots)
  np.testing.assert_allclose(same.vertices, mesh.vertices, atol=1e-12)
  r = augment.rotation_matrix([0, 0, 1], 90)
  rots[1] = r
  posed, sk = augment.pose(mesh, rig, rots)
  moved = mesh.vertices[:, 0] >= 1
  pivot = rig.skeleton.joints[1]
  np.testing.assert_allclose(posed.vertices[moved], (mesh.vertices[moved] - pivot) @ r.T + pivot,
                             atol=1e-12)
  np.testing.assert_allclose(posed.vertices[~moved], mesh.vertices[~moved], atol=1e-12)
  np.testing.assert_allclose(sk.joints, [[0, 0, 0], [1, 0, 0], [1, 1, 0]], atol=1e-12)
  # Rotations compose down the chain: turning the root as well turns everything.
  rots[0] = augment.rotation_matrix([0, 1, 0], 30)
  _, sk2 = augment.pose(mesh, rig, rots)
  expect = (np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.]])) @ rots[0].T
  np.testing.assert_allclose(sk2.joints, expect, atol=1e-12)


def test_rotation_matrix():
  r = augment.rotation_matrix([1, 2, 3], 37)
  np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
  assert np.linalg.det(r) == pytest.approx(1)
  assert np.degrees(np.arccos((np.trace(r) - 1) / 2)) == pytest.approx(37)


def test_mirror_pairs_and_mirrored_rotations():
  mesh, sk = capsule_humanoid(sections=8)
  mirror = augment.mirror_pairs(sk)
  names = sk.names
  assert names[mirror[names.index("hand.L")]] == "hand.R"
  assert mirror[names.index("spine")] == names.index("spine")  # midline: its own reflection
  # Geometric pairing without suffixes.
  anon = Skeleton(sk.joints, sk.parents, tuple(f"j{i}" for i in range(sk.num_joints)))
  np.testing.assert_array_equal(augment.mirror_pairs(anon), mirror)
  from jaxskel.binding import bind_skin
  rig = Rig(sk, bind_skin(mesh.vertices, mesh.faces, sk))
  cfg = AugmentConfig(joint_fraction=1.0)
  rots = augment.random_rotations(sk, np.random.default_rng(3), cfg=cfg, mirror=mirror)
  s = np.diag([-1.0, 1, 1])
  for j in range(sk.num_joints):
    if mirror[j] not in (-1, j):
      np.testing.assert_allclose(rots[mirror[j]], s @ rots[j] @ s, atol=1e-12)
    if sk.parents[j] >= 0:
      angle = np.degrees(np.arccos(np.clip((np.trace(rots[j]) - 1) / 2, -1, 1)))
      assert 30 - 1e-6 <= angle <= 50 + 1e-6 or mirror[j] == j
  # Midline joints rotate freely, so check symmetry on a skeleton where only paired joints turn.
  paired = np.array([mirror[j] not in (-1, j) for j in range(sk.num_joints)])
  rots[~paired] = np.eye(3)
  _, posed = augment.pose(mesh, rig, rots)
  np.testing.assert_allclose(posed.joints[mirror] * [-1, 1, 1], posed.joints, atol=1e-9)


def test_winding_numbers_and_penetration():
  sphere = trimesh.creation.icosphere(subdivisions=3)
  v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
  pts = np.array([[0, 0, 0], [0.5, 0.2, 0.1], [2, 0, 0], [0, -3, 1.]])
  np.testing.assert_allclose(augment.winding_numbers(pts, v, f), [1, 1, 0, 0], atol=1e-5)
  rng = np.random.default_rng(0)
  apart = Mesh(np.concatenate([v, v + [3, 0, 0]]), np.concatenate([f, f + len(v)]))
  assert augment.self_penetration(apart, rng, samples=400) == 0.0
  overlap = Mesh(np.concatenate([v, v + [1.0, 0, 0]]), np.concatenate([f, f + len(v)]))
  frac = augment.self_penetration(overlap, rng, samples=400)
  # Two unit spheres 1 apart: each has the cap within its neighbour, 1/4 of its area
  # (the cap beyond the plane x = 0.5 has height 0.5, area 2π·1·0.5 of 4π).
  assert frac == pytest.approx(0.25, abs=0.06)


def _winding_reference(points, v, f):
  """Van Oosterom–Strackee in float64 numpy, one point at a time."""
  out = []
  for p in points:
    a, b, c = (v[f[:, k]] - p for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
           + np.einsum("ij,ij->i", c, a) * lb)
    out.append(np.arctan2(det, den).sum() / (2 * np.pi))
  return np.asarray(out)


@pytest.mark.parametrize("subdivisions", [1, 4])  # 160 faces; 10,240: 3 blocks, 1 partial
def test_winding_numbers_blocks_against_reference(subdivisions):
  sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
  v = np.concatenate([sphere.vertices, sphere.vertices * 0.5 + [0.3, 0, 0]])
  f = np.concatenate([sphere.faces, sphere.faces + len(sphere.vertices)])  # nested: 2 inside
  pts = np.random.default_rng(0).uniform(-1.3, 1.3, size=(200, 3))
  got = augment.winding_numbers(pts, v, f)
  np.testing.assert_allclose(got, _winding_reference(pts, v, f), atol=2e-5)
  assert got.shape == (200,) and got.dtype == np.float64
  assert np.all(np.isin(np.rint(got), [0, 1, 2]))


def test_bending_into_itself_is_rejected_and_variants_are_deterministic():
  mesh, rig = chain_rig()
  rots = np.broadcast_to(np.eye(3), (3, 3, 3)).copy()
  rots[1] = augment.rotation_matrix([0, 0, 1], 175)  # fold the tube back onto itself
  folded, _ = augment.pose(mesh, rig, rots)
  rest = augment.self_penetration(mesh, np.random.default_rng(0), samples=500)
  assert augment.self_penetration(folded, np.random.default_rng(0), samples=500) - rest > 0.1
  cfg = AugmentConfig(num_variants=4, samples=300, joint_fraction=1.0)
  a = augment.variants(mesh, rig, seed=7, index=3, cfg=cfg)
  b = augment.variants(mesh, rig, seed=7, index=3, cfg=cfg)
  c = augment.variants(mesh, rig, seed=7, index=4, cfg=cfg)
  assert [x.kind for x in a] == ["pose", "scale", "pose", "scale"]
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
  assert not np.allclose(a[1].mesh.vertices, c[1].mesh.vertices)
  for x in a:
    if x.kind == "scale":
      assert all(0.5 <= s <= 1.5 for s in x.params["factors"])
    else:
      assert x.params["penetration"] - x.params["rest_penetration"] <= cfg.max_penetration
