"""A small, strict glTF 2.0 reader (``.gltf`` with external or embedded buffers, and ``.glb``).

It flattens the scene graph (node matrices or TRS), merges every triangle primitive (modes 4, 5
and 6; points and lines are skipped; Draco-compressed primitives are decoded with DracoPy), and
imports skins: the mesh and the joints in the bind pose (see `read_gltf`), the joint tree (the
nearest ancestor node that is a joint), and per-vertex weights from every JOINTS_n/WEIGHTS_n set.
Unskinned meshes that hang below a joint node are bound rigidly to that joint, as a renderer
would move them.

The conversion rules (bind pose, welding, helper pruning) are those of the reference
conversions in ``shared/data/real-dev`` and ``shared/data/train-artist``, which the tests
reproduce.  Only numpy (and DracoPy) are used, so that every error can be named: a file that
breaks the format raises `InputError` with the path and the problem.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import struct
import urllib.parse

import numpy as np

from jaxskel.errors import InputError

_GLB_MAGIC = 0x46546C67  # b"glTF"
_JSON_CHUNK = 0x4E4F534A
_BIN_CHUNK = 0x004E4942
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}
_NORMALIZE_DIVISOR = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_TYPE_SIZE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Required extensions that the reader handles (geometry), or that only change materials/textures.
_SUPPORTED_EXTENSIONS = ("KHR_draco_mesh_compression", "KHR_mesh_quantization")
_IGNORABLE_EXTENSION_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_")
# The node pose counts as the bind pose when every joint's skinning matrix agrees with the first
# within this (relative) tolerance: true bind poses agree to ~1e-4 (float32 round-off in
# FBX2glTF exports), animation frames stored as the rest pose differ by 1e-2 or more.
POSE_TOLERANCE = 1e-3
# Vertices are welded on a grid of this fraction of the bounding-box diagonal (the reference
# conversions' rule): it merges the seams that exporters leave ~1e-7 apart.
WELD_TOLERANCE = 1e-6


@dataclasses.dataclass
class GltfImport:
  """Everything read from a glTF file, in the file's world frame (bind pose for skinned parts).

  vertices, faces: merged triangle soup (not welded).
  joint_names, joint_positions, joint_parents: every joint of every skin (parents index into this
    list, -1 for a root of the joint forest; a forest is possible, e.g. IK bones at the top level).
  weights: dense (num_vertices × num_joints) skin weights; rows of unbound vertices are zero.
  space: "world" (the node pose is the bind pose) or "bind-shape" (see `read_gltf`).
  """

  vertices: np.ndarray
  faces: np.ndarray
  joint_names: list[str]
  joint_positions: np.ndarray
  joint_parents: np.ndarray
  weights: np.ndarray
  num_skins: int
  space: str = "world"


# ------------------------------------------------------------------------------ file structure


def _read_document(path: str) -> tuple[dict, list[bytes]]:
  try:
    with open(path, "rb") as f:
      data = f.read()
  except OSError as e:
    raise InputError(path, f"cannot read: {e.strerror or e}") from None
  if not data:
    raise InputError(path, "empty file")
  glb_bin = None
  if data[:4] == b"glTF":
    if len(data) < 20:
      raise InputError(path, "truncated GLB (no room for the header and the JSON chunk)")
    _, version, length = struct.unpack_from("<III", data, 0)
    if version != 2:
      raise InputError(path, f"GLB version {version} (only glTF 2.0 is supported)")
    if length > len(data):
      raise InputError(path, f"truncated GLB: header says {length} bytes, file has {len(data)}")
    offset, chunks = 12, []
    while offset + 8 <= length:
      clen, ctype = struct.unpack_from("<II", data, offset)
      if offset + 8 + clen > length:
        raise InputError(path, "truncated GLB: a chunk runs past the end of the file")
      chunks.append((ctype, data[offset + 8: offset + 8 + clen]))
      offset += 8 + clen
    if not chunks or chunks[0][0] != _JSON_CHUNK:
      raise InputError(path, "corrupt GLB: the first chunk is not JSON")
    json_bytes = chunks[0][1]
    for ctype, payload in chunks[1:]:
      if ctype == _BIN_CHUNK:
        glb_bin = payload
        break
  else:
    json_bytes = data
  try:
    doc = json.loads(json_bytes.decode("utf-8").rstrip(" \x00"))
  except (UnicodeDecodeError, json.JSONDecodeError):
    kind = "GLB JSON chunk" if data[:4] == b"glTF" else "glTF file (expected JSON)"
    raise InputError(path, f"corrupt {kind}") from None
  if not isinstance(doc, dict) or "asset" not in doc:
    raise InputError(path, "not a glTF 2.0 document (no 'asset')")
  version = str(doc.get("asset", {}).get("version", ""))
  if not version.startswith("2"):
    raise InputError(path, f"glTF version {version!r} (only 2.0 is supported)")
  for ext in doc.get("extensionsRequired", []):
    if ext in _SUPPORTED_EXTENSIONS or str(ext).startswith(_IGNORABLE_EXTENSION_PREFIXES):
      continue
    raise InputError(path, f"requires the extension {ext} (not supported)")
  buffers = []
  base = os.path.dirname(path)
  for i, buf in enumerate(doc.get("buffers", [])):
    uri = buf.get("uri")
    if uri is None:
      if glb_bin is None:
        raise InputError(path, f"buffer {i} refers to a GLB binary chunk that is missing")
      payload = glb_bin
    elif uri.startswith("data:"):
      try:
        payload = base64.b64decode(uri.split(",", 1)[1], validate=False)
      except (IndexError, ValueError):
        raise InputError(path, f"buffer {i} has a corrupt data URI") from None
    else:
      ref = os.path.join(base, urllib.parse.unquote(uri))
      try:
        with open(ref, "rb") as f:
          payload = f.read()
      except OSError:
        raise InputError(path, f"buffer {i} refers to {uri!r}, which cannot be read") from None
    if len(payload) < int(buf.get("byteLength", 0)):
      raise InputError(path, f"buffer {i} is truncated ({len(payload)} of "
                       f"{buf.get('byteLength')} bytes)")
    buffers.append(payload)
  return doc, buffers


class _Reader:

  def __init__(self, path: str, doc: dict, buffers: list[bytes]):
    self.path, self.doc, self.buffers = path, doc, buffers

  def fail(self, problem: str):
    raise InputError(self.path, problem)

  def item(self, kind: str, index) -> dict:
    items = self.doc.get(kind, [])
    if not isinstance(index, int) or not 0 <= index < len(items):
      self.fail(f"reference to {kind}[{index}], which does not exist")
    return items[index]

  def _view_bytes(self, view_index: int, offset: int, count: int, elem_bytes: int,
                  comp_size: int) -> np.ndarray:
    view = self.item("bufferViews", view_index)
    buf = self.buffers[view["buffer"]] if 0 <= view.get("buffer", -1) < len(self.buffers) else None
    if buf is None:
      self.fail(f"bufferViews[{view_index}] names a buffer that does not exist")
    start = int(view.get("byteOffset", 0)) + offset
    stride = int(view.get("byteStride", 0)) or elem_bytes
    end = start + (count - 1) * stride + elem_bytes if count else start
    if end > int(view.get("byteOffset", 0)) + int(view["byteLength"]) or end > len(buf):
      self.fail(f"an accessor reads past the end of bufferViews[{view_index}]")
    raw = np.frombuffer(buf, np.uint8, count=end - start, offset=start) if count else np.zeros(
        0, np.uint8)
    if stride == elem_bytes:
      return raw
    rows = np.lib.stride_tricks.as_strided(raw, shape=(count, elem_bytes), strides=(stride, 1))
    return np.ascontiguousarray(rows).reshape(-1)

  def view_slice(self, view_index, offset: int, length: int) -> memoryview:
    """`length` bytes of a bufferView from `offset` (checked against the view and the buffer)."""
    view = self.item("bufferViews", view_index)
    b = view.get("buffer", -1)
    if not isinstance(b, int) or not 0 <= b < len(self.buffers):
      self.fail(f"bufferViews[{view_index}] names a buffer that does not exist")
    start = int(view.get("byteOffset", 0)) + offset
    if offset + length > int(view.get("byteLength", 0)) or start + length > len(self.buffers[b]):
      self.fail(f"bufferViews[{view_index}] runs past the end of its buffer")
    return memoryview(self.buffers[b])[start:start + length]

  def accessor(self, index: int) -> np.ndarray:
    acc = self.item("accessors", index)
    ctype = acc.get("componentType")
    if ctype not in _COMPONENTS:
      self.fail(f"accessors[{index}] has unknown componentType {ctype}")
    dtype = np.dtype(_COMPONENTS[ctype]).newbyteorder("<")
    width = _TYPE_SIZE.get(acc.get("type"))
    if width is None:
      self.fail(f"accessors[{index}] has unknown type {acc.get('type')!r}")
    count = int(acc.get("count", 0))
    if count < 0:
      self.fail(f"accessors[{index}] has a negative count")
    if "bufferView" in acc:
      raw = self._view_bytes(acc["bufferView"], int(acc.get("byteOffset", 0)), count,
                             width * dtype.itemsize, dtype.itemsize)
      out = raw.view(dtype).reshape(count, width).astype(np.float64 if ctype == 5126 else dtype)
    else:
      out = np.zeros((count, width), dtype)
    sparse = acc.get("sparse")
    if sparse:
      n = int(sparse["count"])
      ii = sparse["indices"]
      itype = np.dtype(_COMPONENTS[ii["componentType"]])
      idx = self._view_bytes(ii["bufferView"], int(ii.get("byteOffset", 0)), n, itype.itemsize,
                             itype.itemsize).view(itype).astype(np.int64)
      vv = sparse["values"]
      vals = self._view_bytes(vv["bufferView"], int(vv.get("byteOffset", 0)), n,
                              width * dtype.itemsize, dtype.itemsize).view(dtype).reshape(n, width)
      if np.any(idx >= count):
        self.fail(f"accessors[{index}] has sparse indices out of range")
      out = out.astype(np.float64 if ctype == 5126 else dtype)
      out[idx] = vals
    if acc.get("normalized") and ctype in _NORMALIZE_DIVISOR:
      out = np.maximum(out.astype(np.float64) / _NORMALIZE_DIVISOR[ctype], -1.0)
    return out


def _draco_decode(r: _Reader, prim: dict, where: str) -> dict:
  """A KHR_draco_mesh_compression primitive, decoded: {"indices": (3F,), NAME: array} for each
  attribute of the extension's ``attributes`` (glTF name -> Draco attribute id).  The glTF
  accessors describe the decoded data (count, componentType, normalized)."""
  ext = prim["extensions"]["KHR_draco_mesh_compression"]
  if not isinstance(ext, dict) or not isinstance(ext.get("attributes"), dict):
    r.fail(f"{where} has a malformed KHR_draco_mesh_compression extension")
  try:
    import DracoPy
  except ImportError:  # pragma: no cover - a declared dependency
    r.fail("is Draco-compressed and DracoPy is not installed (pip install DracoPy)")
  view = r.item("bufferViews", ext.get("bufferView"))
  raw = r.view_slice(ext.get("bufferView"), 0, int(view.get("byteLength", 0)))
  try:
    mesh = DracoPy.decode(bytes(raw))
  except Exception as e:  # DracoPy raises its own types for corrupt data
    r.fail(f"{where}: corrupt Draco data ({type(e).__name__})")
  faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int64).reshape(-1)
  out = {"indices": faces}
  attrs = prim.get("attributes", {})
  for name, uid in ext["attributes"].items():
    if name not in attrs:
      continue
    try:
      att = mesh.get_attribute_by_unique_id(int(uid))
    except Exception:
      att = None
    if not att or att.get("data") is None:
      r.fail(f"{where}: the Draco data has no attribute {uid} for {name}")
    data = np.asarray(att["data"])
    data = data.reshape(len(data), -1)
    acc = r.item("accessors", attrs[name])
    count, width = acc.get("count"), _TYPE_SIZE.get(acc.get("type"))
    if data.shape != (count, width):
      r.fail(f"{where}: Draco attribute {name} decodes to {data.shape[0]} × {data.shape[1]}, "
             f"the accessor says {count} × {width}")
    ctype = acc.get("componentType")
    if acc.get("normalized") and ctype in _NORMALIZE_DIVISOR:
      data = np.maximum(data.astype(np.float64) / _NORMALIZE_DIVISOR[ctype], -1.0)
    out[name] = data
  for name in attrs:  # attributes stored outside the Draco stream
    if name not in out:
      out[name] = r.accessor(attrs[name])
  return out


def _node_matrix(node: dict) -> np.ndarray:
  if "matrix" in node:
    return np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # column-major in the file
  t = np.asarray(node.get("translation", [0, 0, 0]), np.float64)
  x, y, z, w = np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64)
  s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
  n = np.sqrt(x * x + y * y + z * z + w * w)
  if not abs(n - 1.0) <= 1e-3:  # a unit quaternion up to float32 round-off is used as stored
    n = n or 1.0               # (as the reference conversions did); others are normalised
    x, y, z, w = x / n, y / n, z / n, w / n
  r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
  m = np.eye(4)
  m[:3, :3] = r * s[None, :]
  m[:3, 3] = t
  return m


def _triangles(mode: int, idx: np.ndarray) -> np.ndarray:
  if mode == 4:
    return idx[: len(idx) // 3 * 3].reshape(-1, 3)
  if mode == 5:  # strip: alternate winding
    if len(idx) < 3:
      return np.zeros((0, 3), np.int64)
    k = np.arange(len(idx) - 2)
    tri = np.stack([idx[k], idx[k + 1], idx[k + 2]], 1)
    odd = k % 2 == 1
    tri[odd] = tri[odd][:, [1, 0, 2]]
    return tri
  if mode == 6:  # fan
    if len(idx) < 3:
      return np.zeros((0, 3), np.int64)
    k = np.arange(1, len(idx) - 1)
    return np.stack([np.full_like(k, idx[0]), idx[k], idx[k + 1]], 1)
  return np.zeros((0, 3), np.int64)


def _skin_matrices(world: list, js: list[int], ibm: np.ndarray) -> np.ndarray:
  """Per joint of a skin: the node pose's world matrix times the inverse bind matrix (J × 4 × 4),
  i.e. what glTF skinning applies to a vertex bound to that joint alone."""
  g = np.stack([world[j] if world[j] is not None else np.eye(4) for j in js]) if js else np.zeros(
      (0, 4, 4))
  return g @ ibm[: len(js)]


def _is_rigid(skin_mats: np.ndarray, extent: float, tol: float = POSE_TOLERANCE) -> bool:
  """Whether every joint's skinning matrix is (nearly) the same one: then the stored node pose
  is the bind pose, and skinning with it moves the whole mesh by that one matrix."""
  if len(skin_mats) < 2:
    return True
  lin, trans = skin_mats[:, :3, :3], skin_mats[:, :3, 3]
  scale = max(float(np.abs(lin[0]).max()), 1e-30)
  lin_dev = float(np.abs(lin - lin[0]).max()) / scale
  trans_dev = float(np.abs(trans - trans[0]).max()) / (scale * max(extent, 1e-30))
  return lin_dev <= tol and trans_dev <= tol


def read_gltf(path: str | os.PathLike) -> GltfImport:
  """Reads a .gltf/.glb: merged triangles in the bind pose, and every skin it has.

  The bind pose, as the reference conversions define it (real-dev and train-artist READMEs):

  * space ``world``: when every skinned mesh's joints have one common skinning matrix
    (pose matrix × inverse bind matrix), the node pose *is* the bind pose.  Vertices are skinned
    with the node pose (each primitive with its own node's skin, so multi-skin files with
    per-part inverse bind matrices come out whole) and joints are their nodes' world positions.
  * space ``bind-shape``: otherwise (the stored pose is an animation frame, or FBX2glTF's
    −90° x / ×100 armature): vertices are the bind shape mapped by their mesh node's world
    transform, joints the translation of inverse(IBM) mapped by the same transform.

  Vertices of a skinned mesh with all-zero (or NaN) weights stay at their mesh-node position.
  Quaternions are used as stored when they are unit up to float32 round-off (as the reference
  conversions did; normalising moves vertices by ~1e-7, which decides welds on the grid).
  """
  path = os.fspath(path)
  doc, buffers = _read_document(path)
  r = _Reader(path, doc, buffers)
  nodes = doc.get("nodes", [])
  parent = np.full(len(nodes), -1, np.int64)
  for i, node in enumerate(nodes):
    for c in node.get("children", []):
      if not isinstance(c, int) or not 0 <= c < len(nodes):
        r.fail(f"nodes[{i}] has a child {c!r} that does not exist")
      if parent[c] >= 0 or c == i:
        r.fail(f"nodes[{c}] has two parents (the node graph must be a forest)")
      parent[c] = i
  scenes = doc.get("scenes", [])
  if scenes:
    scene = scenes[doc.get("scene", 0)] if 0 <= doc.get("scene", 0) < len(scenes) else None
    if scene is None:
      r.fail(f"default scene {doc.get('scene')} does not exist")
    roots = list(scene.get("nodes", []))
  else:
    roots = [i for i in range(len(nodes)) if parent[i] < 0]
  # World matrices by traversal from the scene roots (iterative, cycle-safe).  The walk pops the
  # last pushed node first, so siblings are visited last to first: the reference conversions'
  # order, which decides whose weights a seam vertex shared by two parts keeps (the first).
  world = [None] * len(nodes)
  order = []
  stack = [(int(n), np.eye(4)) for n in roots]
  while stack:
    i, pm = stack.pop()
    if not 0 <= i < len(nodes):
      r.fail(f"the scene names nodes[{i}], which does not exist")
    if world[i] is not None:
      r.fail(f"nodes[{i}] is reached twice: the node graph has a cycle")
    try:
      world[i] = pm @ _node_matrix(nodes[i])
    except (ValueError, TypeError):
      r.fail(f"nodes[{i}] has a malformed transform")
    order.append(i)
    stack.extend((int(c), world[i]) for c in nodes[i].get("children", []))

  # Joints: the union over skins, in first-seen order.
  skins = doc.get("skins", [])
  joint_nodes: list[int] = []
  joint_index: dict[int, int] = {}
  skin_ibm = []
  for s, skin in enumerate(skins):
    js = [int(j) for j in skin.get("joints", [])]
    for j in js:
      if not 0 <= j < len(nodes):
        r.fail(f"skins[{s}] names nodes[{j}], which does not exist")
    if "inverseBindMatrices" in skin:
      ibm = r.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
      if len(ibm) < len(js):
        r.fail(f"skins[{s}] has fewer inverse bind matrices than joints")
    else:
      ibm = np.broadcast_to(np.eye(4), (len(js), 4, 4))
    skin_ibm.append((js, np.asarray(ibm, np.float64)))
    for j in js:
      if j not in joint_index:
        joint_index[j] = len(joint_nodes)
        joint_nodes.append(j)

  # Every triangle primitive of every mesh node in the scene, read once.
  prims = []  # (node, skin, positions, triangles, joint indices, weights) per primitive
  for i in order:
    node = nodes[i]
    if "mesh" not in node:
      continue
    mesh = r.item("meshes", node["mesh"])
    skin_id = node.get("skin")
    if skin_id is not None and not (isinstance(skin_id, int) and 0 <= skin_id < len(skins)):
      r.fail(f"nodes[{i}] names skins[{skin_id}], which does not exist")
    for p, prim in enumerate(mesh.get("primitives", [])):
      mode = prim.get("mode", 4)
      if mode not in (4, 5, 6):
        continue
      where = f"meshes[{node['mesh']}].primitives[{p}]"
      attrs = prim.get("attributes", {})
      if "POSITION" not in attrs:
        r.fail(f"{where} has no POSITION")
      decoded = _draco_decode(r, prim, where) if "KHR_draco_mesh_compression" in prim.get(
          "extensions", {}) else None
      get = (lambda name: decoded[name]) if decoded is not None else (
          lambda name: r.accessor(attrs[name]))
      pos = np.asarray(get("POSITION"), np.float64)
      if pos.ndim != 2 or pos.shape[1] != 3:
        r.fail(f"{where} POSITION is not VEC3")
      n = len(pos)
      if decoded is not None:
        idx = decoded["indices"]
      elif "indices" in prim:
        idx = r.accessor(prim["indices"]).reshape(-1).astype(np.int64)
      else:
        idx = np.arange(n, dtype=np.int64)
      if len(idx) and (idx.min() < 0 or idx.max() >= n):
        r.fail(f"{where} has indices out of range (max {int(idx.max())}, {n} vertices)")
      tri = _triangles(mode, idx)
      jj = ww = None
      if skin_id is not None:
        js = skin_ibm[skin_id][0]
        jsets, wsets = [], []
        k = 0
        while f"JOINTS_{k}" in attrs and f"WEIGHTS_{k}" in attrs:
          a, b = get(f"JOINTS_{k}"), get(f"WEIGHTS_{k}")
          a, b = np.asarray(a).astype(np.int64), np.asarray(b, np.float64)
          if a.shape != b.shape or len(a) != n:
            r.fail(f"{where} JOINTS_{k}/WEIGHTS_{k} do not match")
          if len(a) and (a.min() < 0 or a.max() >= len(js)):
            r.fail(f"{where} JOINTS_{k} index past the skin's {len(js)} joints")
          jsets.append(a)
          wsets.append(b)
          k += 1
        if jsets:
          jj, ww = np.concatenate(jsets, 1), np.concatenate(wsets, 1)
          # Exporters write NaN for a vertex that no bone influences (0/0 normalisation):
          # such a vertex is unweighted, like one with all-zero weights.
          ww = np.where(np.isfinite(ww), ww, 0.0)
          if np.any(ww < -1e-6):
            r.fail(f"{where} has negative skin weights")
          ww = np.maximum(ww, 0.0)
        else:
          jj, ww = np.zeros((n, 0), np.int64), np.zeros((n, 0))
      prims.append((i, skin_id, pos, tri, jj, ww))

  # Is the stored node pose the bind pose?  (One answer for the file.)
  skin_mats = {}
  pose_is_bind = True
  for i, skin_id, pos, *_ in prims:
    if skin_id is None:
      continue
    if skin_id not in skin_mats:
      js, ibm = skin_ibm[skin_id]
      skin_mats[skin_id] = _skin_matrices(world, js, ibm)
    extent = float(np.linalg.norm(pos.max(0) - pos.min(0))) if len(pos) else 0.0
    pose_is_bind &= _is_rigid(skin_mats[skin_id], extent)

  # Bind-pose world matrix of each joint: its node's in the world space, else the inverse bind
  # matrix mapped by the first mesh node (in scene order) that is skinned with it.
  bind_world: dict[int, np.ndarray] = {}
  for i, skin_id, *_ in prims:
    if skin_id is None:
      continue
    js, ibm = skin_ibm[skin_id]
    for j, inv_bind in zip(js, ibm):
      if j not in bind_world:
        if pose_is_bind:
          bind_world[j] = world[j] if world[j] is not None else np.eye(4)
          continue
        try:
          bind_world[j] = world[i] @ np.linalg.inv(inv_bind)
        except np.linalg.LinAlgError:
          r.fail(f"skins[{skin_id}] has a singular inverse bind matrix")

  verts, faces, vweights = [], [], []
  num_vertices = 0
  for i, skin_id, pos, tri, jj, ww in prims:
    m_world = world[i]
    n = len(pos)
    w = np.zeros((n, len(joint_nodes)))
    if skin_id is not None:
      at_node = pos @ m_world[:3, :3].T + m_world[:3, 3]
      js, ibm = skin_ibm[skin_id]
      cols = np.asarray([joint_index[j] for j in js], np.int64)[jj] if len(js) else jj
      np.add.at(w, (np.repeat(np.arange(n), jj.shape[1]), cols.reshape(-1)), ww.reshape(-1))
      if pose_is_bind and jj.shape[1]:
        total = ww.sum(1, keepdims=True)
        bound = total[:, 0] > 0
        wn = np.divide(ww, total, out=np.zeros_like(ww), where=total > 0)
        mv = np.einsum("vk,vkab->vab", wn, skin_mats[skin_id][jj])
        skinned = np.einsum("vab,vb->va", mv[:, :3, :], np.c_[pos, np.ones(n)])
        at_node = np.where(bound[:, None], skinned, at_node)
    else:
      # Rigid attachment to the nearest ancestor joint, as a renderer would move it, in the
      # joint's bind pose (a prop held in a hand stays in the hand).
      a = parent[i]
      while a >= 0 and a not in joint_index:
        a = parent[a]
      m = m_world
      if a >= 0:
        w[:, joint_index[int(a)]] = 1.0
        if int(a) in bind_world and world[a] is not None:
          try:
            m = bind_world[int(a)] @ np.linalg.inv(world[a]) @ m_world
          except np.linalg.LinAlgError:
            r.fail(f"nodes[{int(a)}] has a singular transform")
      at_node = pos @ m[:3, :3].T + m[:3, 3]
    verts.append(at_node)
    faces.append(tri + num_vertices)
    vweights.append(w)
    num_vertices += n

  vertices = np.concatenate(verts) if verts else np.zeros((0, 3))
  faces_all = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
  weights = np.concatenate(vweights) if vweights else np.zeros((0, len(joint_nodes)))
  positions = np.zeros((len(joint_nodes), 3))
  for j in joint_nodes:
    m = bind_world.get(j)
    if m is None:  # a skin that no mesh uses: the node's own world transform
      m = world[j] if world[j] is not None else np.eye(4)
    positions[joint_index[j]] = m[:3, 3]
  jparents = np.full(len(joint_nodes), -1, np.int64)
  for j in joint_nodes:
    a = parent[j]
    while a >= 0 and a not in joint_index:
      a = parent[a]
    if a >= 0:
      jparents[joint_index[j]] = joint_index[int(a)]
  names, used = [], set()
  for j in joint_nodes:
    name = str(nodes[j].get("name") or f"joint_{j}")
    while name in used:
      name += "_"
    used.add(name)
    names.append(name)
  return GltfImport(vertices, faces_all, names, positions, jparents, weights, len(skins),
                    "world" if pose_is_bind else "bind-shape")


def import_rig(path: str | os.PathLike, *, clean: bool = True, cfg=None):
  """Imports a skinned glTF/GLB as a welded mesh and a one-tree `Rig` with per-vertex weights.

  The conversion rules of the real-dev and train-artist reference conversions:

  * the mesh in the bind pose (`read_gltf`), all primitives merged, vertices welded on a grid of
    `WELD_TOLERANCE` × the bounding-box diagonal; a welded vertex keeps the position and the
    weights of its first occurrence;
  * with ``clean`` (`jaxskel.io.rig.clean_forest`): unweighted helpers (IK, pole-target and
    control bones, and extra roots that no vertex is weighted to) are dropped; in both cases
    the remaining extra roots of the joint forest are re-parented to the nearest joint of the
    main tree, so the result is always one tree.

  Vertices that the file leaves unweighted (all-zero weights) get an all-zero weight row
  (``rig.weights[v].sum() == 0``; rig_info writes no ``skin`` line for them); every other row
  sums to 1.

  Returns (mesh, rig, report); report = {"dropped": [names], "reparented": [(child, parent)],
  "space": "world" | "bind-shape"}.
  """
  from jaxskel.io import meshes as meshes_mod
  from jaxskel.io import rig as rig_mod

  cfg = cfg or meshes_mod.LoadConfig()
  path = os.fspath(path)
  meshes_mod.check_file(path, cfg=cfg, formats=(".glb", ".gltf"))
  g = read_gltf(path)
  if not g.joint_names:
    raise InputError(path, "has no skin: there is no rig to import")
  if len(g.vertices) == 0 or len(g.faces) == 0:
    raise InputError(path, "has a skin but no triangle mesh")
  if not np.all(np.isfinite(g.vertices)):
    raise InputError(path, "vertices have NaN or infinite coordinates")
  if cfg.weld:
    v, f, index = meshes_mod.weld(g.vertices, g.faces, tolerance=WELD_TOLERANCE)
    first = np.full(len(v), len(index), np.int64)
    np.minimum.at(first, index, np.arange(len(index)))
    w = g.weights[first]
  else:
    v, f, w = g.vertices, g.faces, g.weights
  sums = w.sum(1, keepdims=True)
  w = np.divide(w, sums, out=np.zeros_like(w), where=sums > 0)
  import dataclasses as _dc
  mesh = meshes_mod.check_mesh(v, f, path=path, cfg=_dc.replace(cfg, weld=False))
  weighted = w.sum(0) > 0
  bounds = np.stack([mesh.vertices.min(0), mesh.vertices.max(0)])
  keep, parents, rep = rig_mod.clean_forest(g.joint_positions, g.joint_parents, weighted,
                                            drop_helpers=clean, bounds=bounds,
                                            names=g.joint_names)
  new_index = np.full(len(parents), -1, np.int64)
  new_index[keep] = np.arange(len(keep))
  kept_parents = np.where(parents[keep] >= 0, new_index[np.maximum(parents[keep], 0)], -1)
  skeleton = rig_mod.Skeleton(g.joint_positions[keep], kept_parents,
                              tuple(g.joint_names[k] for k in keep))
  weights = w[:, keep]
  sums = weights.sum(1, keepdims=True)
  weights = np.divide(weights, sums, out=np.zeros_like(weights), where=sums > 0)
  report = {"dropped": [g.joint_names[j] for j in rep["dropped"]],
            "reparented": [(g.joint_names[c], g.joint_names[p]) for c, p in rep["reparented"]],
            "space": g.space}
  return mesh, rig_mod.Rig(skeleton, weights), report
