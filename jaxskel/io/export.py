"""Skeleton export: jaxskel's JSON, BVH (Blender, MotionBuilder...) and skinned binary glTF (GLB).

JSON (``jaxskel-skeleton/1``)::

    {"format": "jaxskel-skeleton/1", "joints": [[x, y, z], ...], "parents": [-1, 0, ...],
     "names": ["hips", ...], "root": 0, "confidence": [...]}      # confidence only if present

BVH: one ROOT with 6 channels, every other joint 3 rotation channels, an End Site at each leaf,
and one frame: the root's absolute position, then zeros, which is the rest pose in Blender's
importer (``zero_motion=True`` writes all zeros, the rest pose for three.js's BVHLoader).

GLB: the triangle mesh with area-weighted normals, one skin whose joint nodes mirror the parent
tree (translation only), inverse bind matrices, and the top-4 skin weights per vertex.  The files
are meant to give zero errors and zero warnings in the Khronos glTF validator.

Every writer goes through `jaxskel.io.atomic`, so a failure never leaves a half-written file;
every reader raises `InputError` with one line naming the file and the problem.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct

import numpy as np

from jaxskel.errors import InputError
from jaxskel.io import atomic
from jaxskel.io.rig import Rig, Skeleton, tree_problem, write_rig_info

SKELETON_FORMAT = "jaxskel-skeleton/1"
SKELETON_FORMATS = (".json", ".txt", ".glb", ".gltf")

# ---------------------------------------------------------------------------------------- JSON

_REQUIRED_KEYS = ("format", "joints", "parents", "names", "root")
_OPTIONAL_KEYS = ("confidence",)


def skeleton_to_dict(skeleton: Skeleton) -> dict:
  """The JSON document of a skeleton (plain Python floats, ints and strings)."""
  d = {
      "format": SKELETON_FORMAT,
      "joints": [[float(x), float(y), float(z)] for x, y, z in skeleton.joints],
      "parents": [int(p) for p in skeleton.parents],
      "names": list(skeleton.names),
      "root": int(skeleton.root),
  }
  if skeleton.confidence is not None:
    d["confidence"] = [float(c) for c in skeleton.confidence]
  return d


def format_skeleton_json(skeleton: Skeleton) -> str:
  """The JSON text: one key per line, one joint per line (diff- and eye-friendly)."""
  d = skeleton_to_dict(skeleton)
  dump = lambda v: json.dumps(v, ensure_ascii=False, allow_nan=False)
  lines = []
  for key, value in d.items():
    if key == "joints":
      rows = ",\n".join(f"    {dump(row)}" for row in value)
      lines.append(f'  "joints": [\n{rows}\n  ]')
    else:
      lines.append(f"  {dump(key)}: {dump(value)}")
  return "{\n" + ",\n".join(lines) + "\n}\n"


def write_skeleton_json(path: str | os.PathLike, skeleton: Skeleton) -> None:
  atomic.write_text(path, format_skeleton_json(skeleton))


def _is_int(v) -> bool:
  return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
  return isinstance(v, (int, float)) and not isinstance(v, bool)


def skeleton_from_dict(doc, *, path: str | os.PathLike | None = None) -> Skeleton:
  """Validates a JSON document (as parsed) and builds the `Skeleton`; `InputError` otherwise."""

  def fail(problem: str):
    raise InputError(path, problem)

  if not isinstance(doc, dict):
    fail(f"expected a JSON object with a {SKELETON_FORMAT!r} skeleton, got a "
         f"{type(doc).__name__ if doc is not None else 'null'}")
  tag = doc.get("format")
  if tag != SKELETON_FORMAT:
    fail(f"format tag {tag!r} is not {SKELETON_FORMAT!r}" if "format" in doc
         else f"no 'format' key (expected {SKELETON_FORMAT!r})")
  missing = [k for k in _REQUIRED_KEYS if k not in doc]
  if missing:
    fail(f"missing key {missing[0]!r}")
  unknown = sorted(k for k in doc if k not in _REQUIRED_KEYS + _OPTIONAL_KEYS)
  if unknown:
    fail(f"unknown key {unknown[0]!r} (expected {', '.join(_REQUIRED_KEYS + _OPTIONAL_KEYS)})")

  joints = doc["joints"]
  if not isinstance(joints, list):
    fail("'joints' is not a list")
  if not joints:
    fail("'joints' is empty: a skeleton needs at least one joint")
  for j, row in enumerate(joints):
    if not (isinstance(row, list) and len(row) == 3 and all(_is_number(v) for v in row)):
      fail(f"joints[{j}] is not a list of 3 numbers")
    if not all(math.isfinite(v) for v in row):
      fail(f"joints[{j}] has a NaN or infinite coordinate")
  num = len(joints)

  parents = doc["parents"]
  if not isinstance(parents, list) or not all(_is_int(p) for p in parents):
    fail("'parents' is not a list of integers")
  if len(parents) != num:
    fail(f"{len(parents)} parents for {num} joints")
  for j, p in enumerate(parents):
    if p < -1 or p >= num:
      fail(f"joint {j} has unknown parent index {p} (joints are 0..{num - 1}, -1 for the root)")
    if p == j:
      fail(f"joint {j} is its own parent (a cycle)")

  names = doc["names"]
  if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
    fail("'names' is not a list of strings")
  if len(names) != num:
    fail(f"{len(names)} names for {num} joints")
  empty = [j for j, n in enumerate(names) if not n.strip()]
  if empty:
    fail(f"joint {empty[0]} has an empty name")

  root = doc["root"]
  if not _is_int(root) or not 0 <= root < num:
    fail(f"'root' is {root!r}, not a joint index (0..{num - 1})")
  if parents[root] != -1:
    fail(f"'root' is joint {root} but its parent is {parents[root]} (the root's parent is -1)")
  others = [j for j, p in enumerate(parents) if p == -1 and j != root]
  if others:
    fail(f"joint {others[0]} also has parent -1, but 'root' is joint {root} (one root only)")
  problem = tree_problem(np.asarray(parents, np.int64), num, names)
  if problem:
    fail(problem.replace("#", "joint #"))

  confidence = doc.get("confidence")
  if confidence is not None:
    if not isinstance(confidence, list) or not all(_is_number(c) for c in confidence):
      fail("'confidence' is not a list of numbers")
    if len(confidence) != num:
      fail(f"{len(confidence)} confidence values for {num} joints")
    if not all(math.isfinite(c) for c in confidence):
      fail("'confidence' has a NaN or infinite value")
    confidence = np.asarray(confidence, np.float64)
  try:
    return Skeleton(np.asarray(joints, np.float64), np.asarray(parents, np.int64), tuple(names),
                    confidence)
  except InputError as e:  # a check above missed something: still name the file
    fail(e.problem)


def read_skeleton_json(path: str | os.PathLike) -> Skeleton:
  from jaxskel.io.rig import read_text_file

  text = read_text_file(path, kind="a skeleton JSON", encoding="utf-8-sig")

  def no_constants(name):
    raise ValueError(f"{name} is not allowed")

  try:
    doc = json.loads(text, parse_constant=no_constants)
  except json.JSONDecodeError as e:
    raise InputError(path, f"not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
  except (ValueError, RecursionError) as e:
    raise InputError(path, f"not valid JSON ({e})") from None
  return skeleton_from_dict(doc, path=path)


# ---------------------------------------------------------------------------------- dispatch


def read_skeleton(path: str | os.PathLike) -> Skeleton:
  """Reads a skeleton from jaxskel JSON, RigNet rig_info (.txt) or a skinned glTF/GLB."""
  path = os.fspath(path)
  ext = os.path.splitext(path)[1].lower()
  if ext == ".json":
    return read_skeleton_json(path)
  if ext == ".txt":
    from jaxskel.io.rig import read_rig_info

    return read_rig_info(path).skeleton
  if ext in (".glb", ".gltf"):
    return _read_gltf_skeleton(path)
  what = f"extension {ext!r}" if ext else "a file without an extension"
  raise InputError(path, f"unsupported skeleton {what}; supported: "
                   f"{', '.join(SKELETON_FORMATS)} (jaxskel JSON, rig_info text, glTF skin)")


def _read_gltf_skeleton(path: str) -> Skeleton:
  from jaxskel.io.gltf import read_gltf
  from jaxskel.io.rig import clean_forest

  g = read_gltf(path)
  if not g.joint_names:
    raise InputError(path, "has no skin: there is no skeleton to read")
  weighted = g.weights.sum(0) > 0 if g.weights.size else np.zeros(len(g.joint_names), bool)
  keep, parents, _ = clean_forest(g.joint_positions, g.joint_parents, weighted,
                                  drop_helpers=False, names=g.joint_names)
  new_index = np.full(len(parents), -1, np.int64)
  new_index[keep] = np.arange(len(keep))
  kept = np.where(parents[keep] >= 0, new_index[np.maximum(parents[keep], 0)], -1)
  try:
    return Skeleton(g.joint_positions[keep], kept, tuple(g.joint_names[k] for k in keep))
  except InputError as e:
    raise InputError(path, e.problem) from None


# ----------------------------------------------------------------------------------------- BVH

BVH_FRAME_TIME = "0.0333333"
_BVH_UNSAFE = re.compile(r"[\s{}]+")


def bvh_names(skeleton: Skeleton, name_prefix: str = "") -> list[str]:
  """Joint names as written to BVH: whitespace and braces become '_', made unique."""
  prefix = _BVH_UNSAFE.sub("_", name_prefix)
  out, used = [], set()
  for name in skeleton.names:
    base = prefix + (_BVH_UNSAFE.sub("_", name.strip()) or "joint")
    candidate, k = base, 2
    while candidate in used:
      candidate, k = f"{base}_{k}", k + 1
    used.add(candidate)
    out.append(candidate)
  return out


def _num(x: float) -> str:
  """Fixed-point (no exponent: some BVH readers choke on 1e-05), 10 decimals, trimmed."""
  s = f"{float(x):.10f}".rstrip("0")
  s = s + "0" if s.endswith(".") else s
  return "0.0" if s in ("-0.0", "0.0") else s


def _vec(v) -> str:
  return " ".join(_num(c) for c in v)


def _end_sites(skeleton: Skeleton, fraction: float) -> np.ndarray:
  """End Site offsets (J × 3; used at leaves): the parent→leaf direction continued by
  `fraction` of the bone length, else (zero-length bone, lone root) a short +y offset."""
  j = skeleton.joints
  p = skeleton.parents
  bone = np.where((p >= 0)[:, None], j - j[np.maximum(p, 0)], 0.0)
  length = np.linalg.norm(bone, axis=1)
  nonzero = length[(p >= 0) & (length > 0)]
  fallback = fraction * float(nonzero.mean()) if len(nonzero) else 0.1
  out = bone * fraction
  tiny = length <= 1e-12 * max(1.0, float(np.abs(j).max()))
  out[tiny] = [0.0, fallback, 0.0]
  return out


def format_bvh(skeleton: Skeleton, *, name_prefix: str = "", end_site_fraction: float = 0.5,
               zero_motion: bool = False) -> str:
  """BVH text of the skeleton in its rest pose (one frame).

  Args:
    name_prefix: prepended to every joint name (e.g. to tell two characters apart in one scene).
    end_site_fraction: End Site length as a fraction of the leaf's bone.
    zero_motion: write the frame as all zeros.  By default the root's position channels hold
      the root's absolute position, which is the rest pose for Blender's importer (it poses the
      root at channels − OFFSET; all zeros would move the skeleton to the origin on frame 1).
      three.js's BVHLoader instead adds the channels to the OFFSET, so it shows the rest pose
      with ``zero_motion=True`` (and the root displaced by its own position without it).
  """
  names = bvh_names(skeleton, name_prefix)
  j, p = skeleton.joints, skeleton.parents
  kids = [[] for _ in range(skeleton.num_joints)]
  for c, q in enumerate(p):
    if q >= 0:
      kids[q].append(c)
  ends = _end_sites(skeleton, end_site_fraction)
  lines = ["HIERARCHY"]
  # Iterative pre-order walk (deep chains must not hit Python's recursion limit).
  stack: list[tuple[str, int, int]] = [("open", skeleton.root, 0)]
  while stack:
    kind, k, depth = stack.pop()
    tab = "\t" * depth
    if kind == "close":
      lines.append(f"{tab}}}")
      continue
    offset = j[k] if p[k] < 0 else j[k] - j[p[k]]
    lines.append(f"{tab}{'ROOT' if p[k] < 0 else 'JOINT'} {names[k]}")
    lines.append(f"{tab}{{")
    lines.append(f"{tab}\tOFFSET {_vec(offset)}")
    if p[k] < 0:
      lines.append(f"{tab}\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
    else:
      lines.append(f"{tab}\tCHANNELS 3 Zrotation Xrotation Yrotation")
    if not kids[k]:
      lines += [f"{tab}\tEnd Site", f"{tab}\t{{", f"{tab}\t\tOFFSET {_vec(ends[k])}", f"{tab}\t}}"]
    stack.append(("close", k, depth))
    stack.extend(("open", c, depth + 1) for c in reversed(kids[k]))
  # Rotations are zero: the rest pose.  Root position: see `zero_motion`.
  root_position = [0.0, 0.0, 0.0] if zero_motion else j[skeleton.root]
  values = [_num(c) for c in root_position] + ["0.0"] * (3 + 3 * (skeleton.num_joints - 1))
  lines += ["MOTION", "Frames: 1", f"Frame Time: {BVH_FRAME_TIME}", " ".join(values)]
  return "\n".join(lines) + "\n"


def write_bvh(path: str | os.PathLike, skeleton: Skeleton, **kwargs) -> None:
  atomic.write_text(path, format_bvh(skeleton, **kwargs))


# ----------------------------------------------------------------------------------------- GLB

_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_MAX_UINT32_VERTICES = 2**32 - 1  # index 2^32 - 1 is the primitive-restart value
GENERATOR = "jaxskel skeleton export"


def _index_component(num_vertices: int) -> tuple[int, type]:
  """The smallest index type that avoids the primitive-restart value (65535 / 2^32 - 1)."""
  if num_vertices <= 65535:
    return _USHORT, np.uint16
  if num_vertices <= _MAX_UINT32_VERTICES:
    return _UINT, np.uint32
  raise InputError(None, f"{num_vertices} vertices: more than a glTF index can address "
                   f"({_MAX_UINT32_VERTICES})")


def vertex_normals(vertices: np.ndarray, faces: np.ndarray,
                   fallback=(0.0, 1.0, 0.0)) -> np.ndarray:
  """Area-weighted unit vertex normals (float64); `fallback` where a vertex has none."""
  v = np.asarray(vertices, np.float64)
  f = np.asarray(faces, np.int64)
  fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 × area × unit normal
  n = np.zeros_like(v)
  for c in range(3):
    n[:, c] = (np.bincount(f[:, 0], fn[:, c], len(v)) + np.bincount(f[:, 1], fn[:, c], len(v))
               + np.bincount(f[:, 2], fn[:, c], len(v)))
  length = np.linalg.norm(n, axis=1)
  scale = float(np.abs(v).max()) if len(v) else 1.0
  good = length > 1e-30 * max(scale, 1e-30) ** 2
  out = np.empty_like(n)
  out[good] = n[good] / length[good, None]
  out[~good] = np.asarray(fallback, np.float64) / np.linalg.norm(fallback)
  return out


def _seq_sum_f32(w: np.ndarray) -> np.ndarray:
  """Row sums accumulated in float32, left to right, as the glTF validator does."""
  s = np.zeros(len(w), np.float32)
  for k in range(w.shape[1]):
    s = (s.astype(np.float64) + w[:, k].astype(np.float64)).astype(np.float32)
  return s


def top4_weights(weights: np.ndarray, vertices: np.ndarray | None = None,
                 joints: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
  """(joint indices N × 4 int64, weights N × 4 float32) of the 4 largest weights per vertex,
  renormalised to sum to 1 in float32 (within the validator's tolerance); unused slots hold
  joint 0 with weight 0.  Rows without any positive weight are bound to the nearest joint
  (needs `vertices` and `joints`)."""
  w = np.asarray(weights, np.float64)
  n, num_joints = w.shape
  k = min(4, num_joints)
  idx = np.zeros((n, 4), np.int64)
  val = np.zeros((n, 4), np.float64)
  chunk = max(1, (1 << 22) // max(num_joints, 1))
  for s in range(0, n, chunk):
    block = w[s:s + chunk]
    if num_joints > k:
      part = np.argpartition(-block, k - 1, axis=1)[:, :k]
    else:
      part = np.broadcast_to(np.arange(num_joints), (len(block), num_joints))
    pv = np.take_along_axis(block, part, 1)
    # Largest first, ties by joint index (so the order does not depend on argpartition).
    by_index = np.argsort(part, axis=1, kind="stable")
    part, pv = np.take_along_axis(part, by_index, 1), np.take_along_axis(pv, by_index, 1)
    order = np.argsort(-pv, axis=1, kind="stable")
    idx[s:s + chunk, :k] = np.take_along_axis(part, order, 1)
    val[s:s + chunk, :k] = np.take_along_axis(pv, order, 1)
  empty = ~(val[:, 0] > 0)
  if empty.any():
    if vertices is None or joints is None:
      raise InputError(None, f"{int(empty.sum())} vertices have no positive skin weight")
    idx[empty] = 0
    val[empty] = 0.0
    idx[empty, 0] = nearest_joint(np.asarray(vertices)[empty], joints)
    val[empty, 0] = 1.0
  # Scale each row by its largest weight first, so that huge weights cannot overflow the sum.
  val /= val[:, :1]
  w32 = (val / val.sum(1, keepdims=True)).astype(np.float32)
  # Keep the sum at 1 in float32: give the largest slot the remainder, then nudge by ulps.
  w32[:, 0] = (1.0 - w32[:, 1:].astype(np.float64).sum(1)).astype(np.float32)
  for _ in range(8):
    err = _seq_sum_f32(w32).astype(np.float64) - 1.0
    bad = np.abs(err) > 1.5e-7  # the validator allows 2e-7 per non-zero weight
    if not bad.any():
      break
    w32[bad, 0] = np.nextafter(w32[bad, 0], np.where(err[bad] > 0, -np.inf, np.inf)
                               ).astype(np.float32)
  # A weight that underflowed to zero must not keep a non-zero joint index (validator warning).
  idx[w32 == 0] = 0
  return idx, w32


def nearest_joint(vertices: np.ndarray, joints: np.ndarray) -> np.ndarray:
  """Index of the nearest joint (Euclidean) for each vertex."""
  from scipy.spatial import cKDTree

  _, nearest = cKDTree(np.asarray(joints, np.float64)).query(np.asarray(vertices, np.float64))
  return np.asarray(nearest, np.int64)


def _check_mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
  v = np.asarray(vertices)
  if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
    raise InputError(None, f"vertices must be an N × 3 array with N ≥ 1, got shape {v.shape}")
  if not np.issubdtype(v.dtype, np.number) or np.iscomplexobj(v):
    raise InputError(None, "vertices are not real numbers")
  v = v.astype(np.float64)
  bad = ~np.all(np.isfinite(v), axis=1)
  if bad.any():
    raise InputError(None, f"{int(bad.sum())} vertices have NaN or infinite coordinates "
                     f"(first: vertex {int(np.flatnonzero(bad)[0])})")
  if np.abs(v).max() > np.finfo(np.float32).max:
    raise InputError(None, "vertex coordinates exceed the float32 range of glTF")
  _index_component(len(v))
  f = np.asarray(faces)
  if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
    raise InputError(None, f"faces must be an M × 3 array of triangles with M ≥ 1, "
                     f"got shape {f.shape}")
  if not np.issubdtype(f.dtype, np.integer):
    raise InputError(None, "face indices are not integers")
  f = f.astype(np.int64)
  if f.min() < 0 or f.max() >= len(v):
    raise InputError(None, f"face index out of range (indices {f.min()}..{f.max()}, "
                     f"{len(v)} vertices)")
  return v, f


def _check_weights(weights, num_vertices: int, num_joints: int) -> np.ndarray:
  w = np.asarray(weights)
  if w.shape != (num_vertices, num_joints):
    raise InputError(None, f"skin weights of shape {w.shape}, expected "
                     f"({num_vertices}, {num_joints}) (vertices × joints)")
  if not np.issubdtype(w.dtype, np.number) or np.iscomplexobj(w):
    raise InputError(None, "skin weights are not real numbers")
  w = w.astype(np.float64)
  if not np.all(np.isfinite(w)):
    raise InputError(None, "skin weights contain NaN or infinity")
  if (w < 0).any():
    raise InputError(None, "skin weights contain negative values")
  return w


class _BinBuilder:
  """Accumulates buffer views (4-byte aligned) and accessors."""

  def __init__(self):
    self.chunks: list[bytes] = []
    self.length = 0
    self.views: list[dict] = []
    self.accessors: list[dict] = []

  def view(self, data: bytes, target: int | None) -> int:
    v = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
    if target is not None:
      v["target"] = target
    self.chunks.append(data)
    self.length += len(data)
    pad = -self.length % 4
    if pad:
      self.chunks.append(b"\x00" * pad)
      self.length += pad
    self.views.append(v)
    return len(self.views) - 1

  def accessor(self, array: np.ndarray, component: int, kind: str, target: int | None,
               bounds: bool = False) -> int:
    data = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False)
    acc = {"bufferView": self.view(data.tobytes(), target), "componentType": component,
           "count": int(len(array)), "type": kind}
    if bounds:
      acc["min"] = [float(x) for x in array.min(0)]
      acc["max"] = [float(x) for x in array.max(0)]
    self.accessors.append(acc)
    return len(self.accessors) - 1


def _encode_glb(doc: dict, binary: bytes) -> bytes:
  """GLB container: 12-byte header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
  js = json.dumps(doc, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()
  js += b" " * (-len(js) % 4)
  binary += b"\x00" * (-len(binary) % 4)
  total = 12 + 8 + len(js) + (8 + len(binary) if binary else 0)
  if total >= 2**32:
    raise InputError(None, f"the GLB would be {total} bytes, over the format's 4 GiB limit")
  out = [struct.pack("<III", 0x46546C67, 2, total), struct.pack("<II", len(js), 0x4E4F534A), js]
  if binary:
    out += [struct.pack("<II", len(binary), 0x004E4942), binary]
  return b"".join(out)


def glb_bytes(vertices: np.ndarray, faces: np.ndarray, skeleton: Skeleton,
              weights: np.ndarray | None, *, mesh_name: str = "mesh") -> bytes:
  """A binary glTF 2.0 file: the triangle mesh skinned to `skeleton`.

  Args:
    vertices: N × 3, faces: M × 3 (0-based) — in the same frame as the skeleton's joints.
    weights: dense N × J skin weights, or None to bind every vertex rigidly to its nearest
      joint.  Only the 4 largest per vertex are kept (renormalised); a vertex with no positive
      weight is bound to its nearest joint.
  """
  if not isinstance(skeleton, Skeleton):
    raise InputError(None, f"expected a Skeleton, got {type(skeleton).__name__}")
  v, f = _check_mesh_arrays(vertices, faces)
  num_joints = skeleton.num_joints
  if num_joints > 65536:
    raise InputError(None, f"{num_joints} joints: more than glTF JOINTS_0 can index (65536)")
  if weights is None:
    w_idx = np.zeros((len(v), 4), np.int64)
    w_idx[:, 0] = nearest_joint(v, skeleton.joints)
    w_val = np.zeros((len(v), 4), np.float32)
    w_val[:, 0] = 1.0
  else:
    w = _check_weights(weights, len(v), num_joints)
    w_idx, w_val = top4_weights(w, v, skeleton.joints)

  pos = v.astype(np.float32)
  normals = vertex_normals(v, f).astype(np.float32)
  icomp, itype = _index_component(len(v))
  jcomp, jtype = (_UBYTE, np.uint8) if num_joints <= 256 else (_USHORT, np.uint16)
  world = skeleton.joints
  ibm = np.zeros((num_joints, 16), np.float32)
  ibm[:, [0, 5, 10, 15]] = 1.0
  ibm[:, 12:15] = -world  # column-major: the translation is the 4th column

  b = _BinBuilder()
  a_pos = b.accessor(pos, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)
  a_nrm = b.accessor(normals, _FLOAT, "VEC3", _ARRAY_BUFFER)
  a_jnt = b.accessor(w_idx.astype(jtype), jcomp, "VEC4", _ARRAY_BUFFER)
  a_wgt = b.accessor(w_val, _FLOAT, "VEC4", _ARRAY_BUFFER)
  a_idx = b.accessor(f.reshape(-1).astype(itype), icomp, "SCALAR", _ELEMENT_ARRAY_BUFFER)
  a_ibm = b.accessor(ibm, _FLOAT, "MAT4", None)

  # Nodes 0..J-1 are the joints (node j = joint j), node J the skinned mesh.
  nodes = []
  for j in range(num_joints):
    p = skeleton.parents[j]
    local = world[j] - world[p] if p >= 0 else world[j]
    node = {"name": skeleton.names[j]}
    if np.any(local != 0):
      node["translation"] = [float(x) for x in local]
    kids = [int(c) for c in skeleton.children(j)]
    if kids:
      node["children"] = kids
    nodes.append(node)
  mesh_node = num_joints
  nodes.append({"name": mesh_name, "mesh": 0, "skin": 0})

  doc = {
      "asset": {"version": "2.0", "generator": GENERATOR},
      "scene": 0,
      "scenes": [{"name": mesh_name, "nodes": [mesh_node, int(skeleton.root)]}],
      "nodes": nodes,
      "meshes": [{"name": mesh_name, "primitives": [{
          "attributes": {"POSITION": a_pos, "NORMAL": a_nrm, "JOINTS_0": a_jnt,
                         "WEIGHTS_0": a_wgt},
          "indices": a_idx, "mode": 4}]}],
      "skins": [{"name": "skeleton", "inverseBindMatrices": a_ibm,
                 "joints": list(range(num_joints)), "skeleton": int(skeleton.root)}],
      "accessors": b.accessors,
      "bufferViews": b.views,
      "buffers": [{"byteLength": b.length}],
  }
  return _encode_glb(doc, b"".join(b.chunks))


def write_glb(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              skeleton: Skeleton, weights: np.ndarray | None, *, mesh_name: str = "mesh") -> None:
  try:
    data = glb_bytes(vertices, faces, skeleton, weights, mesh_name=mesh_name)
  except InputError as e:
    raise InputError(path, e.problem) from None
  atomic.write_bytes(path, data)


OUTPUT_FORMATS = (".glb", ".json", ".txt", ".bvh")


def write_skeleton(skeleton: Skeleton, path: str | os.PathLike, *, mesh=None,
                   weights: np.ndarray | None = None) -> None:
  """Writes `skeleton` in the format named by the extension: ``.json`` (joints and tree),
  ``.bvh`` (rest pose), ``.txt`` (RigNet rig_info with skin weights) or ``.glb`` (the mesh,
  rigged and skinned).  The last two need `mesh` and its (V, J) skin `weights`, as given: this
  writer computes none (`jaxskel.rigging.save_skeleton` binds, then calls it).  Written
  atomically."""
  path = os.fspath(path)
  ext = os.path.splitext(path)[1].lower()
  if ext not in OUTPUT_FORMATS:
    raise InputError(path, f"unsupported output format {ext or '(none)'!r}; supported: "
                     f"{', '.join(OUTPUT_FORMATS)}")
  if ext == ".json":
    return write_skeleton_json(path, skeleton)
  if ext == ".bvh":
    return write_bvh(path, skeleton)
  if mesh is None:
    raise InputError(path, f"{ext} output needs the mesh (skin weights)")
  if weights is None:
    raise ValueError(f"{ext} output needs the skin weights (a (V, J) array)")
  w = np.asarray(weights)
  if ext == ".txt":
    write_rig_info(path, Rig(skeleton, w))
  else:
    write_glb(path, mesh.vertices, mesh.faces, skeleton, w)
