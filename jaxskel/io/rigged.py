"""Skinned glTF/GLB files as a rigged mesh: the reader (`jaxskel.io.gltf`), the mesh checks
(`jaxskel.io.meshes`) and the rig cleaning (`jaxskel.io.rig`) together.

`import_rig` is the conversion of the real-dev and train-artist reference conversions: the
bind-pose mesh welded on a grid, the joint forest cleaned into one tree, per-vertex weights.
It lives here, not in `jaxskel.io.gltf`, so that the reader needs neither the mesh checks nor
the rig types (`jaxskel.io.meshes.load_mesh` imports the reader for .glb/.gltf).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from jaxskel.errors import InputError
from jaxskel.io import gltf, meshes, rig

# Vertices are welded on a grid of this fraction of the bounding-box diagonal (the reference
# conversions' rule): it merges the seams that exporters leave ~1e-7 apart.
WELD_TOLERANCE = 1e-6


def import_rig(path: str | os.PathLike, *, clean: bool = True,
               cfg: meshes.LoadConfig | None = None):
  """Imports a skinned glTF/GLB as a welded mesh and a one-tree `Rig` with per-vertex weights.

  The conversion rules of the real-dev and train-artist reference conversions:

  * the mesh in the bind pose (`jaxskel.io.gltf.read_gltf`), all primitives merged, vertices
    welded on a grid of `WELD_TOLERANCE` × the bounding-box diagonal; a welded vertex keeps the
    position and the weights of its first occurrence;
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
  cfg = cfg or meshes.LoadConfig()
  path = os.fspath(path)
  meshes.check_file(path, cfg=cfg, formats=(".glb", ".gltf"))
  g = gltf.read_gltf(path)
  if not g.joint_names:
    raise InputError(path, "has no skin: there is no rig to import")
  if len(g.vertices) == 0 or len(g.faces) == 0:
    raise InputError(path, "has a skin but no triangle mesh")
  if not np.all(np.isfinite(g.vertices)):
    raise InputError(path, "vertices have NaN or infinite coordinates")
  if not np.all(np.isfinite(g.joint_positions)):
    raise InputError(path, "joint positions contain NaN or infinity (a degenerate transform)")
  if cfg.weld:
    v, f, index = meshes.weld(g.vertices, g.faces, tolerance=WELD_TOLERANCE)
    first = np.full(len(v), len(index), np.int64)
    np.minimum.at(first, index, np.arange(len(index)))
    w = g.weights[first]
  else:
    v, f, w = g.vertices, g.faces, g.weights
  sums = w.sum(1, keepdims=True)
  w = np.divide(w, sums, out=np.zeros_like(w), where=sums > 0)
  mesh = meshes.check_mesh(v, f, path=path, cfg=dataclasses.replace(cfg, weld=False))
  weighted = w.sum(0) > 0
  bounds = np.stack([mesh.vertices.min(0), mesh.vertices.max(0)])
  keep, parents, rep = rig.clean_forest(g.joint_positions, g.joint_parents, weighted,
                                        drop_helpers=clean, bounds=bounds, names=g.joint_names)
  new_index = np.full(len(parents), -1, np.int64)
  new_index[keep] = np.arange(len(keep))
  kept_parents = np.where(parents[keep] >= 0, new_index[np.maximum(parents[keep], 0)], -1)
  try:
    skeleton = rig.Skeleton(g.joint_positions[keep], kept_parents,
                            tuple(g.joint_names[k] for k in keep))
  except InputError as e:
    raise InputError(path, e.problem) from None
  weights = w[:, keep]
  sums = weights.sum(1, keepdims=True)
  weights = np.divide(weights, sums, out=np.zeros_like(weights), where=sums > 0)
  report = {"dropped": [g.joint_names[j] for j in rep["dropped"]],
            "reparented": [(g.joint_names[c], g.joint_names[p]) for c, p in rep["reparented"]],
            "space": g.space}
  return mesh, rig.Rig(skeleton, weights), report
