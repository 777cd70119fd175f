"""Skin weights of a procedural character's implicit surface: part distances blended per owner
joint, smoothed over the mesh and cut to a number of influences per vertex."""

from __future__ import annotations

import numpy as np

from jaxskel.data.procedural.config import ProceduralConfig
from jaxskel.data.procedural.parts import _Parts
from jaxskel.data.procedural.remesh import _adjacency


def _skin(parts: _Parts, v: np.ndarray, f: np.ndarray, parents: np.ndarray,
          cfg: ProceduralConfig) -> np.ndarray:
  """Skin weights of the implicit surface's vertices (see `jaxskel.data.procedural`)."""
  J = len(parents)
  D = parts.distances(v)
  near = np.argmin(D, axis=1)
  dmin = D[np.arange(len(v)), near]
  size = parts.size
  tau = cfg.weight_blend * np.minimum(size[None, :], size[near][:, None])
  w = np.clip(1.0 - (D - dmin[:, None]) / tau, 0.0, 1.0) ** 2
  adj = np.eye(J, dtype=bool)
  child = np.flatnonzero(parents >= 0)
  adj[child, parents[child]] = True
  adj[parents[child], child] = True
  owner = parts.owner
  w *= adj[owner[near]][:, owner]
  onehot = np.zeros((len(owner), J))
  onehot[np.arange(len(owner)), owner] = 1.0
  W = w @ onehot
  A = _adjacency(f, len(v))
  for _ in range(2):
    W = 0.5 * W + 0.5 * (A @ W)
  return W


def _limit_influences(W: np.ndarray, k: int, floor: float = 0.01) -> np.ndarray:
  W = W / np.maximum(W.sum(1, keepdims=True), 1e-30)
  if W.shape[1] > k:
    kth = -np.partition(-W, k - 1, axis=1)[:, k - 1:k]
    # ties at the k-th value: keep the first k by index
    keep = W > kth
    short = k - keep.sum(1)
    tie = (W == kth) & ~keep
    order = np.cumsum(tie, axis=1)
    keep |= tie & (order <= short[:, None])
    W = np.where(keep, W, 0.0)
  W = np.where(W >= floor, W, 0.0)
  top = np.argmax(W, axis=1)
  empty = W.sum(1) <= 0
  W[empty, top[empty]] = 1.0
  return W / W.sum(1, keepdims=True)
