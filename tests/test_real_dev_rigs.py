"""The glTF skin importer against the 16 real-dev conversions (independent reference files)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tests.conftest import REAL_DEV_NAMES, real_dev_params
from jaxskel import cli
from jaxskel.io import meshes, rig, rigged


def _reference(real_dev, name, full=False):
  base = real_dev / "converted" / f"quaternius_{name}"
  path = base.with_name(base.name + ("_rig_full.txt" if full else "_rig.txt"))
  if full and not path.exists():
    path = base.with_name(base.name + "_rig.txt")  # nothing was dropped: full == cleaned
  obj = meshes.load_mesh(base.with_suffix(".obj"), cfg=meshes.LoadConfig(weld=False,
                                                                          drop_degenerate=False))
  return obj, rig.read_rig_info(path, num_vertices=len(obj.vertices))


def _assert_same_rig(got: rig.Rig, ref: rig.Rig, diag: float):
  gs, rs = got.skeleton, ref.skeleton
  assert sorted(gs.names) == sorted(rs.names)
  for j, name in enumerate(gs.names):
    k = rs.index(name)
    assert np.linalg.norm(gs.joints[j] - rs.joints[k]) <= 1e-4 * diag, name
    gp, rp = gs.parents[j], rs.parents[k]
    assert (gs.names[gp] if gp >= 0 else None) == (rs.names[rp] if rp >= 0 else None), name


@pytest.mark.parametrize("name", real_dev_params())
@pytest.mark.parametrize("clean", [True, False])
def test_import_matches_conversion(real_dev, name, clean):
  mesh, got, report = rigged.import_rig(real_dev / "originals" / f"{name}.glb", clean=clean)
  obj, ref = _reference(real_dev, name, full=not clean)
  diag = float(np.linalg.norm(obj.vertices.max(0) - obj.vertices.min(0)))
  _assert_same_rig(got, ref, diag)
  # Same welded surface: every vertex has an exact partner in the reference OBJ.
  assert len(mesh.vertices) == len(obj.vertices)
  dist, partner = cKDTree(obj.vertices).query(mesh.vertices)
  assert dist.max() <= 1e-6 * diag
  assert len(np.unique(partner)) == len(partner)
  # Skin weights per vertex, in the reference's joint order (reference rounds to 4 decimals).
  order = [got.skeleton.index(n) for n in ref.skeleton.names]
  np.testing.assert_allclose(got.weights[:, order], ref.weights[partner], atol=2e-3)
  np.testing.assert_allclose(got.weights.sum(1), 1.0, atol=1e-9)


@pytest.mark.parametrize("name", real_dev_params())
def test_cli_convert_reproduces_conversion(real_dev, name, tmp_path):
  out_obj, out_rig = tmp_path / f"{name}.obj", tmp_path / f"{name}_rig.txt"
  code = cli.main(["convert", str(real_dev / "originals" / f"{name}.glb"), "--mesh-out",
                   str(out_obj), "--rig-out", str(out_rig), "--clean"])
  assert code == 0
  mesh = meshes.load_mesh(out_obj, cfg=meshes.LoadConfig(weld=False, drop_degenerate=False))
  got = rig.read_rig_info(out_rig, num_vertices=len(mesh.vertices))
  obj, ref = _reference(real_dev, name)
  diag = float(np.linalg.norm(obj.vertices.max(0) - obj.vertices.min(0)))
  _assert_same_rig(got, ref, diag)
  _, partner = cKDTree(obj.vertices).query(mesh.vertices)
  order = [got.skeleton.index(n) for n in ref.skeleton.names]
  np.testing.assert_allclose(got.weights[:, order], ref.weights[partner], atol=2e-3)
  assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out_obj.name, out_rig.name])


def test_cli_bind_real_dev_writes_valid_glbs(real_dev, tmp_path):
  """`jaxskel bind` of every real-dev mesh with its own rig: a GLB that the Khronos validator
  accepts and that re-imports to the same joints and tree (one node process for all 16)."""
  from tests.gltf_validator import assert_valid, require_node, validate_many

  require_node()
  outputs = []
  for name in REAL_DEV_NAMES:
    base = real_dev / "converted" / f"quaternius_{name}"
    out = tmp_path / f"{name}.glb"
    assert cli.main(["bind", str(base.with_suffix(".obj")),
                     str(base.with_name(base.name + "_rig.txt")), "-o", str(out)]) == 0
    outputs.append(out)
  for name, out, report in zip(REAL_DEV_NAMES, outputs, validate_many(outputs)):
    assert_valid(report)
    _, ref = _reference(real_dev, name)
    back_mesh, back, _ = rigged.import_rig(out, clean=False)
    obj = meshes.load_mesh(real_dev / "converted" / f"quaternius_{name}.obj")
    diag = float(np.linalg.norm(obj.vertices.max(0) - obj.vertices.min(0)))
    _assert_same_rig(back, rig.Rig(ref.skeleton), diag)
    np.testing.assert_allclose(back_mesh.vertices, obj.vertices, atol=1e-6 * diag)
    w = back.weights
    assert np.all((w > 0).sum(1) <= 4) and np.allclose(w.sum(1), 1, atol=1e-6)
