"""Hostile glTF/GLB files (issue 17, the glTF part): every one is refused with the CLI's one-line
error (exit 2, naming the file), never a traceback, a hang or a large allocation; the reader is
linear in the file's size (10^5-joint chains); random mutations of a small valid file either
read as a mesh or raise `InputError`."""

from __future__ import annotations

import copy
import json
import os
import struct
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxskel import cli
from jaxskel.errors import InputError
from jaxskel.io import gltf, meshes, rigged

# ------------------------------------------------------------------------------- file builders


def _pad4(b: bytes, fill: bytes = b"\x00") -> bytes:
  return b + fill * (-len(b) % 4)


def base_file(num_joints: int = 2, *, chain_names=None) -> tuple[dict, bytes]:
  """A valid skinned GLB: one triangle weighted to the first joint of a `num_joints` chain."""
  pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
  idx = _pad4(np.array([0, 1, 2], np.uint16).tobytes())
  joints = np.array([[0, 0, 0, 0], [1 % num_joints, 0, 0, 0], [0, 0, 0, 0]], np.uint8).tobytes()
  weights = np.array([[1, 0, 0, 0]] * 3, np.float32).tobytes()
  ibm = np.tile(np.eye(4, dtype=np.float32), (num_joints, 1, 1))
  ibm[:, 3, 1] = -np.arange(num_joints, dtype=np.float32) * 0.1  # column-major: translation row
  ibm = ibm.tobytes()
  parts = [pos, idx, joints, weights, ibm]
  offsets = np.cumsum([0] + [len(p) for p in parts])
  binary = b"".join(parts)
  names = chain_names or [f"j{k}" for k in range(num_joints)]
  nodes = [{"name": "body", "mesh": 0, "skin": 0}]
  for k in range(num_joints):
    node = {"name": names[k], "translation": [0, 0.1 if k else 0, 0]}
    if k + 1 < num_joints:
      node["children"] = [k + 2]
    nodes.append(node)
  doc = {
      "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0, 1]}], "nodes": nodes,
      "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "JOINTS_0": 2, "WEIGHTS_0": 3},
                                  "indices": 1, "mode": 4}]}],
      "skins": [{"joints": list(range(1, num_joints + 1)), "inverseBindMatrices": 4}],
      "buffers": [{"byteLength": len(binary)}],
      "bufferViews": [{"buffer": 0, "byteOffset": int(offsets[i]), "byteLength": len(parts[i])}
                      for i in range(5)],
      "accessors": [
          {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
           "min": [0, 0, 0], "max": [1, 1, 0]},
          {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
          {"bufferView": 2, "componentType": 5121, "count": 3, "type": "VEC4"},
          {"bufferView": 3, "componentType": 5126, "count": 3, "type": "VEC4"},
          {"bufferView": 4, "componentType": 5126, "count": num_joints, "type": "MAT4"}],
  }
  return doc, binary


def glb_bytes(doc, binary: bytes = b"", *, json_text: str | None = None) -> bytes:
  js = _pad4((json_text if json_text is not None else json.dumps(doc)).encode(), b" ")
  chunks = struct.pack("<II", len(js), 0x4E4F534A) + js
  if binary:
    binary = _pad4(binary)
    chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
  return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def write_glb(path, doc, binary=b"", **kw):
  path.write_bytes(glb_bytes(doc, binary, **kw))
  return path


def write_gltf(folder, doc, binary, *, uri="model.bin", write_bin=True, name="model.gltf"):
  """A .gltf whose buffer 0 is the external file `uri` (written beside it unless told not to)."""
  folder.mkdir(parents=True, exist_ok=True)
  doc = copy.deepcopy(doc)
  doc["buffers"][0]["uri"] = uri
  if write_bin:
    (folder / "model.bin").write_bytes(binary)
  path = folder / name
  path.write_text(json.dumps(doc))
  return path


# ------------------------------------------------------------------------------- hostile cases


def _outside(tmp_path, binary):
  (tmp_path / "outside.bin").write_bytes(binary)
  return tmp_path / "model"


def _case_uri(uri, *, setup=None, byte_length=None):
  def make(tmp_path):
    doc, binary = base_file()
    folder = _outside(tmp_path, binary)
    folder.mkdir()
    if setup:
      setup(folder)
    if byte_length is not None:
      doc["buffers"][0]["byteLength"] = byte_length
    return write_gltf(folder, doc, binary, uri=uri(tmp_path) if callable(uri) else uri,
                      write_bin=False)
  return make


def _symlink(name, target):
  def setup(folder):
    os.symlink(target if os.path.isabs(target) else folder / target, folder / name)
  return setup


def _mutate(fn):
  def make(tmp_path):
    doc, binary = base_file()
    out = fn(doc)
    return write_glb(tmp_path / "hostile.glb", out if isinstance(out, dict) else doc, binary)
  return make


def _image(uri, setup=None):
  def make(tmp_path):
    doc, binary = base_file()
    folder = tmp_path / "model"
    folder.mkdir()
    if setup:
      setup(folder)
    doc["images"] = [{"uri": uri}]
    return write_glb(folder / "hostile.glb", doc, binary)
  return make


def _deep_json(tmp_path):
  doc, binary = base_file()
  text = json.dumps(doc)
  deep = "[" * 100_000 + "]" * 100_000
  return write_glb(tmp_path / "deep.glb", None, binary,
                   json_text=text[:-1] + ', "extras": ' + deep + "}")


def _set(path_keys, value):
  def fn(doc):
    d = doc
    for k in path_keys[:-1]:
      d = d[k]
    d[path_keys[-1]] = value
  return fn


def _node_cycle_outside_scene(doc):
  doc["nodes"] += [{"name": "a", "children": [len(doc["nodes"]) + 1]},
                   {"name": "b", "children": [len(doc["nodes"])]}]


def _joint_cycle(doc):
  # the two joints are each other's child: a cycle among the skin's joints
  doc["nodes"][1]["children"] = [2]
  doc["nodes"][2]["children"] = [1]
  doc["scenes"][0]["nodes"] = [0]


def _sparse(count, *, ctype=5123, view=True):
  def fn(doc):
    acc = {"componentType": 5126, "count": count, "type": "VEC3",
           "sparse": {"count": 1, "indices": {"bufferView": 1}, "values": {"bufferView": 0}}}
    if ctype is not None:
      acc["sparse"]["indices"]["componentType"] = ctype
    doc["accessors"].append(acc)
    doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = len(doc["accessors"]) - 1
  return fn


def _zeros(count, type_="VEC3"):
  def fn(doc):
    doc["accessors"].append({"componentType": 5126, "count": count, "type": type_})
    doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = len(doc["accessors"]) - 1
  return fn


HOSTILE = {
    # buffer URIs: only regular files inside the glTF file's own folder, read up to byteLength
    "uri ..": _case_uri("../outside.bin"),
    "uri percent-encoded ..": _case_uri("%2E%2E/outside.bin"),
    "uri absolute": _case_uri(lambda t: str(t / "outside.bin")),
    "uri file scheme": _case_uri(lambda t: (t / "outside.bin").as_uri()),
    "uri http": _case_uri("http://127.0.0.1:9/model.bin"),
    "uri symlink out": _case_uri("link.bin", setup=_symlink("link.bin", "../outside.bin")),
    "uri /dev/zero": _case_uri("/dev/zero", byte_length=1 << 31),
    "uri symlink /dev/zero": _case_uri("zero.bin", setup=_symlink("zero.bin", "/dev/zero"),
                                       byte_length=1 << 31),
    "uri fifo": _case_uri("pipe.bin", setup=lambda f: os.mkfifo(f / "pipe.bin")),
    "uri directory": _case_uri("sub", setup=lambda f: (f / "sub").mkdir()),
    "uri folder itself": _case_uri("."),
    "uri missing": _case_uri("missing.bin"),
    "uri NUL": _case_uri("a%00b.bin"),
    "uri not a string": _mutate(_set(["buffers", 0, "uri"], 7)),
    "uri truncated file": _case_uri("short.bin", setup=lambda f: (f / "short.bin").write_bytes(
        b"\x00" * 10)),
    "data uri corrupt": _mutate(_set(["buffers", 0, "uri"], "data:application/octet-stream")),
    "data uri short": _mutate(_set(["buffers", 0, "uri"],
                                   "data:application/octet-stream;base64,AAAA")),
    "byteLength huge": _mutate(_set(["buffers", 0, "byteLength"], 10 ** 15)),
    "byteLength string": _mutate(_set(["buffers", 0, "byteLength"], "260")),
    "byteLength missing": _mutate(lambda d: d["buffers"][0].pop("byteLength")),
    "image outside": _image("../../etc/passwd"),
    "image fifo": _image("tex.png", setup=lambda f: os.mkfifo(f / "tex.png")),
    "image scheme": _image("https://example.com/tex.png"),
    # declared sizes
    "zeros accessor 1e7": _mutate(_zeros(10 ** 7)),
    "zeros accessor 1e12": _mutate(_zeros(10 ** 12)),
    "sparse accessor 1e7": _mutate(_sparse(10 ** 7)),
    "sparse accessor 1e12": _mutate(_sparse(10 ** 12)),
    "sparse without componentType": _mutate(_sparse(3, ctype=None)),
    "sparse count > count": _mutate(lambda d: _sparse(3)(d) or d["accessors"][-1]["sparse"]
                                    .update(count=5)),
    "count 1e12 in a view": _mutate(_set(["accessors", 0, "count"], 10 ** 12)),
    "count negative": _mutate(_set(["accessors", 0, "count"], -1)),
    "count float": _mutate(_set(["accessors", 0, "count"], 1.5)),
    "count string": _mutate(_set(["accessors", 0, "count"], "3")),
    "count bool": _mutate(_set(["accessors", 0, "count"], True)),
    "accessor byteOffset negative": _mutate(_set(["accessors", 0, "byteOffset"], -12)),
    "accessor byteOffset float": _mutate(_set(["accessors", 0, "byteOffset"], 0.5)),
    "view byteOffset negative": _mutate(_set(["bufferViews", 1, "byteOffset"], -36)),
    "view byteLength negative": _mutate(_set(["bufferViews", 0, "byteLength"], -1)),
    "view byteLength huge": _mutate(_set(["bufferViews", 0, "byteLength"], 2 ** 40)),
    "view byteStride negative": _mutate(_set(["bufferViews", 0, "byteStride"], -12)),
    "view byteStride too small": _mutate(_set(["bufferViews", 0, "byteStride"], 4)),
    "view byteStride huge": _mutate(_set(["bufferViews", 0, "byteStride"], 10 ** 9)),
    "view buffer string": _mutate(_set(["bufferViews", 0, "buffer"], "0")),
    "accessor bufferView string": _mutate(_set(["accessors", 0, "bufferView"], "0")),
    "componentType string": _mutate(_set(["accessors", 0, "componentType"], "5126")),
    "type unknown": _mutate(_set(["accessors", 0, "type"], "VEC7")),
    "POSITION not VEC3": _mutate(_set(["accessors", 0, "type"], "VEC2")),
    "indices float": _mutate(_set(["accessors", 1, "componentType"], 5126)),
    "scene string": _mutate(_set(["scene"], "0")),
    "scene out of range": _mutate(_set(["scene"], 5)),
    "scene nodes string": _mutate(_set(["scenes", 0, "nodes"], "0")),
    "mode string": _mutate(_set(["meshes", 0, "primitives", 0, "mode"], "4")),
    "mode 99": _mutate(_set(["meshes", 0, "primitives", 0, "mode"], 99)),
    "extensionsRequired string": _mutate(_set(["extensionsRequired"], "KHR_mesh_quantization")),
    "extensionsRequired numbers": _mutate(_set(["extensionsRequired"], [1, 2])),
    "extensionsRequired unknown": _mutate(_set(["extensionsRequired"], ["EXT_meshopt_compression"])),
    "asset not an object": _mutate(_set(["asset"], "2.0")),
    "version number": _mutate(_set(["asset", "version"], 2.0)),
    "nodes not a list": _mutate(_set(["nodes"], {"0": {}})),
    "node a string": _mutate(lambda d: d["nodes"].append("node")),
    "children string": _mutate(_set(["nodes", 1, "children"], "2")),
    "child out of range": _mutate(_set(["nodes", 1, "children"], [99])),
    "own child": _mutate(_set(["nodes", 1, "children"], [1])),
    "two parents": _mutate(lambda d: d["nodes"][0].update(children=[2])),
    "node cycle outside the scene": _mutate(_node_cycle_outside_scene),
    "joint cycle in a skin": _mutate(_joint_cycle),
    "joint twice in a skin": _mutate(_set(["skins", 0, "joints"], [1, 1])),
    "joint string": _mutate(_set(["skins", 0, "joints"], ["1", 2])),
    "joints not a list": _mutate(_set(["skins", 0, "joints"], 1)),
    "skin index string": _mutate(_set(["nodes", 0, "skin"], "0")),
    "mesh index string": _mutate(_set(["nodes", 0, "mesh"], "0")),
    "matrix of 15": _mutate(_set(["nodes", 1, "matrix"], [1.0] * 15)),
    "translation string": _mutate(_set(["nodes", 2, "translation"], [0, "1", 0])),
    "rotation nested": _mutate(_set(["nodes", 2, "rotation"], [[0, 0, 0, 1]])),
    "IBM wrong type": _mutate(_set(["accessors", 4, "type"], "VEC4")),
    "IBM wrong count": _mutate(_set(["accessors", 4, "count"], 1)),
    "IBM wrong componentType": _mutate(_set(["accessors", 4, "componentType"], 5125)),
    "IBM singular": None,  # filled below
    "weights not VEC4": _mutate(_set(["accessors", 3, "type"], "VEC3")),
    "joint index past the skin": _mutate(_set(["skins", 0, "joints"], [1])),
    "attributes a list": _mutate(_set(["meshes", 0, "primitives", 0, "attributes"], [0])),
    "primitives an object": _mutate(_set(["meshes", 0, "primitives"], {})),
    "sparse not an object": _mutate(lambda d: d["accessors"][0].update(sparse=[1])),
    "deep JSON (10^5 levels)": _deep_json,
    "JSON huge integer": lambda t: write_glb(t / "big.glb", None, base_file()[1], json_text=(
        json.dumps(base_file()[0])[:-1] + ', "extras": ' + "9" * 10000 + "}")),
    "GLB chunk past the end": lambda t: (t / "cut.glb").write_bytes(
        glb_bytes(*base_file())[:-8]) and t / "cut.glb",
}


def _draco(mutate):
  """A GLB whose primitive is Draco-compressed (a sphere), changed by `mutate(doc, blob)`."""
  def make(tmp_path):
    import DracoPy
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1)
    blob = DracoPy.encode(np.asarray(sphere.vertices, np.float32),
                          np.asarray(sphere.faces, np.uint32))
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "extensionsRequired": ["KHR_draco_mesh_compression"],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1,
                                       "extensions": {"KHR_draco_mesh_compression": {
                                           "bufferView": 0, "attributes": {"POSITION": 0}}}}]}],
           "buffers": [{"byteLength": len(blob)}],
           "bufferViews": [{"buffer": 0, "byteLength": len(blob)}],
           "accessors": [{"componentType": 5126, "count": len(sphere.vertices), "type": "VEC3"},
                         {"componentType": 5125, "count": 3 * len(sphere.faces),
                          "type": "SCALAR"}]}
    blob = mutate(doc, blob) or blob
    return write_glb(tmp_path / "draco.glb", doc, blob)
  return make


HOSTILE.update({
    "draco garbage": _draco(lambda d, b: bytes(len(b))),
    "draco attribute id string": _draco(lambda d, b: d["meshes"][0]["primitives"][0][
        "extensions"]["KHR_draco_mesh_compression"]["attributes"].update(POSITION="0")),
    "draco attribute id missing": _draco(lambda d, b: d["meshes"][0]["primitives"][0][
        "extensions"]["KHR_draco_mesh_compression"]["attributes"].update(POSITION=7)),
    "draco count mismatch": _draco(lambda d, b: d["accessors"][0].update(count=5)),
    "draco count huge": _draco(lambda d, b: d["accessors"][0].update(count=10 ** 12)),
    "draco extension a list": _draco(lambda d, b: d["meshes"][0]["primitives"][0][
        "extensions"].update(KHR_draco_mesh_compression=[0])),
    "draco bufferView missing": _draco(lambda d, b: d["meshes"][0]["primitives"][0][
        "extensions"]["KHR_draco_mesh_compression"].pop("bufferView") and None),
})


def _many_weights(tmp_path):
  # 32768 joints and an (unskinned, zero-filled) 4096-vertex mesh: 1.3e8 dense weights
  doc, binary = base_file(32768)
  del doc["nodes"][0]["skin"]
  doc["accessors"].append({"componentType": 5126, "count": 4096, "type": "VEC3"})
  doc["meshes"][0]["primitives"][0] = {"attributes": {"POSITION": len(doc["accessors"]) - 1}}
  return write_glb(tmp_path / "weights.glb", doc, binary)


def _main_file_special(kind):
  def make(tmp_path):
    path = tmp_path / "special.glb"
    if kind == "fifo":
      os.mkfifo(path)
    else:
      os.symlink("/dev/zero", path)
    return path
  return make


def _instances(doc):
  n0 = len(doc["nodes"])
  doc["nodes"] += [{"mesh": 0} for _ in range((1 << 16) + 8)]
  doc["scenes"][0]["nodes"] += list(range(n0, n0 + (1 << 16) + 8))


HOSTILE.update({
    "2^16 + 8 instances of a mesh": _mutate(_instances),
    "2^17 + 1 nodes": _mutate(lambda d: d["nodes"].extend({} for _ in range(1 << 17))),
    "joints × vertices too many": _many_weights,
    "the file is a FIFO": _main_file_special("fifo"),
    "the file links to /dev/zero": _main_file_special("zero"),
})


def _singular(tmp_path):
  doc, binary = base_file()
  ibm = bytearray(binary)
  start = doc["bufferViews"][4]["byteOffset"]
  ibm[start:start + 64] = b"\x00" * 64
  doc["nodes"][1]["rotation"] = [0.5, 0, 0, 0.866]  # not the bind pose: IBMs are inverted
  return write_glb(tmp_path / "singular.glb", doc, bytes(ibm))


HOSTILE["IBM singular"] = _singular


def _run_cli(capsys, argv):
  t0 = time.perf_counter()
  code = cli.main(argv)
  elapsed = time.perf_counter() - t0
  out, err = capsys.readouterr()
  return code, out, err, elapsed


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_file_is_one_line_error(case, tmp_path, capsys):
  path = HOSTILE[case](tmp_path)
  out_dir = tmp_path / "out"
  out_dir.mkdir()
  mesh_out, rig_out = out_dir / "m.obj", out_dir / "r.txt"
  for argv in (["convert", str(path), "--mesh-out", str(mesh_out), "--rig-out", str(rig_out),
                "--clean"], ["info", str(path)]):
    code, out, err, elapsed = _run_cli(capsys, argv)
    lines = err.splitlines()
    assert code == 2, (case, argv[0], err)
    assert len(lines) == 1 and lines[0].startswith("jaxskel: error:"), (case, err)
    assert str(path) in lines[0], (case, lines[0])
    assert "Traceback" not in err and "internal error" not in err
    assert elapsed < 3.0, (case, elapsed)
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    try:
      assert _run_cli(capsys, argv)[:3] == (code, out, err)
      _, peak = tracemalloc.get_traced_memory()
    finally:
      tracemalloc.stop()
    assert peak < 64 << 20, (case, peak)  # no large allocation (deep JSON: ~30 MiB of lists)
  assert list(out_dir.iterdir()) == []


def test_valid_base_files_read(tmp_path, capsys):
  """The builders make valid files (so each hostile case is one change away from a good one)."""
  doc, binary = base_file()
  path = write_glb(tmp_path / "ok.glb", doc, binary)
  mesh, rig, _ = rigged.import_rig(path, clean=False)
  assert len(mesh.faces) == 1 and rig.skeleton.names == ("j0", "j1")
  np.testing.assert_allclose(rig.skeleton.joints, [[0, 0, 0], [0, 0.1, 0]], atol=1e-7)
  gl = write_gltf(tmp_path / "model", doc, binary)
  assert rigged.import_rig(gl, clean=False)[1].skeleton.num_joints == 2
  data_uri = copy.deepcopy(doc)
  import base64

  data_uri["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                   + base64.b64encode(binary).decode())
  (tmp_path / "embedded.gltf").write_text(json.dumps(data_uri))
  assert len(meshes.load_mesh(tmp_path / "embedded.gltf").faces) == 1
  # a subfolder and a percent-encoded name inside the folder are fine, so is a symlink inside
  sub = tmp_path / "model" / "sub dir"
  sub.mkdir()
  (sub / "b.bin").write_bytes(binary)
  os.symlink(sub / "b.bin", tmp_path / "model" / "link.bin")
  for uri in ("sub%20dir/b.bin", "sub dir/../sub dir/b.bin", "link.bin"):
    assert len(meshes.load_mesh(write_gltf(tmp_path / "model", doc, binary, uri=uri,
                                           write_bin=False, name="u.gltf")).faces) == 1
  # a missing texture does not matter (geometry only)
  doc2 = {**doc, "images": [{"uri": "Textures/colormap.png"}]}
  assert len(meshes.load_mesh(write_glb(tmp_path / "tex.glb", doc2, binary)).faces) == 1
  # a buffer file longer than byteLength: only byteLength bytes are used
  (tmp_path / "model" / "model.bin").write_bytes(binary + b"\x01" * 1000)
  assert len(meshes.load_mesh(write_gltf(tmp_path / "model", doc, binary, write_bin=False))
             .faces) == 1
  assert cli.main(["info", str(path)]) == 0
  capsys.readouterr()


# -------------------------------------------------------------------- linear time on big rigs


def _chain_file(tmp_path, n, **kw):
  doc, binary = base_file(n, **kw)
  return write_glb(tmp_path / f"chain{n}.glb", doc, binary)


def _timed_import(path, clean):
  t0 = time.perf_counter()
  mesh, rig, report = rigged.import_rig(path, clean=clean)
  return time.perf_counter() - t0, rig, report


def test_long_joint_chain_is_linear(tmp_path, capsys):
  """A 10^5-joint chain (every joint a child of the one before): no recursion, linear time; the
  same with every joint named alike (linear duplicate-name handling) and with an unweighted IK
  helper chain (dropped whole by cleaning, in linear time)."""
  small, big = 20_000, 100_000
  t_small, _, _ = _timed_import(_chain_file(tmp_path, small), False)
  t_big, rig, _ = _timed_import(_chain_file(tmp_path, big), False)
  assert rig.skeleton.num_joints == big
  assert rig.skeleton.parents[1:].tolist() == list(range(big - 1))
  # Linear, not quadratic: 5x the joints in at most 15x the time (a quadratic pass takes 25x).
  # Ratios, not seconds: a loaded machine slows both imports alike.
  linear = 15 * t_small + 0.5
  assert t_big < linear, (t_small, t_big)
  same = _chain_file(tmp_path / "same", big, chain_names=["bone"] * big) if (
      tmp_path / "same").mkdir() is None else None
  t_same, rig, _ = _timed_import(same, False)
  assert len(set(rig.skeleton.names)) == big and t_same < linear, (t_small, t_same)
  names = ["hips"] + [f"IK_{k}" for k in range(1, big)]
  (tmp_path / "ik").mkdir()
  t_ik, rig, report = _timed_import(_chain_file(tmp_path / "ik", big, chain_names=names), True)
  # (the triangle's second vertex is weighted to the first IK bone, which stays)
  assert rig.skeleton.names == ("hips", "IK_1") and len(report["dropped"]) == big - 2
  assert t_ik < linear, (t_small, t_ik)
  out = tmp_path / "chain_rig.txt"
  assert cli.main(["convert", str(tmp_path / f"chain{big}.glb"), "--rig-out", str(out)]) == 0
  assert len(out.read_text().splitlines()) == 2 * big + 3  # joints, root, hier, 3 skin lines
  capsys.readouterr()


def test_deep_node_chain(tmp_path):
  """A mesh at the bottom of 10^5 nested plain nodes."""
  doc, binary = base_file()
  n0 = len(doc["nodes"])
  depth = 100_000
  doc["nodes"][0] = {"name": "body", "mesh": 0, "skin": 0}
  doc["nodes"] += [{"children": [n0 + k + 1]} for k in range(depth - 1)] + [{"children": [0]}]
  doc["scenes"][0]["nodes"] = [n0, 1]
  path = write_glb(tmp_path / "deep_nodes.glb", doc, binary)
  t0 = time.perf_counter()
  mesh = meshes.load_mesh(path)
  assert len(mesh.faces) == 1 and time.perf_counter() - t0 < 6.0


# -------------------------------------------------------------------------- property based

_BASE_DOC, _BASE_BIN = base_file(3)


def _json_paths(value, prefix=()):
  yield prefix
  if isinstance(value, dict):
    for k, v in value.items():
      yield from _json_paths(v, prefix + (k,))
  elif isinstance(value, list):
    for i, v in enumerate(value):
      yield from _json_paths(v, prefix + (i,))


_PATHS = [p for p in _json_paths(_BASE_DOC) if p]
_VALUES = st.one_of(
    st.integers(-3, 8), st.sampled_from([-1, 0, 1, 2, 3, 4, 5, 5126, 5125, 2 ** 31, 2 ** 63,
                                         10 ** 12, -2 ** 40]),
    st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.none(),
    st.sampled_from(["", "VEC3", "MAT4", "SCALAR", "0", "data:,", "../x.bin", "/dev/zero",
                     "KHR_draco_mesh_compression"]),
    st.lists(st.integers(-2, 6), max_size=5), st.just({}), st.just([[[]]]),
    st.dictionaries(st.sampled_from(["count", "bufferView", "byteOffset", "componentType",
                                     "type", "uri", "children", "mesh", "skin"]),
                    st.integers(-2, 6), max_size=3))


def _apply(doc, path, action, value):
  d = doc
  for k in path[:-1]:
    d = d[k]
  key = path[-1]
  if action == "delete":
    del d[key]
  else:
    d[key] = value


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(st.sampled_from(_PATHS), st.sampled_from(["set", "set", "delete"]),
                                _VALUES), min_size=1, max_size=4),
       flips=st.lists(st.tuples(st.integers(0, len(_BASE_BIN) - 1), st.integers(0, 255)),
                      max_size=4),
       cut=st.one_of(st.none(), st.integers(0, len(_BASE_BIN))))
def test_mutated_glb_reads_or_raises_input_error(tmp_path_factory, edits, flips, cut):
  doc = copy.deepcopy(_BASE_DOC)
  for path, action, value in edits:
    try:
      _apply(doc, path, action, copy.deepcopy(value))
    except (KeyError, IndexError, TypeError):
      pass  # the path no longer exists after an earlier edit
  binary = bytearray(_BASE_BIN)
  for at, byte in flips:
    binary[at] = byte
  if cut is not None:
    binary = binary[:cut]
  path = tmp_path_factory.mktemp("mut") / "m.glb"
  write_glb(path, doc, bytes(binary))
  for read in (lambda: meshes.load_mesh(path), lambda: rigged.import_rig(path, clean=True),
               lambda: gltf.read_gltf(path)):
    try:
      result = read()
    except InputError as e:
      assert "\n" not in str(e) and str(path) in str(e)
      continue
    if isinstance(result, meshes.Mesh):
      assert np.all(np.isfinite(result.vertices)) and len(result.faces)
      assert result.faces.min() >= 0 and result.faces.max() < len(result.vertices)
