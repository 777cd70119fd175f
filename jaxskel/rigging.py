"""Rigging a mesh with a skeleton and saving the result: skin binding, then the file writer.

`save_skeleton` is the public ``jsk.save_skeleton``: for the formats that carry skin weights
(``.txt`` rig_info, ``.glb``) it binds the mesh to the skeleton (`jaxskel.binding`) and hands
the weights to `jaxskel.io.export.write_skeleton`, which only writes the arrays it is given.
"""

from __future__ import annotations

import os

import numpy as np

from jaxskel import binding
from jaxskel.io import export
from jaxskel.io.rig import Skeleton

WEIGHT_METHODS = ("heat", "nearest")


def skin_weights(skeleton: Skeleton, mesh, method: str = "heat") -> np.ndarray:
  """(V, J) skin weights of `mesh` for `skeleton`: "heat" (bone heat diffusion,
  `binding.bind_skin`) or "nearest" (nearest bone, `binding.nearest_bone_weights`)."""
  if method not in WEIGHT_METHODS:
    raise ValueError(f"weights {method!r}: 'heat', 'nearest' or an array")
  if method == "nearest":
    return binding.nearest_bone_weights(mesh.vertices, skeleton)
  return binding.bind_skin(mesh.vertices, mesh.faces, skeleton)


def save_skeleton(skeleton: Skeleton, path: str | os.PathLike, *, mesh=None,
                  weights: str | np.ndarray = "heat") -> None:
  """Writes `skeleton` in the format named by the extension: ``.json`` (joints and tree),
  ``.bvh`` (rest pose), ``.txt`` (RigNet rig_info with skin weights) or ``.glb`` (the mesh,
  rigged and skinned).  The last two need `mesh`; `weights` is "heat" (bone heat, default),
  "nearest" (nearest bone) or a (V, J) array.  Written atomically."""
  ext = os.path.splitext(os.fspath(path))[1].lower()
  w = None
  if ext in (".txt", ".glb") and mesh is not None:  # other cases: the writer's errors
    w = skin_weights(skeleton, mesh, weights) if isinstance(weights, str) else weights
  export.write_skeleton(skeleton, path, mesh=mesh, weights=w)
