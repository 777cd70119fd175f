"""Global bilateral symmetry: detect the plane (not assumed at x = 0), reflect and average maps.

Detection: sample the surface (area-weighted), then for candidate planes through the samples'
centroid — normals along the coordinate axes and the principal axes — reflect the samples and
measure how far they land from the surface (mean nearest-sample distance over the bounding-box
diagonal).  The best candidate is refined by iterating: match each reflected sample to its
nearest sample, fit the plane that best bisects the matched pairs, repeat.  The plane is
accepted when the refined score is below ``tolerance``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree


@dataclasses.dataclass(frozen=True)
class SymmetryConfig:
  """samples: surface samples.  tolerance: accept when the mean distance between the reflected
  and the original surface is below this fraction of the bounding-box diagonal.  refine:
  refinement iterations.  seed: sampling seed."""

  samples: int = 4000
  tolerance: float = 0.01
  refine: int = 8
  seed: int = 0


@dataclasses.dataclass(frozen=True)
class Plane:
  """Points x with normal · x = offset; `score` is the mean reflected-surface distance / diag."""

  normal: np.ndarray
  offset: float
  score: float

  def reflect(self, points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, np.float64)
    return p - 2 * (p @ self.normal - self.offset)[..., None] * self.normal

  def transformed(self, scale: float, translation: np.ndarray) -> "Plane":
    """The same plane after x → x · scale + translation."""
    return Plane(self.normal, float(self.offset * scale + self.normal @ translation), self.score)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng) -> np.ndarray:
  tri = vertices[faces]
  area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
  face = rng.choice(len(faces), size=n, p=area / area.sum())
  r1, r2 = rng.uniform(size=(2, n))
  s = np.sqrt(r1)
  bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
  return np.einsum("pk,pki->pi", bary, tri[face])


def _score(points, tree, normal, offset, diag):
  refl = points - 2 * (points @ normal - offset)[:, None] * normal
  d, idx = tree.query(refl)
  return float(d.mean() / diag), idx


def detect(vertices: np.ndarray, faces: np.ndarray, *, cfg: SymmetryConfig = SymmetryConfig()
           ) -> Plane | None:
  """The mesh's bilateral symmetry plane, or None when it has none within the tolerance."""
  rng = np.random.default_rng(cfg.seed)
  pts = sample_surface(np.asarray(vertices, np.float64), np.asarray(faces), cfg.samples, rng)
  diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
  tree = cKDTree(pts)
  c = pts.mean(0)
  _, vecs = np.linalg.eigh(np.cov((pts - c).T))
  candidates = [np.eye(3)[i] for i in range(3)] + [vecs[:, i] for i in range(3)]
  best = None
  for n in candidates:
    n = n / np.linalg.norm(n)
    s, _ = _score(pts, tree, n, float(n @ c), diag)
    if best is None or s < best[0]:
      best = (s, n, float(n @ c))
  s, n, off = best
  # Refine on the vertices: artists' symmetric meshes have mirrored vertices, so reflected
  # vertices find their exact partners (random samples only find near ones).
  verts = np.unique(np.asarray(vertices, np.float64), axis=0)
  if len(verts) > 20000:
    verts = verts[rng.choice(len(verts), 20000, replace=False)]
  vtree = cKDTree(verts)
  for _ in range(cfg.refine):
    refl = verts - 2 * (verts @ n - off)[:, None] * n
    dist, idx = vtree.query(refl)
    q = verts[idx]  # the partner of each vertex
    d = verts - q
    # Pairs across the plane whose reflection lands close (trimmed: the better half).
    keep = (np.linalg.norm(d, axis=1) > 1e-9 * diag) & (dist <= np.median(dist))
    if keep.sum() < 10:
      break
    # The plane bisecting the pairs: normal along the mean (sign-aligned) pair direction,
    # through the mean of the pair midpoints.
    dirs = d[keep] * np.sign(d[keep] @ n)[:, None]
    new_n = dirs.mean(0)
    new_n /= np.linalg.norm(new_n)
    new_off = float(((verts[keep] + q[keep]) / 2).mean(0) @ new_n)
    new_s, _ = _score(pts, tree, new_n, new_off, diag)
    if new_s > s * 1.05:
      break
    converged = abs(new_n @ n) > 1 - 1e-12 and abs(new_off - off) < 1e-9 * diag
    s, n, off = new_s, new_n, new_off
    if converged:
      break
  if s > cfg.tolerance:
    return None
  return Plane(n, off, s)


def symmetrize_volume(volume: np.ndarray, plane_voxels: Plane) -> np.ndarray:
  """(V + V∘reflect) / 2 for a volume indexed in voxel coordinates and a plane given in voxel
  coordinates; exact flip when the plane is a grid mid-plane, trilinear otherwise."""
  shape = volume.shape
  n = plane_voxels.normal
  axis = int(np.argmax(np.abs(n)))
  if abs(abs(n[axis]) - 1) < 1e-9:
    c2 = 2 * plane_voxels.offset * np.sign(n[axis])  # reflection x → 2c - x along the axis
    if abs(c2 - round(c2)) < 1e-6 and round(c2) == shape[axis] - 1:
      return (volume + np.flip(volume, axis)) / 2
  grid = np.stack(np.meshgrid(*[np.arange(s, dtype=np.float64) for s in shape], indexing="ij"),
                  -1).reshape(-1, 3)
  refl = plane_voxels.reflect(grid)
  sampled = map_coordinates(volume, refl.T, order=1, mode="constant", cval=0.0).reshape(shape)
  return (volume + sampled) / 2
