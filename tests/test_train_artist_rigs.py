"""The glTF skin importer against the 141 train-artist conversions (independent reference files).

The rules these conversions follow (train-artist and real-dev READMEs), all implemented by
`jaxskel.io.rigged.import_rig`, none keyed on file names:

* bind pose: where every joint's skinning matrix (pose × inverse bind matrix) is one matrix, the
  node pose is the bind pose and vertices are skinned with it, each primitive with its own skin
  (multi-skin FBX2glTF files); otherwise ("bind-shape": FBX2glTF's −90° x / ×100 armature, or an
  animation frame stored as the pose) the bind shape is mapped by the mesh node's world transform
  and joints are inverse(IBM) mapped the same way; props hanging below a joint follow the joint's
  bind pose; quaternions are used as stored;
* vertices with all-zero (or NaN) weights stay at their mesh-node position and have no skin line:
  `import_rig` gives them an all-zero weight row (every other row sums to 1);
* welding on a grid of 1e-6 × the bounding-box diagonal, first occurrence kept (position, weights);
* Draco-compressed primitives decoded (DracoPy);
* cleaning: unweighted IK / pole / control helpers (``PT.*``, camelCase ``...IK``, ``control-*``,
  ``IK-*``) and unweighted extra roots dropped; weighted extra roots re-parented.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tests.conftest import TRAIN_ARTIST, TRAIN_ARTIST_ORIGINALS, train_artist_params
from jaxskel import cli
from tests.test_real_dev_rigs import _assert_same_rig  # one comparison for both folders
from jaxskel.io import meshes, rig, rigged

# One of each kind of file: Draco-compressed, multi-skin (per-part IBMs), FBX2glTF bind-shape with
# a prop on a bone, KayKit (control-* / ...IK helpers), unweighted vertices, Kenney (two skins).
CLI_CASES = ["quaternius_Space_Mech_BarbaraTheBee", "quaternius_Man_Adventurer",
             "quaternius_Platformer_Character_Gun", "kaykit_Adventurers_Barbarian",
             "quaternius_EasyEnemy_Wasp", "kenney_MiniChar_character-male-d"]


@functools.lru_cache(maxsize=None)
def _reference_obj(name):
  obj = meshes.load_mesh(TRAIN_ARTIST / "converted" / f"{name}.obj",
                         cfg=meshes.LoadConfig(weld=False, drop_degenerate=False))
  diag = float(np.linalg.norm(obj.vertices.max(0) - obj.vertices.min(0)))
  return obj, diag


def _reference(name, full=False):
  obj, diag = _reference_obj(name)
  base = TRAIN_ARTIST / "converted" / name
  path = base.with_name(name + ("_rig_full.txt" if full else "_rig.txt"))
  if full and not path.exists():
    path = base.with_name(name + "_rig.txt")  # nothing was dropped: full == cleaned
  return obj, diag, rig.read_rig_info(path, num_vertices=len(obj.vertices))


def _assert_same_skin(vertices, got: rig.Rig, obj, ref: rig.Rig, diag: float):
  """Same welded surface (a unique partner within 1e-5 of the diagonal for every vertex) and the
  same weights in the reference's joint order (the reference rounds them to 4 decimals)."""
  assert len(vertices) == len(obj.vertices)
  dist, partner = cKDTree(obj.vertices).query(vertices)
  assert dist.max() <= 1e-5 * diag
  assert len(np.unique(partner)) == len(partner)
  order = [got.skeleton.index(n) for n in ref.skeleton.names]
  ref_w = ref.weights[partner]
  np.testing.assert_allclose(got.weights[:, order], ref_w, atol=2e-3)
  # Vertices without a skin line in the reference have an all-zero row; the others sum to 1.
  np.testing.assert_allclose(got.weights.sum(1), (ref_w.sum(1) > 0).astype(float), atol=1e-9)


@pytest.mark.parametrize("name", train_artist_params())
@pytest.mark.parametrize("clean", [True, False])
def test_import_matches_conversion(train_artist, name, clean):
  mesh, got, _ = rigged.import_rig(train_artist / "originals" / TRAIN_ARTIST_ORIGINALS[name],
                                 clean=clean)
  obj, diag, ref = _reference(name, full=not clean)
  _assert_same_rig(got, ref, diag)
  _assert_same_skin(mesh.vertices, got, obj, ref, diag)


@pytest.mark.parametrize("name", CLI_CASES)
def test_cli_convert_reproduces_conversion(train_artist, name, tmp_path):
  out_obj, out_rig = tmp_path / f"{name}.obj", tmp_path / f"{name}_rig.txt"
  code = cli.main(["convert", str(train_artist / "originals" / TRAIN_ARTIST_ORIGINALS[name]),
                   "--mesh-out", str(out_obj), "--rig-out", str(out_rig), "--clean"])
  assert code == 0
  mesh = meshes.load_mesh(out_obj, cfg=meshes.LoadConfig(weld=False, drop_degenerate=False))
  got = rig.read_rig_info(out_rig, num_vertices=len(mesh.vertices))
  obj, diag, ref = _reference(name)
  _assert_same_rig(got, ref, diag)
  _assert_same_skin(mesh.vertices, got, obj, ref, diag)
  assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out_obj.name, out_rig.name])


def test_every_character_is_covered(train_artist):
  """The README's table and the converted folder agree (no character silently untested)."""
  objs = sorted(p.stem for p in (train_artist / "converted").glob("*.obj"))
  assert objs == sorted(TRAIN_ARTIST_ORIGINALS)
  assert set(CLI_CASES) <= set(objs)
