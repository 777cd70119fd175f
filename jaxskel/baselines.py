"""A geometric (learning-free) baseline: a curve skeleton from mesh contraction, made a tree.

    sk = geometric_skeleton(mesh)                       # jaxskel.io.Skeleton, mesh coordinates

All in the paper's normalised frame (longest side 1, `jaxskel.io.meshes.normalize`):

1. clean the mesh (merge duplicate vertices, drop degenerate and repeated faces); over the face
   budget, decimate it (quadric edge collapse, ``fast_simplification``): bounded runtime;
2. contract it by constrained Laplacian smoothing (Au et al. 2008, ``skeletor.pre.contract``);
3. skeletonise (``skeletor.skeletonize``: vertex clusters on the contracted mesh, wave fronts
   or TEASAR) and clean up (``skeletor.post.clean_up``: parallel twigs, nodes outside);
4. join the curve skeleton's components into one tree (a mesh of several components, e.g.
   overlapping body parts, gives a forest): a minimum spanning tree over the components, two
   components joined at their nearest nodes;
5. reduce the dense tree to an animation-like skeleton: prune short and covered terminal twigs
   (see `prune_twigs`), merge close branch points, keep branch and end points and place joints
   along every chain about ``min_segment`` apart (tens of joints);
6. root it at the joint nearest the vertex centroid (as the network's MST does) and map it
   back to the input's coordinates.

skeletor is an optional dependency (``pip install 'jaxskel[baselines]'``).  When it fails on a
mesh, a one-joint skeleton at the centroid comes back with a `GeometricWarning` saying why, so
callers (``jaxskel evaluate --baseline geometric``) always get a tree.

Measured (2 shared CPU cores): about 1 s for a mesh of 8k faces; 16 real-dev characters give
CD-joint2bone 9.5 % of the longest side on average (3.5-7.6 % where the reference rig has
13-47 joints; 8.7-26 % against the 4-joint rigs of blob-like characters), 21-60 joints.
"""

from __future__ import annotations

import dataclasses
import logging
import warnings

import numpy as np

from jaxskel import mst
from jaxskel.errors import InputError, JaxskelError
from jaxskel.io.meshes import Mesh, normalize
from jaxskel.io.rig import Skeleton

METHODS = ("vertex_clusters", "wavefront", "teasar")


class GeometricWarning(UserWarning):
  """The geometric baseline fell back to a one-joint skeleton (the message says why)."""


@dataclasses.dataclass(frozen=True)
class GeometricConfig:
  """Knobs of `geometric_skeleton`; lengths are fractions of the mesh's longest side.

  Contraction (skeletor.pre.contract): contract on/off (the vertex-cluster method needs it);
  epsilon, the target ratio of contracted to original surface area; iterations and time_limit
  (seconds, checked after each round) cap it; operator, its Laplacian ("cotangent",
  "umbrella"; "auto" takes "robust" when ``robust_laplacian`` is installed); split: contract
  each connected component on its own (one part turning unstable then does not stop the rest;
  slower, and on the real-dev characters no better).
  Skeletonisation: method "vertex_clusters", "wavefront" or "teasar"; sampling, the cluster
  radius (vertex clusters) or the invalidation distance (TEASAR); waves (wavefront); clean:
  ``skeletor.post.clean_up`` against the uncontracted mesh.
  Reduction to joints: prune, terminal twigs shorter than this go; cover, so do twigs whose
  end lies inside the rest of the tree's balls (node k's ball reaches the surface) grown
  `cover` times, as they add nothing to the shape the skeleton spans (0: no such test);
  max_ends, then the shortest twigs go until at most this many end joints are left (None: no
  limit); merge, branch points joined by a chain shorter than this become one; smooth,
  smoothing passes over each chain's dense points (zig-zags would inflate its length);
  min_segment, the joint spacing along a chain (``max(1, round(length / min_segment))``
  bones per chain).
  max_faces: meshes with more faces are decimated to this many first (the runtime bound).
  """

  contract: bool = True
  epsilon: float = 0.1
  iterations: int = 40
  time_limit: float | None = 10.0
  operator: str = "cotangent"
  split: bool = False
  method: str = "vertex_clusters"
  sampling: float = 0.02
  waves: int = 1
  clean: bool = True
  prune: float = 0.04
  cover: float = 1.0
  max_ends: int | None = 12
  merge: float = 0.05
  smooth: int = 4
  min_segment: float = 0.1
  max_faces: int = 10_000

  def __post_init__(self):
    if self.method not in METHODS:
      raise InputError(None, f"unknown skeletonisation method {self.method!r}; choose from "
                       f"{', '.join(METHODS)}")
    for name in ("epsilon", "sampling", "min_segment"):
      if not getattr(self, name) > 0:
        raise InputError(None, f"GeometricConfig.{name} must be positive")
    if self.operator not in ("auto", "cotangent", "umbrella", "robust"):
      raise InputError(None, f"unknown contraction operator {self.operator!r}")
    if self.max_faces < 4 or self.iterations < 1:
      raise InputError(None, "GeometricConfig: max_faces must be >= 4 and iterations >= 1")


def geometric_skeleton(mesh: Mesh, *, cfg: GeometricConfig = GeometricConfig()) -> Skeleton:
  """The reduced, rooted curve skeleton of `mesh`, in `mesh`'s coordinates (always a tree)."""
  vertices = np.asarray(mesh.vertices, np.float64)
  faces = np.asarray(mesh.faces, np.int64)
  if vertices.ndim != 2 or vertices.shape[1:] != (3,) or len(vertices) == 0:
    raise InputError(None, f"geometric skeleton needs N × 3 vertices, got shape {vertices.shape}")
  if not np.all(np.isfinite(vertices)):
    raise InputError(None, "vertices contain NaN or infinite coordinates")
  try:
    import skeletor  # noqa: F401
  except ImportError:
    raise JaxskelError("the geometric baseline needs the skeletor package: "
                       "pip install 'jaxskel[baselines]'") from None
  centroid = vertices.mean(0)
  try:
    normalised, transform = normalize(vertices)
    # Rounded to 1e-9 of the longest side, so that a scaled or shifted copy of the mesh meets
    # the same numbers (and the same discrete choices) as the mesh itself.
    joints, edges = _curve_skeleton(np.round(normalised, 9), faces, cfg)
  except Exception as e:  # skeletor (or a degenerate mesh) failed: a one-joint fallback
    warnings.warn(f"geometric skeleton failed ({type(e).__name__}: "
                  f"{' '.join(str(e).split())[:200] or 'no message'}); returning a one-joint "
                  "skeleton at the centroid", GeometricWarning, stacklevel=2)
    return Skeleton(centroid[None], np.array([-1]), ("root",))
  joints = transform.invert(joints)
  root = mst.choose_root(joints, centroid)
  parents = _orient(len(joints), edges, joints, root)
  names = tuple("root" if j == root else f"joint_{j}" for j in range(len(joints)))
  return Skeleton(joints, parents, names)


# ------------------------------------------------------------------------------------ skeletor


def _prepare(vertices: np.ndarray, faces: np.ndarray, cfg: GeometricConfig):
  import trimesh

  tm = trimesh.Trimesh(vertices, faces, process=True)  # merges duplicate vertices
  tm.update_faces(tm.nondegenerate_faces())
  tm.update_faces(tm.unique_faces())
  tm.remove_unreferenced_vertices()
  if len(tm.faces) == 0:
    raise ValueError("the mesh has no non-degenerate faces")
  if len(tm.faces) > cfg.max_faces:
    import fast_simplification

    v, f = fast_simplification.simplify(np.asarray(tm.vertices), np.asarray(tm.faces, np.int32),
                                        target_count=cfg.max_faces)
    tm = trimesh.Trimesh(v, f, process=True)
    tm.update_faces(tm.nondegenerate_faces())
    tm.remove_unreferenced_vertices()
  return tm


def _contract(tm, cfg: GeometricConfig):
  """Mesh contraction (skeletor: constrained Laplacian smoothing until the area ratio reaches
  epsilon, or it turns unstable, or the caps).  With `cfg.split`, component by component: one
  part going unstable then does not stop the others; a part that stalls above 4 × epsilon is
  retried with the umbrella operator, and a part that cannot be contracted stays as it is."""
  import time

  import skeletor
  import trimesh

  def run(part, operator, time_limit):
    return skeletor.pre.contract(part, epsilon=cfg.epsilon, iter_lim=cfg.iterations,
                                 time_lim=time_limit, operator=operator, progress=False,
                                 validate=True)

  if not cfg.split or tm.body_count <= 1:
    return run(tm, cfg.operator, cfg.time_limit)
  operators = [cfg.operator] + (["umbrella"] if cfg.operator not in ("umbrella", "auto") else [])
  start = time.perf_counter()
  out = []
  for part in sorted(tm.split(only_watertight=False), key=lambda p: -len(p.faces)):
    best, eps = part, 1.0
    for op in operators if len(part.faces) >= 20 else ():
      left = None if cfg.time_limit is None else cfg.time_limit - (time.perf_counter() - start)
      if left is not None and left <= 0:
        break
      try:
        c = run(part, op, left)
      except (ValueError, IndexError, RuntimeError, ArithmeticError):
        continue  # a degenerate part (skeletor's mesh fixing can empty it)
      if np.all(np.isfinite(c.vertices)) and c.epsilon < eps:
        best, eps = c, float(c.epsilon)
      if eps <= 4 * cfg.epsilon:
        break
    out.append(best)
  return trimesh.util.concatenate(out)


def _skeletor_nodes(tm, cfg: GeometricConfig) -> tuple[np.ndarray, np.ndarray]:
  """Dense skeleton nodes (N, 3) and edges (E, 2) from skeletor, normalised frame."""
  import skeletor

  logging.getLogger("skeletor").setLevel(logging.WARNING)
  target = _contract(tm, cfg) if cfg.contract else tm
  if cfg.method == "vertex_clusters":
    s = skeletor.skeletonize.by_vertex_clusters(target, sampling_dist=cfg.sampling,
                                                cluster_pos="center", progress=False)
  elif cfg.method == "wavefront":
    s = skeletor.skeletonize.by_wavefront(target, waves=cfg.waves, progress=False)
  else:
    s = skeletor.skeletonize.by_teasar(target, inv_dist=cfg.sampling, progress=False)
  if cfg.clean and len(s.swc) > 1:
    s = skeletor.post.clean_up(s, mesh=tm)
  swc = s.swc
  ids = swc["node_id"].to_numpy()
  pos = swc[["x", "y", "z"]].to_numpy(np.float64)
  row = {int(n): i for i, n in enumerate(ids)}
  par = swc["parent_id"].to_numpy()
  edges = np.array([(i, row[int(p)]) for i, p in enumerate(par) if p >= 0 and int(p) in row],
                   np.int64).reshape(-1, 2)
  if len(pos) == 0:
    raise ValueError("skeletor returned no skeleton nodes")
  if not np.all(np.isfinite(pos)):
    raise ValueError("skeletor returned non-finite skeleton nodes")
  return pos, edges


def _curve_skeleton(vertices: np.ndarray, faces: np.ndarray, cfg: GeometricConfig
                    ) -> tuple[np.ndarray, np.ndarray]:
  """Reduced joints (J, 3) and bones (J-1, 2) of one tree, normalised frame."""
  tm = _prepare(vertices, faces, cfg)
  with warnings.catch_warnings():
    # skeletor's pandas calls warn about deprecations on every mesh: not the user's concern
    warnings.simplefilter("ignore", FutureWarning)
    warnings.simplefilter("ignore", DeprecationWarning)
    pos, edges = _skeletor_nodes(tm, cfg)
  pos, edges = _merge_duplicates(pos, edges)
  edges = spanning_forest(pos, edges)
  edges = join_components(pos, edges)
  radius = None
  if cfg.cover > 0:
    import trimesh

    radius = trimesh.proximity.closest_point(tm, pos)[1]
  return reduce_tree(pos, edges, prune=cfg.prune, merge=cfg.merge,
                     min_segment=cfg.min_segment, max_ends=cfg.max_ends, smooth=cfg.smooth,
                     radius=radius, cover=cfg.cover)


# ------------------------------------------------------------------------------- graph helpers


def _merge_duplicates(pos: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Nodes at identical positions become one (clean-up can snap nodes together)."""
  uniq, inverse = np.unique(np.round(pos, 12), axis=0, return_inverse=True)
  inverse = inverse.reshape(-1)
  first = np.zeros(len(uniq), np.int64)
  first[inverse[::-1]] = np.arange(len(pos))[::-1]
  e = inverse[edges] if len(edges) else edges
  e = e[e[:, 0] != e[:, 1]] if len(e) else e
  return pos[first], np.unique(np.sort(e, axis=1), axis=0) if len(e) else e.reshape(0, 2)


def spanning_forest(pos: np.ndarray, edges: np.ndarray) -> np.ndarray:
  """A minimum (Euclidean) spanning forest of the graph: drops any cycle."""
  import scipy.sparse as sp
  from scipy.sparse.csgraph import minimum_spanning_tree

  n = len(pos)
  if len(edges) == 0:
    return edges.reshape(0, 2)
  w = np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1)
  w = np.maximum(w, 1e-12)  # a zero weight would read as "no edge"
  g = sp.coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
  t = minimum_spanning_tree(g).tocoo()
  return np.stack([t.row, t.col], axis=1).astype(np.int64)


def join_components(pos: np.ndarray, edges: np.ndarray) -> np.ndarray:
  """Adds the fewest, shortest edges that make the forest one tree: a minimum spanning tree
  over its components, where two components are joined at their nearest pair of nodes."""
  import scipy.sparse as sp
  from scipy.sparse.csgraph import connected_components
  from scipy.spatial import cKDTree

  n = len(pos)
  g = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
  k, labels = connected_components(g, directed=False)
  if k <= 1:
    return edges
  dist = np.full((k, k), np.inf)
  near = np.zeros((k, k, 2), np.int64)  # near[a, b] = (node in a, node in b)
  for c in range(k):
    members = np.flatnonzero(labels == c)
    d, j = cKDTree(pos[members]).query(pos)
    best = np.full(k, np.inf)
    np.minimum.at(best, labels, d)
    hit = np.flatnonzero(d <= best[labels])[::-1]
    first = np.zeros(k, np.int64)
    first[labels[hit]] = hit  # the lowest-index node of each component at its minimum
    dist[c] = best
    near[c, :, 0] = members[j[first]]
    near[c, :, 1] = first
  np.fill_diagonal(dist, np.inf)
  dist = np.minimum(dist, dist.T)
  parents = mst.prim(dist, 0)
  extra = []
  for b, a in enumerate(parents):
    if a >= 0:
      extra.append(near[a, b])  # node of component a nearest to component b, and that node
  return np.concatenate([edges, np.asarray(extra, np.int64).reshape(-1, 2)])


def _adjacency(n: int, edges: np.ndarray) -> list[set[int]]:
  adj = [set() for _ in range(n)]
  for a, b in edges:
    if a != b:
      adj[int(a)].add(int(b))
      adj[int(b)].add(int(a))
  return adj


def _walk(adj: list[set[int]], start: int, nxt: int) -> list[int]:
  """Nodes from `start` through `nxt` to the next node whose degree is not 2."""
  path = [start, nxt]
  while len(adj[path[-1]]) == 2:
    a, b = adj[path[-1]]
    step = a if a != path[-2] else b
    if step == start:  # a cycle (not expected in a tree)
      break
    path.append(step)
  return path


def _length(pos: np.ndarray, path) -> float:
  p = pos[list(path)]
  return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def prune_twigs(pos: np.ndarray, adj: list[set[int]], min_length: float,
                max_ends: int | None = None, *, radius: np.ndarray | None = None,
                cover: float = 0.0) -> None:
  """Removes terminal twigs (a leaf up to its branch point), in place, one at a time, most
  redundant first, re-judging after each: a twig goes when it is shorter than `min_length` or
  when its leaf lies inside the balls of the rest of the tree grown `cover` times (node k's
  ball: radius[k], its distance to the surface), i.e. the part of the shape the twig reaches is
  already covered: hairs along a tube, stars at rounded ends, the buried end of a part that
  overlaps another.  Then, while more than `max_ends` leaves remain, the shortest twig goes.
  Never removes the last path of the tree."""
  alive = np.array([len(a) > 0 for a in adj])
  while True:
    worst, worst_key, shortest, shortest_len = None, 1.0, None, np.inf
    leaves = [i for i, a in enumerate(adj) if len(a) == 1]
    for leaf in leaves:
      path = _walk(adj, leaf, next(iter(adj[leaf])))
      if len(adj[path[-1]]) < 3:
        continue  # the other end is a leaf too: the whole tree is this path
      length = _length(pos, path)
      key = length / min_length if min_length > 0 else np.inf
      if radius is not None and cover > 0:
        rest = alive.copy()
        rest[path[:-1]] = False
        gap = np.linalg.norm(pos[rest] - pos[leaf], axis=1) / np.maximum(radius[rest], 1e-12)
        key = min(key, float(gap.min()) / cover)
      if key < worst_key:
        worst, worst_key = path, key
      if length < shortest_len:
        shortest, shortest_len = path, length
    if worst is None:
      if shortest is None or max_ends is None or len(leaves) <= max_ends:
        return
      worst = shortest
    for a, b in zip(worst[:-1], worst[1:]):
      adj[a].discard(b)
      adj[b].discard(a)
    alive[worst[:-1]] = False


def smooth_polyline(pts: np.ndarray, rounds: int) -> np.ndarray:
  """`rounds` passes of the (1, 2, 1) / 4 filter over the interior points (ends fixed)."""
  p = np.array(pts, np.float64)
  for _ in range(rounds if len(p) > 2 else 0):
    p[1:-1] = 0.25 * p[:-2] + 0.5 * p[1:-1] + 0.25 * p[2:]
  return p


def reduce_tree(pos: np.ndarray, edges: np.ndarray, *, prune: float, merge: float,
                min_segment: float, max_ends: int | None = None, smooth: int = 0,
                radius: np.ndarray | None = None, cover: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray]:
  """Joints (J, 3) and bones (J-1, 2) of an animation-like skeleton from a dense tree: twigs
  pruned, close branch points merged, joints at branch and end points and along each chain
  (smoothed `smooth` times, see `smooth_polyline`) about `min_segment` apart."""
  n = len(pos)
  adj = _adjacency(n, edges)
  if n == 1 or not any(adj):
    return pos[:1].copy(), np.zeros((0, 2), np.int64)
  prune_twigs(pos, adj, prune, max_ends, radius=radius, cover=cover)
  alive = [i for i in range(n) if adj[i]]
  keys = [i for i in alive if len(adj[i]) != 2]
  if not keys:  # cannot happen for a tree, but stay total
    keys = alive[:1]
  # Chains between key nodes (each once).
  seen, chains = set(), []
  for k in keys:
    for nb in adj[k]:
      if (k, nb) in seen:
        continue
      path = _walk(adj, k, nb)
      seen.add((path[-1], path[-2]))
      seen.add((k, nb))
      chains.append(path)
  # Merge branch points joined by short chains (union-find, positions averaged).
  parent = {k: k for k in keys}

  def find(x):
    while parent[x] != x:
      parent[x] = parent[parent[x]]
      x = parent[x]
    return x

  members = {k: [k] for k in keys}
  order = sorted(range(len(chains)), key=lambda c: _length(pos, chains[c]))
  for c in order:
    a, b = chains[c][0], chains[c][-1]
    if len(adj[a]) < 3 or len(adj[b]) < 3 or _length(pos, chains[c]) >= merge:
      continue
    ra, rb = find(a), find(b)
    if ra != rb:
      parent[rb] = ra
      members[ra] += members.pop(rb)
  key_pos = {}
  for r, ms in members.items():
    key_pos[r] = pos[ms].mean(0)
  index = {r: i for i, r in enumerate(members)}
  joints = [key_pos[r] for r in members]
  bones = []
  for path in chains:
    ra, rb = find(path[0]), find(path[-1])
    if ra == rb:
      continue  # merged away (a short chain between two merged branch points)
    pts = smooth_polyline(np.concatenate([key_pos[ra][None], pos[path[1:-1]],
                                          key_pos[rb][None]]), smooth)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    pieces = max(1, int(round(total / min_segment)))
    prev = index[ra]
    for i in range(1, pieces):
      s = total * i / pieces
      m = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(seg) - 1))
      t = (s - arc[m]) / seg[m] if seg[m] > 0 else 0.0
      joints.append(pts[m] + t * (pts[m + 1] - pts[m]))
      bones.append((prev, len(joints) - 1))
      prev = len(joints) - 1
    bones.append((prev, index[rb]))
  return np.asarray(joints, np.float64).reshape(-1, 3), np.asarray(bones, np.int64).reshape(-1, 2)


def _orient(n: int, bones: np.ndarray, joints: np.ndarray, root: int) -> np.ndarray:
  """Parents of the tree `bones` hung from `root` (Prim over the bone lengths)."""
  if n == 1:
    return np.array([-1])
  cost = np.full((n, n), np.inf)
  length = np.linalg.norm(joints[bones[:, 0]] - joints[bones[:, 1]], axis=1)
  cost[bones[:, 0], bones[:, 1]] = length
  cost[bones[:, 1], bones[:, 0]] = length
  return mst.prim(cost, root)
