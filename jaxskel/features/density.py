"""Vertex density: a Gaussian kernel density estimate of the mesh vertices at the voxel centres.

density(x) = 1/V · Σ_v (2π σ²)^(-3/2) · exp(-|x - v|² / 2σ²), a probability density in
1/normalised units³, with σ = `density_bandwidth` or `density_bandwidth_edges` (10, the paper's
value) × the mean edge length of the normalised mesh.  The authors' code built the kernel in
voxel units while measuring the edge length in mesh units, so its kernel was ~88× narrower.

Evaluation: the vertices are splatted trilinearly onto the grid and the separable kernel is
applied as three N × N matrix products (the kernel is not truncated: exact sums over every voxel
pair).  Splatting errs by at most ~(h / σ)² / 8 relative to the exact sum (h the voxel size):
below 1e-3 for the default bandwidth, which is many voxels wide.
"""

from __future__ import annotations

import numpy as np

from jaxskel.features.volume import FeatureConfig, Grid


def density_bandwidth(mean_edge: float, *, cfg: FeatureConfig) -> float:
  """σ in normalised units."""
  if cfg.density_bandwidth is not None:
    return float(cfg.density_bandwidth)
  return float(cfg.density_bandwidth_edges * mean_edge)


def splat(points: np.ndarray, *, grid: Grid) -> np.ndarray:
  """Trilinear splat of unit masses at points onto the voxel centres ((N, N, N) float64)."""
  n = grid.resolution
  idx = np.clip(grid.point_to_index(points), 0, n - 1)
  base = np.minimum(np.floor(idx).astype(np.int64), n - 2)
  frac = idx - base
  out = np.zeros(n ** 3)
  for corner in range(8):
    o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
    w = np.prod(np.where(o, frac, 1 - frac), axis=1)
    c = base + o
    out += np.bincount((c[:, 0] * n + c[:, 1]) * n + c[:, 2], weights=w, minlength=n ** 3)
  return out.reshape(n, n, n)


def vertex_density(vertices: np.ndarray, *, grid: Grid, bandwidth: float) -> np.ndarray:
  """The density channel ((N, N, N) float32, 1/normalised units³)."""
  v = np.asarray(vertices, np.float64)
  n = grid.resolution
  mass = splat(v, grid=grid)
  x = np.arange(n) * grid.voxel_size
  g = np.exp(-((x[:, None] - x[None, :]) ** 2) / (2 * bandwidth ** 2))
  out = np.tensordot(g, mass, (1, 0))  # [a, j, k]
  out = np.tensordot(out, g, (1, 1))  # [a, k, b]
  out = np.tensordot(out, g, (1, 1))  # [a, b, c]
  out *= 1.0 / (len(v) * (2 * np.pi * bandwidth ** 2) ** 1.5)
  return out.astype(np.float32)
