"""A small, strict glTF 2.0 reader (``.gltf`` with external or embedded buffers, and ``.glb``).

It flattens the scene graph (node matrices or TRS), merges every triangle primitive (modes 4, 5
and 6; points and lines are skipped), and imports skins: joint positions in the bind pose (the
skinned mesh's world matrix times the inverse of each inverse bind matrix), the joint tree (the
nearest ancestor node that is a joint), and per-vertex weights from every JOINTS_n/WEIGHTS_n set.
Unskinned meshes that hang below a joint node are bound rigidly to that joint, as a renderer
would move them.

Only numpy is used, so that every error can be named: a file that breaks the format raises
`InputError` with the path and the problem.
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


@dataclasses.dataclass
class GltfImport:
  """Everything read from a glTF file, in the file's world frame (bind pose for skinned parts).

  vertices, faces: merged triangle soup (not welded).
  joint_names, joint_positions, joint_parents: every joint of every skin (parents index into this
    list, -1 for a root of the joint forest; a forest is possible, e.g. IK bones at the top level).
  weights: dense (num_vertices × num_joints) skin weights; rows of unbound vertices are zero.
  """

  vertices: np.ndarray
  faces: np.ndarray
  joint_names: list[str]
  joint_positions: np.ndarray
  joint_parents: np.ndarray
  weights: np.ndarray
  num_skins: int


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
    raise InputError(path, f"requires the extension {ext} (not supported; e.g. Draco-compressed "
                     "meshes must be decompressed first)")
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


def _node_matrix(node: dict) -> np.ndarray:
  if "matrix" in node:
    return np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # column-major in the file
  t = np.asarray(node.get("translation", [0, 0, 0]), np.float64)
  x, y, z, w = np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64)
  s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
  n = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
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


def read_gltf(path: str | os.PathLike) -> GltfImport:
  """Reads a .gltf/.glb: merged triangles in world coordinates, and every skin it has."""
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
  # World matrices by traversal from the scene roots (iterative, cycle-safe).
  world = [None] * len(nodes)
  order = []
  stack = [(int(n), np.eye(4)) for n in reversed(roots)]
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
    stack.extend((int(c), world[i]) for c in reversed(nodes[i].get("children", [])))

  # Joints: the union over skins, in first-seen order.
  skins = doc.get("skins", [])
  joint_nodes: list[int] = []
  joint_index: dict[int, int] = {}
  bind_world: dict[int, np.ndarray] = {}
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
    skin_ibm.append((js, ibm))
    for j in js:
      if j not in joint_index:
        joint_index[j] = len(joint_nodes)
        joint_nodes.append(j)

  verts, faces, vweights = [], [], []
  num_vertices = 0
  for i in order:
    node = nodes[i]
    if "mesh" not in node:
      continue
    mesh = r.item("meshes", node["mesh"])
    skin_id = node.get("skin")
    m_world = world[i]
    for p, prim in enumerate(mesh.get("primitives", [])):
      mode = int(prim.get("mode", 4))
      if mode not in (4, 5, 6):
        continue
      attrs = prim.get("attributes", {})
      if "POSITION" not in attrs:
        r.fail(f"meshes[{node['mesh']}].primitives[{p}] has no POSITION")
      pos = r.accessor(attrs["POSITION"]).astype(np.float64)
      if pos.shape[1] != 3:
        r.fail(f"meshes[{node['mesh']}].primitives[{p}] POSITION is not VEC3")
      n = len(pos)
      if "indices" in prim:
        idx = r.accessor(prim["indices"]).reshape(-1).astype(np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
          r.fail(f"meshes[{node['mesh']}].primitives[{p}] has indices out of range "
                 f"(max {int(idx.max())}, {n} vertices)")
      else:
        idx = np.arange(n, dtype=np.int64)
      tri = _triangles(mode, idx)
      w = np.zeros((n, len(joint_nodes)))
      if skin_id is not None:
        if not 0 <= skin_id < len(skins):
          r.fail(f"nodes[{i}] names skins[{skin_id}], which does not exist")
        js, _ = skin_ibm[skin_id]
        k = 0
        while f"JOINTS_{k}" in attrs and f"WEIGHTS_{k}" in attrs:
          jj = r.accessor(attrs[f"JOINTS_{k}"]).astype(np.int64)
          ww = r.accessor(attrs[f"WEIGHTS_{k}"]).astype(np.float64)
          if jj.shape != ww.shape or len(jj) != n:
            r.fail(f"meshes[{node['mesh']}].primitives[{p}] JOINTS_{k}/WEIGHTS_{k} do not match")
          if len(jj) and (jj.min() < 0 or jj.max() >= len(js)):
            r.fail(f"meshes[{node['mesh']}].primitives[{p}] JOINTS_{k} index past the skin's "
                   f"{len(js)} joints")
          cols = np.asarray([joint_index[j] for j in js], np.int64)[jj] if len(js) else jj
          np.add.at(w, (np.repeat(np.arange(n), jj.shape[1]), cols.reshape(-1)), ww.reshape(-1))
          k += 1
      else:
        # Rigid attachment to the nearest ancestor joint, as a renderer would move it.
        a = parent[i]
        while a >= 0 and a not in joint_index:
          a = parent[a]
        if a >= 0:
          w[:, joint_index[int(a)]] = 1.0
      verts.append(pos @ m_world[:3, :3].T + m_world[:3, 3])
      faces.append(tri + num_vertices)
      vweights.append(w)
      num_vertices += n
    if skin_id is not None:
      js, ibm = skin_ibm[skin_id]
      for j, inv_bind in zip(js, ibm):
        if j not in bind_world:
          try:
            bind_world[j] = m_world @ np.linalg.inv(inv_bind)
          except np.linalg.LinAlgError:
            r.fail(f"skins[{skin_id}] has a singular inverse bind matrix")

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
  names = []
  for j in joint_nodes:
    name = str(nodes[j].get("name") or f"joint_{j}")
    while name in names:
      name += "_"
    names.append(name)
  return GltfImport(vertices, faces_all, names, positions, jparents, weights, len(skins))


def import_rig(path: str | os.PathLike, *, clean: bool = True, cfg=None):
  """Imports a skinned glTF/GLB as a welded mesh and a one-tree `Rig` with per-vertex weights.

  With ``clean`` (the real-dev conversion rules, `jaxskel.io.rig.clean_forest`): unweighted
  helper leaves (IK and pole targets) are dropped; in both cases extra roots of the joint forest
  are re-parented to the nearest joint of the main tree, so the result is always one tree.

  Returns (mesh, rig, report); report = {"dropped": [names], "reparented": [(child, parent)]}.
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
  v, f, index = meshes_mod.weld(g.vertices, g.faces) if cfg.weld else (
      g.vertices, g.faces, np.arange(len(g.vertices)))
  w = np.zeros((len(v), len(g.joint_names)))
  np.add.at(w, index, g.weights)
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
            "reparented": [(g.joint_names[c], g.joint_names[p]) for c, p in rep["reparented"]]}
  return mesh, rig_mod.Rig(skeleton, weights), report
