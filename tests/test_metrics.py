"""Metrics on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from jaxskel import metrics
from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Skeleton


def tube(radius=0.1, length=3.0):
  t = trimesh.creation.cylinder(radius=radius, height=length, sections=64)
  t.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
  t.apply_translation([length / 2, 0, 0])
  return Mesh(np.asarray(t.vertices), np.asarray(t.faces))


def chain(xs):
  j = np.stack([np.asarray(xs, float), np.zeros(len(xs)), np.zeros(len(xs))], 1)
  return Skeleton(j, np.arange(len(xs)) - 1, tuple(f"j{i}" for i in range(len(xs))))


def test_identical_skeletons_are_perfect():
  mesh, sk = tube(), chain([0.2, 1.0, 2.0, 2.8])
  m = metrics.evaluate(sk, sk, mesh)
  for k in ("cd_joint", "cd_joint2bone", "cd_bone2bone"):
    assert m[k] == pytest.approx(0, abs=1e-9)
  for k in ("mr_pred", "mr_ref", "iou", "precision", "recall"):
    assert m[k] == pytest.approx(100)


def test_shift_along_the_bones():
  mesh, ref = tube(), chain([0.2, 1.0, 2.0, 2.8])
  delta = 0.05
  pred = chain(np.array([0.2, 1.0, 2.0, 2.8]) + delta)
  m = metrics.evaluate(pred, ref, mesh)
  extent = 3.0
  assert m["cd_joint"] == pytest.approx(100 * delta / extent)
  # Every predicted joint but the last lies on a reference bone, and every reference joint but
  # the first on a predicted bone: 0.5·(δ/4 + δ/4).
  assert m["cd_joint2bone"] == pytest.approx(100 * 0.5 * (delta / 4 + delta / 4) / extent)
  assert m["cd_joint2bone"] < 0.3 * m["cd_joint"]
  # δ = 0.05 < 0.5 × diameter 0.2: all joints match.
  assert m["mr_pred"] == m["mr_ref"] == m["iou"] == 100


def test_shape_diameter_of_a_cylinder_is_its_diameter():
  mesh, sk = tube(radius=0.1), chain([0.5, 1.5, 2.5])
  np.testing.assert_allclose(metrics.local_shape_diameter(mesh, sk), 0.2, rtol=0.01)


def test_matching_rates_and_iou_by_hand():
  mesh, ref = tube(radius=0.1), chain([0.5, 1.5, 2.5])
  # tolerance 0.1: joints 0.05 away match, 0.3 away do not; one extra predicted joint.
  pred = chain([0.55, 1.8, 2.45, 2.9])
  m = metrics.evaluate(pred, ref, mesh)
  assert m["mr_pred"] == pytest.approx(100 * 2 / 4)
  assert m["mr_ref"] == pytest.approx(100 * 2 / 3)
  assert m["precision"] == pytest.approx(50) and m["recall"] == pytest.approx(200 / 3)
  assert m["iou"] == pytest.approx(100 * 2 / (4 + 3 - 2))
