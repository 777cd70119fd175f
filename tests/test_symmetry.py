"""Symmetry detection on shapes with known planes, and map averaging."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from jaxskel import symmetry
from jaxskel.examples import capsule_humanoid


def test_finds_a_plane_that_is_not_x0():
  mesh, _ = capsule_humanoid(sections=10)
  rot = trimesh.transformations.rotation_matrix(0.4, [0, 1, 0])[:3, :3]
  v = mesh.vertices @ rot.T + [0.7, -0.2, 0.3]
  plane = symmetry.detect(v, mesh.faces)
  assert plane is not None
  expect = rot @ np.array([1.0, 0, 0])
  assert abs(abs(plane.normal @ expect) - 1) < 1e-3
  assert plane.offset * np.sign(plane.normal @ expect) == pytest.approx(expect @ [0.7, -0.2, 0.3],
                                                                          abs=2e-3)


def test_rejects_an_asymmetric_shape():
  a = trimesh.creation.box(extents=(1, 1, 1))
  b = trimesh.creation.icosphere(radius=0.4)
  b.apply_translation([0.9, 0.6, 0.2])
  c = trimesh.creation.cylinder(radius=0.1, height=1.5)
  c.apply_translation([-0.4, 0.1, 0.9])
  m = trimesh.util.concatenate([a, b, c])
  assert symmetry.detect(np.asarray(m.vertices), np.asarray(m.faces)) is None


def test_symmetrize_volume():
  rng = np.random.default_rng(0)
  vol = rng.uniform(size=(9, 6, 5))
  plane = symmetry.Plane(np.array([1.0, 0, 0]), 4.0, 0.0)  # the grid's mid-plane x = 4
  out = symmetry.symmetrize_volume(vol, plane)
  np.testing.assert_allclose(out, (vol + vol[::-1]) / 2)
  np.testing.assert_allclose(out, out[::-1])
  # A plane off the grid's centre goes through interpolation and stays symmetric about it.
  plane2 = symmetry.Plane(np.array([0, 1.0, 0]), 2.0, 0.0)
  out2 = symmetry.symmetrize_volume(vol, plane2)
  np.testing.assert_allclose(out2[:, 1], out2[:, 3])
