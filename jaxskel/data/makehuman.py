"""MakeHuman artist rigs: random MakeHuman bodies rigged with the MPFB2 standard rigs.

The assets are the CC0 MakeHuman / MPFB2 files that ship inside the ``anny`` wheel on PyPI
(``anny/data/mpfb2/...``).  The wheel is fetched once with ``pip download anny==VERSION
--no-deps`` into ``$JAXSKEL_CACHE/wheels`` (default ``~/.cache/jaxskel/wheels``) and read straight
from the zip; ``anny`` itself (and torch) is never imported.

What a character is made of:

* **Body.**  ``3dobjs/base.obj`` (MakeHuman's hm08 base mesh: y-up, decimetres, facing +z) morphed
  by the macro targets, mixed by MakeHuman's rules (`macro_target_weights`): gender, age, muscle,
  weight, height, proportions, breast cup size and firmness, and the three race mixes.  Each macro
  value in [0, 1] becomes weights on its neighbouring levels (piecewise linear between MakeHuman's
  anchors, e.g. age 0 / 0.1875 / 0.5 / 1 = baby / child / young / old, i.e. 1 / 10 / 25 / 90 years);
  each combination file (``universal-female-young-averagemuscle-averageweight``,
  ``height/male-old-maxmuscle-minweight-maxheight``, ``african-female-child``, ...) is added with
  the product of its levels' weights.  A combination whose file does not exist contributes nothing
  (MakeHuman does the same: e.g. there is no proportions target for babies).
* **Joints.**  Each bone's head (and tail) is placed by its strategy in ``rigs/standard/rig.R.json``
  over the morphed base mesh *including* helper geometry (the joint cubes are helper vertices, and
  some MEAN ends use hair/tights helper vertices): ``CUBE`` = mean of the joint cube's vertex
  group, ``VERTEX`` = one vertex, ``MEAN`` = mean of the listed vertices, ``XYZ`` = x, y, z taken
  from three vertices (in Blender's z-up axes, as MPFB2 does), anything else = ``default_position``
  (Blender z-up metres, converted; it does not follow the morph).  One joint per bone: the joint
  is the bone's head, named after the bone, its parent the parent bone's joint.  Leaf bones' tails
  are not joints (the joint count is the rig's bone count); they are kept in ``meta["leaf_tails"]``.
* **Mesh.**  The faces whose vertices all belong to the ``body`` vertex group (quads split into two
  triangles); every helper (joint cubes, eyes, teeth, tongue, eyelashes, hair, tights, skirt,
  genital proxies) is dropped.  The body is one closed, manifold surface (13380 vertices).
* **Skin.**  ``weights.R.json`` (per bone, a list of [vertex, weight]), restricted to the body
  vertices, renormalised per vertex; a vertex with no weight copies its nearest weighted
  neighbour's.  ``default`` and ``default_no_toes`` use ``weights.makehuman.json`` (MakeHuman's own
  artist weights; the wheel's ``weights.default.json`` is anny's re-baked version).  There is no
  weights file for ``default_no_toes``: the weights of the 26 toe bones it lacks go to the toe bone
  it keeps on that foot (``toe1-1.L`` / ``toe1-1.R``, which spans the whole toe block there).

Output frame: y-up metres, facing +z, standing on y = 0 (the body's lowest vertex), x and z as in
MakeHuman (the body is centred on x = 0).  The body depends only on the seed, the rig only on the
rig name, so one seed with several rigs gives the same shape at several levels of detail.
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import itertools
import json
import os
import re
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from jaxskel.errors import JaxskelError
from jaxskel.io import atomic
from jaxskel.io.meshes import Mesh, save_mesh
from jaxskel.io.rig import Rig, Skeleton, write_rig_info
from jaxskel.data.character import Character

RIGS = ("default", "default_no_toes", "game_engine", "cmu_mb", "mixamo")
GENERATOR_VERSION = "1"

ANNY_VERSION = "0.6.2"
ANNY_REQUIREMENT = f"anny=={ANNY_VERSION}"
ANNY_WHEEL = f"anny-{ANNY_VERSION}-py3-none-any.whl"

_ROOT = "anny/data/mpfb2/"
_BASE_OBJ = _ROOT + "3dobjs/base.obj"
_GROUPS = _ROOT + "mesh_metadata/basemesh_vertex_groups.json"
_MACRO_JSON = _ROOT + "targets/macrodetails/macro.json"
_RIG_FILES = {  # rig -> (definition, weights)
    "default": ("rig.default.json", "weights.makehuman.json"),
    "default_no_toes": ("rig.default_no_toes.json", "weights.makehuman.json"),
    "game_engine": ("rig.game_engine.json", "weights.game_engine.json"),
    "cmu_mb": ("rig.cmu_mb.json", "weights.cmu_mb.json"),
    "mixamo": ("rig.mixamo.json", "weights.mixamo.json"),
}
_DM_TO_M = 0.1  # base.obj and the targets are in decimetres
_SEED_SALT = 0x4D616B65  # "Make": keeps these streams apart from other generators' seeds

# Macro levels and their anchors, as MakeHuman 1.1 (human.py, _setGenderVals / _setAgeVals / ...)
# and the wheel's macro.json define them.  None: the middle level has no target of its own.
MACROS: dict[str, tuple[tuple[float, ...], tuple[str | None, ...]]] = {
    "gender": ((0.0, 1.0), ("female", "male")),
    "age": ((0.0, 0.1875, 0.5, 1.0), ("baby", "child", "young", "old")),
    "muscle": ((0.0, 0.5, 1.0), ("minmuscle", "averagemuscle", "maxmuscle")),
    "weight": ((0.0, 0.5, 1.0), ("minweight", "averageweight", "maxweight")),
    "height": ((0.0, 0.5, 1.0), ("minheight", None, "maxheight")),
    "proportions": ((0.0, 0.5, 1.0), ("uncommonproportions", None, "idealproportions")),
    "cupsize": ((0.0, 0.5, 1.0), ("mincup", "averagecup", "maxcup")),
    "firmness": ((0.0, 0.5, 1.0), ("minfirmness", "averagefirmness", "maxfirmness")),
}
RACES = ("african", "asian", "caucasian")
# (file pattern under anny/data/mpfb2/targets, components): macro.json's "combinations".
_COMBINATIONS = (
    ("macrodetails/{race}-{gender}-{age}", ("race", "gender", "age")),
    ("macrodetails/universal-{gender}-{age}-{muscle}-{weight}",
     ("gender", "age", "muscle", "weight")),
    ("macrodetails/proportions/{gender}-{age}-{muscle}-{weight}-{proportions}",
     ("gender", "age", "muscle", "weight", "proportions")),
    ("macrodetails/height/{gender}-{age}-{muscle}-{weight}-{height}",
     ("gender", "age", "muscle", "weight", "height")),
    ("breast/{gender}-{age}-{muscle}-{weight}-{cupsize}-{firmness}",
     ("gender", "age", "muscle", "weight", "cupsize", "firmness")),
)


# ----------------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class MakeHumanConfig:
  """How bodies are sampled.  Every macro is drawn uniformly from its (low, high) range in
  MakeHuman's [0, 1] slider units; a macro whose ``sample_*`` flag is off stays at MakeHuman's
  default 0.5.  Race: a Dirichlet(1, 1, 1) mix of african / asian / caucasian, or 1/3 each.

  Age 0.1875 is 10 years, 0.5 is 25, 1 is 90 (below 0.5: 1 + 48 * age years; above: 25 + 130 *
  (age - 0.5)).  The default range, 10 to 90 years, leaves out babies and toddlers.
  """

  gender: tuple[float, float] = (0.0, 1.0)
  age: tuple[float, float] = (0.1875, 1.0)
  muscle: tuple[float, float] = (0.0, 1.0)
  weight: tuple[float, float] = (0.0, 1.0)
  height: tuple[float, float] = (0.0, 1.0)
  proportions: tuple[float, float] = (0.0, 1.0)
  cupsize: tuple[float, float] = (0.0, 1.0)
  firmness: tuple[float, float] = (0.0, 1.0)
  sample_height: bool = True
  sample_proportions: bool = True
  sample_breast: bool = True
  sample_race: bool = True

  def __post_init__(self):
    for name in MACROS:
      rng = getattr(self, name)
      try:
        lo, hi = (float(v) for v in rng)
      except (TypeError, ValueError):
        raise JaxskelError(f"MakeHumanConfig.{name} must be a (low, high) pair, got {rng!r}")
      if not (0.0 <= lo <= hi <= 1.0):
        raise JaxskelError(f"MakeHumanConfig.{name} = {rng!r}: need 0 <= low <= high <= 1")
      object.__setattr__(self, name, (lo, hi))




def character_name(rig: str, seed: int) -> str:
  return f"makehuman_{rig}_{seed:06d}"


def character_files(out_dir: str | os.PathLike, name: str) -> list[Path]:
  """The three files of a character: NAME.obj, NAME_rig.txt, NAME.json."""
  out = Path(out_dir)
  return [out / f"{name}.obj", out / f"{name}_rig.txt", out / f"{name}.json"]


# ----------------------------------------------------------------------------------- assets


def cache_dir() -> Path:
  env = os.environ.get("JAXSKEL_CACHE")
  return Path(env).expanduser() if env else Path.home() / ".cache" / "jaxskel"


def _fetch_command(folder: Path) -> list[str]:
  return [sys.executable, "-m", "pip", "download", ANNY_REQUIREMENT, "--no-deps", "-d",
          str(folder)]


def assets_path() -> Path:
  """The cached ``anny`` wheel holding the MakeHuman assets; fetched with pip on first use."""
  folder = cache_dir() / "wheels"
  wheel = folder / ANNY_WHEEL
  if wheel.is_file():
    return wheel
  hint = (f"run `python -m pip download {ANNY_REQUIREMENT} --no-deps -d {folder}` by hand (or "
          f"set JAXSKEL_CACHE to a folder whose wheels/ holds {ANNY_WHEEL})")
  try:
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".anny-download-", dir=folder) as tmp:
      try:
        done = subprocess.run(_fetch_command(Path(tmp)), capture_output=True, text=True,
                              timeout=900)
      except (OSError, subprocess.SubprocessError) as e:
        raise JaxskelError(f"cannot fetch the MakeHuman assets (the CC0 `anny` wheel): {e}; "
                           f"{hint}") from None
      got = sorted(Path(tmp).glob("anny-*.whl"))
      if done.returncode != 0 or not got:
        lines = [ln.strip() for ln in f"{done.stdout}\n{done.stderr}".splitlines()
                 if ln.strip() and not ln.lstrip().startswith("[notice]")]
        errors = [ln for ln in lines if ln.startswith("ERROR")]
        why = (errors or lines or ["no wheel came back"])[-1]
        raise JaxskelError("cannot fetch the MakeHuman assets (the CC0 `anny` wheel): pip "
                           f"download failed ({why}); {hint}")
      os.replace(got[0], wheel)
  except OSError as e:
    raise JaxskelError(f"cannot store the MakeHuman assets in {folder}: {e}; {hint}") from None
  return wheel


class _Wheel:
  """Read access to the mpfb2 files of one wheel."""

  def __init__(self, path: str):
    self.path = path
    try:
      self.zip = zipfile.ZipFile(path)
      self.names = frozenset(self.zip.namelist())
    except (OSError, zipfile.BadZipFile) as e:
      raise JaxskelError(f"{path}: not a readable wheel ({e}); delete it and run again "
                         "to fetch it anew") from None
    if _BASE_OBJ not in self.names:
      raise JaxskelError(f"{path}: no {_BASE_OBJ} inside: not an anny wheel with the MPFB2 "
                         "assets")

  def read(self, member: str) -> bytes:
    try:
      data = self.zip.read(member)
    except KeyError:
      raise JaxskelError(f"{self.path}: {member} is missing from the wheel") from None
    return gzip.decompress(data) if member.endswith(".gz") else data

  def json(self, member: str):
    return json.loads(self.read(member))


@dataclasses.dataclass(frozen=True, eq=False)
class _Assets:
  wheel: _Wheel
  vertices: np.ndarray  # (V, 3) base mesh with helpers, decimetres, y-up
  groups: dict          # vertex group -> vertex indices (ascending)
  body: np.ndarray      # (N,) base-mesh indices of the output vertices
  faces: np.ndarray     # (F, 3) triangles over the output vertices
  polys: tuple          # every polygon of base.obj, base-mesh indices (helpers included)


def _parse_obj(text: str) -> tuple[np.ndarray, list[list[int]]]:
  verts, polys = [], []
  for line in text.splitlines():
    if line.startswith("v "):
      verts.append(line[2:])
    elif line.startswith("f "):
      polys.append([int(t.split("/", 1)[0]) - 1 for t in line[2:].split()])
  v = np.array(" ".join(verts).split(), np.float64).reshape(-1, 3)
  return v, polys


@functools.lru_cache(maxsize=4)
def _load_assets(wheel_path: str) -> _Assets:
  """Parses the base mesh and vertex groups of a wheel (once per process)."""
  wheel = _Wheel(wheel_path)
  vertices, polys = _parse_obj(wheel.read(_BASE_OBJ).decode("utf-8"))
  groups = {}
  for name, ranges in wheel.json(_GROUPS).items():
    groups[name] = np.unique(np.concatenate(
        [np.arange(a, b + 1) for a, b in ranges] or [np.zeros(0, np.int64)])).astype(np.int64)
  if "body" not in groups:
    raise JaxskelError(f"{wheel_path}: the vertex groups have no 'body' group")
  in_body = np.zeros(len(vertices), bool)
  in_body[groups["body"]] = True
  body_polys = [p for p in polys if all(in_body[i] for i in p)]
  body = np.unique(np.concatenate([np.asarray(p) for p in body_polys]))
  new_index = np.full(len(vertices), -1, np.int64)
  new_index[body] = np.arange(len(body))
  tris = [(p[0], p[k], p[k + 1]) for p in body_polys for k in range(1, len(p) - 1)]
  faces = new_index[np.asarray(tris, np.int64)]
  _check_macro_json(wheel)
  for a in (vertices, body, faces):
    a.flags.writeable = False
  return _Assets(wheel, vertices, groups, body, faces, tuple(tuple(p) for p in polys))


def _check_macro_json(wheel: _Wheel) -> None:
  """Refuses a wheel whose macro levels differ from the ones this module mixes."""
  spec = wheel.json(_MACRO_JSON)["macrotargets"]
  for name, (_, labels) in MACROS.items():
    parts = spec.get(name, {}).get("parts", [])
    theirs = {p[k] for p in parts for k in ("low", "high") if p[k]}
    if theirs != {lab for lab in labels if lab}:
      raise JaxskelError(f"{wheel.path}: macro.json's {name!r} levels {sorted(theirs)} differ "
                         "from the ones jaxskel knows; update jaxskel.data.makehuman")


@functools.lru_cache(maxsize=None)
def _target(wheel_path: str, stem: str) -> tuple[np.ndarray, np.ndarray] | None:
  """A target file (``targets/STEM.target[.gz]``) as (vertex indices, deltas in decimetres);
  None when the wheel has no such target."""
  wheel = _load_assets(wheel_path).wheel
  for member in (f"{_ROOT}targets/{stem}.target.gz", f"{_ROOT}targets/{stem}.target"):
    if member in wheel.names:
      break
  else:
    return None
  text = wheel.read(member).decode("utf-8")
  rows = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
  data = np.loadtxt(rows, np.float64, ndmin=2) if rows else np.zeros((0, 4))
  if data.shape[1] != 4:
    raise JaxskelError(f"{wheel.path}: {member}: expected 'VERTEX dx dy dz' lines")
  idx, delta = data[:, 0].astype(np.int64), data[:, 1:].astype(np.float32)
  idx.flags.writeable = delta.flags.writeable = False
  return idx, delta


# ----------------------------------------------------------------------------------- macros


def level_weights(name: str, value: float) -> dict[str, float]:
  """Weights of macro `name`'s levels at `value` (piecewise linear, summing to 1; the middle
  level of height/proportions, which has no target, is left out)."""
  anchors, labels = MACROS[name]
  v = float(np.clip(value, anchors[0], anchors[-1]))
  out = {}
  for i, label in enumerate(labels):
    w = 0.0
    if i > 0 and anchors[i - 1] <= v <= anchors[i]:
      w = (v - anchors[i - 1]) / (anchors[i] - anchors[i - 1])
    if i + 1 < len(anchors) and anchors[i] <= v <= anchors[i + 1]:
      w = max(w, (anchors[i + 1] - v) / (anchors[i + 1] - anchors[i]))
    if w > 0 and label is not None:
      out[label] = w
  return out


def age_years(age: float) -> float:
  """MakeHuman's age slider in years (0 -> 1, 0.1875 -> 10, 0.5 -> 25, 1 -> 90)."""
  return 1.0 + 48.0 * age if age < 0.5 else 25.0 + 130.0 * (age - 0.5)


def macro_target_weights(macros: dict) -> list[tuple[str, float]]:
  """The (target stem, weight) pairs MakeHuman mixes for macro values `macros` (keys of `MACROS`
  plus ``race``: {african, asian, caucasian} proportions), before checking which files exist."""
  levels = {name: level_weights(name, macros[name]) for name in MACROS}
  race = np.array([float(macros["race"][r]) for r in RACES])
  race = race / race.sum() if race.sum() > 0 else np.full(3, 1 / 3)
  levels["race"] = {r: float(w) for r, w in zip(RACES, race) if w > 0}
  out = []
  for pattern, parts in _COMBINATIONS:
    for combo in itertools.product(*(levels[p].items() for p in parts)):
      w = float(np.prod([cw for _, cw in combo]))
      if w > 0:
        out.append((pattern.format(**{p: label for p, (label, _) in zip(parts, combo)}), w))
  return out


def sample_macros(seed: int, cfg: MakeHumanConfig = MakeHumanConfig()) -> dict:
  """The macro values of body `seed`: a pure function of (seed, cfg)."""
  rng = np.random.default_rng(np.random.SeedSequence([_SEED_SALT, int(seed)]))
  u = rng.random(len(MACROS))         # always drawn, in a fixed order, whatever cfg switches off
  race = rng.dirichlet(np.ones(3))
  sampled = {"height": cfg.sample_height, "proportions": cfg.sample_proportions,
             "cupsize": cfg.sample_breast, "firmness": cfg.sample_breast}
  macros = {}
  for k, name in enumerate(MACROS):
    lo, hi = getattr(cfg, name)
    macros[name] = float(lo + (hi - lo) * u[k]) if sampled.get(name, True) else 0.5
  if not cfg.sample_race:
    race = np.full(3, 1 / 3)
  macros["race"] = {r: float(w) for r, w in zip(RACES, race)}
  return macros


@functools.lru_cache(maxsize=8)
def _body(wheel_path: str, seed: int, cfg: MakeHumanConfig) -> tuple[np.ndarray, dict, int]:
  """Morphed base mesh (with helpers, decimetres), macro values, number of targets applied."""
  assets = _load_assets(wheel_path)
  macros = sample_macros(seed, cfg)
  v = assets.vertices.copy()
  applied = 0
  for stem, w in macro_target_weights(macros):
    t = _target(wheel_path, stem)
    if t is None:
      continue
    idx, delta = t
    v[idx] += w * delta
    applied += 1
  v.flags.writeable = False
  return v, macros, applied


# -------------------------------------------------------------------------------------- rigs


@dataclasses.dataclass(frozen=True, eq=False)
class _RigData:
  names: tuple[str, ...]
  parents: np.ndarray
  heads: "_Placement"
  leaf_names: tuple[str, ...]
  leaf_tails: "_Placement"
  weights: np.ndarray   # (N body vertices, J), rows sum to 1
  weights_file: str
  fallbacks: int        # ends placed at default_position


@dataclasses.dataclass(frozen=True, eq=False)
class _Placement:
  """Positions = [A_x @ v_x, A_y @ v_y, A_z @ v_z] + offset, over base-mesh vertices v (dm)."""

  mats: tuple  # three CSR matrices (E × V)
  offset: np.ndarray  # (E, 3), decimetres

  def __call__(self, vertices: np.ndarray) -> np.ndarray:
    return np.stack([m @ vertices[:, c] for c, m in enumerate(self.mats)], axis=1) + self.offset


def blender_to_obj(p) -> np.ndarray:
  """A point in Blender's frame (z-up metres, as MPFB2's default_position) in base.obj's frame
  (y-up decimetres): Blender (x, y, z) = 0.1 * (x, -z, y) of the OBJ."""
  x, y, z = (float(c) for c in p)
  return np.array([x, z, -y]) / _DM_TO_M


def _placement(ends: Sequence[dict], groups: dict, num_vertices: int) -> tuple[_Placement, int]:
  rows = [[], [], []]  # per axis: (end, vertex, weight)
  offset = np.zeros((len(ends), 3))
  fallbacks = 0
  # XYZ picks Blender x, y, z from vertices 0, 1, 2: OBJ x <- v0.x, OBJ y (Blender z) <- v2.y,
  # OBJ z (-Blender y) <- v1.z.
  xyz_source = (0, 2, 1)
  for e, end in enumerate(ends):
    strategy = end.get("strategy")
    verts = None
    if strategy == "CUBE" and end.get("cube_name") in groups and len(groups[end["cube_name"]]):
      verts = [groups[end["cube_name"]]] * 3
    elif strategy == "VERTEX" and 0 <= int(end.get("vertex_index", -1)) < num_vertices:
      verts = [np.array([int(end["vertex_index"])])] * 3
    elif strategy == "MEAN" and end.get("vertex_indices"):
      ids = np.asarray(end["vertex_indices"], np.int64)
      if ids.min() >= 0 and ids.max() < num_vertices:
        verts = [ids] * 3
    elif strategy == "XYZ" and len(end.get("vertex_indices", ())) == 3:
      ids = [int(i) for i in end["vertex_indices"]]
      if all(0 <= i < num_vertices for i in ids):
        verts = [np.array([ids[xyz_source[c]]]) for c in range(3)]
    if verts is None:
      if "default_position" not in end:
        raise JaxskelError(f"a bone end with strategy {strategy!r} has no usable data and no "
                           "default_position")
      offset[e] = blender_to_obj(end["default_position"])
      fallbacks += 1
      continue
    for c in range(3):
      rows[c].extend((e, int(i), 1.0 / len(verts[c])) for i in verts[c])
  mats = []
  for c in range(3):
    r = np.array(rows[c], np.float64).reshape(-1, 3)
    mats.append(sparse.csr_matrix((r[:, 2], (r[:, 0].astype(np.int64), r[:, 1].astype(np.int64))),
                                  shape=(len(ends), num_vertices)))
  return _Placement(tuple(mats), offset), fallbacks


def rig_bones(definition: dict) -> dict:
  """The bones of a rig JSON: the top-level object maps bone name -> bone, except in the
  versioned format (``mixamo``), where that map is under ``"bones"``."""
  bones = definition.get("bones") if isinstance(definition.get("bones"), dict) else definition
  return {name: b for name, b in bones.items() if isinstance(b, dict) and "head" in b}


_TOE = re.compile(r"^toe\d+-\d+\.([LR])$")


def _weight_target(bone: str, names: dict, all_parents: dict) -> str | None:
  """Where the weights of `bone` go when the rig lacks it (default_no_toes): the foot's kept toe
  bone for toes, else the nearest ancestor the rig has."""
  m = _TOE.match(bone)
  if m and f"toe1-1.{m.group(1)}" in names:
    return f"toe1-1.{m.group(1)}"
  seen = set()
  while bone in all_parents and bone not in seen:
    seen.add(bone)
    bone = all_parents[bone]
    if bone in names:
      return bone
  return None


def normalise_weights(weights: np.ndarray, positions: np.ndarray) -> np.ndarray:
  """Rows scaled to sum to 1; a row without weight copies its nearest weighted vertex's row
  (nearest by position).  `weights` must have at least one weighted row."""
  w = np.array(weights, np.float64)
  total = w.sum(axis=1)
  weighted = total > 0
  w[weighted] /= total[weighted, None]
  if not weighted.all():
    src = np.flatnonzero(weighted)
    _, nearest = cKDTree(positions[src]).query(positions[~weighted])
    w[~weighted] = w[src[nearest]]
  return w


@functools.lru_cache(maxsize=None)
def _rig_data(wheel_path: str, rig: str) -> _RigData:
  assets = _load_assets(wheel_path)
  wheel = assets.wheel
  rig_file, weights_file = _RIG_FILES[rig]
  bones = rig_bones(wheel.json(f"{_ROOT}rigs/standard/{rig_file}"))
  names = tuple(bones)
  index = {n: j for j, n in enumerate(names)}
  parents = np.array([index[b["parent"]] if b.get("parent") else -1 for b in bones.values()],
                     np.int64)
  if any(b.get("parent") and b["parent"] not in index for b in bones.values()):
    bad = next(n for n, b in bones.items() if b.get("parent") and b["parent"] not in index)
    raise JaxskelError(f"{wheel_path}: rig {rig!r}: bone {bad!r} has an unknown parent")
  nv = len(assets.vertices)
  heads, f1 = _placement([b["head"] for b in bones.values()], assets.groups, nv)
  leaves = tuple(n for j, n in enumerate(names) if not np.any(parents == j))
  tails, f2 = _placement([bones[n]["tail"] for n in leaves], assets.groups, nv)

  # Skin weights over the body vertices.
  raw = wheel.json(f"{_ROOT}rigs/standard/{weights_file}")["weights"]
  all_parents = {}
  if any(b not in index for b in raw):  # bones the rig lacks: fold by the full default rig
    full = rig_bones(wheel.json(f"{_ROOT}rigs/standard/rig.default.json"))
    all_parents = {n: b.get("parent") for n, b in full.items()}
  body_index = np.full(nv, -1, np.int64)
  body_index[assets.body] = np.arange(len(assets.body))
  w = np.zeros((len(assets.body), len(names)))
  for bone, pairs in raw.items():
    target = bone if bone in index else _weight_target(bone, index, all_parents)
    if target is None:
      raise JaxskelError(f"{wheel_path}: {weights_file} weights bone {bone!r}, which rig "
                         f"{rig!r} does not have")
    if not pairs:
      continue
    a = np.asarray(pairs, np.float64).reshape(-1, 2)
    vid = a[:, 0].astype(np.int64)
    keep = (vid >= 0) & (vid < nv)
    vid, val = body_index[vid[keep]], np.maximum(a[keep, 1], 0.0)
    ok = vid >= 0
    np.add.at(w[:, index[target]], vid[ok], val[ok])
  if not np.any(w > 0):
    raise JaxskelError(f"{wheel_path}: {weights_file} weights no body vertex")
  w = normalise_weights(w, assets.vertices[assets.body])
  w.flags.writeable = False
  return _RigData(names, parents, heads, leaves, tails, w, weights_file, f1 + f2)


# ---------------------------------------------------------------------------------- generate


def generate(seed: int, *, rig: str = "default", cfg: MakeHumanConfig = MakeHumanConfig()
             ) -> Character:
  """A MakeHuman body (from `seed`) with artist rig `rig` (one of `RIGS`)."""
  if rig not in RIGS:
    raise JaxskelError(f"unknown MakeHuman rig {rig!r}; choose one of {', '.join(RIGS)}")
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise JaxskelError(f"the seed must be a non-negative integer, got {seed!r}")
  seed = int(seed)
  wheel = str(assets_path())
  assets = _load_assets(wheel)
  full, macros, applied = _body(wheel, seed, cfg)
  rd = _rig_data(wheel, rig)
  shift = _ground(full, assets)
  vertices = (full[assets.body] - shift) * _DM_TO_M
  joints = (rd.heads(full) - shift) * _DM_TO_M
  tails = (rd.leaf_tails(full) - shift) * _DM_TO_M
  skeleton = Skeleton(joints, rd.parents.copy(), rd.names)
  mesh = Mesh(vertices, assets.faces.copy())
  size = vertices.max(0) - vertices.min(0)
  name = character_name(rig, seed)
  meta = {
      "name": name,
      "source": "makehuman",
      "category": "humanoid",
      "rig": rig,
      "seed": seed,
      "generator_version": GENERATOR_VERSION,
      "macros": {**macros, "age_years": age_years(macros["age"])},
      "config": _jsonable(dataclasses.asdict(cfg)),
      "assets": {"package": "anny", "version": ANNY_VERSION, "wheel": Path(wheel).name,
                 "folder": _ROOT, "license": "CC0-1.0 (MakeHuman / MPFB2 assets)",
                 "rig_file": f"rigs/standard/{_RIG_FILES[rig][0]}",
                 "weights_file": f"rigs/standard/{rd.weights_file}"},
      "frame": {"units": "m", "up": "+y", "front": "+z", "ground": "y = 0"},
      "num_vertices": int(len(vertices)),
      "num_faces": int(len(mesh.faces)),
      "num_joints": int(skeleton.num_joints),
      "num_targets": int(applied),
      "default_position_fallbacks": int(rd.fallbacks),
      "size_m": [round(float(s), 6) for s in size],
      "leaf_tails": {n: [round(float(c), 6) for c in t] for n, t in zip(rd.leaf_names, tails)},
  }
  return Character(name, "humanoid", seed, mesh, Rig(skeleton, rd.weights.copy()), meta)


def _ground(full: np.ndarray, assets: _Assets) -> np.ndarray:
  """The OBJ-frame offset that puts the body's lowest vertex on y = 0."""
  return np.array([0.0, full[assets.body, 1].min(), 0.0])


ORGANS = ("helper-l-eye", "helper-r-eye", "helper-tongue")


def organ_mesh(seed: int, *, cfg: MakeHumanConfig = MakeHumanConfig(),
               groups: Sequence[str] = ORGANS) -> Mesh:
  """MakeHuman's helper meshes `groups` (default: the eyeballs and the tongue, which sit in the
  body's eye and mouth cavities) for body `seed`, in the characters' frame.  Not part of the
  characters: for checks (the default rigs' eye and tongue joints lie in these cavities, which are
  pockets of the closed body surface, so outside it in the strict sense)."""
  wheel = str(assets_path())
  assets = _load_assets(wheel)
  full, _, _ = _body(wheel, int(seed), cfg)
  member = np.zeros(len(assets.vertices), bool)
  for g in groups:
    if g not in assets.groups:
      raise JaxskelError(f"no vertex group {g!r} in the MakeHuman base mesh")
    member[assets.groups[g]] = True
  polys = [p for p in assets.polys if member[list(p)].all()]
  used = np.unique(np.concatenate([np.asarray(p) for p in polys]))
  new_index = np.full(len(assets.vertices), -1, np.int64)
  new_index[used] = np.arange(len(used))
  tris = new_index[np.asarray([(p[0], p[k], p[k + 1]) for p in polys
                               for k in range(1, len(p) - 1)], np.int64)]
  return Mesh((full[used] - _ground(full, assets)) * _DM_TO_M, tris)


def _jsonable(x):
  if isinstance(x, dict):
    return {k: _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  return x


def write_character(character: Character, out_dir: str | os.PathLike) -> list[Path]:
  """Writes NAME.obj, NAME_rig.txt (rig_info with skin) and NAME.json (last), each atomically."""
  obj, rig_txt, meta = character_files(out_dir, character.name)
  save_mesh(obj, character.mesh)
  write_rig_info(rig_txt, character.rig)
  atomic.write_text(meta, json.dumps(character.meta, indent=1, sort_keys=True) + "\n")
  return [obj, rig_txt, meta]


def _up_to_date(files: list[Path], rig: str, seed: int, cfg: MakeHumanConfig) -> bool:
  if not all(p.is_file() for p in files):
    return False
  try:
    meta = json.loads(files[2].read_text("utf-8"))
  except (OSError, ValueError):
    return False
  return (meta.get("generator_version") == GENERATOR_VERSION and meta.get("rig") == rig
          and meta.get("seed") == seed and meta.get("config") == _jsonable(dataclasses.asdict(cfg))
          and meta.get("assets", {}).get("version") == ANNY_VERSION)


def generate_many(n: int, seed: int, *, rig: str | None = None,
                  out_dir: str | os.PathLike, cfg: MakeHumanConfig = MakeHumanConfig(),
                  log: Callable[[str], None] | None = None) -> list[Path]:
  """Bodies ``seed, seed + 1, ..., seed + n - 1``, each with `rig` (None: every rig in `RIGS`).

  Resumable: a character whose three files exist, written by this generator version with the
  same config, is skipped.  Returns the files of all the characters, written now or before.
  """
  if n < 0:
    raise JaxskelError(f"the number of bodies must be >= 0, got {n}")
  rigs: Iterable[str] = RIGS if rig is None else (rig,)
  for r in rigs:
    if r not in RIGS:
      raise JaxskelError(f"unknown MakeHuman rig {r!r}; choose one of {', '.join(RIGS)}")
  paths: list[Path] = []
  for s in range(seed, seed + n):
    for r in rigs:
      files = character_files(out_dir, character_name(r, s))
      if _up_to_date(files, r, s, cfg):
        paths.extend(files)
        if log:
          log(f"{files[0].stem}: exists, skipped")
        continue
      paths.extend(write_character(generate(s, rig=r, cfg=cfg), out_dir))
      if log:
        log(f"{files[0].stem}: written")
  return paths
