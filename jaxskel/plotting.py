"""Pictures and text summaries of feature volumes (`jaxskel show`, `jaxskel features`).

Matplotlib is used through its object API with the Agg canvas (no pyplot, no global backend
switch), so plotting works headless and leaves the caller's matplotlib state alone.
"""

from __future__ import annotations

import os

import numpy as np

from jaxskel.errors import InputError
from jaxskel.features.volume import CHANNEL_UNITS, CHANNELS, FeatureVolume

_AXES = "xyz"
_TITLES = {
    "sdf": "signed distance",
    "k1": "k1 (max. curvature)",
    "k2": "k2 (min. curvature)",
    "lsd": "shape diameter",
    "density": "vertex density",
}
_UNITS = {
    "sdf": "normalised units (< 0 inside)",
    "k1": "1 / normalised units",
    "k2": "1 / normalised units",
    "lsd": "normalised units",
    "density": "1 / normalised units³",
}
_SURFACE_ONLY = ("k1", "k2", "lsd")


def default_slice(volume: FeatureVolume, axis: str) -> int:
  """The middle of the mask's extent along `axis` (the grid's middle when the mask is empty)."""
  a = _check_axis(axis)
  others = tuple(i for i in range(3) if i != a)
  hit = np.flatnonzero(volume.mask.any(axis=others))
  if len(hit) == 0:
    return volume.resolution // 2
  return int((hit[0] + hit[-1]) // 2)


def _check_axis(axis: str) -> int:
  if not isinstance(axis, str) or axis.lower() not in _AXES:
    raise InputError(None, f"axis must be one of x, y, z, got {axis!r}")
  return _AXES.index(axis.lower())


def _check_index(volume: FeatureVolume, axis: str, index) -> int:
  """The slice index (default: the middle of the mask), checked against the grid."""
  n = volume.resolution
  if index is None:
    index = default_slice(volume, axis)
  if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < n:
    raise InputError(None, f"slice index must be a whole number in 0..{n - 1}, got {index!r}")
  return int(index)


def _slice(a: np.ndarray, axis: int, index: int) -> np.ndarray:
  """A 2-D cross-section oriented for imshow(origin='lower'): rows are the vertical axis."""
  if axis == 0:  # x = const: horizontal z, vertical y
    return a[index, :, :]
  if axis == 1:  # y = const: horizontal x, vertical z
    return a[:, index, :].T
  return a[:, :, index].T  # z = const: horizontal x, vertical y


def _plane_axes(axis: int) -> tuple[int, int]:
  return {0: (2, 1), 1: (0, 2), 2: (0, 1)}[axis]


def plot_cross_sections(volume: FeatureVolume, *, axis: str = "z", index: int | None = None,
                        out_path: str | os.PathLike, dpi: int = 100) -> int:
  """Draws the cross-section `index` (default: the middle of the mask) perpendicular to `axis`
  of every channel and of the mask, side by side, with colour bars, and writes it (atomically) to
  `out_path` (the format follows the extension; PNG recommended).  Returns the slice index."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.colors import ListedColormap, TwoSlopeNorm
  from matplotlib.figure import Figure

  from jaxskel.io.atomic import atomic_path

  a = _check_axis(axis)
  n = volume.resolution
  index = _check_index(volume, axis, index)
  h = volume.voxel_size
  hor, ver = _plane_axes(a)
  o = volume.origin
  extent = [o[hor] - h / 2, o[hor] + (n - 0.5) * h, o[ver] - h / 2, o[ver] + (n - 0.5) * h]
  coord = o[a] + index * h
  surf = _slice(volume.surface, a, index)
  interior = _slice(volume.interior, a, index)

  fig = Figure(figsize=(4.0 * (len(CHANNELS) + 1), 4.4), dpi=dpi, layout="constrained")
  FigureCanvasAgg(fig)
  axes = fig.subplots(1, len(CHANNELS) + 1)
  for ax, name in zip(axes, CHANNELS):
    data = _slice(volume.channel(name), a, index).astype(np.float64)
    kwargs = dict(origin="lower", extent=extent, interpolation="nearest")
    if name == "sdf":
      lo, hi = min(float(data.min()), -1e-6), max(float(data.max()), 1e-6)
      im = ax.imshow(data, cmap="RdBu", norm=TwoSlopeNorm(0.0, lo, hi), **kwargs)
      if data.min() < 0 < data.max():
        xs = np.linspace(extent[0] + h / 2, extent[1] - h / 2, n)
        ys = np.linspace(extent[2] + h / 2, extent[3] - h / 2, n)
        ax.contour(xs, ys, data, levels=[0.0], colors="k", linewidths=0.8)
    elif name in _SURFACE_ONLY:
      shown = np.ma.masked_where(~surf, data)
      vals = data[surf]
      if name == "lsd":
        hi = float(np.percentile(vals, 99)) if vals.size else 1.0
        im = ax.imshow(shown, cmap="viridis", vmin=0, vmax=hi or 1.0, **kwargs)
      else:
        lim = float(np.percentile(np.abs(vals), 98)) if vals.size else 1.0
        im = ax.imshow(shown, cmap="coolwarm", vmin=-(lim or 1.0), vmax=lim or 1.0, **kwargs)
      ax.set_facecolor("0.85")
    else:
      im = ax.imshow(data, cmap="magma", **kwargs)
    cb = fig.colorbar(im, ax=ax, orientation="horizontal", shrink=0.9, pad=0.02)
    cb.set_label(_UNITS[name], fontsize=8)
    cb.ax.tick_params(labelsize=7)
    extra = " (surface voxels)" if name in _SURFACE_ONLY else ""
    ax.set_title(f"{_TITLES[name]}{extra}", fontsize=10)
  cat = np.where(surf, 2, np.where(interior, 1, 0))
  ax = axes[-1]
  im = ax.imshow(cat, origin="lower", extent=extent, interpolation="nearest",
                 cmap=ListedColormap(["white", "0.55", "tab:orange"]), vmin=-0.5, vmax=2.5)
  cb = fig.colorbar(im, ax=ax, orientation="horizontal", shrink=0.9, pad=0.02, ticks=[0, 1, 2])
  cb.ax.set_xticklabels(["outside", "interior", "surface"], fontsize=8)
  ax.set_title("loss mask", fontsize=10)
  for ax in axes:
    ax.set_xlabel(f"{_AXES[hor]} (normalised)", fontsize=8)
    ax.set_ylabel(f"{_AXES[ver]} (normalised)", fontsize=8)
    ax.tick_params(labelsize=7)
  fig.suptitle(f"{_AXES[a]} = {coord:.4f} (slice {index} of 0..{n - 1}), {n}³ voxels of "
               f"{h:.5f} normalised units", fontsize=11)
  path = os.fspath(out_path)
  fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
  with atomic_path(path) as tmp:
    fig.savefig(tmp, format=fmt)
  return index


def _range(values: np.ndarray) -> str:
  if values.size == 0:
    return "(none)"
  return f"{float(values.min()):.4g} .. {float(values.max()):.4g}"


def summary(volume: FeatureVolume) -> str:
  """A few lines for the terminal: grid, voxel counts, and the range of every channel."""
  n = volume.resolution
  h = volume.voxel_size
  interior = volume.interior
  surf = volume.surface
  t = volume.translation
  lines = [
      f"grid: {n}³ voxels of {h:.5f} normalised units (cube side {n * h:.4f}), voxel [0,0,0] "
      f"centred at ({volume.origin[0]:.4f}, {volume.origin[1]:.4f}, {volume.origin[2]:.4f})",
      f"normalised = input × {volume.scale:.6g} + ({t[0]:.4g}, {t[1]:.4g}, {t[2]:.4g})",
      f"voxels: {int(interior.sum())} interior, {int(surf.sum())} surface, "
      f"{int(volume.mask.sum())} in the loss mask ({100 * volume.mask.mean():.2f} % of the grid)",
  ]
  for name in CHANNELS:
    data = volume.channel(name)
    where = " on surface voxels" if name in _SURFACE_ONLY else ""
    vals = data[surf] if name in _SURFACE_ONLY else data.reshape(-1)
    lines.append(f"{name}: {_range(vals)} [{CHANNEL_UNITS[name]}]{where}")
  return "\n".join(lines)


def plot_probability_sections(volume: FeatureVolume, joint_prob: np.ndarray,
                              bone_prob: np.ndarray, *, axis: str = "z",
                              index: int | None = None, joints: np.ndarray | None = None,
                              parents: np.ndarray | None = None, slab: float = 1.5,
                              out_path: str | os.PathLike | None = None, dpi: int = 100):
  """The joint and bone probability maps' cross-section `index` perpendicular to `axis`, with
  the shape's outline (SDF = 0) and, when given, the joints (voxel coordinates) within `slab`
  voxels of the slice drawn on it (bones projected, faint).  Writes `out_path` atomically when
  given; returns the matplotlib Figure (it displays in a notebook)."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  a = _check_axis(axis)
  n = volume.resolution
  index = _check_index(volume, axis, index)
  for name, m in (("joint", joint_prob), ("bone", bone_prob)):
    if np.shape(m) != (n, n, n):
      raise InputError(None, f"{name} map of shape {np.shape(m)}, expected {(n, n, n)}")
  hor, ver = _plane_axes(a)
  fig = Figure(figsize=(9.0, 4.6), dpi=dpi, layout="constrained")
  FigureCanvasAgg(fig)
  axes = fig.subplots(1, 2)
  sdf = _slice(volume.channel("sdf"), a, index)
  for ax, name, m in zip(axes, ("joint", "bone"), (joint_prob, bone_prob)):
    data = _slice(np.asarray(m, np.float64), a, index)
    im = ax.imshow(data, origin="lower", cmap="inferno", vmin=0.0,
                   vmax=max(float(np.asarray(m).max()), 1e-6), interpolation="nearest")
    if sdf.min() < 0 < sdf.max():
      ax.contour(sdf, levels=[0.0], colors="w", linewidths=0.7)
    if joints is not None and len(joints):
      j = np.asarray(joints, np.float64)
      if parents is not None:
        for c, p in enumerate(np.asarray(parents)):
          if p >= 0:
            ax.plot([j[p, hor], j[c, hor]], [j[p, ver], j[c, ver]], color="c", lw=0.6,
                    alpha=0.5)
      near = np.abs(j[:, a] - index) <= slab
      ax.scatter(j[~near, hor], j[~near, ver], s=6, c="c", alpha=0.35, linewidths=0)
      ax.scatter(j[near, hor], j[near, ver], s=28, c="lime", edgecolors="k", linewidths=0.5)
    fig.colorbar(im, ax=ax, shrink=0.85).set_label(f"P({name})", fontsize=8)
    ax.set_title(f"{name} probability", fontsize=10)
    ax.set_xlabel(f"{_AXES[hor]} (voxels)", fontsize=8)
    ax.set_ylabel(f"{_AXES[ver]} (voxels)", fontsize=8)
    ax.set_xlim(-0.5, n - 0.5)
    ax.set_ylim(-0.5, n - 0.5)
  fig.suptitle(f"slice {index} of 0..{n - 1} along {_AXES[a]}"
               + ("" if joints is None else f"; joints within {slab:g} voxels in green"),
               fontsize=10)
  if out_path is not None:
    from jaxskel.io.atomic import atomic_path

    path = os.fspath(out_path)
    fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    with atomic_path(path) as tmp:
      fig.savefig(tmp, format=fmt)
  return fig
