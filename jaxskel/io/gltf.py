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

The reader assumes hostile input (tests/test_gltf_hostile.py): external buffers and images must
be regular files inside the glTF file's own folder (after percent-decoding, ``..`` and symlinks)
and are read only up to ``byteLength``; every declared size, offset, index and type is checked
before anything is allocated (limits below); the node graph is checked for cycles everywhere;
all walks are iterative and linear (10^5-joint chains); anything else left over becomes a
one-line `InputError` too, never a traceback.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import stat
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


# ------------------------------------------------------------------------------ limits

# Declared sizes are checked against these before anything is allocated (a hostile file can
# declare any count; real characters stay far below: 21k vertices, 51 joints in train-artist).
MAX_ACCESSOR_COUNT = 1 << 26     # elements of one accessor
MAX_VERTICES = 1 << 24           # POSITION elements of all primitives together
MAX_WEIGHT_ENTRIES = 1 << 25     # vertices × joints of the dense weight matrix (256 MiB)
MAX_NODES = 1 << 17
MAX_PRIMITIVES = 1 << 16         # triangle primitives drawn (instances included)
MAX_BUFFER_BYTES = 1 << 32       # byteLength of one buffer
# An accessor without a bufferView (zeros, or a sparse one) is not backed by bytes: it may
# declare at most this many bytes per byte of the file's buffers (plus a small allowance).
_UNBACKED_FACTOR, _UNBACKED_ALLOWANCE = 16, 1 << 20
_SKIN_CHUNK = 1 << 16            # vertices skinned at a time (bounded temporaries)


def _show(value, limit: int = 60) -> str:
  """A short, one-line, recursion-free rendering of a JSON value for an error message."""
  if isinstance(value, bool) or value is None or isinstance(value, (int, float)):
    text = repr(value)
  elif isinstance(value, str):
    text = repr(value)
  else:
    return f"a JSON {'array' if isinstance(value, list) else 'object'}"
  return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_int(value) -> bool:
  return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
  return isinstance(value, (int, float)) and not isinstance(value, bool)


# ------------------------------------------------------------------------------ file structure


def _read_regular_file(path: str, limit: int | None) -> bytes:
  """The bytes of a regular file (at most `limit`; the whole file when None), opened without
  blocking and checked with fstat, so that FIFOs, devices and directories are refused."""
  flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
  try:
    fd = os.open(path, flags)
  except (OSError, ValueError) as e:
    raise InputError(path, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
  try:
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
      raise InputError(path, "not a regular file")
    size = st.st_size if limit is None else min(st.st_size, limit)
    chunks, left = [], size
    while left > 0:
      chunk = os.read(fd, min(left, 1 << 24))
      if not chunk:
        break
      chunks.append(chunk)
      left -= len(chunk)
    return b"".join(chunks)
  except OSError as e:
    raise InputError(path, f"cannot read: {e.strerror or e}") from None
  finally:
    os.close(fd)


def _resolve_uri(path: str, uri: str, what: str) -> str:
  """The file that a relative URI names, which must lie inside the glTF file's own folder once
  percent-encoding, ``..`` and symlinks are resolved."""
  if "\x00" in uri:
    raise InputError(path, f"{what} URI {_show(uri)} contains a NUL character")
  parts = urllib.parse.urlsplit(uri)
  if parts.scheme or parts.netloc:
    raise InputError(path, f"{what} URI {_show(uri)} is not a relative file reference "
                     "(only files beside the glTF file and data: URIs are read)")
  rel = urllib.parse.unquote(parts.path)
  if not rel or "\x00" in rel or os.path.isabs(rel):
    raise InputError(path, f"{what} URI {_show(uri)} is not a relative file reference")
  base = os.path.realpath(os.path.dirname(os.path.abspath(path)))
  target = os.path.realpath(os.path.join(base, rel))
  if target == base or os.path.commonpath([base, target]) != base:
    raise InputError(path, f"{what} URI {_show(uri)} points outside the glTF file's folder")
  return target


def _data_uri(path: str, uri: str, what: str) -> bytes:
  head, sep, body = uri.partition(",")
  if not sep:
    raise InputError(path, f"{what} has a corrupt data URI")
  try:
    if head.endswith(";base64"):
      return base64.b64decode(body, validate=False)
    return urllib.parse.unquote_to_bytes(body)
  except (ValueError, TypeError):
    raise InputError(path, f"{what} has a corrupt data URI") from None


def _read_document(path: str) -> tuple[dict, list[bytes]]:
  data = _read_regular_file(path, None)
  if not data:
    raise InputError(path, "empty file")
  glb_bin = None
  is_glb = data[:4] == b"glTF"
  if is_glb:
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
  kind = "GLB JSON chunk" if is_glb else "glTF file (expected JSON)"
  try:
    doc = json.loads(json_bytes.decode("utf-8").rstrip(" \x00"))
  except RecursionError:
    raise InputError(path, f"corrupt {kind}: JSON nested too deeply") from None
  except (UnicodeDecodeError, ValueError):  # JSONDecodeError, and too-long integer literals
    raise InputError(path, f"corrupt {kind}") from None
  if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
    raise InputError(path, "not a glTF 2.0 document (no 'asset')")
  version = doc["asset"].get("version", "")
  if not isinstance(version, str):
    raise InputError(path, f"asset.version is not a string ({_show(version)})")
  if not version.startswith("2"):
    raise InputError(path, f"glTF version {_show(version)} (only 2.0 is supported)")
  required = doc.get("extensionsRequired", [])
  if not isinstance(required, list) or not all(isinstance(e, str) for e in required):
    raise InputError(path, "extensionsRequired is not a list of extension names")
  for ext in required:
    if ext in _SUPPORTED_EXTENSIONS or ext.startswith(_IGNORABLE_EXTENSION_PREFIXES):
      continue
    raise InputError(path, f"requires the extension {_show(ext)} (not supported)")
  for kind_ in ("buffers", "bufferViews", "accessors", "meshes", "nodes", "skins", "scenes",
                "images"):
    if not isinstance(doc.get(kind_, []), list):
      raise InputError(path, f"'{kind_}' is not a JSON array")
  buffers = []
  for i, buf in enumerate(doc.get("buffers", [])):
    what = f"buffers[{i}]"
    if not isinstance(buf, dict):
      raise InputError(path, f"{what} is not a JSON object")
    nbytes = buf.get("byteLength")
    if not _is_int(nbytes) or not 0 <= nbytes <= MAX_BUFFER_BYTES:
      raise InputError(path, f"{what} has an invalid byteLength {_show(nbytes)}")
    uri = buf.get("uri")
    if uri is None:
      if glb_bin is None:
        raise InputError(path, f"{what} refers to a GLB binary chunk that is missing")
      payload = glb_bin
    elif not isinstance(uri, str):
      raise InputError(path, f"{what} has a URI that is not a string")
    elif uri.startswith("data:"):
      payload = _data_uri(path, uri, what)
    else:
      target = _resolve_uri(path, uri, what)
      try:
        payload = _read_regular_file(target, nbytes)
      except InputError as e:
        raise InputError(path, f"{what} URI {_show(uri)}: {e.problem}") from None
    if len(payload) < nbytes:
      raise InputError(path, f"{what} is truncated ({len(payload)} of {nbytes} bytes)")
    buffers.append(payload[:nbytes] if len(payload) > nbytes else payload)
  for i, image in enumerate(doc.get("images", [])):
    # Images are not read (geometry only); a file reference must still stay in the folder and,
    # when it exists, be a regular file.  A missing texture is fine.
    if not isinstance(image, dict):
      raise InputError(path, f"images[{i}] is not a JSON object")
    uri = image.get("uri")
    if uri is None:
      continue
    if not isinstance(uri, str):
      raise InputError(path, f"images[{i}] has a URI that is not a string")
    if uri.startswith("data:"):
      continue
    target = _resolve_uri(path, uri, f"images[{i}]")
    if os.path.lexists(target) and not os.path.isfile(target):
      raise InputError(path, f"images[{i}] URI {_show(uri)} is not a regular file")
  return doc, buffers


class _Reader:

  def __init__(self, path: str, doc: dict, buffers: list[bytes]):
    self.path, self.doc, self.buffers = path, doc, buffers
    self.buffer_bytes = sum(len(b) for b in buffers)

  def fail(self, problem: str):
    raise InputError(self.path, problem)

  def int_(self, value, what: str, lo: int = 0, hi: int | None = None) -> int:
    if not _is_int(value):
      self.fail(f"{what} is not an integer ({_show(value)})")
    if value < lo or (hi is not None and value > hi):
      self.fail(f"{what} = {_show(value)} is out of range")
    return value

  def dict_(self, value, what: str) -> dict:
    if not isinstance(value, dict):
      self.fail(f"{what} is not a JSON object")
    return value

  def list_(self, value, what: str) -> list:
    if not isinstance(value, list):
      self.fail(f"{what} is not a JSON array")
    return value

  def item(self, kind: str, index) -> dict:
    items = self.doc.get(kind, [])
    if not _is_int(index) or not 0 <= index < len(items):
      self.fail(f"reference to {kind}[{_show(index)}], which does not exist")
    return self.dict_(items[index], f"{kind}[{index}]")

  def view(self, view_index) -> tuple[dict, bytes, int, int]:
    """A checked bufferView: (view, its buffer, byteOffset, byteLength)."""
    view = self.item("bufferViews", view_index)
    where = f"bufferViews[{view_index}]"
    b = view.get("buffer")
    if not _is_int(b) or not 0 <= b < len(self.buffers):
      self.fail(f"{where} names a buffer that does not exist")
    start = self.int_(view.get("byteOffset", 0), f"{where}.byteOffset")
    length = self.int_(view.get("byteLength"), f"{where}.byteLength")
    if start + length > len(self.buffers[b]):
      self.fail(f"{where} runs past the end of buffers[{b}]")
    return view, self.buffers[b], start, length

  def _view_bytes(self, view_index, offset: int, count: int, elem_bytes: int) -> np.ndarray:
    view, buf, vstart, vlength = self.view(view_index)
    stride = view.get("byteStride")
    stride = elem_bytes if stride is None else self.int_(
        stride, f"bufferViews[{view_index}].byteStride", 4, 252)
    if stride < elem_bytes:
      self.fail(f"bufferViews[{view_index}].byteStride {stride} is smaller than an element "
                f"({elem_bytes} bytes)")
    need = (count - 1) * stride + elem_bytes if count else 0
    if offset + need > vlength:
      self.fail(f"an accessor reads past the end of bufferViews[{view_index}]")
    start = vstart + offset
    if not count:
      return np.zeros(0, np.uint8)
    raw = np.frombuffer(buf, np.uint8, count=need, offset=start)
    if stride == elem_bytes:
      return raw
    rows = np.lib.stride_tricks.as_strided(raw, shape=(count, elem_bytes), strides=(stride, 1))
    return np.ascontiguousarray(rows).reshape(-1)

  def view_slice(self, view_index, offset: int, length: int) -> memoryview:
    """`length` bytes of a bufferView from `offset` (checked against the view and the buffer)."""
    _, buf, start, vlength = self.view(view_index)
    if offset + length > vlength:
      self.fail(f"bufferViews[{view_index}] is shorter than the data it should hold")
    return memoryview(buf)[start + offset:start + offset + length]

  def accessor_info(self, index, *, types=None, ctypes=None) -> tuple[dict, int, int, int]:
    """A checked accessor's (dict, componentType, width, count), before any data is read."""
    acc = self.item("accessors", index)
    where = f"accessors[{index}]"
    ctype = acc.get("componentType")
    if not _is_int(ctype) or ctype not in _COMPONENTS:
      self.fail(f"{where} has unknown componentType {_show(ctype)}")
    width = _TYPE_SIZE.get(acc.get("type")) if isinstance(acc.get("type"), str) else None
    if width is None:
      self.fail(f"{where} has unknown type {_show(acc.get('type'))}")
    if types is not None and acc["type"] not in types:
      self.fail(f"{where} is {acc['type']}, expected {' or '.join(types)}")
    if ctypes is not None and ctype not in ctypes:
      self.fail(f"{where} has componentType {ctype}, expected one of {sorted(ctypes)}")
    count = self.int_(acc.get("count"), f"{where}.count", 0, MAX_ACCESSOR_COUNT)
    return acc, ctype, width, count

  def accessor(self, index, *, types=None, ctypes=None) -> np.ndarray:
    acc, ctype, width, count = self.accessor_info(index, types=types, ctypes=ctypes)
    where = f"accessors[{index}]"
    dtype = np.dtype(_COMPONENTS[ctype]).newbyteorder("<")
    elem = width * dtype.itemsize
    if "bufferView" in acc:
      offset = self.int_(acc.get("byteOffset", 0), f"{where}.byteOffset")
      raw = self._view_bytes(acc["bufferView"], offset, count, elem)
      out = raw.view(dtype).reshape(count, width).astype(np.float64 if ctype == 5126 else dtype)
    else:
      if count * elem > _UNBACKED_FACTOR * self.buffer_bytes + _UNBACKED_ALLOWANCE:
        self.fail(f"{where} declares {count} elements that no buffer holds")
      out = np.zeros((count, width), np.float64 if ctype == 5126 else dtype)
    sparse = acc.get("sparse")
    if sparse is not None:
      sparse = self.dict_(sparse, f"{where}.sparse")
      n = self.int_(sparse.get("count"), f"{where}.sparse.count", 1, count)
      ii = self.dict_(sparse.get("indices"), f"{where}.sparse.indices")
      itype = ii.get("componentType")
      if not _is_int(itype) or itype not in (5121, 5123, 5125):
        self.fail(f"{where}.sparse.indices has an invalid componentType {_show(itype)}")
      itype = np.dtype(_COMPONENTS[itype]).newbyteorder("<")
      idx = self._view_bytes(ii.get("bufferView"),
                             self.int_(ii.get("byteOffset", 0), f"{where}.sparse.indices"
                                       ".byteOffset"), n, itype.itemsize)
      idx = idx.view(itype).astype(np.int64)
      vv = self.dict_(sparse.get("values"), f"{where}.sparse.values")
      vals = self._view_bytes(vv.get("bufferView"),
                              self.int_(vv.get("byteOffset", 0), f"{where}.sparse.values"
                                        ".byteOffset"), n, elem).view(dtype).reshape(n, width)
      if np.any(idx >= count):
        self.fail(f"{where} has sparse indices out of range")
      out = out.astype(np.float64 if ctype == 5126 else dtype)
      out[idx] = vals
    if acc.get("normalized") is True and ctype in _NORMALIZE_DIVISOR:
      out = np.maximum(out.astype(np.float64) / _NORMALIZE_DIVISOR[ctype], -1.0)
    return out


def _draco_decode(r: _Reader, prim: dict, where: str) -> dict:
  """A KHR_draco_mesh_compression primitive, decoded: {"indices": (3F,), NAME: array} for each
  attribute of the extension's ``attributes`` (glTF name -> Draco attribute id).  The glTF
  accessors describe the decoded data (count, componentType, normalized)."""
  ext = prim["extensions"]["KHR_draco_mesh_compression"]
  if not isinstance(ext, dict) or not isinstance(ext.get("attributes"), dict):
    r.fail(f"{where} has a malformed KHR_draco_mesh_compression extension")
  attrs = prim.get("attributes", {})
  expected = {}
  for name, uid in ext["attributes"].items():
    r.int_(uid, f"{where} Draco attribute id of {_show(name)}")
    if name in attrs:
      _, _, width, count = r.accessor_info(attrs[name])
      expected[name] = (int(uid), count, width)
  try:
    import DracoPy
  except ImportError:  # pragma: no cover - a declared dependency
    r.fail("is Draco-compressed and DracoPy is not installed (pip install DracoPy)")
  _, _, _, length = r.view(ext.get("bufferView"))
  raw = r.view_slice(ext.get("bufferView"), 0, length)
  try:
    mesh = DracoPy.decode(bytes(raw))
  except Exception as e:  # DracoPy raises its own types for corrupt data
    r.fail(f"{where}: corrupt Draco data ({type(e).__name__})")
  faces = np.asarray(getattr(mesh, "faces", None) if getattr(mesh, "faces", None) is not None
                     else np.zeros((0, 3)), np.int64).reshape(-1)
  out = {"indices": faces}
  for name, (uid, count, width) in expected.items():
    try:
      att = mesh.get_attribute_by_unique_id(uid)
    except Exception:
      att = None
    if not att or att.get("data") is None:
      r.fail(f"{where}: the Draco data has no attribute {uid} for {_show(name)}")
    data = np.asarray(att["data"])
    data = data.reshape(len(data), -1) if data.ndim else data.reshape(0, 1)
    if data.shape != (count, width):
      r.fail(f"{where}: Draco attribute {name} decodes to {data.shape[0]} × {data.shape[1]}, "
             f"the accessor says {count} × {width}")
    acc = r.item("accessors", attrs[name])
    ctype = acc.get("componentType")
    if acc.get("normalized") is True and ctype in _NORMALIZE_DIVISOR:
      data = np.maximum(data.astype(np.float64) / _NORMALIZE_DIVISOR[ctype], -1.0)
    out[name] = data
  for name in attrs:  # attributes stored outside the Draco stream
    if name not in out:
      out[name] = r.accessor(attrs[name])
  return out


def _node_matrix(node: dict) -> np.ndarray:
  """One node's local matrix (see `_local_matrices`, which checks the values)."""
  return _local_matrices([node])[0]


def _numbers(r, value, n: int, what: str) -> list:
  if not isinstance(value, list) or len(value) != n or not all(_is_number(x) for x in value):
    if r is None:
      raise ValueError(what)
    r.fail(f"{what} is not a list of {n} numbers")
  return value


def _local_matrices(nodes: list, r: _Reader | None = None) -> np.ndarray:
  """Local matrices of all nodes (N × 4 × 4): ``matrix`` (column-major) or T · R · S, computed
  with numpy over all nodes at once.  A unit quaternion up to float32 round-off (|q| within 1e-3
  of 1) is used as stored, as the reference conversions did; others are normalised."""
  n = len(nodes)
  t = np.zeros((n, 3))
  q = np.zeros((n, 4))
  q[:, 3] = 1.0
  s = np.ones((n, 3))
  has_matrix = np.zeros(n, bool)
  mats = np.zeros((n, 16))
  for i, node in enumerate(nodes):
    if "matrix" in node:
      mats[i] = _numbers(r, node["matrix"], 16, f"nodes[{i}].matrix")
      has_matrix[i] = True
      continue
    if "translation" in node:
      t[i] = _numbers(r, node["translation"], 3, f"nodes[{i}].translation")
    if "rotation" in node:
      q[i] = _numbers(r, node["rotation"], 4, f"nodes[{i}].rotation")
    if "scale" in node:
      s[i] = _numbers(r, node["scale"], 3, f"nodes[{i}].scale")
  x, y, z, w = q.T
  with np.errstate(all="ignore"):
    norm = np.sqrt(x * x + y * y + z * z + w * w)
    fix = ~(np.abs(norm - 1.0) <= 1e-3)
    if fix.any():
      nn = np.where(norm[fix] == 0, 1.0, norm[fix])
      q[fix] = q[fix] / nn[:, None]
      x, y, z, w = q.T
    rot = np.empty((n, 3, 3))
    rot[:, 0, 0] = 1 - 2 * (y * y + z * z)
    rot[:, 0, 1] = 2 * (x * y - z * w)
    rot[:, 0, 2] = 2 * (x * z + y * w)
    rot[:, 1, 0] = 2 * (x * y + z * w)
    rot[:, 1, 1] = 1 - 2 * (x * x + z * z)
    rot[:, 1, 2] = 2 * (y * z - x * w)
    rot[:, 2, 0] = 2 * (x * z - y * w)
    rot[:, 2, 1] = 2 * (y * z + x * w)
    rot[:, 2, 2] = 1 - 2 * (x * x + y * y)
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = rot * s[:, None, :]
    out[:, :3, 3] = t
    out[:, 3, 3] = 1.0
  out[has_matrix] = mats[has_matrix].reshape(-1, 4, 4).transpose(0, 2, 1)
  return out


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


def _skin_matrices(world: np.ndarray, js: list[int], ibm: np.ndarray) -> np.ndarray:
  """Per joint of a skin: the node pose's world matrix times the inverse bind matrix (J × 4 × 4),
  i.e. what glTF skinning applies to a vertex bound to that joint alone."""
  if not js:
    return np.zeros((0, 4, 4))
  return world[np.asarray(js, np.int64)] @ ibm[: len(js)]


def _is_rigid(skin_mats: np.ndarray, extent: float, tol: float = POSE_TOLERANCE) -> bool:
  """Whether every joint's skinning matrix is (nearly) the same one: then the stored node pose
  is the bind pose, and skinning with it moves the whole mesh by that one matrix."""
  if len(skin_mats) < 2:
    return True
  lin, trans = skin_mats[:, :3, :3], skin_mats[:, :3, 3]
  scale = max(float(np.abs(lin[0]).max()), 1e-30)
  with np.errstate(all="ignore"):
    lin_dev = float(np.abs(lin - lin[0]).max()) / scale
    trans_dev = float(np.abs(trans - trans[0]).max()) / (scale * max(extent, 1e-30))
  return lin_dev <= tol and trans_dev <= tol


def _node_graph(r: _Reader, nodes: list) -> tuple[list[int], list[int]]:
  """(parent of each node, -1 for roots; an order with every parent before its children).

  Linear in the number of nodes, without recursion; a node with two parents, a node that is its
  own child and a cycle anywhere in the node graph (in a scene or not) are errors."""
  n = len(nodes)
  parent = [-1] * n
  for i, node in enumerate(nodes):
    children = node.get("children", [])
    if not isinstance(children, list):
      r.fail(f"nodes[{i}].children is not a JSON array")
    for c in children:
      if not _is_int(c) or not 0 <= c < n:
        r.fail(f"nodes[{i}] has a child {_show(c)} that does not exist")
      if c == i:
        r.fail(f"nodes[{i}] is its own child (the node graph has a cycle)")
      if parent[c] >= 0:
        r.fail(f"nodes[{c}] has two parents (the node graph must be a forest)")
      parent[c] = i
  state = bytearray(n)  # 0 unseen, 1 on the current path, 2 done
  topo: list[int] = []
  for start in range(n):
    path, k = [], start
    while k >= 0 and state[k] == 0:
      state[k] = 1
      path.append(k)
      k = parent[k]
    if k >= 0 and state[k] == 1:
      r.fail(f"the node graph has a cycle through nodes[{k}]")
    for x in reversed(path):
      state[x] = 2
      topo.append(x)
  return parent, topo


def _read_primitive(r: _Reader, prim: dict, where: str, num_skin_joints: int | None):
  """(positions, triangles, joint indices, weights) of a triangle primitive (joints and weights
  None when unskinned), or None for points and lines."""
  mode = r.int_(prim.get("mode", 4), f"{where}.mode", 0, 6)
  if mode not in (4, 5, 6):
    return None
  attrs = r.dict_(prim.get("attributes", {}), f"{where}.attributes")
  if "POSITION" not in attrs:
    r.fail(f"{where} has no POSITION")
  _, _, _, count = r.accessor_info(attrs["POSITION"], types=("VEC3",))
  if count > MAX_VERTICES:
    r.fail(f"{where} has {count} vertices, over the limit of {MAX_VERTICES}")
  extensions = r.dict_(prim.get("extensions", {}), f"{where}.extensions")
  decoded = (_draco_decode(r, prim, where) if "KHR_draco_mesh_compression" in extensions
             else None)
  get = (lambda name, **kw: decoded[name]) if decoded is not None else (
      lambda name, **kw: r.accessor(attrs[name], **kw))
  pos = np.asarray(get("POSITION", types=("VEC3",)), np.float64)
  n = len(pos)
  if decoded is not None:
    idx = decoded["indices"]
  elif "indices" in prim:
    idx = r.accessor(prim["indices"], types=("SCALAR",),
                     ctypes=(5121, 5123, 5125)).reshape(-1).astype(np.int64)
  else:
    idx = np.arange(n, dtype=np.int64)
  if len(idx) and (idx.min() < 0 or idx.max() >= n):
    r.fail(f"{where} has indices out of range (max {int(idx.max())}, {n} vertices)")
  tri = _triangles(mode, idx)
  if num_skin_joints is None:
    return pos, tri, None, None
  jsets, wsets = [], []
  k = 0
  while f"JOINTS_{k}" in attrs and f"WEIGHTS_{k}" in attrs:
    a = get(f"JOINTS_{k}", types=("VEC4",), ctypes=(5121, 5123))
    b = get(f"WEIGHTS_{k}", types=("VEC4",), ctypes=(5121, 5123, 5126))
    a, b = np.asarray(a).astype(np.int64), np.asarray(b, np.float64)
    if a.shape != b.shape or len(a) != n:
      r.fail(f"{where} JOINTS_{k}/WEIGHTS_{k} do not match")
    if len(a) and (a.min() < 0 or a.max() >= num_skin_joints):
      r.fail(f"{where} JOINTS_{k} index past the skin's {num_skin_joints} joints")
    jsets.append(a)
    wsets.append(b)
    k += 1
  if not jsets:
    return pos, tri, np.zeros((n, 0), np.int64), np.zeros((n, 0))
  jj, ww = np.concatenate(jsets, 1), np.concatenate(wsets, 1)
  # Exporters write NaN for a vertex that no bone influences (0/0 normalisation): such a vertex
  # is unweighted, like one with all-zero weights.
  ww = np.where(np.isfinite(ww), ww, 0.0)
  if np.any(ww < -1e-6):
    r.fail(f"{where} has negative skin weights")
  return pos, tri, jj, np.maximum(ww, 0.0)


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

  Everything in the file is checked before it is used: a malformed, inconsistent or hostile file
  (sizes that no data backs, cycles, wrong types, references outside the file's folder...)
  raises `InputError` naming the file, in time linear in the file's size.
  """
  path = os.fspath(path)
  doc, buffers = _read_document(path)
  r = _Reader(path, doc, buffers)
  try:
    with np.errstate(all="ignore"):  # NaN/inf transforms are reported by the mesh checks
      return _read_gltf(r)
  except InputError:
    raise
  except (MemoryError, RecursionError) as e:
    r.fail(f"cannot be read ({type(e).__name__})")
  except (ArithmeticError, ValueError, TypeError, KeyError, IndexError, AttributeError,
          np.linalg.LinAlgError) as e:  # a check this reader lacks: still one line, no trace
    r.fail(f"malformed glTF ({type(e).__name__}: {_show(str(e), 80)})")


def _read_gltf(r: _Reader) -> GltfImport:
  doc = r.doc
  nodes = doc.get("nodes", [])
  if len(nodes) > MAX_NODES:
    r.fail(f"{len(nodes)} nodes, over the limit of {MAX_NODES}")
  for i, node in enumerate(nodes):
    r.dict_(node, f"nodes[{i}]")
  parent, topo = _node_graph(r, nodes)

  scenes = doc.get("scenes", [])
  if scenes:
    si = doc.get("scene", 0)
    if not _is_int(si) or not 0 <= si < len(scenes):
      r.fail(f"default scene {_show(si)} does not exist")
    scene = r.dict_(scenes[si], f"scenes[{si}]")
    roots = r.list_(scene.get("nodes", []), f"scenes[{si}].nodes")
    for n in roots:
      if not _is_int(n) or not 0 <= n < len(nodes):
        r.fail(f"the scene names nodes[{_show(n)}], which does not exist")
  else:
    roots = [i for i in range(len(nodes)) if parent[i] < 0]
  # The nodes drawn, in the order of an iterative walk from the scene roots that pops the last
  # pushed node first, so siblings are visited last to first: the reference conversions' order,
  # which decides whose weights a seam vertex shared by two parts keeps (the first).
  seen = bytearray(len(nodes))
  order = []
  stack = list(roots)
  while stack:
    i = stack.pop()
    if seen[i]:
      r.fail(f"nodes[{i}] is reached twice: the node graph has a cycle")
    seen[i] = 1
    order.append(i)
    stack.extend(nodes[i].get("children", []))
  instances = sum(1 for i in order if "mesh" in nodes[i])
  if instances > MAX_PRIMITIVES:
    r.fail(f"{instances} mesh nodes drawn, over the limit of {MAX_PRIMITIVES}")
  local = _local_matrices(nodes, r)
  world = np.empty_like(local)
  for i in topo:  # parents first
    p = parent[i]
    world[i] = local[i] if p < 0 else world[p] @ local[i]
  del local

  # Joints: the union over skins, in first-seen order.
  skins = doc.get("skins", [])
  joint_nodes: list[int] = []
  joint_index: dict[int, int] = {}
  skin_ibm = []
  for s, skin in enumerate(skins):
    skin = r.dict_(skin, f"skins[{s}]")
    js = r.list_(skin.get("joints", []), f"skins[{s}].joints")
    in_skin = set()
    for j in js:
      if not _is_int(j) or not 0 <= j < len(nodes):
        r.fail(f"skins[{s}] names nodes[{_show(j)}], which does not exist")
      if j in in_skin:
        r.fail(f"skins[{s}] names nodes[{j}] twice")
      in_skin.add(j)
    if "inverseBindMatrices" in skin:
      _, _, _, count = r.accessor_info(skin["inverseBindMatrices"], types=("MAT4",),
                                       ctypes=(5126,))
      if count < len(js):
        r.fail(f"skins[{s}] has {count} inverse bind matrices for {len(js)} joints")
      ibm = r.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    else:
      ibm = np.broadcast_to(np.eye(4), (len(js), 4, 4))
    skin_ibm.append((js, np.asarray(ibm, np.float64)))
    for j in js:
      if j not in joint_index:
        joint_index[j] = len(joint_nodes)
        joint_nodes.append(j)
  # The nearest ancestor of each node that is a joint (-1 for none), parents first: linear.
  joint_above = [-1] * len(nodes)
  for i in topo:
    p = parent[i]
    if p >= 0:
      joint_above[i] = p if p in joint_index else joint_above[p]

  # Every triangle primitive of every mesh node in the scene, read once.
  prims = []  # (node, skin, positions, triangles, joint indices, weights) per primitive
  read = {}
  total_vertices = 0
  for i in order:
    node = nodes[i]
    if "mesh" not in node:
      continue
    mesh = r.item("meshes", node["mesh"])
    skin_id = node.get("skin")
    if skin_id is not None and not (_is_int(skin_id) and 0 <= skin_id < len(skins)):
      r.fail(f"nodes[{i}] names skins[{_show(skin_id)}], which does not exist")
    for p, prim in enumerate(r.list_(mesh.get("primitives", []),
                                     f"meshes[{node['mesh']}].primitives")):
      where = f"meshes[{node['mesh']}].primitives[{p}]"
      key = (node["mesh"], p, skin_id)
      if key not in read:  # a mesh used by several nodes is read once
        read[key] = _read_primitive(r, r.dict_(prim, where), where,
                                    None if skin_id is None else len(skin_ibm[skin_id][0]))
      if read[key] is None:
        continue
      pos, tri, jj, ww = read[key]
      total_vertices += len(pos)
      if total_vertices > MAX_VERTICES:
        r.fail(f"more than {MAX_VERTICES} vertices, over the limit")
      if len(prims) >= MAX_PRIMITIVES:
        r.fail(f"more than {MAX_PRIMITIVES} primitives drawn, over the limit")
      prims.append((i, skin_id, pos, tri, jj, ww))
  if total_vertices * max(len(joint_nodes), 1) > MAX_WEIGHT_ENTRIES:
    r.fail(f"{total_vertices} vertices × {len(joint_nodes)} joints: too many skin weights "
           f"(over {MAX_WEIGHT_ENTRIES})")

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
    new = [k for k, j in enumerate(js) if j not in bind_world]
    if not new:
      continue
    if pose_is_bind:
      for k in new:
        bind_world[js[k]] = world[js[k]]
      continue
    try:
      inv = np.linalg.inv(ibm[new])
    except np.linalg.LinAlgError:
      r.fail(f"skins[{skin_id}] has a singular inverse bind matrix")
    for k, m in zip(new, inv):
      bind_world[js[k]] = world[i] @ m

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
        mats = skin_mats[skin_id]
        for lo in range(0, n, _SKIN_CHUNK):  # bounded temporaries (chunk × influences × 16)
          sl = slice(lo, lo + _SKIN_CHUNK)
          wc, jc, pc = ww[sl], jj[sl], pos[sl]
          total = wc.sum(1, keepdims=True)
          bound = total[:, 0] > 0
          wn = np.divide(wc, total, out=np.zeros_like(wc), where=total > 0)
          mv = np.einsum("vk,vkab->vab", wn, mats[jc])
          skinned = np.einsum("vab,vb->va", mv[:, :3, :], np.c_[pc, np.ones(len(pc))])
          at_node[sl] = np.where(bound[:, None], skinned, at_node[sl])
    else:
      # Rigid attachment to the nearest ancestor joint, as a renderer would move it, in the
      # joint's bind pose (a prop held in a hand stays in the hand).
      a = joint_above[i]
      m = m_world
      if a >= 0:
        w[:, joint_index[a]] = 1.0
        if a in bind_world:
          try:
            m = bind_world[a] @ np.linalg.inv(world[a]) @ m_world
          except np.linalg.LinAlgError:
            r.fail(f"nodes[{a}] has a singular transform")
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
      m = world[j]
    positions[joint_index[j]] = m[:3, 3]
  jparents = np.full(len(joint_nodes), -1, np.int64)
  for j in joint_nodes:
    a = joint_above[j]
    if a >= 0:
      jparents[joint_index[j]] = joint_index[a]
  # Unique joint names in linear time: a repeated name gets the first free "_k" suffix.
  names, used, next_k = [], set(), {}
  for j in joint_nodes:
    name = nodes[j].get("name")
    name = name if isinstance(name, str) and name else f"joint_{j}"
    if name in used:
      k = next_k.get(name, 1)
      while f"{name}_{k}" in used:
        k += 1
      next_k[name] = k + 1
      name = f"{name}_{k}"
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
  if not np.all(np.isfinite(g.joint_positions)):
    raise InputError(path, "joint positions contain NaN or infinity (a degenerate transform)")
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
  try:
    skeleton = rig_mod.Skeleton(g.joint_positions[keep], kept_parents,
                                tuple(g.joint_names[k] for k in keep))
  except InputError as e:
    raise InputError(path, e.problem) from None
  weights = w[:, keep]
  sums = weights.sum(1, keepdims=True)
  weights = np.divide(weights, sums, out=np.zeros_like(weights), where=sums > 0)
  report = {"dropped": [g.joint_names[j] for j in rep["dropped"]],
            "reparented": [(g.joint_names[c], g.joint_names[p]) for c, p in rep["reparented"]],
            "space": g.space}
  return mesh, rig_mod.Rig(skeleton, weights), report
