"""A small procedural character with an exact skeleton, made by the project itself.

`capsule_humanoid()` builds a humanoid from one capsule per bone (overlapping components, as in
real game assets) around a 17-joint skeleton.  It is deterministic, needs no data files, and
serves as the README's example mesh and as a known-skeleton test case.
"""

from __future__ import annotations

import numpy as np

from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Skeleton

# name, parent, position (metres, y-up, facing +z), radius of the bone to the parent
_HUMANOID = (
    ("hips", None, (0.0, 1.00, 0.0), 0.0),
    ("spine", "hips", (0.0, 1.25, 0.0), 0.15),
    ("chest", "spine", (0.0, 1.45, 0.0), 0.16),
    ("neck", "chest", (0.0, 1.62, 0.0), 0.13),
    ("head", "neck", (0.0, 1.85, 0.02), 0.07),
    ("shoulder.L", "chest", (0.17, 1.50, 0.0), 0.08),
    ("elbow.L", "shoulder.L", (0.45, 1.50, 0.0), 0.055),
    ("hand.L", "elbow.L", (0.72, 1.50, 0.0), 0.045),
    ("shoulder.R", "chest", (-0.17, 1.50, 0.0), 0.08),
    ("elbow.R", "shoulder.R", (-0.45, 1.50, 0.0), 0.055),
    ("hand.R", "elbow.R", (-0.72, 1.50, 0.0), 0.045),
    ("thigh.L", "hips", (0.10, 0.92, 0.0), 0.10),
    ("knee.L", "thigh.L", (0.11, 0.50, 0.02), 0.075),
    ("foot.L", "knee.L", (0.11, 0.08, 0.0), 0.06),
    ("thigh.R", "hips", (-0.10, 0.92, 0.0), 0.10),
    ("knee.R", "thigh.R", (-0.11, 0.50, 0.02), 0.075),
    ("foot.R", "knee.R", (-0.11, 0.08, 0.0), 0.06),
)


def humanoid_skeleton() -> Skeleton:
  names = [n for n, _, _, _ in _HUMANOID]
  parents = [-1 if p is None else names.index(p) for _, p, _, _ in _HUMANOID]
  return Skeleton(np.array([x for _, _, x, _ in _HUMANOID]), np.array(parents), tuple(names))


def _capsule(a: np.ndarray, b: np.ndarray, radius: float, sections: int) -> Mesh:
  import trimesh

  axis = b - a
  length = float(np.linalg.norm(axis))
  cap = trimesh.creation.capsule(height=max(length, 1e-6), radius=radius,
                                 count=[sections, sections])
  # trimesh's capsule runs along z, centred at the origin.
  z = axis / length
  x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
  x /= np.linalg.norm(x)
  y = np.cross(z, x)
  rot = np.stack([x, y, z], axis=1)
  v = np.asarray(cap.vertices) @ rot.T + (a + b) / 2
  return Mesh(v, np.asarray(cap.faces, np.int64))


def capsule_humanoid(*, sections: int = 14) -> tuple[Mesh, Skeleton]:
  """The humanoid mesh (one capsule per bone, plus a head sphere) and its skeleton."""
  import trimesh

  skeleton = humanoid_skeleton()
  parts = []
  for (name, parent, _, radius), j in zip(_HUMANOID, range(skeleton.num_joints)):
    if parent is None:
      continue
    p = skeleton.parents[j]
    parts.append(_capsule(skeleton.joints[p], skeleton.joints[j], radius, sections))
  head = trimesh.creation.icosphere(subdivisions=3, radius=0.13)
  parts.append(Mesh(np.asarray(head.vertices) + skeleton.joints[skeleton.index("head")] +
                    [0, 0.06, 0], np.asarray(head.faces, np.int64)))
  offsets = np.cumsum([0] + [len(m.vertices) for m in parts[:-1]])
  vertices = np.concatenate([m.vertices for m in parts])
  faces = np.concatenate([m.faces + o for m, o in zip(parts, offsets)])
  return Mesh(vertices, faces), skeleton
