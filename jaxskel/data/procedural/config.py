"""The procedural generator's version, categories and settings (`ProceduralConfig`)."""

from __future__ import annotations

import dataclasses

from jaxskel.errors import InputError

GENERATOR_VERSION = "1.4"

CATEGORIES: tuple[str, ...] = ("humanoid", "biped", "quadruped", "bird", "fish", "snake",
                               "insect", "fantasy", "robot", "blob")

# How often each category is drawn when `generate` is given no category (humanoids dominate
# collections of rigged characters; the paper's own dataset is mostly humanoids and bipeds).
DEFAULT_CATEGORY_WEIGHTS: tuple[float, ...] = (0.18, 0.14, 0.14, 0.07, 0.07, 0.07, 0.08, 0.10,
                                               0.09, 0.06)

REMESH_MODES = ("adaptive", "uniform")

# How blobs are rigged (generator 1.3; 1.4 scales one template): "artist" is the chain of
# train-artist's AnimMonster and Platformer blobs (the root a third of the way up, a floor joint
# below it, two above at twice and 2.8 times its height, an optional mouth); "floor" is
# generator 1.2's chain of 2-4 joints rooted at the floor.
BLOB_RIGS = ("artist", "floor")


@dataclasses.dataclass(frozen=True)
class ProceduralConfig:
  """Settings of the generator (all characters of a data set should share one; the whole
  config is recorded in each character's JSON).  Files are byte-identical for the same seed and
  config on one platform; another CPU or BLAS build may change the last digits of a few
  coordinates.

  resolution: grid cells along the longest side of the implicit surface (marching cubes).
  faces: (low, high) target face count, drawn log-uniformly per character (characters with
    many joints get at least 70 faces a joint; rigid robots land near the range).
  remesh: "adaptive" (denser near articulated joints, as artists model) or "uniform".
  joint_zone: radius of the adaptive refinement around a joint, in limb radii (capped at 40 %
    of the adjacent bones).
  fine_prob: probability that each kind of fine part (fingers, ears, tail tip...) is present.
  fine_rigged_prob: probability that a present fine part has its own joints.
  end_joint_prob: probability that a character has end (leaf) joints at its extremities.
  asymmetry: standard deviation of each side's random offset, as a fraction of the height
    (joints get a further 0.3× jitter); each side's radii are scaled by 1 ± 6× this fraction.
  blend: smooth-union width, in radii of the thinner of two parts.
  weight_blend: skin-weight blend width, in radii (see `jaxskel.data.procedural`).
  max_influences: joints per vertex kept in the skin weights.
  min_radius_cells: parts thinner than this many grid cells are thickened (so marching cubes
    sees them).
  category_weights: probabilities of `CATEGORIES` when no category is given (None: defaults).
  blob_rig: how blobs are rigged, one of `BLOB_RIGS` ("artist": the artists' chain template
    of generator 1.4; "floor": generator 1.2's).
  """

  resolution: int = 144
  faces: tuple[int, int] = (3000, 12000)
  remesh: str = "adaptive"
  joint_zone: float = 1.6
  fine_prob: float = 0.55
  fine_rigged_prob: float = 0.6
  end_joint_prob: float = 0.6
  asymmetry: float = 0.004
  blend: float = 0.6
  weight_blend: float = 1.0
  max_influences: int = 4
  min_radius_cells: float = 2.0
  category_weights: tuple[float, ...] | None = None
  blob_rig: str = "artist"

  def __post_init__(self):
    if self.remesh not in REMESH_MODES:
      raise InputError(None, f"remesh must be one of {', '.join(REMESH_MODES)}, "
                       f"got {self.remesh!r}")
    if self.blob_rig not in BLOB_RIGS:
      raise InputError(None, f"blob_rig must be one of {', '.join(BLOB_RIGS)}, "
                       f"got {self.blob_rig!r}")
    if not 32 <= self.resolution <= 512:
      raise InputError(None, f"resolution {self.resolution} outside 32..512")
    lo, hi = self.faces
    if not 200 <= lo <= hi:
      raise InputError(None, f"faces range {self.faces} must satisfy 200 <= low <= high")
    if self.category_weights is not None and (
        len(self.category_weights) != len(CATEGORIES) or min(self.category_weights) < 0 or
        sum(self.category_weights) <= 0):
      raise InputError(None, f"category_weights needs {len(CATEGORIES)} non-negative numbers")
    if self.max_influences < 1:
      raise InputError(None, "max_influences must be at least 1")
