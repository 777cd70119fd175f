"""Loading triangle meshes from disk, welding, checking, and the paper's normalisation.

`load_mesh` reads OBJ, PLY, STL, OFF (through trimesh, without its processing, so the arrays are
the file's own) and glTF/GLB (through `jaxskel.io.gltf`, scene graph flattened, every triangle
primitive merged).  Polygons are fan-triangulated.  Coincident vertices are welded by default
(glTF and STL split vertices at every seam).  Every problem raises `InputError` with one line.
"""

from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import numpy as np

from jaxskel.errors import InputError

MESH_FORMATS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
_TRIMESH_TYPES = {".obj": "obj", ".ply": "ply", ".stl": "stl", ".off": "off"}


class Mesh(NamedTuple):
  """A triangle mesh: vertices (float64, N × 3) and faces (int64, M × 3)."""

  vertices: np.ndarray
  faces: np.ndarray


@dataclasses.dataclass(frozen=True)
class LoadConfig:
  """Limits and switches of `load_mesh`.

  max_faces / max_vertices: meshes beyond these are refused (the features of a bigger mesh would
    not fit a 2-core, 24 GiB machine; raise them deliberately).
  max_bytes: files larger than this are refused before they are read.
  weld: merge vertices with identical coordinates (after the node transforms).
  drop_degenerate: remove faces with a repeated vertex index; a mesh left with none is refused.
  """

  max_faces: int = 2_000_000
  max_vertices: int = 2_000_000
  max_bytes: int = 1 << 30
  weld: bool = True
  drop_degenerate: bool = True


@dataclasses.dataclass(frozen=True)
class Transform:
  """normalised = input * scale + translation (a uniform scale, no rotation)."""

  scale: float
  translation: np.ndarray

  def apply(self, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) * self.scale + self.translation

  def invert(self, points: np.ndarray) -> np.ndarray:
    return (np.asarray(points, np.float64) - self.translation) / self.scale

  def matrix(self) -> np.ndarray:
    m = np.eye(4) * self.scale
    m[3, 3] = 1.0
    m[:3, 3] = self.translation
    return m


def normalize(vertices: np.ndarray) -> tuple[np.ndarray, Transform]:
  """The paper's normalisation: longest bounding-box side 1, lowest point on the x-z plane
  (y = 0), and the vertex centroid projected to the origin of that plane (x = z = 0).

  Returns the normalised vertices and the `Transform` that made them, so that any result
  computed in the normalised frame maps back with `Transform.invert`.
  """
  v = np.asarray(vertices, np.float64)
  if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
    raise InputError(None, f"normalize needs an N × 3 array of vertices, got shape {v.shape}")
  if not np.all(np.isfinite(v)):
    raise InputError(None, "vertices contain NaN or infinite coordinates")
  extent = float(np.max(v.max(0) - v.min(0)))
  if not extent > 0:
    raise InputError(None, "all vertices coincide: the mesh has no extent")
  scale = 1.0 / extent
  centroid = v.mean(0) * scale
  translation = np.array([-centroid[0], -v[:, 1].min() * scale, -centroid[2]])
  t = Transform(scale, translation)
  return t.apply(v), t


def weld(vertices: np.ndarray, faces: np.ndarray, *, tolerance: float = 0.0
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Merges coincident vertices, keeping first-occurrence order (and first-occurrence positions).

  ``tolerance`` 0 merges identical coordinates only; a positive ``tolerance`` merges vertices
  whose coordinates round to the same point of a grid with spacing ``tolerance`` × the
  bounding-box diagonal (the glTF import's rule: exporters leave seams ~1e-7 apart).

  Returns (vertices, faces, index) with ``new_vertices[index] ≈ old_vertices``.
  """
  v = np.ascontiguousarray(vertices, np.float64)
  if len(v) == 0:
    return v, faces, np.zeros(0, np.int64)
  key = v + 0.0
  if tolerance > 0:
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    if diag > 0 and np.isfinite(diag):
      key = np.round(v / (tolerance * diag)) + 0.0
  _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
  inverse = inverse.reshape(-1)
  order = np.argsort(first)
  rank = np.empty_like(order)
  rank[order] = np.arange(len(order))
  index = rank[inverse]
  return v[first[order]], index[faces], index


def _triangulate(polys) -> np.ndarray:
  tris = []
  for poly in polys:
    poly = list(poly)
    tris.extend((poly[0], poly[k], poly[k + 1]) for k in range(1, len(poly) - 1))
  return np.asarray(tris, np.int64).reshape(-1, 3)


def _read_trimesh(path: str, ext: str) -> tuple[np.ndarray, np.ndarray]:
  import trimesh  # deferred: trimesh import costs ~0.3 s

  try:
    loaded = trimesh.load(path, file_type=_TRIMESH_TYPES[ext], process=False, maintain_order=True,
                          skip_materials=True)
  except Exception as e:  # trimesh raises many types for corrupt files
    msg = str(e).splitlines()[0] if str(e) else type(e).__name__
    raise InputError(path, f"cannot parse as {ext[1:].upper()}: {msg[:200]}") from None
  if isinstance(loaded, trimesh.Scene):
    geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    if not geoms:
      return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    vs, fs, n = [], [], 0
    for g in geoms:
      vs.append(np.asarray(g.vertices, np.float64))
      fs.append(np.asarray(g.faces, np.int64) + n)
      n += len(g.vertices)
    return np.concatenate(vs), np.concatenate(fs)
  if isinstance(loaded, trimesh.Trimesh):
    return np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)
  if isinstance(loaded, trimesh.PointCloud) or hasattr(loaded, "vertices"):
    return np.asarray(loaded.vertices, np.float64).reshape(-1, 3), np.zeros((0, 3), np.int64)
  raise InputError(path, f"cannot parse as {ext[1:].upper()}")


def _read_off(path: str) -> tuple[np.ndarray, np.ndarray]:
  """OFF (also COFF/NOFF/CNOFF headers) with polygons of any size; per-face colours ignored."""
  with open(path, "rb") as f:
    text = f.read().decode("utf-8", errors="replace")
  rows = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
  rows = [r for r in rows if r]
  if not rows or not rows[0][0].upper().endswith("OFF"):
    raise InputError(path, "not an OFF file (no 'OFF' header)")
  head = rows[0][0].upper()
  counts = rows[0][1:] if len(rows[0]) > 1 else (rows[1] if len(rows) > 1 else [])
  body = rows[1:] if len(rows[0]) > 1 else rows[2:]
  try:
    nv, nf = int(counts[0]), int(counts[1])
  except (ValueError, IndexError):
    raise InputError(path, "corrupt OFF: no vertex and face counts after the header") from None
  if nv < 0 or nf < 0 or len(body) < nv + nf:
    raise InputError(path, f"truncated OFF: header promises {nv} vertices and {nf} faces, "
                     f"the file has {len(body)} data lines")
  try:
    v = np.asarray([[float(t) for t in r[:3]] for r in body[:nv]], np.float64).reshape(-1, 3)
    polys = []
    for r in body[nv:nv + nf]:
      k = int(r[0])
      if len(r) < k + 1:
        raise ValueError
      polys.append([int(t) for t in r[1:k + 1]])
  except ValueError:
    raise InputError(path, f"corrupt {head}: a vertex or face line is malformed") from None
  return v, _triangulate(polys)


def _read_obj(path: str, cfg: LoadConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
  """OBJ: vertices and polygons of any size (negative, relative indices too); other records
  (normals, texture coordinates, groups, materials) are ignored.  With `cfg`, reading stops
  as soon as the vertex or face count passes its limit (a 10⁷-line file is refused after
  the first lines over the limit, not after parsing it whole)."""
  verts, polys = [], []
  max_v = cfg.max_vertices if cfg is not None else None
  max_f = cfg.max_faces if cfg is not None else None
  with open(path, "rb") as f:
    for lineno, raw in enumerate(f, 1):
      if max_v is not None and (len(verts) > max_v or len(polys) > max_f):
        raise InputError(path, f"line {lineno}: more than {max_v} vertices or {max_f} "
                         "faces: over the limit (raise --max-faces)")
      if raw.startswith(b"v "):
        parts = raw.split()
        if len(parts) < 4:
          raise InputError(path, f"line {lineno}: a vertex with fewer than 3 coordinates")
        try:
          verts.append((float(parts[1]), float(parts[2]), float(parts[3])))
        except ValueError:
          raise InputError(path, f"line {lineno}: a vertex coordinate is not a number") from None
      elif raw.startswith(b"f "):
        try:
          idx = [int(t.split(b"/", 1)[0]) for t in raw.split()[1:]]
        except ValueError:
          raise InputError(path, f"line {lineno}: a face index is not an integer") from None
        if len(idx) < 3:
          raise InputError(path, f"line {lineno}: a face with fewer than 3 vertices")
        if any(i == 0 for i in idx):
          raise InputError(path, f"line {lineno}: face index 0 (OBJ indices start at 1)")
        n = len(verts)
        polys.append([i - 1 if i > 0 else n + i for i in idx])
  return np.asarray(verts, np.float64).reshape(-1, 3), _triangulate(polys)


def check_file(path: str, *, cfg: LoadConfig = LoadConfig(), formats=MESH_FORMATS) -> str:
  """Checks extension, existence, emptiness and size of a mesh file; returns the extension."""
  ext = os.path.splitext(path)[1].lower()
  if ext not in formats:
    what = f"format {ext!r}" if ext else "a file without an extension"
    raise InputError(path, f"unsupported {what}; supported: "
                     f"{', '.join(e[1:].upper() for e in formats)} (convert FBX and others "
                     "to GLB first, e.g. with Blender)")
  if not os.path.isfile(path):
    raise InputError(path, "no such file")
  size = os.path.getsize(path)
  if size == 0:
    raise InputError(path, "empty file")
  if size > cfg.max_bytes:
    raise InputError(path, f"file is {size / 2**20:.0f} MiB, over the limit of "
                     f"{cfg.max_bytes / 2**20:.0f} MiB (raise --max-bytes to allow it)")
  return ext


def load_mesh(path: str | os.PathLike, *, cfg: LoadConfig = LoadConfig()) -> Mesh:
  """Reads a triangle mesh, checks it, and returns `Mesh(vertices, faces)`.

  Raises `InputError` (one line, naming the file) for a missing, empty, corrupt or unsupported
  file, NaN/infinite coordinates, out-of-range indices, no faces, only degenerate faces, or a
  mesh beyond the configured size limits.
  """
  path = os.fspath(path)
  ext = check_file(path, cfg=cfg)
  if ext in (".glb", ".gltf"):
    from jaxskel.io import gltf

    imported = gltf.read_gltf(path)
    v, f = imported.vertices, imported.faces
  elif ext == ".obj":
    v, f = _read_obj(path, cfg)
  elif ext == ".off":
    v, f = _read_off(path)
  else:
    v, f = _read_trimesh(path, ext)
  return check_mesh(v, f, path=path, cfg=cfg)


def check_mesh(vertices: np.ndarray, faces: np.ndarray, *, path: str | None = None,
               cfg: LoadConfig = LoadConfig()) -> Mesh:
  """Validates (and optionally welds) a mesh given as arrays; the checks of `load_mesh`."""
  v = np.asarray(vertices, np.float64).reshape(-1, 3)
  f = np.asarray(faces).reshape(-1, 3)
  if len(v) == 0:
    raise InputError(path, "no vertices")
  if len(f) == 0:
    raise InputError(path, "no faces (a point cloud or line set is not a mesh)")
  if len(v) > cfg.max_vertices or len(f) > cfg.max_faces:
    raise InputError(path, f"{len(v)} vertices and {len(f)} faces: over the limit of "
                     f"{cfg.max_vertices} vertices / {cfg.max_faces} faces (raise --max-faces)")
  if not np.issubdtype(f.dtype, np.integer):
    raise InputError(path, "face indices are not integers")
  f = f.astype(np.int64)
  if f.min() < 0 or f.max() >= len(v):
    raise InputError(path, f"face index out of range (indices {f.min()}..{f.max()}, "
                     f"{len(v)} vertices)")
  bad = ~np.all(np.isfinite(v), axis=1)
  if bad.any():
    raise InputError(path, f"{int(bad.sum())} vertices have NaN or infinite coordinates "
                     f"(first: vertex {int(np.flatnonzero(bad)[0])})")
  if cfg.weld:
    v, f, _ = weld(v, f)
  if cfg.drop_degenerate:
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    ok &= area2 > 0
    if not ok.any():
      raise InputError(path, f"all {len(f)} faces are degenerate (zero area)")
    f = f[ok]
  if float(np.max(v.max(0) - v.min(0))) <= 0:
    raise InputError(path, "all vertices coincide: the mesh has no extent")
  return Mesh(v, f)


def format_obj(vertices: np.ndarray, faces: np.ndarray) -> str:
  v = np.asarray(vertices, np.float64)
  f = np.asarray(faces, np.int64) + 1
  lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
  lines += [f"f {a} {b} {c}" for a, b, c in f]
  return "\n".join(lines) + "\n"


def format_off(vertices: np.ndarray, faces: np.ndarray) -> str:
  v = np.asarray(vertices, np.float64)
  f = np.asarray(faces, np.int64)
  lines = ["OFF", f"{len(v)} {len(f)} 0"]
  lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
  lines += [f"3 {a} {b} {c}" for a, b, c in f]
  return "\n".join(lines) + "\n"


def save_mesh(path: str | os.PathLike, mesh: Mesh) -> None:
  """Writes a mesh as OBJ, OFF, PLY or STL (by extension), atomically."""
  from jaxskel.io import atomic

  path = os.fspath(path)
  ext = os.path.splitext(path)[1].lower()
  if ext == ".obj":
    atomic.write_text(path, format_obj(*mesh))
  elif ext == ".off":
    atomic.write_text(path, format_off(*mesh))
  elif ext in (".ply", ".stl"):
    import trimesh

    data = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(file_type=ext[1:])
    atomic.write_bytes(path, data if isinstance(data, bytes) else data.encode())
  else:
    raise InputError(path, f"unsupported mesh output {ext or '(none)'!r}; supported: OBJ, OFF, "
                     "PLY, STL (use `jaxskel bind` for a rigged GLB)")
