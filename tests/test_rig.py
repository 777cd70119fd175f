"""Skeleton validation, rig_info reading/writing, and forest cleaning."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxskel.errors import InputError
from jaxskel.io import rig
from jaxskel.io.rig import Rig, Skeleton, clean_forest, parse_rig_info, tree_problem

CHAIN = """joints hips 0 1 0
joints spine 0 1.5 0
joints head 0 2 0.1
joints arm_l 0.5 1.5 0
root hips
hier hips spine
hier spine head
hier spine arm_l
skin 0 hips 0.75 spine 0.25
skin 2 head 1
"""


def test_parse_and_format_round_trip():
  r = parse_rig_info(CHAIN)
  sk = r.skeleton
  assert sk.names == ("hips", "spine", "head", "arm_l")
  np.testing.assert_array_equal(sk.parents, [-1, 0, 1, 1])
  assert sk.root == 0
  np.testing.assert_array_equal(sk.bones, [[0, 1], [1, 2], [1, 3]])
  assert r.weights.shape == (3, 4)
  np.testing.assert_allclose(r.weights[0], [0.75, 0.25, 0, 0])
  np.testing.assert_allclose(r.weights[1], 0)
  again = parse_rig_info(rig.format_rig_info(r))
  np.testing.assert_allclose(again.skeleton.joints, sk.joints)
  np.testing.assert_array_equal(again.skeleton.parents, sk.parents)
  np.testing.assert_allclose(again.weights, r.weights)


def test_write_is_atomic(tmp_path, monkeypatch):
  path = tmp_path / "r.txt"
  path.write_text("old contents")
  monkeypatch.setattr(rig, "format_rig_info", lambda *a, **k: 1 / 0)
  with pytest.raises(ZeroDivisionError):
    rig.write_rig_info(path, parse_rig_info(CHAIN))
  assert path.read_text() == "old contents"
  assert [p.name for p in tmp_path.iterdir()] == ["r.txt"]


BAD = {
    "cycle": ("joints a 0 0 0\njoints b 0 1 0\njoints c 0 2 0\nroot a\nhier b c\nhier c b\n",
              "no parent|cycle|second parent"),
    "unknown parent": ("joints a 0 0 0\njoints b 0 1 0\nroot a\nhier x b\n", "unknown joint 'x'"),
    "orphan": ("joints a 0 0 0\njoints b 0 1 0\nroot a\n", "no parent and is not the root"),
    "no root": ("joints a 0 0 0\n", "no 'root'"),
    "root unknown": ("joints a 0 0 0\nroot z\n", "root 'z' is not a joint"),
    "root with parent": ("joints a 0 0 0\njoints b 0 0 0\nroot a\nhier b a\n", "root 'a' is given"),
    "two parents": ("joints a 0 0 0\njoints b 0 1 0\njoints c 0 2 0\nroot a\nhier a c\n"
                    "hier b c\nhier a b\n", "second parent"),
    "duplicate": ("joints a 0 0 0\njoints a 0 1 0\nroot a\n", "defined twice"),
    "nan": ("joints a 0 nan 0\nroot a\n", "NaN"),
    "bad record": ("joints a 0 0 0\nroot a\nbones a\n", "unknown record 'bones'"),
    "bad skin joint": ("joints a 0 0 0\nroot a\nskin 0 q 1\n", "unknown joint 'q'"),
    "negative weight": ("joints a 0 0 0\nroot a\nskin 0 a -1\n", "negative"),
    "no joints": ("root a\n", "no 'joints'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_rig_info(case):
  text, message = BAD[case]
  with pytest.raises(InputError, match=message) as err:
    parse_rig_info(text, path="x_rig.txt")
  assert "\n" not in str(err.value) and str(err.value).startswith("x_rig.txt: ")


def test_skin_vertex_beyond_mesh():
  with pytest.raises(InputError, match="mesh has 2 vertices"):
    parse_rig_info(CHAIN, num_vertices=2)


def test_skeleton_validation():
  with pytest.raises(InputError, match="cycle"):
    Skeleton(np.zeros((3, 3)), [-1, 2, 1], ("a", "b", "c"))
  with pytest.raises(InputError, match="2 roots"):
    Skeleton(np.zeros((3, 3)), [-1, -1, 0], ("a", "b", "c"))
  with pytest.raises(InputError, match="out of range"):
    Skeleton(np.zeros((2, 3)), [-1, 5], ("a", "b"))
  with pytest.raises(InputError, match="used twice"):
    Skeleton(np.zeros((2, 3)), [-1, 0], ("a", "a"))
  with pytest.raises(InputError, match="NaN"):
    Skeleton(np.full((1, 3), np.nan), [-1], ("a",))
  with pytest.raises(InputError, match="do not match"):
    Rig(Skeleton(np.zeros((2, 3)), [-1, 0], ("a", "b")), np.ones((4, 3)))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-1, 9), min_size=1, max_size=10))
def test_tree_problem_agrees_with_brute_force(parents):
  parents = np.asarray(parents)
  n = len(parents)
  parents = np.where(parents >= n, -1, parents)

  def is_tree():
    if np.sum(parents < 0) != 1:
      return False
    for j in range(n):  # walk up: must reach the root within n steps
      k, steps = j, 0
      while parents[k] >= 0 and steps <= n:
        k, steps = parents[k], steps + 1
      if steps > n:
        return False
    return True

  assert (tree_problem(parents, n) == "") == is_tree()


def test_clean_forest():
  # 0 root - 1 - 2 ; 3 pole target (unweighted leaf under root, far away); 4 IK root (weighted)
  # with child 5; 6 detached weighted root; 7 unweighted end joint inside (kept).
  joints = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 1, 9], [0.1, 2.1, 0], [0.1, 2.5, 0],
                     [0, 0.9, 0.1], [0, 2.2, 0]], float)
  parents = np.array([-1, 0, 1, 0, -1, 4, -1, 2])
  weighted = np.array([0, 1, 1, 0, 1, 1, 1, 0], bool)
  names = ["Root", "Spine", "Head", "PoleTarget.L", "IKArm", "Hand", "Body", "Head_end"]
  bounds = np.array([[-1, -0.1, -1], [1, 2.6, 1]])
  keep, new_parents, report = clean_forest(joints, parents, weighted, names=names, bounds=bounds)
  assert report["dropped"] == [3]
  assert report["reparented"] == [(4, 2), (6, 1)]
  np.testing.assert_array_equal(keep, [0, 1, 2, 4, 5, 6, 7])
  remap = np.full(len(joints), -1)
  remap[keep] = np.arange(len(keep))
  kept = np.where(new_parents[keep] >= 0, remap[np.maximum(new_parents[keep], 0)], -1)
  assert tree_problem(kept, len(keep)) == ""
  np.testing.assert_array_equal(kept, [-1, 0, 1, 2, 3, 1, 2])
  keep2, new_parents2, report2 = clean_forest(joints, parents, weighted, drop_helpers=False)
  assert report2["dropped"] == [] and len(keep2) == 8
  assert new_parents2[4] == 2 and new_parents2[6] == 1 and new_parents2[3] == 0


def test_clean_forest_helper_names_and_unweighted_roots():
  """The train-artist rules: ``PT.*`` pole targets, camelCase ``...IK`` bones and KayKit
  ``control-*`` / ``IK-*`` chains are helpers; an unweighted extra root is dropped when cleaning
  and hangs from the main root otherwise; a weighted extra root goes to the nearest joint."""
  names = ["root", "hips", "leg.l", "foot.l", "kneeIK.l", "PT.L", "control-toe-roll.l",
           "IK-foot.l", "heelIK.l", "Foot.L", "FootBack.R", "Pelvis", "PTarm"]
  joints = np.array([[0, 0, 0], [0, 1, 0], [0.2, 0.5, 0], [0.2, 0, 0], [0.2, 0.5, 1],
                     [0.2, 0.5, 2], [0.2, 0, 0.3], [0.2, 0, 0.1], [0.2, 0, -0.1], [0.2, 0, 0.05],
                     [0.25, 0, 0], [0, 1.1, 0], [0, 1.2, 0]], float)
  parents = np.array([-1, 0, 1, 2, 0, 0, 0, 6, 6, -1, -1, 1, 1])
  weighted = np.array([0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 1, 0, 0], bool)
  keep, new_parents, report = clean_forest(joints, parents, weighted, names=names)
  dropped = {names[j] for j in report["dropped"]}
  assert dropped == {"kneeIK.l", "PT.L", "control-toe-roll.l", "IK-foot.l", "heelIK.l", "Foot.L"}
  assert [names[k] for k in keep] == ["root", "hips", "leg.l", "foot.l", "FootBack.R", "Pelvis",
                                      "PTarm"]
  assert report["reparented"] == [(10, 3)]  # FootBack.R (weighted) -> nearest joint foot.l
  keep2, new_parents2, report2 = clean_forest(joints, parents, weighted, names=names,
                                              drop_helpers=False)
  assert len(keep2) == len(names) and report2["dropped"] == []
  assert new_parents2[9] == 0 and new_parents2[10] == 3  # Foot.L (unweighted) -> the root


def test_helper_name_pattern():
  import re

  helpers = ["IK-foot.l", "kneeIK.l", "handIK.r", "PT.L", "PT_R", "PoleTarget.L", "control-x",
             "IKBackLeg.L", "Ctrl_hand", "leg_ik"]
  ordinary = ["Pelvis", "Spike", "HIKE", "BIKER", "Optic", "PTarm", "Hips", "toes.l", "kick"]
  for n in helpers:
    assert re.search(rig.HELPER_NAME, n), n
  for n in ordinary:
    assert not re.search(rig.HELPER_NAME, n), n
