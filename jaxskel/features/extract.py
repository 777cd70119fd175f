"""`extract`: a mesh's five feature channels and loss mask on the grid, and its input checks."""

from __future__ import annotations

import time
import warnings

import jax
import numpy as np

from jaxskel.errors import InputError
from jaxskel.features import density as density_mod
from jaxskel.features import geometry, lsd, sdf, surface
from jaxskel.features.volume import FeatureConfig, FeatureVolume, FeatureWarning, grid_for
from jaxskel.io.meshes import LoadConfig, check_mesh, normalize

FLAT_TOLERANCE = 1e-9  # smallest / largest singular value of the centred vertices


def numpy_rng(key) -> np.random.Generator:
  """A numpy Generator seeded from a JAX PRNG key (typed or raw uint32), so that every random
  choice of the features is a function of the key."""
  if key is None:  # jax.random.PRNGKey(0)'s data, without running jax for it
    return np.random.default_rng([0, 0])
  try:
    data = jax.random.key_data(key)
  except TypeError:
    data = key
  return np.random.default_rng(np.asarray(data, np.uint32).reshape(-1).tolist())


def prepare_mesh(vertices: np.ndarray, faces: np.ndarray, *, cfg: FeatureConfig,
                 path: str | None = None, welded: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, dict]:
  """Checks a raw mesh and cleans it for feature extraction: `check_mesh` (weld, drop
  degenerate faces, size limits), duplicate faces removed, winding made consistent across
  manifold edges (`geometry.make_winding_consistent`), inside-out closed components flipped.
  Raises a one-line `InputError` for an empty, flat (coplanar: no volume) or single-triangle
  mesh.  Returns (vertices, faces, notes).

  `welded`: the arrays are a `Mesh` that `jaxskel.io.meshes.load_mesh` or `check_mesh`
  returned with `LoadConfig`'s ``weld`` and ``drop_degenerate`` on (the defaults, and the
  CLI's).  Then the weld and the degenerate-face drop are not repeated: on such arrays they
  change no bit (every vertex is already unique, so the weld's first-occurrence index is the
  identity, and no face is degenerate), and the weld's sort is the costly part of the check.
  The cheap checks (size limits, index range, finite coordinates, extent) still run, since the
  feature limits may be tighter than the loader's.  Raw arrays (the default) are checked whole.
  """
  load_cfg = LoadConfig(max_faces=cfg.max_faces, max_vertices=cfg.max_vertices,
                        weld=not welded, drop_degenerate=not welded)
  try:
    with np.errstate(over="ignore", invalid="ignore"):  # absurd coordinates: refused below
      mesh = check_mesh(vertices, faces, path=path, cfg=load_cfg)
  except InputError:
    raise
  except (TypeError, ValueError) as e:  # arrays that are not N × 3 / M × 3
    raise InputError(path, f"not a triangle mesh: {str(e).splitlines()[0][:200]}") from None
  v, f = mesh.vertices, geometry.dedupe_faces(mesh.faces)
  with np.errstate(over="ignore", invalid="ignore"):
    span = np.ptp(v, axis=0)
  if not np.all(np.isfinite(span)):
    raise InputError(path, "the vertex coordinates span more than the floating-point range")
  duplicates = len(mesh.faces) - len(f)
  if len(f) == 1:
    raise InputError(path, "the mesh is a single triangle: it has no volume")
  used = np.unique(f)
  centred = v[used] - v[used].mean(0)
  sv = np.linalg.svd(centred, compute_uv=False) if len(used) >= 3 else np.zeros(3)
  if len(sv) < 3 or sv[0] <= 0 or sv[2] <= FLAT_TOLERANCE * sv[0]:
    raise InputError(path, f"the mesh is flat (all {len(used)} vertices lie in one plane): it "
                     "has no volume")
  f, flipped_faces = geometry.make_winding_consistent(f)
  f, flipped = geometry.orient_closed_components(v, f)
  return v, f, {"faces": int(len(f)), "duplicate_faces": int(duplicates),
                "flipped_faces": flipped_faces, "flipped_components": flipped}


def extract_timed(vertices: np.ndarray, faces: np.ndarray, *, cfg: FeatureConfig = FeatureConfig(),
                  key=None, path: str | None = None, welded: bool = False
                  ) -> tuple[FeatureVolume, dict]:
  """`extract`, also returning wall-clock seconds per stage and a few notes."""
  rng = numpy_rng(key)
  times = {}
  t0 = time.perf_counter()
  v, f, notes = prepare_mesh(vertices, faces, cfg=cfg, path=path, welded=welded)
  vn, transform = normalize(v)
  grid = grid_for(vn, cfg=cfg)
  times["prepare"] = time.perf_counter() - t0

  t0 = time.perf_counter()
  dist = sdf.signed_distance(vn, f, grid=grid, cfg=cfg)
  times["sdf"] = time.perf_counter() - t0

  t0 = time.perf_counter()
  samples = surface.sample_surface(vn, f, grid=grid, distance=dist, cfg=cfg, rng=rng)
  surf = surface.surface_voxels(samples, grid=grid)
  edge = surface.mean_edge_length(vn, f)
  times["sampling"] = time.perf_counter() - t0

  t0 = time.perf_counter()
  k1, k2 = surface.principal_curvatures(samples, grid=grid, cfg=cfg)
  times["curvature"] = time.perf_counter() - t0

  t0 = time.perf_counter()
  diameter, engine = lsd.shape_diameter(vn, f, samples, grid=grid, distance=dist, cfg=cfg)
  times["lsd"] = time.perf_counter() - t0

  t0 = time.perf_counter()
  bw = density_mod.density_bandwidth(edge, cfg=cfg)
  dens = density_mod.vertex_density(vn[np.unique(f)], grid=grid, bandwidth=bw)
  times["density"] = time.perf_counter() - t0

  t0 = time.perf_counter()
  interior = dist.sdf < 0
  mask = interior | surf
  times["mask"] = time.perf_counter() - t0
  if not interior.any():
    warnings.warn(f"{path + ': ' if path else ''}the mesh has no interior at resolution "
                  f"{cfg.resolution} (an open sheet, or parts thinner than a voxel): the "
                  "features have an empty interior and the mask covers the surface only",
                  FeatureWarning, stacklevel=3)
  volume = FeatureVolume(np.stack([dist.sdf, k1, k2, diameter, dens]), mask, surf, grid.origin,
                         grid.voxel_size, transform.scale, transform.translation)
  notes.update(lsd_engine=engine, samples=int(len(samples.points)), mean_edge=edge,
               density_bandwidth=bw)
  return volume, {"seconds": times, **notes}


def extract(vertices: np.ndarray, faces: np.ndarray, *, cfg: FeatureConfig = FeatureConfig(),
            key=None, path: str | None = None, welded: bool = False) -> FeatureVolume:
  """The network input for a mesh given in its own (input) coordinates.

  The mesh is checked and cleaned (`prepare_mesh`), normalised with
  `jaxskel.io.meshes.normalize` (its scale and translation are stored in the result), and the
  channels are computed on the grid of `grid_for`: sdf (`sdf.signed_distance`), k1 and k2
  (`surface.principal_curvatures`), lsd (`lsd.shape_diameter`), density
  (`density.vertex_density`), and the mask (surface or interior voxels).  `key` (a JAX PRNG key,
  default ``PRNGKey(0)``) drives the surface sampling and ray patterns; `path` only names the
  mesh in errors and warnings.  A mesh with no interior voxel gets a `FeatureWarning`.
  `welded`: True for a mesh straight from `jaxskel.io.meshes.load_mesh` (default
  `LoadConfig`), which is then not welded a second time (see `prepare_mesh`); the features are
  bit-identical either way.
  """
  return extract_timed(vertices, faces, cfg=cfg, key=key, path=path, welded=welded)[0]
