"""The feature grid, its configuration, the `FeatureVolume` result and its file format.

Grid layout (see `grid_for`): a cube of ``N³`` voxels whose centre is the centre of the normalised
shape's bounding box.  The longest bounding-box side (1 after `jaxskel.io.meshes.normalize`) spans
``N - 2·pad`` voxels, so ``voxel_size = 1 / (N - 2·pad)`` and the shape keeps ``pad`` empty voxels
to every face of the cube.  ``origin`` is the centre of voxel ``[0, 0, 0]``; voxel ``[i, j, k]``
has its centre at ``origin + voxel_size · (i, j, k)`` in the normalised frame (x, y, z).
"""

from __future__ import annotations

import dataclasses
import math
import os
import zipfile
from typing import IO, ClassVar, Collection

import numpy as np

from jaxskel.errors import InputError
from jaxskel.io.meshes import Transform

CHANNELS = ("sdf", "k1", "k2", "lsd", "density")
"""Channel order of `FeatureVolume.channels` (and of the network's input)."""

CHANNEL_UNITS = {
    "sdf": "normalised units, < 0 inside",
    "k1": "1/normalised units, > 0 convex",
    "k2": "1/normalised units, > 0 convex",
    "lsd": "normalised units",
    "density": "1/normalised units³ (a probability density of the vertices)",
}

FORMAT_NAME = "jaxskel.features"
FORMAT_VERSION = 1
MIN_RESOLUTION, MAX_RESOLUTION = 16, 256


class FeatureWarning(UserWarning):
  """A mesh whose features were computed but are probably not what the user wanted
  (e.g. an open sheet with no interior).  The CLI prints these as ``jaxskel: warning: ...``."""


def _positive(name, value, *, integer=False, minimum=None, maximum=None):
  kinds = (int, np.integer) if integer else (int, float, np.number)
  ok = isinstance(value, kinds)
  if not ok or isinstance(value, bool) or not np.isfinite(value):
    raise InputError(None, f"{name} must be a {'whole' if integer else 'finite'} number, "
                     f"got {value!r}")
  lo = 0 if minimum is None else minimum
  if (minimum is None and not value > 0) or (minimum is not None and value < minimum):
    raise InputError(None, f"{name} must be {'> 0' if minimum is None else f'>= {lo}'}, "
                     f"got {value!r}")
  if maximum is not None and value > maximum:
    raise InputError(None, f"{name} must be <= {maximum}, got {value!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class FeatureConfig:
  """Everything `extract` and the channel functions can be told.  Lengths are in voxels unless
  the name says otherwise.

  resolution: N, the grid has N³ voxels (88 in the paper; 16..256 accepted, 32..128 tested).
  pad_voxels: empty voxels between the shape's bounding box and each face of the cube.
  band_voxels: half-width of the band around the surface where distances are exact
    point-to-triangle distances (>= 1); further out they come from closest-point propagation.
  sample_spacing_voxels: mean spacing of the dense surface sampling (area density
    1 / (spacing · voxel_size)²).  The samples define the surface voxels.
  curvature_neighbours: points in each quadratic patch fit (k nearest support samples).
  curvature_radius_voxels: the fit's neighbourhood radius; the support samples are thinned so
    that `curvature_neighbours` of them cover it.  Curvature is measured at this scale: on a
    mesh whose facets are larger, flat facets read 0 and their creases high.
  curvature_max_normal_angle_deg: neighbours whose normal turns more than this from the centre
    sample's normal are left out of its fit (the other side of a thin part, a touching part).
  curvature_samples_per_voxel: patches fitted per surface voxel (at that many of its samples,
    chosen at random; the voxel records their mean).
  lsd_rays / lsd_cone_angle_deg: rays per sample and the full opening angle of their cone,
    around the inward normal.  Wide cones read short on rounded parts: on a sphere the median
    chord is 2r · (1 + cos(angle / 2)) / 2 (1.7 % short at 30°; Shapira et al.'s 120°: 25 %).
  lsd_samples_per_voxel: surface samples per surface voxel whose rays are cast (the voxel
    records the mean over them).
  lsd_engine: "auto" (Embree through trimesh + embreex when importable, else the built-in
    caster), "embree" (required), or "builtin".
  density_bandwidth_edges: Gaussian bandwidth (standard deviation) of the vertex density, in
    mean edge lengths of the normalised mesh (10 in the paper).
  density_bandwidth: an absolute bandwidth in normalised units; overrides the above when set.
  max_faces / max_vertices: larger meshes are refused (one-line `InputError`).
  """

  resolution: int = 88
  pad_voxels: int = 3
  band_voxels: float = 2.0
  sample_spacing_voxels: float = 0.5
  curvature_neighbours: int = 32
  curvature_radius_voxels: float = 2.0
  curvature_max_normal_angle_deg: float = 100.0
  curvature_samples_per_voxel: int = 2
  lsd_rays: int = 16
  lsd_cone_angle_deg: float = 30.0
  lsd_samples_per_voxel: int = 1
  lsd_engine: str = "auto"
  density_bandwidth_edges: float = 10.0
  density_bandwidth: float | None = None
  max_faces: int = 2_000_000
  max_vertices: int = 2_000_000

  def __post_init__(self):
    _positive("resolution", self.resolution, integer=True, minimum=MIN_RESOLUTION,
              maximum=MAX_RESOLUTION)
    _positive("pad_voxels", self.pad_voxels, integer=True, minimum=2)
    if self.resolution - 2 * self.pad_voxels < 8:
      raise InputError(None, f"pad_voxels={self.pad_voxels} leaves fewer than 8 voxels for the "
                       f"shape at resolution {self.resolution}")
    _positive("band_voxels", self.band_voxels, minimum=1.0, maximum=8.0)
    _positive("sample_spacing_voxels", self.sample_spacing_voxels, maximum=2.0)
    _positive("curvature_neighbours", self.curvature_neighbours, integer=True, minimum=8,
              maximum=256)
    _positive("curvature_radius_voxels", self.curvature_radius_voxels, maximum=16.0)
    _positive("curvature_max_normal_angle_deg", self.curvature_max_normal_angle_deg,
              maximum=180.0)
    _positive("curvature_samples_per_voxel", self.curvature_samples_per_voxel, integer=True,
              minimum=1, maximum=64)
    _positive("lsd_rays", self.lsd_rays, integer=True, minimum=1, maximum=256)
    _positive("lsd_cone_angle_deg", self.lsd_cone_angle_deg, minimum=0.0, maximum=179.0)
    _positive("lsd_samples_per_voxel", self.lsd_samples_per_voxel, integer=True, minimum=1,
              maximum=64)
    if self.lsd_engine not in ("auto", "embree", "builtin"):
      raise InputError(None, f"lsd_engine must be 'auto', 'embree' or 'builtin', "
                       f"got {self.lsd_engine!r}")
    _positive("density_bandwidth_edges", self.density_bandwidth_edges)
    if self.density_bandwidth is not None:
      _positive("density_bandwidth", self.density_bandwidth)
    _positive("max_faces", self.max_faces, integer=True, minimum=1)
    _positive("max_vertices", self.max_vertices, integer=True, minimum=3)


@dataclasses.dataclass(frozen=True, eq=False)
class Grid:
  """A cubic grid: N³ voxels of side `voxel_size`; `origin` is the centre of voxel [0, 0, 0]."""

  resolution: int
  origin: np.ndarray
  voxel_size: float

  def __post_init__(self):
    object.__setattr__(self, "origin", np.asarray(self.origin, np.float64).reshape(3))
    object.__setattr__(self, "voxel_size", float(self.voxel_size))
    object.__setattr__(self, "resolution", int(self.resolution))

  @property
  def shape(self) -> tuple[int, int, int]:
    return (self.resolution,) * 3

  def index_to_point(self, index) -> np.ndarray:
    """Voxel indices (integer or fractional, ... × 3) to normalised coordinates."""
    return self.origin + self.voxel_size * np.asarray(index, np.float64)

  def point_to_index(self, points) -> np.ndarray:
    """Normalised coordinates to fractional voxel indices (round to get the voxel)."""
    return (np.asarray(points, np.float64) - self.origin) / self.voxel_size

  def voxel_of(self, points) -> np.ndarray:
    """The voxel containing each point (int64, clipped to the grid)."""
    idx = np.rint(self.point_to_index(points)).astype(np.int64)
    return np.clip(idx, 0, self.resolution - 1)

  def axis_centres(self) -> np.ndarray:
    """(3, N) voxel-centre coordinates along x, y and z."""
    return self.origin[:, None] + self.voxel_size * np.arange(self.resolution)[None, :]


def grid_for(vertices: np.ndarray, *, cfg: FeatureConfig) -> Grid:
  """The grid for normalised vertices: bounding-box centre at the cube's centre, the longest
  side over N - 2·pad voxels (for a normalised mesh, voxel_size = 1 / (N - 2·pad))."""
  v = np.asarray(vertices, np.float64)
  lo, hi = v.min(0), v.max(0)
  n = cfg.resolution
  h = float(np.max(hi - lo)) / (n - 2 * cfg.pad_voxels)
  centre = (lo + hi) / 2
  return Grid(n, centre - h * (n - 1) / 2, h)


@dataclasses.dataclass(frozen=True, eq=False)
class FeatureVolume:
  """The network's input for one mesh.

  channels: (5, N, N, N) float32 in the order of `CHANNELS` (sdf, k1, k2, lsd, density), indexed
    [channel, x, y, z] in the normalised frame; units in `CHANNEL_UNITS`.
  mask: (N, N, N) bool, surface or interior voxels (where the loss is computed).
  surface: (N, N, N) bool, voxels that contain surface samples (they carry k1, k2, lsd).
  origin: centre of voxel [0, 0, 0] (normalised units); voxel_size (normalised units).
  scale, translation: normalised = input · scale + translation.
  """

  channels: np.ndarray
  mask: np.ndarray
  surface: np.ndarray
  origin: np.ndarray
  voxel_size: float
  scale: float
  translation: np.ndarray

  CHANNELS: ClassVar[tuple[str, ...]] = CHANNELS

  def __post_init__(self):
    ch = np.asarray(self.channels, np.float32)
    if ch.ndim != 4 or ch.shape[0] != len(CHANNELS) or len(set(ch.shape[1:])) != 1:
      raise InputError(None, f"feature channels must have shape (5, N, N, N), got {ch.shape}")
    object.__setattr__(self, "channels", ch)
    for name in ("mask", "surface"):
      m = np.asarray(getattr(self, name))
      if m.shape != ch.shape[1:]:
        raise InputError(None, f"{name} has shape {m.shape}, the channels {ch.shape[1:]}")
      object.__setattr__(self, name, m.astype(bool))
    object.__setattr__(self, "origin", np.asarray(self.origin, np.float64).reshape(3))
    object.__setattr__(self, "translation", np.asarray(self.translation, np.float64).reshape(3))
    object.__setattr__(self, "voxel_size", float(self.voxel_size))
    object.__setattr__(self, "scale", float(self.scale))

  # channels by name
  @property
  def sdf(self) -> np.ndarray:
    return self.channels[0]

  @property
  def k1(self) -> np.ndarray:
    return self.channels[1]

  @property
  def k2(self) -> np.ndarray:
    return self.channels[2]

  @property
  def lsd(self) -> np.ndarray:
    return self.channels[3]

  @property
  def density(self) -> np.ndarray:
    return self.channels[4]

  def channel(self, name: str) -> np.ndarray:
    return self.channels[CHANNELS.index(name)]

  @property
  def interior(self) -> np.ndarray:
    """Voxels whose centre is inside the shape (sdf < 0)."""
    return self.sdf < 0

  @property
  def resolution(self) -> int:
    return int(self.channels.shape[1])

  @property
  def grid(self) -> Grid:
    return Grid(self.resolution, self.origin, self.voxel_size)

  @property
  def transform(self) -> Transform:
    """The input → normalised `Transform` (``invert`` maps normalised points back)."""
    return Transform(self.scale, self.translation)

  # coordinates: voxel index ↔ normalised ↔ input
  def index_to_normalised(self, index) -> np.ndarray:
    return self.grid.index_to_point(index)

  def normalised_to_index(self, points) -> np.ndarray:
    """Fractional voxel indices; ``np.rint`` gives the voxel containing the point."""
    return self.grid.point_to_index(points)

  def index_to_input(self, index) -> np.ndarray:
    return self.transform.invert(self.index_to_normalised(index))

  def input_to_index(self, points) -> np.ndarray:
    return self.normalised_to_index(self.transform.apply(points))


# ---------------------------------------------------------------------------------- file format

_ARRAY_KEYS = CHANNELS + ("mask", "surface")


def save_volume(path: str | os.PathLike, volume: FeatureVolume, *, compress: bool = True) -> None:
  """Writes `volume` as .npz (atomically): float32 `sdf k1 k2 lsd density` and bool
  `mask surface`, each (N, N, N) [x, y, z]; `origin`, `voxel_size`, `scale`, `translation`
  (float64); `format` and `format_version`."""
  from jaxskel.io.atomic import atomic_path

  arrays = {name: volume.channels[i] for i, name in enumerate(CHANNELS)}
  arrays.update(mask=volume.mask, surface=volume.surface,
                origin=volume.origin, voxel_size=np.float64(volume.voxel_size),
                scale=np.float64(volume.scale), translation=volume.translation,
                format=np.str_(FORMAT_NAME), format_version=np.int64(FORMAT_VERSION))
  writer = np.savez_compressed if compress else np.savez
  with atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      writer(f, **arrays)
      f.flush()
      os.fsync(f.fileno())


_NPY_KINDS = "biufSU"  # plain numbers, bools and strings: no objects, no structured records
_NPY_HEADER_MAX = 10_000


def read_npz(source: str | os.PathLike | IO[bytes], *, path: str | None,
             max_array_bytes: int, max_total_bytes: int, keys: Collection[str] | None = None,
             max_members: int = 64, what: str = ".npz") -> dict[str, np.ndarray]:
  """The arrays of an ``.npz`` (a zip of ``.npy`` files) without trusting it: the member sizes
  in the zip's central directory and each ``.npy`` header's shape and dtype are checked against
  the limits *before* anything is inflated or allocated, so a zip bomb (gigabytes of zeros
  compressed to kilobytes) or a header lying about its shape is refused, never unpacked.

  `keys`: read only these members (others are not inflated).  No pickles, object or structured
  dtypes.  Every problem is a one-line `InputError` naming `path`."""

  def bad(problem):
    return InputError(path, f"not a usable {what}: {problem}")

  try:
    zf = zipfile.ZipFile(source)
  except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError,
          NotImplementedError) as e:
    raise bad(f"not a zip archive ({str(e).splitlines()[0][:120] if str(e) else type(e).__name__})"
              ) from None
  with zf:
    infos = zf.infolist()
    if len(infos) > max_members:
      raise bad(f"{len(infos)} members, more than {max_members}")
    chosen, total = [], 0
    for info in infos:
      name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
      if keys is not None and name not in keys:
        continue
      if not info.filename.endswith(".npy") or info.is_dir():
        raise bad(f"member {info.filename[:80]!r} is not an .npy array")
      if info.file_size > max_array_bytes + _NPY_HEADER_MAX + 16:
        raise bad(f"member {info.filename[:80]!r} inflates to {info.file_size:,} bytes, more "
                  f"than the {max_array_bytes:,} an array may have")
      total += info.file_size
      if total > max_total_bytes:
        raise bad(f"its arrays inflate to more than {max_total_bytes:,} bytes")
      chosen.append((name, info))
    out = {}
    for name, info in chosen:
      try:
        with zf.open(info) as f:
          out[name] = _read_npy(f, info, max_array_bytes, bad)
      except InputError:
        raise
      except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError,
              RuntimeError) as e:  # bad CRC, truncated, encrypted, unknown compression
        msg = str(e).splitlines()[0][:160] if str(e) else type(e).__name__
        raise bad(f"member {info.filename[:80]!r}: {msg}") from None
  return out


def _read_npy(f, info: zipfile.ZipInfo, max_array_bytes: int, bad) -> np.ndarray:
  version = np.lib.format.read_magic(f)
  if version == (1, 0):
    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f, _NPY_HEADER_MAX)
  elif version in ((2, 0), (3, 0)):
    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f, _NPY_HEADER_MAX)
  else:
    raise bad(f"member {info.filename!r}: .npy version {version}")
  if dtype.hasobject or dtype.kind not in _NPY_KINDS or dtype.fields is not None or (
      dtype.subdtype is not None):
    raise bad(f"member {info.filename!r} has dtype {dtype}, not plain numbers")
  if any(not isinstance(n, int) or n < 0 for n in shape) or len(shape) > 8:
    raise bad(f"member {info.filename!r} has shape {shape}")
  nbytes = math.prod(shape) * dtype.itemsize
  if nbytes > max_array_bytes:
    raise bad(f"member {info.filename!r} claims shape {shape} of {dtype} ({nbytes:,} bytes), "
              f"more than the {max_array_bytes:,} an array may have")
  held = info.file_size - f.tell()
  if held != nbytes:
    raise bad(f"member {info.filename!r} claims shape {shape} of {dtype} ({nbytes:,} bytes) "
              f"but holds {max(held, 0):,}")
  buf = bytearray(nbytes)
  view, n = memoryview(buf), 0
  while n < nbytes:
    k = f.readinto(view[n:])
    if not k:
      raise bad(f"member {info.filename!r} is truncated")
    n += k
  array = np.frombuffer(buf, dtype=dtype)
  return array.reshape(shape[::-1]).T if fortran else array.reshape(shape)


MAX_VOLUME_ARRAY_BYTES = 8 * MAX_RESOLUTION ** 3  # one float64 channel at the largest grid
MAX_VOLUME_BYTES = 8 * MAX_VOLUME_ARRAY_BYTES


def load_volume(path: str | os.PathLike) -> FeatureVolume:
  """Reads a file written by `save_volume`; every problem is a one-line `InputError` (and a
  hostile file, e.g. a zip bomb, is refused before it is inflated: `read_npz`)."""
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise InputError(path, "no such file")
  if os.path.getsize(path) > MAX_VOLUME_BYTES:
    raise InputError(path, f"{os.path.getsize(path):,} bytes, larger than a feature volume "
                     f"can be ({MAX_VOLUME_BYTES:,})")
  names = _ARRAY_KEYS + ("origin", "voxel_size", "scale", "translation", "format",
                         "format_version")
  try:
    with open(path, "rb") as f:
      data = read_npz(f, path=path, max_array_bytes=MAX_VOLUME_ARRAY_BYTES,
                      max_total_bytes=MAX_VOLUME_BYTES, keys=names, what="feature volume (.npz)")
  except OSError as e:
    raise InputError(path, f"cannot read: {e.strerror or e}") from None
  if data.get("format") is None or data["format"].shape != () or str(data["format"]) != \
      FORMAT_NAME:
    raise InputError(path, "not a jaxskel feature volume (no 'format' entry; write it with "
                     "`jaxskel features`)")
  fv = data.get("format_version")
  version = int(fv) if fv is not None and fv.shape == () and fv.dtype.kind in "iu" else -1
  if version != FORMAT_VERSION:
    raise InputError(path, f"feature volume format version {version}, this jaxskel reads "
                     f"{FORMAT_VERSION}")
  missing = [k for k in _ARRAY_KEYS + ("origin", "voxel_size", "scale", "translation")
             if k not in data]
  if missing:
    raise InputError(path, f"feature volume lacks {', '.join(missing)}")
  shape = data["sdf"].shape
  if len(shape) != 3 or len(set(shape)) != 1 or not MIN_RESOLUTION <= shape[0] <= MAX_RESOLUTION:
    raise InputError(path, f"sdf has shape {shape}, expected (N, N, N) with "
                     f"{MIN_RESOLUTION} <= N <= {MAX_RESOLUTION}")
  for k in _ARRAY_KEYS:
    if data[k].shape != shape:
      raise InputError(path, f"{k} has shape {data[k].shape}, sdf has {shape}")
  for k in CHANNELS:
    if not np.issubdtype(data[k].dtype, np.floating):
      raise InputError(path, f"{k} is {data[k].dtype}, expected floating point")
    if not np.all(np.isfinite(data[k])):
      raise InputError(path, f"{k} contains NaN or infinite values")
  for k in ("mask", "surface"):
    if data[k].dtype != np.bool_:
      raise InputError(path, f"{k} is {data[k].dtype}, expected bool")
  try:
    origin = np.asarray(data["origin"], np.float64).reshape(3)
    translation = np.asarray(data["translation"], np.float64).reshape(3)
    voxel_size = float(np.asarray(data["voxel_size"]).reshape(()))
    scale = float(np.asarray(data["scale"]).reshape(()))
  except (ValueError, TypeError):
    raise InputError(path, "origin/translation must have 3 values and voxel_size/scale one")
  if not (np.all(np.isfinite(origin)) and np.all(np.isfinite(translation))
          and np.isfinite(voxel_size) and voxel_size > 0 and np.isfinite(scale) and scale > 0):
    raise InputError(path, "origin, translation, voxel_size or scale is not finite, or "
                     "voxel_size/scale is not positive")
  return FeatureVolume(np.stack([data[k] for k in CHANNELS]).astype(np.float32), data["mask"],
                       data["surface"], origin, voxel_size, scale, translation)
