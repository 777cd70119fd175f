"""Skeletons and rigs as plain arrays, and RigNet's ``rig_info`` text format.

A `Skeleton` is joint positions, a parent index per joint (-1 for the root) and names, optionally
a confidence per joint.  A `Rig` is a skeleton plus dense per-vertex skin weights (N × J, rows sum
to 1 where a vertex is weighted at all).

rig_info (RigNet, Xu et al. 2020)::

    joints NAME x y z          one per joint
    root NAME                  exactly one
    hier PARENT CHILD          one per non-root joint
    skin VID JOINT W JOINT W   optional, one per weighted vertex (VID is the 0-based vertex index)
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Sequence

import numpy as np

from jaxskel.errors import InputError
from jaxskel.io import atomic


@dataclasses.dataclass(frozen=True, eq=False)
class Skeleton:
  """Joints (J × 3, float64), parents (J,, int64, -1 at the root), names, optional confidence."""

  joints: np.ndarray
  parents: np.ndarray
  names: tuple[str, ...]
  confidence: np.ndarray | None = None

  def __post_init__(self):
    joints = np.asarray(self.joints, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
    names = tuple(str(n) for n in self.names) if self.names is not None else ()
    if not names:
      names = tuple(f"joint_{i}" for i in range(len(joints)))
    object.__setattr__(self, "joints", joints)
    object.__setattr__(self, "parents", parents)
    object.__setattr__(self, "names", names)
    if self.confidence is not None:
      object.__setattr__(self, "confidence", np.asarray(self.confidence, np.float64).reshape(-1))
    problem = tree_problem(parents, len(joints), names)
    if problem:
      raise InputError(None, f"invalid skeleton: {problem}")
    if not np.all(np.isfinite(joints)):
      raise InputError(None, "invalid skeleton: joint positions contain NaN or infinity")
    if self.confidence is not None and len(self.confidence) != len(joints):
      raise InputError(None, "invalid skeleton: confidence length differs from the joint count")

  @property
  def num_joints(self) -> int:
    return len(self.joints)

  @property
  def root(self) -> int:
    return int(np.flatnonzero(self.parents < 0)[0])

  @property
  def bones(self) -> np.ndarray:
    """(J-1) × 2 array of (parent, child) joint indices."""
    child = np.flatnonzero(self.parents >= 0)
    return np.stack([self.parents[child], child], axis=1)

  def children(self, j: int) -> np.ndarray:
    return np.flatnonzero(self.parents == j)

  def depth_first_order(self) -> np.ndarray:
    """Joint indices in pre-order from the root, children in index order."""
    kids = [[] for _ in range(self.num_joints)]
    for c, p in enumerate(self.parents):
      if p >= 0:
        kids[p].append(c)
    order, stack = [], [self.root]
    while stack:
      j = stack.pop()
      order.append(j)
      stack.extend(reversed(kids[j]))
    return np.asarray(order, dtype=np.int64)

  def transformed(self, matrix: np.ndarray) -> "Skeleton":
    """The same skeleton with joints mapped by a 4 × 4 affine matrix."""
    m = np.asarray(matrix, np.float64)
    return dataclasses.replace(self, joints=self.joints @ m[:3, :3].T + m[:3, 3])

  def index(self, name: str) -> int:
    return self.names.index(name)


@dataclasses.dataclass(frozen=True, eq=False)
class Rig:
  """A skeleton with optional dense skin weights (num_vertices × num_joints, float64)."""

  skeleton: Skeleton
  weights: np.ndarray | None = None

  def __post_init__(self):
    if self.weights is not None:
      w = np.asarray(self.weights, dtype=np.float64)
      if w.ndim != 2 or w.shape[1] != self.skeleton.num_joints:
        raise InputError(None, f"skin weights of shape {w.shape} do not match "
                         f"{self.skeleton.num_joints} joints")
      object.__setattr__(self, "weights", w)


def tree_problem(parents: np.ndarray, num_joints: int, names: Sequence[str] | None = None) -> str:
  """Empty string when `parents` describes one tree over `num_joints` joints, else the problem."""
  parents = np.asarray(parents)
  label = (lambda j: repr(names[j])) if names else (lambda j: f"#{j}")
  if num_joints == 0:
    return "no joints"
  if len(parents) != num_joints:
    return f"{len(parents)} parent entries for {num_joints} joints"
  if names is not None and len(names) != num_joints:
    return f"{len(names)} names for {num_joints} joints"
  if names is not None and len(set(names)) != len(names):
    seen = set()
    dup = next(n for n in names if n in seen or seen.add(n))  # linear: the first repeat
    return f"joint name {dup!r} is used twice"
  bad = np.flatnonzero((parents < -1) | (parents >= num_joints))
  if len(bad):
    return f"joint {label(int(bad[0]))} has parent index {int(parents[bad[0]])} out of range"
  roots = np.flatnonzero(parents < 0)
  if len(roots) != 1:
    return (f"{len(roots)} roots ({', '.join(label(int(r)) for r in roots[:5])})" if len(roots)
            else "no root (every joint has a parent, so the hierarchy has a cycle)")
  # Every joint must reach the root; walking up at most J steps.
  state = np.zeros(num_joints, np.int8)  # 0 unknown, 1 on current path, 2 reaches root
  state[roots[0]] = 2
  for start in range(num_joints):
    path, j = [], start
    while state[j] == 0:
      state[j] = 1
      path.append(j)
      j = int(parents[j])
    if state[j] == 1:
      return f"the hierarchy has a cycle through joint {label(j)}"
    for k in path:
      state[k] = 2
  return ""


# ----------------------------------------------------------------------------------- rig_info


_NAME_SAFE = re.compile(r"\s+")


def _safe_name(name: str) -> str:
  return _NAME_SAFE.sub("_", name.strip()) or "joint"


def format_rig_info(rig: Rig | Skeleton, *, weight_threshold: float = 0.0, decimals: int = 8) -> str:
  """rig_info text for a rig (skin lines only when it has weights)."""
  if isinstance(rig, Skeleton):
    rig = Rig(rig)
  sk = rig.skeleton
  names = [_safe_name(n) for n in sk.names]
  if len(set(names)) != len(names):
    raise InputError(None, "joint names are not unique once whitespace is replaced by '_'")
  order = sk.depth_first_order()
  lines = []
  for j in order:
    x, y, z = sk.joints[j]
    lines.append(f"joints {names[j]} {x:.{decimals}g} {y:.{decimals}g} {z:.{decimals}g}")
  lines.append(f"root {names[sk.root]}")
  for j in order:
    if sk.parents[j] >= 0:
      lines.append(f"hier {names[sk.parents[j]]} {names[j]}")
  if rig.weights is not None:
    for v, row in enumerate(rig.weights):
      idx = np.flatnonzero(row > weight_threshold)
      if len(idx) == 0:
        continue
      idx = idx[np.argsort(-row[idx], kind="stable")]
      total = row[idx].sum()
      parts = " ".join(f"{names[j]} {row[j] / total:.6g}" for j in idx)
      lines.append(f"skin {v} {parts}")
  return "\n".join(lines) + "\n"


def write_rig_info(path: str | os.PathLike, rig: Rig | Skeleton, **kwargs) -> None:
  atomic.write_text(path, format_rig_info(rig, **kwargs))


MAX_UNSKINNED_VERTICES = 1 << 16  # vertices a rig_info file may leave without a skin line
MAX_WEIGHT_ENTRIES = 1 << 28  # dense N × J weights (2 GiB of float64)


def parse_rig_info(text: str, *, path: str | os.PathLike | None = None,
                   num_vertices: int | None = None) -> Rig:
  """Parses rig_info text.  Raises `InputError` naming the line for anything malformed."""
  names: list[str] = []
  positions: list[tuple[float, float, float]] = []
  index: dict[str, int] = {}
  root: str | None = None
  hier: list[tuple[str, str, int]] = []
  skin: list[tuple[int, list[tuple[str, float]], int]] = []

  def fail(lineno: int, problem: str):
    raise InputError(path, f"line {lineno}: {problem}")

  for lineno, raw in enumerate(text.splitlines(), 1):
    tok = raw.split()
    if not tok or tok[0].startswith("#"):
      continue
    kind = tok[0]
    if kind == "joints":
      if len(tok) != 5:
        fail(lineno, "expected 'joints NAME x y z'")
      try:
        xyz = tuple(float(t) for t in tok[2:5])
      except ValueError:
        fail(lineno, f"joint {tok[1]!r} has a non-numeric coordinate")
      if not all(np.isfinite(xyz)):
        fail(lineno, f"joint {tok[1]!r} has a NaN or infinite coordinate")
      if tok[1] in index:
        fail(lineno, f"joint {tok[1]!r} is defined twice")
      index[tok[1]] = len(names)
      names.append(tok[1])
      positions.append(xyz)
    elif kind == "root":
      if len(tok) != 2:
        fail(lineno, "expected 'root NAME'")
      if root is not None:
        fail(lineno, "a second 'root' line")
      root = tok[1]
    elif kind == "hier":
      if len(tok) != 3:
        fail(lineno, "expected 'hier PARENT CHILD'")
      hier.append((tok[1], tok[2], lineno))
    elif kind == "skin":
      if len(tok) < 4 or len(tok) % 2:
        fail(lineno, "expected 'skin VID JOINT WEIGHT [JOINT WEIGHT ...]'")
      try:
        vid = int(tok[1])
        pairs = [(tok[i], float(tok[i + 1])) for i in range(2, len(tok), 2)]
      except ValueError:
        fail(lineno, "non-numeric vertex index or weight")
      if vid < 0:
        fail(lineno, f"negative vertex index {vid}")
      if any(not np.isfinite(w) or w < 0 for _, w in pairs):
        fail(lineno, "negative, NaN or infinite skin weight")
      skin.append((vid, pairs, lineno))
    else:
      fail(lineno, f"unknown record {kind!r} (expected joints, root, hier or skin)")

  if not names:
    raise InputError(path, "no 'joints' lines: not a rig_info file")
  if root is None:
    raise InputError(path, "no 'root' line")
  if root not in index:
    raise InputError(path, f"root {root!r} is not a joint")
  parents = np.full(len(names), -1, np.int64)
  for p, c, lineno in hier:
    for n in (p, c):
      if n not in index:
        fail(lineno, f"unknown joint {n!r}")
    if c == root:
      fail(lineno, f"the root {root!r} is given a parent")
    if parents[index[c]] >= 0:
      fail(lineno, f"joint {c!r} has a second parent")
    if p == c:
      fail(lineno, f"joint {c!r} is its own parent")
    parents[index[c]] = index[p]
  orphans = [names[j] for j in range(len(names)) if parents[j] < 0 and names[j] != root]
  if orphans:
    raise InputError(path, f"joint {orphans[0]!r} has no parent and is not the root")
  problem = tree_problem(np.where(np.arange(len(names)) == index[root], -1, parents), len(names))
  if problem:
    raise InputError(path, problem.replace("#", "joint #"))
  skeleton = Skeleton(np.asarray(positions), parents, tuple(names))

  weights = None
  if skin:
    top = max(skin, key=lambda s: s[0])
    n = top[0] + 1
    if num_vertices is not None:
      if n > num_vertices:
        raise InputError(path, f"skin names vertex {n - 1} but the mesh has {num_vertices} vertices")
      n = num_vertices
    elif n > 2 * len(skin) + MAX_UNSKINNED_VERTICES:
      # Declared sizes are bounded by the lines that back them: a vertex index far beyond the
      # number of skin lines would make the dense weight matrix of zeros unbounded.
      fail(top[2], f"skin names vertex {n - 1} but the file has only {len(skin)} skin lines")
    if n * max(len(names), 1) > MAX_WEIGHT_ENTRIES:
      raise InputError(path, f"{n} vertices × {len(names)} joints of skin weights: over the "
                       f"limit of {MAX_WEIGHT_ENTRIES} entries")
    weights = np.zeros((n, len(names)))
    for vid, pairs, lineno in skin:
      for name, w in pairs:
        if name not in index:
          fail(lineno, f"skin names unknown joint {name!r}")
        weights[vid, index[name]] += w
    sums = weights.sum(axis=1, keepdims=True)
    weights = np.divide(weights, sums, out=np.zeros_like(weights), where=sums > 0)
  return Rig(skeleton, weights)


def read_text_file(path: str | os.PathLike, *, kind: str, encoding: str = "utf-8") -> str:
  """A text input file's contents; unreadable, empty or binary files raise `InputError`."""
  try:
    with open(path, "rb") as f:
      data = f.read()
  except OSError as e:
    raise InputError(path, f"cannot read: {e.strerror or e}") from None
  if not data.strip():
    raise InputError(path, "empty file")
  try:
    return data.decode(encoding)
  except UnicodeDecodeError:
    raise InputError(path, f"not a text file ({kind} is UTF-8 text)") from None


def read_rig_info(path: str | os.PathLike, *, num_vertices: int | None = None) -> Rig:
  text = read_text_file(path, kind="rig_info")
  return parse_rig_info(text, path=path, num_vertices=num_vertices)


# ------------------------------------------------------------------------------------ cleaning


def subset_rig(rig: Rig, keep: np.ndarray, parents: np.ndarray) -> Rig:
  """Keeps joints `keep` (indices into `rig`), with `parents` given in the old indexing."""
  keep = np.asarray(keep, np.int64)
  new_index = np.full(rig.skeleton.num_joints, -1, np.int64)
  new_index[keep] = np.arange(len(keep))
  old_parents = np.asarray(parents)[keep]
  new_parents = np.where(old_parents >= 0, new_index[np.maximum(old_parents, 0)], -1)
  sk = rig.skeleton
  skeleton = Skeleton(sk.joints[keep], new_parents, tuple(sk.names[k] for k in keep),
                      None if sk.confidence is None else sk.confidence[keep])
  weights = None if rig.weights is None else rig.weights[:, keep]
  return Rig(skeleton, weights)


# A helper bone's name: a word starting with IK / pole / target / ctrl / control / helper (any
# case: ``IK-foot.l``, ``PoleTarget.L``, ``control-toe-roll.r``), a camelCase ``...IK`` word
# (KayKit ``kneeIK.l``, ``handIK.r``) or a ``PT`` word (Quaternius pole targets ``PT.L``).
HELPER_NAME = (r"(?i:(^|[^a-z])(ik|pole|target|ctrl|control|helper))"
               r"|[a-z]IK(?![a-z])|(^|[^A-Za-z])PT(?![a-z])")


def _tree_roots(parents: np.ndarray, alive: np.ndarray) -> np.ndarray:
  """The root of each alive joint's tree (-1 for the others), in linear time without recursion;
  `parents` must be a forest over the alive joints (no cycles)."""
  n = len(parents)
  root = np.full(n, -1, np.int64)
  for start in np.flatnonzero(alive):
    if root[start] >= 0:
      continue
    path, k = [], int(start)
    while root[k] < 0 and parents[k] >= 0:
      path.append(k)
      k = int(parents[k])
      if len(path) > n:
        raise InputError(None, f"invalid skeleton: the hierarchy has a cycle through joint #{k}")
    r = root[k] if root[k] >= 0 else k
    root[k] = r
    root[path] = r
  return root


def clean_forest(joints: np.ndarray, parents: np.ndarray, weighted: np.ndarray, *,
                 drop_helpers: bool = True, bounds: np.ndarray | None = None,
                 helper_name: str = HELPER_NAME, names: Sequence[str] | None = None,
                 outside_margin: float = 0.25
                 ) -> tuple[np.ndarray, np.ndarray, dict]:
  """Turns a joint forest into one tree, the way the real-dev conversions were made.

  1. (``drop_helpers``) Helper leaves are dropped, repeatedly, so an unweighted helper chain goes
     as a whole.  A helper is a leaf that no vertex is weighted to and that is either named like a
     control (``helper_name``: IK, pole, target, ctrl...) or lies far outside the mesh's bounding
     box ``bounds`` (2 × 3), by more than ``outside_margin`` of its diagonal.  An unweighted leaf
     near the shape with an ordinary name (an end joint, a spare body bone such as the Goleling's
     ``Body1`` just below its floating body) is kept: it is still a joint an artist placed.
     Then (still ``drop_helpers``) every extra tree of the forest that no vertex is weighted to
     is dropped whole (a detached unweighted bone such as the Quaternius mechs' ``Foot.L``).
  2. The tree with the most joints is the main tree; every other root (a weighted helper such as
     an IK bone, or a detached body joint) is re-parented to the nearest joint of the main tree,
     except that an extra tree no vertex is weighted to (kept when not ``drop_helpers``) hangs
     from the main tree's root (the reference conversions' ``_rig_full`` files).

  Args:
    joints: J × 3 positions.  parents: J parent indices, -1 for each root (a forest).
    weighted: J booleans, whether any vertex has a positive weight for the joint.
  Returns:
    (keep, parents, report): the kept joint indices in the original indexing, the new parent
    array (original indexing, one tree) and a report {"dropped": [...], "reparented": [(j, p)]}.
  """
  joints = np.asarray(joints, np.float64)
  parents = np.asarray(parents, np.int64).copy()
  alive = np.ones(len(parents), bool)
  dropped = []
  helper = np.zeros(len(parents), bool)
  if drop_helpers:
    if names is not None:
      helper |= np.array([re.search(helper_name, n) is not None for n in names], bool)
    if bounds is not None:
      lo, hi = np.asarray(bounds, np.float64)
      pad = outside_margin * np.linalg.norm(hi - lo)
      helper |= np.any((joints < lo - pad) | (joints > hi + pad), axis=1)
    helper &= ~np.asarray(weighted, bool)
  if drop_helpers:
    # Peel helper leaves round by round (a helper chain goes as a whole), keeping at least one
    # joint; each round only looks at the joints whose last child the round before removed, so
    # a chain of any length costs linear time.
    n = len(parents)
    has_parent = parents >= 0
    child_count = np.bincount(parents[has_parent], minlength=n)
    n_alive = n
    frontier = np.flatnonzero((child_count == 0) & helper)
    while len(frontier) and len(frontier) < n_alive:
      alive[frontier] = False
      dropped.extend(int(j) for j in frontier)
      n_alive -= len(frontier)
      up = parents[frontier]
      up = up[up >= 0]
      np.subtract.at(child_count, up, 1)
      up = np.unique(up)
      frontier = up[(child_count[up] == 0) & helper[up] & alive[up]]
  # Trees of the remaining forest.
  roots = [int(r) for r in np.flatnonzero(alive & (parents < 0))]
  tree_of = _tree_roots(parents, alive)
  sizes = np.bincount(tree_of[alive], minlength=len(parents))
  main = max(roots, key=lambda r: (int(sizes[r]), -r))
  if drop_helpers:
    tree_weighted = np.zeros(len(parents), bool)
    tree_weighted[tree_of[np.asarray(weighted, bool) & alive]] = True
    for r in roots:
      if r != main and not tree_weighted[r]:
        members = np.flatnonzero(alive & (tree_of == r))
        alive[members] = False
        dropped.extend(int(j) for j in members)
    roots = [r for r in roots if alive[r]]
  in_main = np.flatnonzero(alive & (tree_of == main))
  w_alive = np.asarray(weighted, bool) & alive
  tree_weighted = np.zeros(len(parents), bool)
  tree_weighted[tree_of[w_alive]] = True
  reparented = []
  extra = [r for r in roots if r != main]
  kd = None
  if len(extra) * len(in_main) > 1 << 22:  # many roots and a big main tree: a k-d tree
    from scipy.spatial import cKDTree

    kd = cKDTree(joints[in_main])
  for r in extra:
    if not tree_weighted[r]:  # an unweighted extra tree (kept without drop_helpers): the root
      parents[r] = main
      reparented.append((r, main))
      continue
    cand = in_main
    if kd is not None:  # the candidates at the nearest distance (ties: the lowest index wins)
      dmin, _ = kd.query(joints[r])
      cand = in_main[np.sort(kd.query_ball_point(joints[r], dmin * (1 + 1e-9) + 1e-300))]
    d = np.linalg.norm(joints[cand] - joints[r], axis=1)
    p = int(cand[np.argmin(d)])
    parents[r] = p
    reparented.append((r, p))
  keep = np.flatnonzero(alive)
  return keep, parents, {"dropped": sorted(dropped), "reparented": reparented}


def rigged_obj_pairs(folder: str | os.PathLike, limit: int | None = None
                     ) -> list[tuple[str, str, str]]:
  """(name, NAME.obj, NAME_rig.txt) of every OBJ in `folder` with a rig_info file beside it,
  sorted by name; the first `limit` when given (the layout `evaluate` and `tune` read)."""
  folder = os.fspath(folder)
  if not os.path.isdir(folder):
    raise InputError(folder, "not a directory (expected a folder of NAME.obj + NAME_rig.txt)")
  if limit is not None and limit < 1:
    raise InputError(folder, f"limit must be at least 1, got {limit}")
  pairs = [(o[:-4], os.path.join(folder, o), os.path.join(folder, o[:-4] + "_rig.txt"))
           for o in sorted(p for p in os.listdir(folder) if p.endswith(".obj"))]
  pairs = [p for p in pairs if os.path.exists(p[2])]
  if not pairs:
    raise InputError(folder, "no NAME.obj with NAME_rig.txt beside it")
  return pairs[:limit] if limit else pairs
