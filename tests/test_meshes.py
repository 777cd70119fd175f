"""Mesh loading in every supported format, welding, normalisation, and bad input."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxskel.errors import InputError
from jaxskel.io import meshes
from jaxskel.io.meshes import LoadConfig, load_mesh, normalize


def _box():
  return trimesh.creation.box(extents=(1.0, 2.0, 3.0))


def _same_surface(a_v, a_f, b_v, b_f):
  """Same triangles as sets of corner positions (independent of vertex order and rotation)."""
  def canon(v, f):
    tris = np.round(v[f], 6)
    out = []
    for t in tris:
      k = min(range(3), key=lambda i: tuple(t[i]))
      out.append(tuple(np.roll(t, -k, axis=0).reshape(-1)))
    return sorted(out)
  assert canon(a_v, a_f) == canon(b_v, b_f)


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb"])
def test_formats_round_trip(tmp_path, ext):
  box = _box()
  path = tmp_path / f"box.{ext}"
  box.export(path)
  mesh = load_mesh(path)
  assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
  assert mesh.vertices.shape == (8, 3) and mesh.faces.shape == (12, 3)  # welded
  _same_surface(mesh.vertices, mesh.faces, np.asarray(box.vertices), np.asarray(box.faces))


def test_gltf_with_external_buffer_and_node_transforms(tmp_path):
  scene = trimesh.Scene()
  a, b = _box(), trimesh.creation.icosphere(subdivisions=1)
  ta = trimesh.transformations.rotation_matrix(0.7, [0, 1, 0])
  ta[:3, 3] = [5, 0, 0]
  tb = trimesh.transformations.scale_matrix(2.0)
  tb[:3, 3] = [0, -3, 1]
  scene.add_geometry(a, node_name="a", transform=ta)
  scene.add_geometry(b, node_name="b", transform=tb)
  files = scene.export(file_type="gltf")
  for name, data in files.items():
    (tmp_path / name).write_bytes(data)
  mesh = load_mesh(tmp_path / "model.gltf", cfg=LoadConfig(weld=False))
  expect_v = np.concatenate([trimesh.transform_points(a.vertices, ta),
                             trimesh.transform_points(b.vertices, tb)])
  expect_f = np.concatenate([a.faces, b.faces + len(a.vertices)])
  _same_surface(mesh.vertices, mesh.faces, expect_v, expect_f)


def test_polygons_are_triangulated(tmp_path):
  obj = tmp_path / "quad.obj"
  obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf -5/1 -4/2 -1/3\n")
  mesh = load_mesh(obj)
  assert len(mesh.faces) == 3
  np.testing.assert_array_equal(mesh.faces[:2], [[0, 1, 2], [0, 2, 3]])
  np.testing.assert_array_equal(mesh.faces[2], [0, 1, 4])  # negative (relative) indices
  off = tmp_path / "penta.off"
  ang = np.linspace(0, 2 * np.pi, 6)[:-1]
  pts = "\n".join(f"{np.cos(t)} {np.sin(t)} 0" for t in ang)
  off.write_text(f"OFF\n# comment\n5 1 0\n{pts}\n5 0 1 2 3 4 255 0 0\n")
  assert load_mesh(off).faces.shape == (3, 3)


def test_weld_keeps_first_occurrence_order():
  v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 0], [5, 5, 5.]])
  f = np.array([[0, 1, 2], [3, 4, 5]])
  wv, wf, index = meshes.weld(v, f)
  np.testing.assert_array_equal(wv, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
  np.testing.assert_array_equal(index, [0, 1, 2, 1, 0, 3])
  np.testing.assert_array_equal(wf, [[0, 1, 2], [1, 0, 3]])
  np.testing.assert_array_equal(wv[index], v)


def test_normalize_is_the_papers(rng):
  v = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [10, -4, 2]
  nv, t = normalize(v)
  ext = nv.max(0) - nv.min(0)
  assert ext.max() == pytest.approx(1.0)
  assert nv[:, 1].min() == pytest.approx(0.0, abs=1e-12)
  np.testing.assert_allclose(nv.mean(0)[[0, 2]], 0.0, atol=1e-12)
  np.testing.assert_allclose(t.invert(nv), v, atol=1e-12)
  np.testing.assert_allclose(t.apply(v), nv)
  hom = np.c_[v, np.ones(len(v))] @ t.matrix().T
  np.testing.assert_allclose(hom[:, :3], nv, atol=1e-12)
  # Invariant to translation and scale of the input.
  nv2, _ = normalize(v * 7.5 + [1, 2, 3])
  np.testing.assert_allclose(nv2, nv, atol=1e-12)


def test_save_mesh_round_trip(tmp_path, rng):
  box = _box()
  mesh = meshes.Mesh(np.asarray(box.vertices, float), np.asarray(box.faces, np.int64))
  for ext in ("obj", "off", "ply", "stl"):
    meshes.save_mesh(tmp_path / f"m.{ext}", mesh)
    got = load_mesh(tmp_path / f"m.{ext}")
    _same_surface(got.vertices, got.faces, mesh.vertices, mesh.faces)
  with pytest.raises(InputError, match="unsupported mesh output"):
    meshes.save_mesh(tmp_path / "m.fbx", mesh)


# --------------------------------------------------------------------------------- bad input

BAD_OBJ = {
    "nan": ("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n", "NaN or infinite"),
    "inf": ("v 0 0 0\nv 1 0 inf\nv 0 1 0\nf 1 2 3\n", "NaN or infinite"),
    "no_faces": ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    "no_vertices": ("# nothing here\ng group\n", "no vertices"),
    "degenerate": ("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 2\n", "degenerate"),
    "out_of_range": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "out of range"),
    "zero_index": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "index 0"),
    "text_in_vertex": ("v 0 0 zero\n", "not a number"),
}


@pytest.mark.parametrize("case", sorted(BAD_OBJ))
def test_bad_obj_one_line_error(tmp_path, case):
  text, message = BAD_OBJ[case]
  path = tmp_path / f"{case}.obj"
  path.write_text(text)
  with pytest.raises(InputError, match=message) as err:
    load_mesh(path)
  assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_bad_files(tmp_path, real_dev):
  empty = tmp_path / "empty.glb"
  empty.write_bytes(b"")
  with pytest.raises(InputError, match="empty file"):
    load_mesh(empty)
  garbage = tmp_path / "garbage.glb"
  garbage.write_bytes(b"\x00\x01 this is not a glb" * 10)
  with pytest.raises(InputError, match="corrupt glTF"):
    load_mesh(garbage)
  data = (real_dev / "originals" / "Cat.glb").read_bytes()
  for cut in (10, 20, 1000, len(data) // 2, len(data) - 1):
    truncated = tmp_path / f"truncated_{cut}.glb"
    truncated.write_bytes(data[:cut])
    with pytest.raises(InputError, match="truncated|corrupt"):
      load_mesh(truncated)
  fbx = tmp_path / "model.fbx"
  fbx.write_bytes(b"Kaydara FBX Binary")
  with pytest.raises(InputError, match="supported: OBJ, PLY, STL, OFF, GLB"):
    load_mesh(fbx)
  with pytest.raises(InputError, match="no such file"):
    load_mesh(tmp_path / "missing.obj")


def test_size_limits(tmp_path):
  path = tmp_path / "sphere.obj"
  trimesh.creation.icosphere(subdivisions=3).export(path)
  assert len(load_mesh(path).faces) == 1280
  with pytest.raises(InputError, match="over the limit"):
    load_mesh(path, cfg=LoadConfig(max_faces=1000))
  with pytest.raises(InputError, match="over the limit of 0 MiB"):
    load_mesh(path, cfg=LoadConfig(max_bytes=100))


def _glb(doc: dict, binary: bytes = b"") -> bytes:
  js = json.dumps(doc).encode()
  js += b" " * (-len(js) % 4)
  binary += b"\x00" * (-len(binary) % 4)
  chunks = struct.pack("<II", len(js), 0x4E4F534A) + js
  if binary:
    chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
  return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def test_gltf_structural_errors(tmp_path):
  pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
  idx = np.array([0, 1, 5], np.uint32).tobytes()
  doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
         "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
         "buffers": [{"byteLength": 48}],
         "bufferViews": [{"buffer": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36,
                                                           "byteLength": 12}],
         "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"},
                       {"bufferView": 1, "componentType": 5125, "count": 3, "type": "SCALAR"}]}
  cases = {
      "indices out of range": (doc, pos + idx),
      "past the end": ({**doc, "accessors": [{**doc["accessors"][0], "count": 30},
                                             doc["accessors"][1]]}, pos + idx),
      "cycle|two parents": ({**doc, "nodes": [{"mesh": 0, "children": [1]},
                                              {"children": [0]}]}, pos + idx),
      "does not exist": ({**doc, "nodes": [{"mesh": 3}]}, pos + idx),
      "version": ({**doc, "asset": {"version": "1.0"}}, pos + idx),
      "extension 'EXT_meshopt": ({**doc, "extensionsRequired": ["EXT_meshopt_compression"]},
                                pos + idx),
      "binary chunk that is missing": (doc, b""),
  }
  for i, (message, (d, binary)) in enumerate(cases.items()):
    path = tmp_path / f"case{i}.glb"
    path.write_bytes(_glb(d, binary))
    with pytest.raises(InputError, match=message):
      load_mesh(path)
  good = tmp_path / "good.glb"
  fixed = np.array([0, 1, 2], np.uint32).tobytes()
  good.write_bytes(_glb(doc, pos + fixed))
  assert load_mesh(good).faces.tolist() == [[0, 1, 2]]


def test_gltf_draco_primitive(tmp_path):
  """A KHR_draco_mesh_compression primitive is decoded (DracoPy); the extension's attribute ids
  name the Draco attributes; the accessors describe the decoded data."""
  import DracoPy

  sphere = trimesh.creation.icosphere(subdivisions=2)
  v = np.asarray(sphere.vertices, np.float32)
  blob = DracoPy.encode(v, np.asarray(sphere.faces, np.uint32), quantization_bits=16)
  n, m = len(v), len(sphere.faces)
  doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}],
         "nodes": [{"mesh": 0, "translation": [0, 2, 0]}],
         "extensionsUsed": ["KHR_draco_mesh_compression"],
         "extensionsRequired": ["KHR_draco_mesh_compression"],
         "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "extensions": {
             "KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}}}]}],
         "buffers": [{"byteLength": len(blob)}],
         "bufferViews": [{"buffer": 0, "byteLength": len(blob)}],
         "accessors": [{"componentType": 5126, "count": n, "type": "VEC3"},
                       {"componentType": 5125, "count": 3 * m, "type": "SCALAR"}]}
  path = tmp_path / "draco.glb"
  path.write_bytes(_glb(doc, blob))
  mesh = load_mesh(path)
  assert len(mesh.faces) == m and len(mesh.vertices) == n
  dist, _ = cKDTree(v + [0, 2, 0]).query(mesh.vertices)
  assert dist.max() < 1e-3
  bad = {**doc, "accessors": [{**doc["accessors"][0], "count": n + 1}, doc["accessors"][1]]}
  path.write_bytes(_glb(bad, blob))
  with pytest.raises(InputError, match="Draco attribute POSITION decodes to"):
    load_mesh(path)
  path.write_bytes(_glb(doc, b"\x01" * len(blob)))
  with pytest.raises(InputError, match="corrupt Draco data"):
    load_mesh(path)


def test_weld_tolerance():
  v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1e-9, 0, 0], [0.5, 0.5, 0]], float)
  f = np.array([[0, 1, 2], [3, 1, 4]])
  wv, wf, index = meshes.weld(v, f)
  assert len(wv) == 5
  wv, wf, index = meshes.weld(v, f, tolerance=1e-6)
  assert len(wv) == 4 and index.tolist() == [0, 1, 2, 0, 3]
  np.testing.assert_array_equal(wv[0], [0, 0, 0])  # the first occurrence's position


# ---------------------------------------------------------------------------- property based

@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=600), ext=st.sampled_from(meshes.MESH_FORMATS),
       prefix=st.sampled_from([b"", b"glTF\x02\x00\x00\x00", b"OFF\n", b"ply\n", b"v 1 2 3\n",
                               b"solid x\n", b"{\"asset\": {\"version\": \"2.0\"}, "]))
def test_random_bytes_never_crash(tmp_path_factory, data, ext, prefix):
  path = tmp_path_factory.mktemp("fuzz") / f"x{ext}"
  path.write_bytes(prefix + data)
  try:
    mesh = load_mesh(path)
  except InputError as e:
    assert "\n" not in str(e)
  else:
    assert mesh.vertices.ndim == 2 and np.isfinite(mesh.vertices).all()
    assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.vertices)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(3, 40), m=st.integers(1, 60), seed=st.integers(0, 2**31 - 1),
       ext=st.sampled_from(["obj", "off", "ply", "glb"]))
def test_random_meshes_round_trip(tmp_path_factory, n, m, seed, ext):
  r = np.random.default_rng(seed)
  v = np.round(r.normal(size=(n, 3)), 3)
  f = r.integers(0, n, size=(m, 3))
  path = tmp_path_factory.mktemp("rand") / f"m.{ext}"
  trimesh.Trimesh(v, f, process=False).export(path)
  try:
    mesh = load_mesh(path)
  except InputError as e:
    assert "degenerate" in str(e) or "no faces" in str(e)
    return
  # Reference: welded, non-degenerate triangles of the input as position triples.
  tri = v[f]
  area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
  keep = area > 0
  got = mesh.vertices[mesh.faces]
  assert len(got) == keep.sum()
  np.testing.assert_allclose(np.sort(got.reshape(-1, 9), axis=0),
                             np.sort(tri[keep].reshape(-1, 9), axis=0), atol=1e-6)
