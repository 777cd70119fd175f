"""A small, strict glTF 2.0 reader (``.gltf`` with external or embedded buffers, and ``.glb``).

It flattens the scene graph (node matrices or TRS), merges every triangle primitive (modes 4, 5
and 6; points and lines are skipped; Draco-compressed primitives are decoded with DracoPy), and
imports skins: the mesh and the joints in the bind pose (see `read_gltf`), the joint tree (the
nearest ancestor node that is a joint), and per-vertex weights from every JOINTS_n/WEIGHTS_n set.
Unskinned meshes that hang below a joint node are bound rigidly to that joint, as a renderer
would move them.  This module reads only: the welded mesh and cleaned one-tree `Rig` that a
skinned file converts to are `jaxskel.io.rigged.import_rig`'s.

The bind-pose rule is that of the reference conversions in ``shared/data/real-dev`` and
``shared/data/train-artist``, which the tests reproduce.  Only numpy (and DracoPy) are used, so
that every error can be named: a file that breaks the format raises `InputError` with the path
and the problem.

The reader assumes hostile input (tests/test_gltf_hostile.py): the file layer
(`jaxskel.io.gltf_document`: container, buffers, accessors, Draco) reads external buffers and
images only as regular files inside the glTF file's own folder (after percent-decoding, ``..``
and symlinks), up to ``byteLength``; every declared size, offset, index and type is checked
before anything is allocated (limits below and there); the node graph is checked for cycles;
all walks are iterative and linear (10^5-joint chains); anything else left over becomes a
one-line `InputError` too, never a traceback.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from jaxskel.errors import InputError
from jaxskel.io.gltf_document import Reader, draco_decode, is_int, is_number, read_document, show

# The node pose counts as the bind pose when every joint's skinning matrix agrees with the first
# within this (relative) tolerance: true bind poses agree to ~1e-4 (float32 round-off in
# FBX2glTF exports), animation frames stored as the rest pose differ by 1e-2 or more.
POSE_TOLERANCE = 1e-3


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
# The file-level limits (accessor count, buffer size) are in `jaxskel.io.gltf_document`.
MAX_VERTICES = 1 << 24           # POSITION elements of all primitives together
MAX_WEIGHT_ENTRIES = 1 << 25     # vertices × joints of the dense weight matrix (256 MiB)
MAX_NODES = 1 << 17
MAX_PRIMITIVES = 1 << 16         # triangle primitives drawn (instances included)
_SKIN_CHUNK = 1 << 16            # vertices skinned at a time (bounded temporaries)


def _numbers(r, value, n: int, what: str) -> list:
  if not isinstance(value, list) or len(value) != n or not all(is_number(x) for x in value):
    if r is None:
      raise ValueError(what)
    r.fail(f"{what} is not a list of {n} numbers")
  return value


def _local_matrices(nodes: list, r: Reader | None = None) -> np.ndarray:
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


def _node_graph(r: Reader, nodes: list) -> tuple[list[int], list[int]]:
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
      if not is_int(c) or not 0 <= c < n:
        r.fail(f"nodes[{i}] has a child {show(c)} that does not exist")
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


def _read_primitive(r: Reader, prim: dict, where: str, num_skin_joints: int | None):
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
  decoded = (draco_decode(r, prim, where) if "KHR_draco_mesh_compression" in extensions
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
  doc, buffers = read_document(path)
  r = Reader(path, doc, buffers)
  try:
    with np.errstate(all="ignore"):  # NaN/inf transforms are reported by the mesh checks
      return _read_gltf(r)
  except InputError:
    raise
  except (MemoryError, RecursionError) as e:
    r.fail(f"cannot be read ({type(e).__name__})")
  except (ArithmeticError, ValueError, TypeError, KeyError, IndexError, AttributeError,
          np.linalg.LinAlgError) as e:  # a check this reader lacks: still one line, no trace
    r.fail(f"malformed glTF ({type(e).__name__}: {show(str(e), 80)})")


def _read_gltf(r: Reader) -> GltfImport:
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
    if not is_int(si) or not 0 <= si < len(scenes):
      r.fail(f"default scene {show(si)} does not exist")
    scene = r.dict_(scenes[si], f"scenes[{si}]")
    roots = r.list_(scene.get("nodes", []), f"scenes[{si}].nodes")
    for n in roots:
      if not is_int(n) or not 0 <= n < len(nodes):
        r.fail(f"the scene names nodes[{show(n)}], which does not exist")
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
      if not is_int(j) or not 0 <= j < len(nodes):
        r.fail(f"skins[{s}] names nodes[{show(j)}], which does not exist")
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
    if skin_id is not None and not (is_int(skin_id) and 0 <= skin_id < len(skins)):
      r.fail(f"nodes[{i}] names skins[{show(skin_id)}], which does not exist")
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
