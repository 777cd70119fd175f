"""Vertex density: a Gaussian kernel density estimate of the mesh vertices at the voxel centres.

density(x) = 1/V · Σ_v (2π σ²)^(-3/2) · exp(-|x - v|² / 2σ²), a probability density in
1/normalised units³, with σ = `density_bandwidth` or `density_bandwidth_edges` (10, the paper's
value) × the mean edge length of the normalised mesh.  The authors' code built the kernel in
voxel units while measuring the edge length in mesh units, so its kernel was ~88× narrower.

Evaluation, exact up to interpolation error: every vertex is spread over the 4 × 4 × 4 nearest
nodes of an auxiliary lattice by cubic Lagrange weights (which reproduce the kernel as a cubic
in the vertex position), and the separable kernel from lattice nodes to voxel centres is applied
as three dense matrix products (not truncated).  The lattice is the voxel grid itself, refined
m = ceil(3 voxel_size / σ) times (at most 4) for narrow kernels, so its spacing is at most σ / 3;
the relative error is then below ~1e-3 wherever the density exceeds 1e-3 of its maximum
(checked against the brute-force sum in the tests).
"""

from __future__ import annotations

import numpy as np

from jaxskel.features.volume import FeatureConfig, Grid

MAX_REFINE = 4


def density_bandwidth(mean_edge: float, *, cfg: FeatureConfig) -> float:
  """σ in normalised units."""
  if cfg.density_bandwidth is not None:
    return float(cfg.density_bandwidth)
  return float(cfg.density_bandwidth_edges * mean_edge)


def _cubic_weights(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Nodes (floor(u) - 1 .. floor(u) + 2) and cubic Lagrange weights for positions u (M,)."""
  f = np.floor(u)
  t = u - f
  w = np.stack([-t * (t - 1) * (t - 2) / 6, (t + 1) * (t - 1) * (t - 2) / 2,
                -(t + 1) * t * (t - 2) / 2, (t + 1) * t * (t - 1) / 6], axis=1)
  nodes = f.astype(np.int64)[:, None] + np.arange(-1, 3)[None, :]
  return nodes, w


def vertex_density(vertices: np.ndarray, *, grid: Grid, bandwidth: float) -> np.ndarray:
  """The density channel ((N, N, N) float32, 1/normalised units³) of `vertices` (normalised)."""
  v = np.asarray(vertices, np.float64)
  n, h = grid.resolution, grid.voxel_size
  sigma = float(bandwidth)
  m = int(np.clip(np.ceil(3 * h / sigma), 1, MAX_REFINE))
  hf = h / m
  nf = (n - 1) * m + 1 + 2  # lattice nodes -1 .. (n - 1)·m + 1
  u = (v - grid.origin) / hf  # lattice coordinates (node a sits at (a - 1)·hf)
  nodes, weights = zip(*(_cubic_weights(u[:, i]) for i in range(3)))
  nodes = [np.clip(a + 1, 0, nf - 1) for a in nodes]  # +1: node -1 is column 0
  # lattice masses: 64 entries per vertex
  flat = ((nodes[0][:, :, None, None] * nf + nodes[1][:, None, :, None]) * nf
          + nodes[2][:, None, None, :]).reshape(-1)
  w = (weights[0][:, :, None, None] * weights[1][:, None, :, None]
       * weights[2][:, None, None, :]).reshape(-1)
  x = np.arange(n) * h
  xa = (np.arange(nf) - 1) * hf
  g = np.exp(-((x[:, None] - xa[None, :]) ** 2) / (2 * sigma ** 2))  # (n, nf)
  mass = np.bincount(flat, weights=w, minlength=nf ** 3).reshape(nf, nf, nf)
  out = np.tensordot(mass, g, (2, 1))  # [a, b, k]
  out = np.tensordot(out, g, (1, 1))  # [a, k, j]
  out = np.tensordot(g, out, (1, 0))  # [i, k, j]
  out = np.transpose(out, (0, 2, 1))
  out *= 1.0 / (len(v) * (2 * np.pi * sigma ** 2) ** 1.5)
  return np.maximum(out, 0).astype(np.float32)
