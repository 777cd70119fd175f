"""Skeleton export (jaxskel.io.export): JSON, BVH and skinned GLB, against independent references.

The GLBs are checked by the Khronos glTF validator (tests/gltf_validator.py, needs node + npm),
by a GLB container parser written here, and by re-import through `jaxskel.io.gltf.read_gltf`.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh

from jaxskel.errors import InputError
from jaxskel.io import atomic, export, meshes
from jaxskel.io.gltf import read_gltf
from jaxskel.io.rig import Rig, Skeleton, read_rig_info, write_rig_info
from tests.gltf_validator import assert_valid, describe, gltf_validator, validate_many  # noqa: F401

SHARED = Path(__file__).resolve().parents[2] / "shared"
CONVERTED = SHARED / "data" / "real-dev" / "converted"
ORIGINALS = SHARED / "data" / "real-dev" / "originals"
REAL_NAMES = sorted(p.name[len("quaternius_"):-len("_rig.txt")]
                    for p in CONVERTED.glob("quaternius_*_rig.txt")) if CONVERTED.is_dir() else []
ABSENT = "<../shared absent>"


def _require_shared():
  if not CONVERTED.is_dir():
    pytest.skip(f"real-dev data not found at {CONVERTED} (the ../shared folder is absent)")


# ------------------------------------------------------------------------------------ fixtures


def branching_skeleton(confidence: bool = False) -> Skeleton:
  """5 joints: hips → spine → (arm L, arm R), hips → leg; one name with a space."""
  joints = np.array([[0.0, 0.0, 0.05], [0.01, 0.02, 0.45], [0.0, 0.0, -0.42],
                     [0.21, 0.0, 0.63], [-0.19, 0.01, 0.61]])
  conf = np.array([0.9, 0.8, 0.7, 0.6, 0.5]) if confidence else None
  return Skeleton(joints, np.array([-1, 0, 0, 1, 1]), ("hips", "spine", "leg", "arm L", "arm_R"),
                  conf)


@pytest.fixture(scope="module")
def capsule():
  m = trimesh.creation.capsule(height=1.0, radius=0.3, count=[16, 16])
  return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def capsule_weights(num_vertices: int, seed: int = 0) -> np.ndarray:
  """Random dense weights: most vertices with 5 influences, some with 1, 2 or 3."""
  rng = np.random.default_rng(seed)
  w = rng.random((num_vertices, 5)) ** 2 + 0.01
  for n_keep, rows in ((1, slice(0, 40)), (2, slice(40, 80)), (3, slice(80, 120))):
    block = w[rows]
    drop = np.argsort(block, axis=1)[:, :5 - n_keep]
    np.put_along_axis(block, drop, 0.0, axis=1)
    w[rows] = block
  return w * rng.uniform(0.5, 3.0, (num_vertices, 1))  # rows need not sum to 1


def top4_reference(w: np.ndarray) -> np.ndarray:
  """Dense N × J: each row's 4 largest weights, renormalised (written independently of export)."""
  out = np.zeros_like(w)
  for i, row in enumerate(w):
    keep = sorted(range(len(row)), key=lambda j: -row[j])[:4]
    keep = [j for j in keep if row[j] > 0]
    total = sum(row[j] for j in keep)
    for j in keep:
      out[i, j] = row[j] / total
  return out


# ------------------------------------------------------------------------------- GLB container


def parse_glb(data: bytes) -> tuple[dict, bytes, bytes]:
  """(json document, raw JSON chunk, BIN chunk), checking the container's layout."""
  magic, version, length = struct.unpack_from("<III", data, 0)
  assert (magic, version, length) == (0x46546C67, 2, len(data))
  jlen, jtype = struct.unpack_from("<II", data, 12)
  assert jtype == 0x4E4F534A and jlen % 4 == 0
  jraw = data[20:20 + jlen]
  blen, btype = struct.unpack_from("<II", data, 20 + jlen)
  assert btype == 0x004E4942 and blen % 4 == 0
  bin_chunk = data[28 + jlen:28 + jlen + blen]
  assert 28 + jlen + blen == len(data)
  doc = json.loads(jraw.decode("utf-8"))
  stripped = jraw.rstrip(b" ")
  assert stripped.endswith(b"}") and len(jraw) - len(stripped) < 4  # padded with spaces only
  return doc, jraw, bin_chunk


def accessor_array(doc: dict, bin_chunk: bytes, index: int) -> np.ndarray:
  acc = doc["accessors"][index]
  view = doc["bufferViews"][acc["bufferView"]]
  dtype = {5121: "<u1", 5123: "<u2", 5125: "<u4", 5126: "<f4"}[acc["componentType"]]
  width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
  start = view["byteOffset"] + acc.get("byteOffset", 0)
  return np.frombuffer(bin_chunk, dtype, acc["count"] * width, start).reshape(acc["count"], width)


# ---------------------------------------------------------------------------------------- JSON


def test_json_round_trip_exact(tmp_path):
  for confidence in (False, True):
    sk = branching_skeleton(confidence)
    # Values whose shortest repr has 17 digits must come back bit for bit.
    sk = Skeleton(sk.joints + np.array([1e-17, 1 / 3, -2 / 7]), sk.parents, sk.names,
                  sk.confidence)
    path = tmp_path / f"sk_{confidence}.json"
    export.write_skeleton_json(path, sk)
    back = export.read_skeleton_json(path)
    assert np.array_equal(back.joints, sk.joints)
    assert np.array_equal(back.parents, sk.parents)
    assert back.names == sk.names
    if confidence:
      assert np.array_equal(back.confidence, sk.confidence)
    else:
      assert back.confidence is None
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert doc == export.skeleton_to_dict(sk)
    expected_keys = {"format", "joints", "parents", "names", "root"} | (
        {"confidence"} if confidence else set())
    assert set(doc) == expected_keys
    assert doc["format"] == "jaxskel-skeleton/1"
    assert doc["root"] == 0 and doc["parents"] == [-1, 0, 0, 1, 1]
    assert doc["names"] == ["hips", "spine", "leg", "arm L", "arm_R"]
    assert doc["joints"][3] == [float(v) for v in sk.joints[3]]
    assert all(type(v) is float for row in doc["joints"] for v in row)
    assert all(type(p) is int for p in doc["parents"])
    assert export.read_skeleton(path).names == sk.names  # dispatch on .json


def test_json_root_not_first_and_unicode_names(tmp_path):
  sk = Skeleton(np.array([[0, 1, 0], [0, 0, 0], [0, 2, 0.0]]), [1, -1, 0],
                ("tête", "根", "joint with  spaces"))
  path = tmp_path / "sk.json"
  export.write_skeleton_json(path, sk)
  back = export.read_skeleton_json(path)
  assert back.root == 1 and back.names == sk.names
  assert json.loads(path.read_bytes())["root"] == 1


def _good_doc():
  return export.skeleton_to_dict(branching_skeleton(confidence=True))


def _with(**changes):
  doc = _good_doc()
  for key, value in changes.items():
    if value is KeyError:
      del doc[key]
    else:
      doc[key] = value
  return json.dumps(doc)


BAD_JSON = {
    "empty": ("", "empty file"),
    "not_json": ('{"format": "jaxskel-skeleton/1", "joints": [', "not JSON"),
    "binary": (b"\xff\xfe\x00\x01garbage", "not a text file"),
    "top_level_list": ("[1, 2, 3]", "expected a JSON object"),
    "null": ("null", "expected a JSON object"),
    "wrong_tag": (_with(format="jaxskel-skeleton/2"), "format tag"),
    "no_tag": (_with(format=KeyError), "no 'format' key"),
    "missing_parents": (_with(parents=KeyError), "missing key 'parents'"),
    "unknown_key": (_with(colour="red"), "unknown key 'colour'"),
    "joints_not_list": (_with(joints={"a": 1}), "'joints' is not a list"),
    "no_joints": (_with(joints=[], parents=[], names=[], confidence=[]), "'joints' is empty"),
    "joint_two_coords": (_with(joints=[[0, 0, 0], [1, 2], [0, 0, 1], [1, 1, 1], [2, 2, 2]]),
                         "joints[1] is not a list of 3 numbers"),
    "joint_string": (_with(joints=[[0, 0, 0], [1, "2", 3], [0, 0, 1], [1, 1, 1], [2, 2, 2]]),
                     "joints[1] is not a list of 3 numbers"),
    "joint_bool": (_with(joints=[[0, 0, 0], [1, True, 3], [0, 0, 1], [1, 1, 1], [2, 2, 2]]),
                   "joints[1] is not a list of 3 numbers"),
    "nan": ('{"format": "jaxskel-skeleton/1", "joints": [[NaN, 0, 0]], "parents": [-1], '
            '"names": ["a"], "root": 0}', "NaN is not allowed"),
    "infinite": ('{"format": "jaxskel-skeleton/1", "joints": [[1e999, 0, 0]], "parents": [-1], '
                 '"names": ["a"], "root": 0}', "NaN or infinite"),
    "parents_length": (_with(parents=[-1, 0, 0, 1]), "4 parents for 5 joints"),
    "parent_float": (_with(parents=[-1, 0, 0, 1.0, 1]), "'parents' is not a list of integers"),
    "unknown_parent": (_with(parents=[-1, 0, 0, 7, 1]), "unknown parent index 7"),
    "parent_below_minus_one": (_with(parents=[-1, 0, 0, -2, 1]), "unknown parent index -2"),
    "self_parent": (_with(parents=[-1, 0, 2, 1, 1]), "its own parent"),
    "cycle": (_with(parents=[-1, 4, 0, 1, 3]), "cycle"),
    "all_have_parents": (_with(parents=[1, 0, 0, 1, 1]), "'root' is joint 0 but its parent is 1"),
    "two_roots": (_with(parents=[-1, 0, -1, 1, 1]), "joint 2 also has parent -1"),
    "root_inconsistent": (_with(root=1), "'root' is joint 1 but its parent is 0"),
    "root_out_of_range": (_with(root=5), "'root' is 5, not a joint index"),
    "root_not_int": (_with(root="0"), "'root' is '0', not a joint index"),
    "names_length": (_with(names=["a", "b", "c", "d"]), "4 names for 5 joints"),
    "names_not_strings": (_with(names=["a", "b", 3, "d", "e"]), "'names' is not a list of strings"),
    "duplicate_name": (_with(names=["a", "b", "c", "b", "e"]), "'b' is used twice"),
    "empty_name": (_with(names=["a", "b", " ", "d", "e"]), "joint 2 has an empty name"),
    "confidence_length": (_with(confidence=[0.5, 0.5]), "2 confidence values for 5 joints"),
    "confidence_not_numbers": (_with(confidence=[0.5, None, 1, 1, 1]),
                               "'confidence' is not a list of numbers"),
}


@pytest.mark.parametrize("case", sorted(BAD_JSON))
def test_json_bad_input_is_one_line_input_error(tmp_path, case):
  content, expected = BAD_JSON[case]
  path = tmp_path / f"{case}.json"
  path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
  with pytest.raises(InputError) as info:
    export.read_skeleton_json(path)
  message = str(info.value)
  assert "\n" not in message and message.startswith(str(path) + ": "), message
  assert expected in message, message
  with pytest.raises(InputError):  # the dispatcher gives the same
    export.read_skeleton(path)


def test_json_missing_file(tmp_path):
  with pytest.raises(InputError, match="cannot read"):
    export.read_skeleton_json(tmp_path / "nope.json")


# ------------------------------------------------------------------------------------ dispatch


def test_read_skeleton_dispatch(tmp_path, capsule):
  sk = branching_skeleton()
  write_rig_info(tmp_path / "rig.txt", sk)
  got = export.read_skeleton(tmp_path / "rig.txt")
  # rig_info lists joints depth-first and replaces whitespace in names by '_'.
  assert got.names == ("hips", "spine", "arm_L", "arm_R", "leg")
  assert np.allclose(got.joints, sk.joints[[0, 1, 3, 4, 2]], atol=1e-7)
  assert got.parents.tolist() == [-1, 0, 1, 1, 0]
  v, f = capsule
  export.write_glb(tmp_path / "rig.GLB", v, f, sk, None)
  got = export.read_skeleton(tmp_path / "rig.GLB")
  assert got.names == sk.names and np.array_equal(got.parents, sk.parents)
  assert np.allclose(got.joints, sk.joints, atol=1e-6)
  for bad in ("rig.bvh", "rig", "rig.fbx"):
    with pytest.raises(InputError) as info:
      export.read_skeleton(tmp_path / bad)
    assert ".json, .txt, .glb, .gltf" in str(info.value) and "\n" not in str(info.value)
  with pytest.raises(InputError, match="no skin"):
    mesh_only = tmp_path / "plain.glb"
    trimesh.Trimesh(v, f).export(mesh_only)
    export.read_skeleton(mesh_only)


@pytest.mark.parametrize("name", REAL_NAMES or [ABSENT])
def test_read_skeleton_from_original_glb_is_one_tree(name):
  """The real-dev originals hold joint forests (IK bones at the top level): read_skeleton makes
  one tree, keeping every joint, as the conversion's un-cleaned rig (…_rig_full.txt) does."""
  _require_shared()
  full = CONVERTED / f"quaternius_{name}_rig_full.txt"
  ref = read_rig_info(full if full.exists() else CONVERTED / f"quaternius_{name}_rig.txt").skeleton
  got = export.read_skeleton(ORIGINALS / f"{name}.glb")
  assert sorted(got.names) == sorted(ref.names)
  diag = float(np.linalg.norm(ref.joints.max(0) - ref.joints.min(0))) or 1.0
  for j, n in enumerate(got.names):
    k = ref.index(n)
    assert np.linalg.norm(got.joints[j] - ref.joints[k]) <= 1e-4 * diag, n
    gp, rp = got.parents[j], ref.parents[k]
    assert (got.names[gp] if gp >= 0 else None) == (ref.names[rp] if rp >= 0 else None), n


# ----------------------------------------------------------------------------------------- BVH


def parse_bvh(text: str) -> dict:
  """A small, strict BVH reader, line-oriented the way Blender's importer is (each of ROOT/JOINT,
  '{', OFFSET, CHANNELS, 'End Site', '}' on its own line)."""
  lines = [ln.split() for ln in text.splitlines()]
  assert lines[0] == ["HIERARCHY"]
  names, parents, world, channels, end_sites = [], [], [], [], {}
  stack: list[int | None] = []  # joint index, or None for an End Site block
  i = 1
  while lines[i] != ["MOTION"]:
    tok = lines[i]
    if tok[0] in ("ROOT", "JOINT"):
      assert len(tok) == 2, f"joint name with whitespace: {tok}"
      assert (tok[0] == "ROOT") == (not names), "exactly one ROOT, first"
      assert lines[i + 1] == ["{"] and lines[i + 2][0] == "OFFSET" and lines[i + 3][0] == "CHANNELS"
      offset = np.array([float(x) for x in lines[i + 2][1:]])
      assert offset.shape == (3,)
      ch = lines[i + 3]
      assert int(ch[1]) == len(ch) - 2
      parent = stack[-1] if stack else -1
      assert parent is not None, "a joint inside an End Site"
      names.append(tok[1])
      parents.append(parent)
      world.append(offset if parent < 0 else world[parent] + offset)
      channels.append(ch[2:])
      stack.append(len(names) - 1)
      i += 4
    elif tok == ["End", "Site"]:
      assert lines[i + 1] == ["{"] and lines[i + 2][0] == "OFFSET" and lines[i + 3] == ["}"]
      end_sites[stack[-1]] = np.array([float(x) for x in lines[i + 2][1:]])
      i += 4
    elif tok == ["}"]:
      stack.pop()
      i += 1
    else:
      raise AssertionError(f"unexpected line {i + 1}: {tok}")
  assert not stack, "unbalanced braces"
  assert lines[i + 1][0] == "Frames:" and lines[i + 2][:2] == ["Frame", "Time:"]
  frames = int(lines[i + 1][1])
  frame_time = float(lines[i + 2][2])
  motion = [[float(x) for x in ln] for ln in lines[i + 3:] if ln]
  return dict(names=names, parents=np.array(parents), joints=np.array(world), channels=channels,
              end_sites=end_sites, frames=frames, frame_time=frame_time, motion=motion)


def _check_bvh_against(sk: Skeleton, parsed: dict, zero_motion: bool = False):
  names = export.bvh_names(sk)
  order = {n: j for j, n in enumerate(names)}
  assert sorted(parsed["names"]) == sorted(names)
  assert all(" " not in n and "\t" not in n for n in parsed["names"])
  scale = max(1.0, float(np.abs(sk.joints).max()))
  for b, name in enumerate(parsed["names"]):
    j = order[name]
    assert np.allclose(parsed["joints"][b], sk.joints[j], rtol=0, atol=1e-6 * scale), name
    p = parsed["parents"][b]
    assert (parsed["names"][p] if p >= 0 else None) == (names[sk.parents[j]] if sk.parents[j] >= 0
                                                         else None)
  leaves = {b for b in range(len(names)) if b not in set(parsed["parents"].tolist())}
  assert set(parsed["end_sites"]) == leaves
  for b in leaves:
    assert np.linalg.norm(parsed["end_sites"][b]) > 0
  assert parsed["channels"][0] == ["Xposition", "Yposition", "Zposition", "Zrotation",
                                   "Xrotation", "Yrotation"]
  assert all(ch == ["Zrotation", "Xrotation", "Yrotation"] for ch in parsed["channels"][1:])
  assert parsed["frames"] == 1 and len(parsed["motion"]) == 1
  assert parsed["frame_time"] == pytest.approx(1 / 30, rel=1e-5)
  values = parsed["motion"][0]
  assert len(values) == 6 + 3 * (len(names) - 1)
  # Rest pose, no rotations.  Blender's importer poses the root at (channels - OFFSET): the
  # channels hold the root's absolute position; three.js adds them to the OFFSET: zeros.
  root_channels = np.zeros(3) if zero_motion else sk.joints[sk.root]
  assert np.allclose(values[:3], root_channels, rtol=0, atol=1e-6 * scale)
  assert not any(values[3:])


def test_bvh_round_trip(tmp_path):
  sk = branching_skeleton()
  path = tmp_path / "sk.bvh"
  export.write_bvh(path, sk)
  text = path.read_text(encoding="utf-8")
  parsed = parse_bvh(text)
  _check_bvh_against(sk, parsed)
  assert parsed["names"] == ["hips", "spine", "arm_L", "arm_R", "leg"]  # depth-first
  # The leaf End Site continues the parent→leaf direction.
  leg = parsed["names"].index("leg")
  bone = sk.joints[2] - sk.joints[0]
  end = parsed["end_sites"][leg]
  assert np.allclose(np.cross(end, bone), 0, atol=1e-9) and end @ bone > 0
  assert text.startswith("HIERARCHY\nROOT hips\n{\n")
  assert "Frame Time: 0.0333333\n" in text
  lifted = Skeleton(sk.joints + [0.1, 0.9, -0.2], sk.parents, sk.names)
  _check_bvh_against(lifted, parse_bvh(export.format_bvh(lifted)))
  zero = parse_bvh(export.format_bvh(lifted, zero_motion=True))
  _check_bvh_against(lifted, zero, zero_motion=True)
  assert zero["motion"][0] == [0.0] * (6 + 3 * 4)


def test_bvh_name_sanitising_root_not_first_and_deep_chain():
  sk = Skeleton(np.array([[0, 1, 0], [0, 0, 0], [0, 2, 0.0], [1, 2, 0]]), [1, -1, 0, 2],
                ("left arm", "root\tnode", "left_arm", "{brace}"))
  parsed = parse_bvh(export.format_bvh(sk))
  assert len(set(parsed["names"])) == 4
  assert parsed["names"][0] == "root_node"
  _check_bvh_against(sk, parsed)
  prefixed = parse_bvh(export.format_bvh(sk, name_prefix="char "))
  assert all(n.startswith("char_") for n in prefixed["names"])
  # 3000-joint chain: no recursion limit, and offsets accumulate to 1e-6.
  n = 3000
  chain = Skeleton(np.cumsum(np.full((n, 3), [0.001, 0.0023, -0.0007]), 0) + 5.0,
                   np.arange(-1, n - 1), ())
  _check_bvh_against(chain, parse_bvh(export.format_bvh(chain)))


def test_bvh_lone_root_and_zero_length_leaf():
  lone = Skeleton(np.array([[0.5, 0.2, 0.1]]), [-1], ("only",))
  parsed = parse_bvh(export.format_bvh(lone))
  _check_bvh_against(lone, parsed)
  end = parsed["end_sites"][0]
  assert end[0] == 0 and end[2] == 0 and end[1] > 0
  zero = Skeleton(np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0.0]]), [-1, 0, 1], ())
  parsed = parse_bvh(export.format_bvh(zero))
  assert parsed["end_sites"][2][1] > 0


# ----------------------------------------------------------------------------------------- GLB


@pytest.fixture(scope="module")
def capsule_glb(capsule, tmp_path_factory):
  v, f = capsule
  sk = branching_skeleton()
  w = capsule_weights(len(v))
  assert (np.count_nonzero(w, axis=1) > 4).sum() > len(v) // 2
  path = tmp_path_factory.mktemp("capsule") / "capsule.glb"
  export.write_glb(path, v, f, sk, w)
  return path, v, f, sk, w


def test_glb_capsule_validates(capsule_glb, gltf_validator):
  report = gltf_validator(capsule_glb[0])
  assert report["issues"]["numErrors"] == 0, describe(report)
  assert report["issues"]["numWarnings"] == 0, describe(report)
  assert_valid(report)


def test_glb_capsule_reimports_and_structure(capsule_glb):
  path, v, f, sk, w = capsule_glb
  g = read_gltf(path)
  assert np.allclose(g.vertices, v, rtol=0, atol=1e-6 * np.abs(v).max())
  assert np.array_equal(g.faces, f)
  assert g.joint_names == list(sk.names)
  scale = float(np.abs(sk.joints).max())
  assert np.allclose(g.joint_positions, sk.joints, rtol=0, atol=1e-6 * scale)
  assert np.array_equal(g.joint_parents, sk.parents)
  assert np.allclose(g.weights, top4_reference(w), rtol=0, atol=1e-6)

  # The file's structure, read independently of read_gltf.
  doc, _, bin_chunk = parse_glb(path.read_bytes())
  assert doc["asset"]["version"] == "2.0"
  assert doc["buffers"] == [{"byteLength": len(bin_chunk)}]
  for view in doc["bufferViews"]:
    assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= len(bin_chunk)
  prim = doc["meshes"][0]["primitives"][0]
  attrs = prim["attributes"]
  acc = doc["accessors"]
  targets = {doc["bufferViews"][acc[a]["bufferView"]].get("target") for a in attrs.values()}
  assert targets == {34962}
  assert doc["bufferViews"][acc[prim["indices"]]["bufferView"]]["target"] == 34963
  skin = doc["skins"][0]
  assert "target" not in doc["bufferViews"][acc[skin["inverseBindMatrices"]]["bufferView"]]
  assert acc[prim["indices"]]["componentType"] == 5123  # < 65536 vertices: UNSIGNED_SHORT
  assert acc[attrs["JOINTS_0"]]["componentType"] == 5121  # ≤ 256 joints: UNSIGNED_BYTE
  assert acc[attrs["WEIGHTS_0"]]["componentType"] == 5126
  pos = accessor_array(doc, bin_chunk, attrs["POSITION"])
  assert acc[attrs["POSITION"]]["min"] == pos.min(0).tolist()
  assert acc[attrs["POSITION"]]["max"] == pos.max(0).tolist()
  # Normals: unit length, and equal to area-weighted face normals summed per vertex.
  normals = accessor_array(doc, bin_chunk, attrs["NORMAL"]).astype(np.float64)
  assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
  ref = np.zeros_like(v)
  for a, b, c in f:
    n = 0.5 * np.cross(v[b] - v[a], v[c] - v[a])
    ref[a] += n
    ref[b] += n
    ref[c] += n
  ref /= np.linalg.norm(ref, axis=1, keepdims=True)
  assert np.allclose(normals, ref, atol=1e-6)
  # Joints: the unused slots are joint 0 with weight 0; weights sum to 1 in float32.
  jj = accessor_array(doc, bin_chunk, attrs["JOINTS_0"])
  ww = accessor_array(doc, bin_chunk, attrs["WEIGHTS_0"])
  assert np.all(jj[ww == 0] == 0)
  assert np.allclose(ww.astype(np.float64).sum(1), 1.0, atol=3e-7)
  assert (np.count_nonzero(ww, axis=1) == 1).sum() >= 40
  # Nodes: joint tree with translations only; the mesh node and the root joint at the scene root.
  nodes = doc["nodes"]
  joint_nodes = skin["joints"]
  assert skin["skeleton"] == joint_nodes[sk.root]
  mesh_node = next(i for i, n in enumerate(nodes) if "mesh" in n)
  assert set(doc["scenes"][doc["scene"]]["nodes"]) == {mesh_node, joint_nodes[sk.root]}
  assert not {"translation", "rotation", "scale", "matrix"} & set(nodes[mesh_node])
  for j, node_index in enumerate(joint_nodes):
    node = nodes[node_index]
    assert node["name"] == sk.names[j]
    assert not {"rotation", "scale", "matrix"} & set(node)
    p = sk.parents[j]
    local = sk.joints[j] - (sk.joints[p] if p >= 0 else 0)
    assert np.allclose(node.get("translation", [0, 0, 0]), local, atol=1e-12)
    kids = [joint_nodes[c] for c in np.flatnonzero(sk.parents == j)]
    assert sorted(node.get("children", [])) == sorted(kids)
  ibm = accessor_array(doc, bin_chunk, skin["inverseBindMatrices"]).reshape(-1, 4, 4)
  for j in range(sk.num_joints):
    expected = np.eye(4)
    expected[:3, 3] = -sk.joints[j]
    assert np.allclose(ibm[j].T, expected, atol=1e-7)  # stored column-major


@pytest.fixture(scope="module")
def variant_glbs(capsule, tmp_path_factory):
  """GLBs beyond the capsule case: rigid binding, unweighted rows, > 256 joints, > 65535 vertices.
  name -> (path, vertices, faces, skeleton, weights given to write_glb)."""
  out = tmp_path_factory.mktemp("variants")
  v, f = capsule
  sk = branching_skeleton()
  unicode_names = Skeleton(sk.joints, sk.parents, ("hüfte", "脊椎", "leg", "arm L", "arm.R"))
  cases = {"rigid": (v, f, unicode_names, None)}
  w = capsule_weights(len(v), seed=3)
  w[::7] = 0.0  # rows with no weight at all
  cases["partial"] = (v, f, sk, w)

  rng = np.random.default_rng(1)
  n = 300
  parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, n)])
  joints = rng.uniform(-0.5, 0.5, (n, 3)) * [0.6, 0.6, 1.6]
  many = Skeleton(joints, parents, tuple(f"bone.{j:03d}" for j in range(n)))
  w = np.exp(-np.linalg.norm(v[:, None] - joints[None], axis=2) / 0.05)
  w[w < 1e-6] = 0
  cases["many_joints"] = (v, f, many, w)

  nx, ny = 300, 220  # 66000 vertices: indices must be UNSIGNED_INT
  x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
  gv = np.stack([x.ravel(), y.ravel(), 0.1 * np.sin(6 * x.ravel())], 1)
  k = (np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None]).ravel()
  gf = np.concatenate([np.stack([k, k + ny, k + 1], 1), np.stack([k + 1, k + ny, k + ny + 1], 1)])
  cases["grid"] = (gv, gf, Skeleton(np.array([[0.5, 0.5, 0.0], [0.5, 0.9, 0.0]]), [-1, 0],
                                    ("a", "b")), None)
  cases["lone_root"] = (v, f, Skeleton(np.zeros((1, 3)), [-1], ("root",)), np.ones((len(v), 1)))
  two = Skeleton(np.array([[0, 0, -0.3], [0, 0, 0.3]]), [-1, 0], ("lower", "upper"))
  cases["two_joints"] = (v, f, two, np.stack([0.5 - v[:, 2], 0.5 + v[:, 2]], 1).clip(0))
  result = {}
  for name, (cv, cf, csk, cw) in cases.items():
    path = out / f"{name}.glb"
    export.write_glb(path, cv, cf, csk, cw)
    result[name] = (path, cv, cf, csk, cw)
  return result


def test_glb_variants_validate(variant_glbs, gltf_validator):
  reports = validate_many([c[0] for c in variant_glbs.values()])
  for name, report in zip(variant_glbs, reports):
    assert report["issues"]["numErrors"] == 0, f"{name}: {describe(report)}"
    assert_valid(report)


def test_glb_nearest_joint_binding_and_unweighted_rows(variant_glbs):
  path, v, _, sk, _ = variant_glbs["rigid"]
  assert read_gltf(path).joint_names == ["hüfte", "脊椎", "leg", "arm L", "arm.R"]
  nearest = np.array([np.argmin([np.sum((p - q) ** 2) for q in sk.joints]) for p in v])
  one_hot = np.eye(sk.num_joints)[nearest]
  assert np.array_equal(read_gltf(path).weights, one_hot)
  # Rows with no weight at all fall back to the nearest joint too.
  path, _, _, _, w = variant_glbs["partial"]
  expected = top4_reference(w)
  expected[::7] = one_hot[::7]
  assert np.allclose(read_gltf(path).weights, expected, atol=1e-6)


def test_glb_fewer_than_four_joints(variant_glbs):
  for name in ("lone_root", "two_joints"):
    path, _, _, sk, w = variant_glbs[name]
    g = read_gltf(path)
    assert g.joint_names == list(sk.names) and np.array_equal(g.joint_parents, sk.parents)
    assert np.allclose(g.joint_positions, sk.joints, atol=1e-6)
    assert np.allclose(g.weights, top4_reference(w), atol=1e-6)


def test_glb_many_joints_uses_unsigned_short(variant_glbs):
  path, _, _, sk, w = variant_glbs["many_joints"]
  doc, _, _ = parse_glb(path.read_bytes())
  jacc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["JOINTS_0"]]
  assert jacc["componentType"] == 5123
  g = read_gltf(path)
  assert g.joint_names == list(sk.names) and np.array_equal(g.joint_parents, sk.parents)
  assert np.allclose(g.joint_positions, sk.joints, atol=1e-6)
  assert np.allclose(g.weights, top4_reference(w), atol=1e-6)
  assert g.weights[:, 256:].sum() > 0  # joints beyond the byte range are really used


def test_glb_unsigned_int_indices(variant_glbs):
  path, v, f, _, _ = variant_glbs["grid"]
  assert len(v) > 65535
  doc, _, _ = parse_glb(path.read_bytes())
  assert doc["accessors"][doc["meshes"][0]["primitives"][0]["indices"]]["componentType"] == 5125
  assert np.array_equal(read_gltf(path).faces, f)


def test_index_type_limits():
  assert export._index_component(65535)[0] == 5123  # max index 65534: restart value avoided
  assert export._index_component(65536)[0] == 5125
  assert export._index_component(2**32 - 1)[0] == 5125
  with pytest.raises(InputError, match="more than a glTF index can address"):
    export._index_component(2**32)


def test_glb_bad_inputs(tmp_path, capsule):
  v, f = capsule
  sk = branching_skeleton()
  w = capsule_weights(len(v))
  nan_v = v.copy()
  nan_v[5, 1] = np.nan
  neg_w = w.copy()
  neg_w[3, 2] = -0.1
  nan_w = w.copy()
  nan_w[3, 2] = np.nan
  cases = [
      ((nan_v, f, sk, w), "NaN or infinite"),
      ((v * 1e39, f, sk, w), "float32 range"),
      ((v[:, :2], f, sk, w), "N × 3"),
      ((v, f + len(v), sk, w), "face index out of range"),
      ((v, f.astype(float), sk, w), "not integers"),
      ((v, f[:0], sk, w), "M × 3"),
      ((v, f, sk, w[:, :4]), "skin weights of shape"),
      ((v, f, sk, neg_w), "negative"),
      ((v, f, sk, nan_w), "NaN"),
  ]
  for args, expected in cases:
    with pytest.raises(InputError, match=expected) as info:
      export.glb_bytes(*args)
    assert "\n" not in str(info.value)
    out = tmp_path / "bad.glb"
    with pytest.raises(InputError) as info:
      export.write_glb(out, *args)
    assert str(info.value).startswith(str(out))
    assert not out.exists()
  assert os.listdir(tmp_path) == []


# --------------------------------------------------------------- writer and binder (rigging)


def test_write_skeleton_writes_the_weights_it_is_given(tmp_path, capsule):
  """`export.write_skeleton` binds nothing: .txt/.glb take the weights as an argument, and
  `jaxskel.rigging.save_skeleton` is bone heat (or nearest bone) followed by that writer."""
  from jaxskel import binding, rigging

  v, f = capsule
  sk = branching_skeleton()
  mesh = meshes.Mesh(v, f)
  w = binding.bind_skin(v, f, sk)
  for ext in (".glb", ".txt"):
    export.write_skeleton(sk, tmp_path / f"given{ext}", mesh=mesh, weights=w)
    rigging.save_skeleton(sk, tmp_path / f"saved{ext}", mesh=mesh)
    assert (tmp_path / f"given{ext}").read_bytes() == (tmp_path / f"saved{ext}").read_bytes()
    with pytest.raises(ValueError, match="skin weights"):
      export.write_skeleton(sk, tmp_path / f"none{ext}", mesh=mesh)
    with pytest.raises(InputError, match="needs the mesh"):
      rigging.save_skeleton(sk, tmp_path / f"none{ext}")
  near = binding.nearest_bone_weights(v, sk)
  export.write_skeleton(sk, tmp_path / "near_given.txt", mesh=mesh, weights=near)
  rigging.save_skeleton(sk, tmp_path / "near_saved.txt", mesh=mesh, weights="nearest")
  assert ((tmp_path / "near_given.txt").read_bytes()
          == (tmp_path / "near_saved.txt").read_bytes())
  with pytest.raises(ValueError, match="'heat', 'nearest'"):
    rigging.save_skeleton(sk, tmp_path / "bad.glb", mesh=mesh, weights="magic")
  with pytest.raises(InputError, match="unsupported output format"):
    rigging.save_skeleton(sk, tmp_path / "bad.obj", mesh=mesh)
  rigging.save_skeleton(sk, tmp_path / "s.json")
  assert export.read_skeleton(tmp_path / "s.json").num_joints == sk.num_joints
  assert not any(p.name.startswith("none") or p.name.startswith("bad")
                 for p in tmp_path.iterdir())


# ------------------------------------------------------------------------------ atomic writing


def _boom(*args, **kwargs):
  raise OSError(28, "No space left on device")


@pytest.mark.parametrize("kind", ["glb", "glb-encoder", "bvh", "json"])
def test_failed_write_leaves_nothing_behind(tmp_path, capsule, monkeypatch, kind):
  v, f = capsule
  sk = branching_skeleton()
  path = tmp_path / f"out.{kind.split('-')[0]}"
  path.write_bytes(b"previous contents")
  write = {
      "glb": lambda: export.write_glb(path, v, f, sk, None),
      "glb-encoder": lambda: export.write_glb(path, v, f, sk, None),
      "bvh": lambda: export.write_bvh(path, sk),
      "json": lambda: export.write_skeleton_json(path, sk),
  }[kind]
  seen = []

  def failing_fsync(fd):
    seen.append(os.fstat(fd).st_size)
    _boom()

  with monkeypatch.context() as patch:
    if kind == "glb-encoder":
      patch.setattr(export, "_encode_glb", lambda *a: _boom())
    else:
      # The data is in the temporary file when fsync fails: a failure midway through the write.
      patch.setattr(atomic.os, "fsync", failing_fsync)
    # A write failure is the project's one-line error naming the output (the library raises
    # InputError for its own temporary file's failures; anything else stays an OSError).
    with pytest.raises((OSError, InputError), match="No space left") as info:
      write()
    if kind != "glb-encoder":
      assert isinstance(info.value, InputError) and str(path) in str(info.value)
  if kind != "glb-encoder":
    assert seen and seen[0] > 0  # there really was a partial file on disk
  assert sorted(os.listdir(tmp_path)) == [path.name]
  assert path.read_bytes() == b"previous contents"
  write()  # and once the failure is gone the same call succeeds
  assert path.read_bytes() != b"previous contents"
  assert sorted(os.listdir(tmp_path)) == [path.name]


# ---------------------------------------------------------------------------- real-dev rigs


@pytest.fixture(scope="module")
def real_dev_glbs(tmp_path_factory):
  """Every real-dev rig written as a GLB with its own weights, validated in one node call."""
  _require_shared()
  out = tmp_path_factory.mktemp("real_dev_glb")
  cases = {}
  for name in REAL_NAMES:
    base = CONVERTED / f"quaternius_{name}"
    mesh = meshes.load_mesh(base.with_suffix(".obj"), cfg=meshes.LoadConfig(weld=False))
    rig = read_rig_info(base.with_name(base.name + "_rig.txt"), num_vertices=len(mesh.vertices))
    path = out / f"{name}.glb"
    export.write_glb(path, mesh.vertices, mesh.faces, rig.skeleton, rig.weights)
    cases[name] = (mesh, rig, path)
  return cases


@pytest.fixture(scope="module")
def real_dev_reports(real_dev_glbs):
  """The validator's reports for all of them, from one node process."""
  from tests.gltf_validator import ensure_validator, require_node

  require_node()
  ensure_validator()
  return dict(zip(real_dev_glbs, validate_many([c[2] for c in real_dev_glbs.values()])))


@pytest.mark.parametrize("name", REAL_NAMES or [ABSENT])
def test_real_dev_rig_glb_validates(name, real_dev_reports):
  report = real_dev_reports[name]
  assert report["issues"]["numErrors"] == 0, describe(report)
  assert_valid(report)  # and no warnings


@pytest.mark.parametrize("name", REAL_NAMES or [ABSENT])
def test_real_dev_rig_glb_reimports(name, real_dev_glbs):
  mesh, rig, path = real_dev_glbs[name]
  g = read_gltf(path)
  sk = rig.skeleton
  assert g.joint_names == list(sk.names)
  assert np.array_equal(g.joint_parents, sk.parents)
  scale = float(np.abs(sk.joints).max())
  assert np.allclose(g.joint_positions, sk.joints, rtol=0, atol=1e-6 * scale)
  assert np.allclose(g.vertices, mesh.vertices, rtol=0, atol=1e-6 * np.abs(mesh.vertices).max())
  assert np.allclose(g.weights, top4_reference(rig.weights), atol=1e-6)
  back = export.read_skeleton(path)
  assert back.names == sk.names and np.array_equal(back.parents, sk.parents)
