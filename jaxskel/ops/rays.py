"""Ray queries against a triangle mesh by Embree (the ``embreex`` package), in float32, without
importing trimesh (~0.3 s of every `jaxskel predict`).

`RayScene` places the mesh as trimesh's `RayMeshIntersector` does (moved to its vertices'
minimum corner and scaled so that its referenced vertices' bounding-box diagonal is 100, for
float32 precision; directions made unit length), so `first_hits` gives trimesh's
`intersects_first` answers (tested against it).  Users: the shape diameter
(`features.lsd`) and the skin binding's visibility test (`binding`).
"""

from __future__ import annotations

import numpy as np

_ZERO = float(np.finfo(np.float64).resolution * 100)  # trimesh's TOL_ZERO, for unit vectors


def embree_available() -> bool:
  try:
    from embreex import rtcore_scene  # noqa: F401
    from embreex.mesh_construction import TriangleMesh  # noqa: F401
  except Exception:  # ImportError, or a broken embreex build
    return False
  return True


class RayScene:
  """An Embree scene of one triangle mesh (vertices V × 3, faces F × 3)."""

  def __init__(self, vertices: np.ndarray, faces: np.ndarray):
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    used = v[np.unique(f)] if f.size else v[:0]
    diag = float((np.ptp(used, axis=0) ** 2).sum() ** 0.5) if len(used) else 0.0
    self.scale = 100.0 / diag if diag >= 1e-13 else 100.0
    self.origin = v.min(axis=0) if len(v) else np.zeros(3)
    self.scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=self.scene, vertices=((v - self.origin) * self.scale).astype(np.float32),
                 indices=f.astype(np.int32))

  def _rays(self, origins, dirs) -> tuple[np.ndarray, np.ndarray]:
    d = np.array(dirs, np.float32)
    norm = np.sqrt(np.dot(d * d, [1.0] * 3))
    ok = norm > _ZERO
    norm[ok] **= -1
    o = (np.array(np.array(origins, np.float32), np.float64) - self.origin) * self.scale
    return o.astype(np.float32), (d * norm.reshape(-1, 1)).astype(np.float32)

  def first_hits(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Index of the first triangle each ray hits (-1: none)."""
    if len(origins) == 0:
      return np.zeros(0, np.int32)
    return self.scene.run(*self._rays(origins, dirs))

  def occluded(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Whether each segment from `starts` to `ends` (N × 3, the mesh's units) crosses a
    triangle (Embree's occlusion query along the segment's length)."""
    starts, ends = np.asarray(starts, np.float64), np.asarray(ends, np.float64)
    if len(starts) == 0:
      return np.zeros(0, bool)
    dvec = ends - starts
    length = np.linalg.norm(dvec, axis=1)
    live = length > 0
    o = ((starts - self.origin) * self.scale).astype(np.float32)
    d = np.where(live[:, None], dvec / np.where(live, length, 1.0)[:, None], [0.0, 0.0, 1.0])
    dist = np.where(live, length * self.scale, 0.0).astype(np.float32)
    hit = self.scene.run(o, d.astype(np.float32), dists=dist, query="OCCLUDED")
    return (np.asarray(hit) != -1) & live
