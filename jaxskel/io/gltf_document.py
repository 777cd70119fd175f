"""The file layer of the glTF reader (`jaxskel.io.gltf`): the container and its checks.

It reads a ``.gltf`` (JSON) or ``.glb`` (binary container), its buffers (the GLB binary chunk,
data URIs, or external files that must be regular files inside the glTF file's own folder,
read only up to ``byteLength``), and gives checked access to the JSON document (`Reader`:
objects, arrays, integers in range, buffer views and accessors, sparse and normalised ones
included) and to Draco-compressed primitives (`draco_decode`).  Every declared size, offset,
index and type is checked before anything is allocated; a problem raises a one-line
`InputError` naming the file.  The scene graph, skins and poses are `jaxskel.io.gltf`'s.
"""

from __future__ import annotations

import base64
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

# Declared sizes are checked against these before anything is allocated (a hostile file can
# declare any count; the scene-level limits are in `jaxskel.io.gltf`).
MAX_ACCESSOR_COUNT = 1 << 26     # elements of one accessor
MAX_BUFFER_BYTES = 1 << 32       # byteLength of one buffer
# An accessor without a bufferView (zeros, or a sparse one) is not backed by bytes: it may
# declare at most this many bytes per byte of the file's buffers (plus a small allowance).
_UNBACKED_FACTOR, _UNBACKED_ALLOWANCE = 16, 1 << 20


def show(value, limit: int = 60) -> str:
  """A short, one-line, recursion-free rendering of a JSON value for an error message."""
  if isinstance(value, bool) or value is None or isinstance(value, (int, float)):
    text = repr(value)
  elif isinstance(value, str):
    text = repr(value)
  else:
    return f"a JSON {'array' if isinstance(value, list) else 'object'}"
  return text if len(text) <= limit else text[: limit - 3] + "..."


def is_int(value) -> bool:
  return isinstance(value, int) and not isinstance(value, bool)


def is_number(value) -> bool:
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
    raise InputError(path, f"{what} URI {show(uri)} contains a NUL character")
  parts = urllib.parse.urlsplit(uri)
  if parts.scheme or parts.netloc:
    raise InputError(path, f"{what} URI {show(uri)} is not a relative file reference "
                     "(only files beside the glTF file and data: URIs are read)")
  rel = urllib.parse.unquote(parts.path)
  if not rel or "\x00" in rel or os.path.isabs(rel):
    raise InputError(path, f"{what} URI {show(uri)} is not a relative file reference")
  base = os.path.realpath(os.path.dirname(os.path.abspath(path)))
  target = os.path.realpath(os.path.join(base, rel))
  if target == base or os.path.commonpath([base, target]) != base:
    raise InputError(path, f"{what} URI {show(uri)} points outside the glTF file's folder")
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


def read_document(path: str) -> tuple[dict, list[bytes]]:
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
    raise InputError(path, f"asset.version is not a string ({show(version)})")
  if not version.startswith("2"):
    raise InputError(path, f"glTF version {show(version)} (only 2.0 is supported)")
  required = doc.get("extensionsRequired", [])
  if not isinstance(required, list) or not all(isinstance(e, str) for e in required):
    raise InputError(path, "extensionsRequired is not a list of extension names")
  for ext in required:
    if ext in _SUPPORTED_EXTENSIONS or ext.startswith(_IGNORABLE_EXTENSION_PREFIXES):
      continue
    raise InputError(path, f"requires the extension {show(ext)} (not supported)")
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
    if not is_int(nbytes) or not 0 <= nbytes <= MAX_BUFFER_BYTES:
      raise InputError(path, f"{what} has an invalid byteLength {show(nbytes)}")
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
        raise InputError(path, f"{what} URI {show(uri)}: {e.problem}") from None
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
      raise InputError(path, f"images[{i}] URI {show(uri)} is not a regular file")
  return doc, buffers


class Reader:

  def __init__(self, path: str, doc: dict, buffers: list[bytes]):
    self.path, self.doc, self.buffers = path, doc, buffers
    self.buffer_bytes = sum(len(b) for b in buffers)

  def fail(self, problem: str):
    raise InputError(self.path, problem)

  def int_(self, value, what: str, lo: int = 0, hi: int | None = None) -> int:
    if not is_int(value):
      self.fail(f"{what} is not an integer ({show(value)})")
    if value < lo or (hi is not None and value > hi):
      self.fail(f"{what} = {show(value)} is out of range")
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
    if not is_int(index) or not 0 <= index < len(items):
      self.fail(f"reference to {kind}[{show(index)}], which does not exist")
    return self.dict_(items[index], f"{kind}[{index}]")

  def view(self, view_index) -> tuple[dict, bytes, int, int]:
    """A checked bufferView: (view, its buffer, byteOffset, byteLength)."""
    view = self.item("bufferViews", view_index)
    where = f"bufferViews[{view_index}]"
    b = view.get("buffer")
    if not is_int(b) or not 0 <= b < len(self.buffers):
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
    if not is_int(ctype) or ctype not in _COMPONENTS:
      self.fail(f"{where} has unknown componentType {show(ctype)}")
    width = _TYPE_SIZE.get(acc.get("type")) if isinstance(acc.get("type"), str) else None
    if width is None:
      self.fail(f"{where} has unknown type {show(acc.get('type'))}")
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
      if not is_int(itype) or itype not in (5121, 5123, 5125):
        self.fail(f"{where}.sparse.indices has an invalid componentType {show(itype)}")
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


def draco_decode(r: Reader, prim: dict, where: str) -> dict:
  """A KHR_draco_mesh_compression primitive, decoded: {"indices": (3F,), NAME: array} for each
  attribute of the extension's ``attributes`` (glTF name -> Draco attribute id).  The glTF
  accessors describe the decoded data (count, componentType, normalized)."""
  ext = prim["extensions"]["KHR_draco_mesh_compression"]
  if not isinstance(ext, dict) or not isinstance(ext.get("attributes"), dict):
    r.fail(f"{where} has a malformed KHR_draco_mesh_compression extension")
  attrs = prim.get("attributes", {})
  expected = {}
  for name, uid in ext["attributes"].items():
    r.int_(uid, f"{where} Draco attribute id of {show(name)}")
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
      r.fail(f"{where}: the Draco data has no attribute {uid} for {show(name)}")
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
