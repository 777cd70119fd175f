"""Pictures of meshes with their skeletons (matplotlib, orthographic, no display needed).

`draw_rig(ax, mesh, skeleton)` draws into a matplotlib 2D axes: the mesh as shaded,
back-face-culled, depth-sorted triangles (semi-transparent so the skeleton shows through, or
coloured by skin weights), the bones as lines and the joints as dots on top.  Left joints
(``.L``) are blue, right ones (``.R``) red, the others dark; the root is a larger dot.
`gallery(characters, path)` writes one PNG with a titled cell per character.
"""

from __future__ import annotations

import math
import os
from typing import Sequence

import numpy as np

from jaxskel.io import atomic
from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Skeleton

# (yaw about +y in degrees, pitch in degrees): the camera looks at the character from there
VIEWS = {"front": (0.0, 0.0), "back": (180.0, 0.0), "side": (90.0, 0.0), "left": (90.0, 0.0),
         "right": (-90.0, 0.0), "top": (0.0, 89.0), "three_quarter": (35.0, 14.0)}

LEFT_COLOR = "#1f5fbf"
RIGHT_COLOR = "#c8322d"
CENTRE_COLOR = "#222222"
MESH_COLOR = (0.74, 0.77, 0.82)


def view_matrix(view: str | tuple[float, float]) -> np.ndarray:
  """3 × 3 rotation taking world (y up, character facing +z) to camera coordinates (x right,
  y up, z toward the viewer).  `view` is a name of `VIEWS` or (yaw, pitch) in degrees."""
  yaw, pitch = VIEWS[view] if isinstance(view, str) else view
  a, b = math.radians(yaw), math.radians(pitch)
  # yaw: the camera moves around +y toward the character's left (+x) side
  Ry = np.array([[math.cos(a), 0.0, -math.sin(a)], [0.0, 1.0, 0.0],
                 [math.sin(a), 0.0, math.cos(a)]])
  Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(b), -math.sin(b)],
                 [0.0, math.sin(b), math.cos(b)]])
  return Rx @ Ry


def joint_colors(num_joints: int) -> np.ndarray:
  """Distinct, stable colours for skin-weight pictures (J × 3)."""
  import matplotlib

  cmap = matplotlib.colormaps["tab20"]
  idx = (np.arange(num_joints) * 7) % 20
  return np.asarray(cmap(idx))[:, :3]


def _side_color(name: str) -> str:
  return LEFT_COLOR if name.endswith(".L") else RIGHT_COLOR if name.endswith(".R") else \
      CENTRE_COLOR


def draw_rig(ax, mesh: Mesh, skeleton: Skeleton | None, *, view="three_quarter",
             weights: np.ndarray | None = None, alpha: float | None = None,
             mesh_color=MESH_COLOR, joint_size: float = 9.0, bone_width: float = 1.6,
             max_faces: int = 60_000) -> None:
  """Draws `mesh` and `skeleton` into the 2D axes `ax` (orthographic projection).

  view: a name of `VIEWS` ("front", "side", "three_quarter", "top", ...) or (yaw, pitch).
  weights: N × J skin weights; when given the mesh is coloured by them (opaque by default).
  alpha: mesh opacity (default 0.5, or 0.92 with weights).
  """
  from matplotlib.collections import LineCollection, PolyCollection

  R = view_matrix(view)
  v = np.asarray(mesh.vertices, np.float64) @ R.T
  f = np.asarray(mesh.faces, np.int64)
  if len(f) > max_faces:
    f = f[np.linspace(0, len(f) - 1, max_faces).astype(np.int64)]
  tri = v[f]
  n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
  norm = np.linalg.norm(n, axis=1)
  ok = norm > 0
  n[ok] /= norm[ok, None]
  front = ok & (n[:, 2] > 0)
  tri, n, f = tri[front], n[front], f[front]
  order = np.argsort(tri[:, :, 2].mean(1), kind="stable")  # far first
  tri, n, f = tri[order], n[order], f[order]
  light = np.array([-0.35, 0.55, 0.76])
  light /= np.linalg.norm(light)
  shade = 0.38 + 0.62 * np.clip(n @ light, 0.0, 1.0)
  if weights is not None:
    cols = np.asarray(weights, np.float64) @ joint_colors(skeleton.num_joints if skeleton is not
                                                          None else weights.shape[1])
    base = cols[f].mean(1)
    a = 0.92 if alpha is None else alpha
  else:
    base = np.broadcast_to(np.asarray(mesh_color, np.float64), (len(f), 3))
    a = 0.5 if alpha is None else alpha
  rgb = np.clip(base * shade[:, None] + 0.06 * shade[:, None] ** 8, 0.0, 1.0)
  rgba = np.concatenate([rgb, np.full((len(rgb), 1), a)], 1)
  ax.add_collection(PolyCollection(tri[:, :, :2], facecolors=rgba, edgecolors="none",
                                   antialiased=False, zorder=1))
  pts = v[:, :2]
  lo, hi = pts.min(0), pts.max(0)
  if skeleton is not None and skeleton.num_joints:
    j = skeleton.joints @ R.T
    bones = skeleton.bones
    if len(bones):
      segs = np.stack([j[bones[:, 0], :2], j[bones[:, 1], :2]], 1)
      cols = [_side_color(skeleton.names[c]) for c in bones[:, 1]]
      ax.add_collection(LineCollection(segs, colors="white", linewidths=bone_width + 1.6,
                                       zorder=3, capstyle="round"))
      ax.add_collection(LineCollection(segs, colors=cols, linewidths=bone_width, zorder=4,
                                       capstyle="round"))
    cols = [_side_color(nm) for nm in skeleton.names]
    ax.scatter(j[:, 0], j[:, 1], s=joint_size, c=cols, edgecolors="white", linewidths=0.5,
               zorder=5)
    r = skeleton.root
    ax.scatter(j[r:r + 1, 0], j[r:r + 1, 1], s=joint_size * 3.5, c="#f0a020",
               edgecolors="black", linewidths=0.6, zorder=6)
    lo, hi = np.minimum(lo, j[:, :2].min(0)), np.maximum(hi, j[:, :2].max(0))
  pad = 0.04 * float(np.max(hi - lo))
  ax.set_xlim(lo[0] - pad, hi[0] + pad)
  ax.set_ylim(lo[1] - pad, hi[1] + pad)
  ax.set_aspect("equal")
  ax.set_axis_off()


def _auto_view(mesh: Mesh) -> str:
  """"front" for characters wider than deep, "side" for long ones (quadrupeds, fish...)."""
  ext = np.ptp(np.asarray(mesh.vertices), axis=0)
  return "front" if ext[0] >= 0.75 * ext[2] else "side"


def gallery(characters: Sequence, out_path: str | os.PathLike, *, columns: int = 5,
            views: Sequence = ("three_quarter", "auto"), weights_view: bool = True,
            title: str | None = None, dpi: int = 110) -> None:
  """Writes one PNG: a titled cell per character (anything with ``mesh`` and ``rig`` or
  ``skeleton``, optionally ``category``, ``name`` and ``meta``).  Each cell shows the first
  view as a see-through mesh with the skeleton and the second (``"auto"``: front or side,
  whichever shows more) coloured by skin weights, when `weights_view` and there are weights."""
  from matplotlib.figure import Figure

  chars = list(characters)
  if not chars:
    raise ValueError("gallery needs at least one character")
  columns = max(1, min(columns, len(chars)))
  rows = math.ceil(len(chars) / columns)
  per = len(views)
  cell_h, head_h = 3.0, 0.55 if title else 0.1
  fig_h = cell_h * rows + head_h
  fig = Figure(figsize=(2.2 * per * columns, fig_h), facecolor="white")
  gs = fig.add_gridspec(rows, columns * per, hspace=0.22, wspace=0.03, left=0.005,
                        right=0.995, bottom=0.005, top=1 - (head_h + 0.42) / fig_h)
  for i, ch in enumerate(chars):
    r, c = divmod(i, columns)
    rig = getattr(ch, "rig", None)
    skeleton = getattr(ch, "skeleton", None) or (rig.skeleton if rig is not None else None)
    w = rig.weights if rig is not None else None
    axes = [fig.add_subplot(gs[r, c * per + k]) for k in range(per)]
    for k, (ax, view) in enumerate(zip(axes, views)):
      colour = weights_view and w is not None and k == 1
      view = _auto_view(ch.mesh) if view == "auto" else view
      draw_rig(ax, ch.mesh, skeleton, view=view, weights=w if colour else None)
    meta = getattr(ch, "meta", None) or {}
    head = getattr(ch, "category", None) or getattr(ch, "name", "")
    variant = meta.get("variant")
    label = f"{head}" + (f" · {variant}" if variant and variant != head else "")
    stats = (f"{skeleton.num_joints} joints, {len(ch.mesh.faces) / 1000:.1f}k faces"
             if skeleton is not None else f"{len(ch.mesh.faces) / 1000:.1f}k faces")
    box0 = gs[r, c * per].get_position(fig)
    box1 = gs[r, c * per + per - 1].get_position(fig)
    xm = (box0.x0 + box1.x1) / 2
    fig.text(xm, box0.y1 + 0.2 / fig_h, label, ha="center", va="bottom", fontsize=11,
             fontweight="bold")
    fig.text(xm, box0.y1 + 0.03 / fig_h, stats, ha="center", va="bottom", fontsize=8.5,
             color="#555555")
  if title:
    fig.text(0.5, 1 - 0.1 / fig_h, title, ha="center", va="top", fontsize=14,
             fontweight="bold")
  out_path = os.fspath(out_path)
  ext = os.path.splitext(out_path)[1].lower().lstrip(".") or "png"
  with atomic.atomic_path(out_path) as tmp:
    fig.savefig(tmp, dpi=dpi, format=ext, facecolor="white")
