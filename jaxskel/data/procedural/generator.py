"""The procedural generator's entry points: `generate` (one character, a pure function of
seed, category and config), the skeleton and trait samplers, `write_character` and
`generate_many`; the meshing of a built character (`_mesh_character`) and its closed shells."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Callable

import numpy as np

from jaxskel.data.character import Character
from jaxskel.data.procedural import traits as _traits
from jaxskel.data.procedural.builder import _Builder, _pack
from jaxskel.data.procedural.builders import _BUILDERS
from jaxskel.data.procedural.config import (CATEGORIES, DEFAULT_CATEGORY_WEIGHTS,
                                            GENERATOR_VERSION, ProceduralConfig)
from jaxskel.data.procedural.remesh import (_clean, _components, _decimate, _flip_edges,
                                            _implicit_surface, _near_tips, _refine, _relax,
                                            _zone_faces)
from jaxskel.data.procedural.skin import _limit_influences, _skin
from jaxskel.errors import InputError
from jaxskel.io import atomic
from jaxskel.io.meshes import Mesh, format_obj
from jaxskel.io.rig import Rig, Skeleton, format_rig_info


_TYPICAL_SIZE = {"humanoid": 1.75, "biped": 1.2, "quadruped": 1.2, "bird": 0.5, "fish": 0.6,
                 "snake": 1.5, "insect": 0.2, "fantasy": 2.0, "robot": 1.5, "blob": 0.8}


def _mesh_character(b: _Builder, cfg: ProceduralConfig, target: int) -> tuple[
    np.ndarray, np.ndarray, np.ndarray, dict]:
  J = len(b.names)
  parents = np.asarray(b.parents, np.int64)
  joints = np.asarray(b.pos)
  verts, faces, weights = [], [], []
  kinds: list[tuple[str, bool]] = []   # (kind, closed) per shell group
  info: dict = {}
  rigid_faces = sum(len(r[1]) for r in b.rigid)
  if b.cones or b.ells:
    parts, h = _pack(b, cfg)
    v, f = _implicit_surface(parts, h)
    info["marching_cubes_faces"] = int(len(f))
    # characters with many (fine) joints get more faces, as artists' meshes do
    budget = max(600, target - rigid_faces, 70 * J)
    project = lambda x: parts.project(x, 0.5 * h, iterations=1)  # noqa: E731
    if cfg.remesh == "adaptive":
      has_child = np.zeros(J, bool)
      has_child[parents[parents >= 0]] = True
      jr = np.asarray(b.jrad)
      zj = np.flatnonzero(has_child & (jr > 0))
      centres = joints[zj]
      # zone: joint_zone limb radii, but at most 40 % of the shortest adjacent bone
      blen = np.full(J, np.inf)
      child = np.flatnonzero(parents >= 0)
      lens = np.linalg.norm(joints[child] - joints[parents[child]], axis=1)
      np.minimum.at(blen, child, lens)
      np.minimum.at(blen, parents[child], lens)
      radii = np.maximum(np.minimum(cfg.joint_zone * jr[zj], 0.4 * blen[zj]), 2.5 * h)
      if len(zj):
        sample = np.arange(0, len(f), max(1, len(f) // 20_000))
        frac = float(_zone_faces(v, f[sample], centres, radii).mean())
      else:
        frac = 0.0
      v, f = _decimate(v, f, max(400, int(budget / (1.0 + 3.3 * frac))))
      f = _flip_edges(v, f)
      if len(zj):
        v, f = _refine(v, f, _zone_faces(v, f, centres, radii),
                       lambda x: parts.project(x, 0.5 * h, iterations=2))
    else:
      v, f = _decimate(v, f, budget)
      f = _flip_edges(v, f)
      v = _relax(v, f, project, iterations=2, keep=_near_tips(v, joints, parents, b.jrad, h))
    v, f = _clean(v, f)
    verts.append(v)
    faces.append(f)
    weights.append(_skin(parts, v, f, parents, cfg))
    kinds.append(("body", True))
    info["bone_radii"] = np.maximum(np.asarray(b.bone_radii), cfg.min_radius_cells * h)
  else:
    info["bone_radii"] = np.asarray(b.bone_radii)
  for (v, f, owner), kind in zip(b.rigid, b.rigid_kind):
    W = np.zeros((len(v), J))
    for j, w in owner.items():
      W[:, j] += w
    verts.append(np.asarray(v, np.float64))
    faces.append(np.asarray(f, np.int64))
    weights.append(W)
    kinds.append((kind, True))
  if b.traits.get("clothes") and b.cones:
    rows = int(np.clip(round(math.sqrt(target) / 4), 14, 26))
    body_v = verts[0]
    Wb = weights[0] / np.maximum(weights[0].sum(1, keepdims=True), 1e-30)
    from scipy.spatial import cKDTree

    tree = cKDTree(body_v)
    for kind, v, f in _traits.cloth_shells(b, parts, rows):
      dist, idx = tree.query(v, k=4)
      iw = 1.0 / np.maximum(dist, 1e-6)
      W = np.einsum("nk,nkj->nj", iw / iw.sum(1, keepdims=True), Wb[idx])
      verts.append(np.asarray(v, np.float64))
      faces.append(np.asarray(f, np.int64))
      weights.append(W)
      kinds.append((kind, False))
  offsets = np.cumsum([0] + [len(v) for v in verts[:-1]])
  V = np.concatenate(verts)
  F = np.concatenate([f + o for f, o in zip(faces, offsets)])
  W = _limit_influences(np.concatenate(weights), cfg.max_influences)
  # the shells other than the body's, grouped by kind (vertex and face ranges are contiguous)
  foffsets = np.cumsum([0] + [len(f) for f in faces[:-1]])
  shells: list[dict] = []
  for i, (kind, closed) in enumerate(kinds):
    if kind == "body":
      continue
    last = shells[-1] if shells else None
    if (last is not None and last["kind"] == kind and last["closed"] == closed and
        last["vertices"][0] + last["vertices"][1] == offsets[i] and kinds[i - 1][0] == kind):
      last["vertices"][1] += len(verts[i])
      last["faces"][1] += len(faces[i])
      last["pieces"] += 1
    else:
      shells.append({"kind": kind, "closed": closed, "pieces": 1,
                     "vertices": [int(offsets[i]), len(verts[i])],
                     "faces": [int(foffsets[i]), len(faces[i])]})
  for sh in shells:  # "prop/sword" → kind "prop", name "sword"
    kind, _, name = sh["kind"].partition("/")
    sh["kind"] = kind
    if name:
      sh["name"] = name
  info["shells"] = shells
  return V, F, W, info


def closed_mesh(character: Character) -> Mesh:
  """The character's closed shells (the body and every closed part), without the open shells
  (clothes, capes) listed in ``meta["shells"]``: the surface joints lie inside."""
  f = character.mesh.faces
  keep = np.ones(len(f), bool)
  for sh in character.meta.get("shells", []):
    if not sh["closed"]:
      s0, n = sh["faces"]
      keep[s0:s0 + n] = False
  return Mesh(character.mesh.vertices, f[keep])


def winding_numbers(mesh: Mesh, points: np.ndarray) -> np.ndarray:
  """Generalised winding number of each point with respect to the mesh (Jacobson et al.): 1
  inside a closed, outward-oriented component, 0 outside, k inside k overlapping components.
  Robust to overlapping parts and small defects; O(points × faces).  `jaxskel.augment`'s
  implementation, evaluated in float64."""
  import jax

  from jaxskel.augment import winding_numbers as winding

  with jax.enable_x64(True):
    return winding(np.asarray(points, np.float64).reshape(-1, 3),
                   np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))


# ================================================================================ the API


def derive_seed(seed: int, index: int) -> int:
  """The seed of character `index` of a run started with `seed` (readable: seed·10⁶ + index)."""
  if index < 0 or index >= 1_000_000:
    raise InputError(None, f"character index {index} outside 0..999999")
  return int(seed) * 1_000_000 + int(index)


def pick_category(seed: int, cfg: ProceduralConfig = ProceduralConfig()) -> str:
  """The category `generate(seed)` makes when it is given none."""
  w = np.asarray(cfg.category_weights or DEFAULT_CATEGORY_WEIGHTS, np.float64)
  rng = np.random.default_rng([int(seed), 0xCA7])
  return CATEGORIES[int(rng.choice(len(CATEGORIES), p=w / w.sum()))]


def character_name(seed: int, category: str | None = None,
                   cfg: ProceduralConfig = ProceduralConfig()) -> str:
  category = pick_category(seed, cfg) if category is None else category
  return f"{category}_{int(seed):06d}"


def _check_args(seed: int, category: str | None, cfg: ProceduralConfig) -> str:
  if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
    raise InputError(None, f"seed must be a non-negative integer, got {seed!r}")
  if category is None:
    return pick_category(seed, cfg)
  if category not in CATEGORIES:
    raise InputError(None, f"unknown category {category!r}; choose from {', '.join(CATEGORIES)}")
  return category


def _build(seed: int, category: str, cfg: ProceduralConfig) -> tuple[_Builder, int]:
  rng = np.random.default_rng([int(seed), CATEGORIES.index(category)])
  lo, hi = cfg.faces
  target = int(round(math.exp(rng.uniform(math.log(lo), math.log(hi)))))
  b = _Builder(rng, cfg)
  b.box_n = int(np.clip(round(math.sqrt(target / 30 / 12)), 2, 8))
  b.seed, b.category_index = int(seed), CATEGORIES.index(category)
  b.trng = np.random.default_rng([int(seed), CATEGORIES.index(category), 0x7EA17])
  b.arng = np.random.default_rng([int(seed), CATEGORIES.index(category), 0xB10B])  # blob extras
  b.traits = _traits.draw(b, category)
  _BUILDERS[category](b)
  _traits.finish(b)
  return b, target


def sample_traits(seed: int, *, category: str | None = None,
                  cfg: ProceduralConfig = ProceduralConfig()) -> dict:
  """The game-character traits `generate` would give (``meta["traits"]``), without meshing."""
  category = _check_args(seed, category, cfg)
  b, _ = _build(seed, category, cfg)
  return dict(b.traits)


def sample_skeleton(seed: int, *, category: str | None = None,
                    cfg: ProceduralConfig = ProceduralConfig()) -> Skeleton:
  """The skeleton `generate` would make (same joints and hierarchy), without meshing; in the
  builder's unit frame (before the character's scale and placement).  Fast: for statistics."""
  category = _check_args(seed, category, cfg)
  b, _ = _build(seed, category, cfg)
  return Skeleton(np.asarray(b.pos), np.asarray(b.parents), tuple(b.names))


def generate(seed: int, *, category: str | None = None,
             cfg: ProceduralConfig = ProceduralConfig()) -> Character:
  """One character, a pure function of (seed, category, cfg).  `category` None picks one from
  the seed (`pick_category`)."""
  category = _check_args(seed, category, cfg)
  b, target = _build(seed, category, cfg)
  scale = _TYPICAL_SIZE[category] * float(b.rng.uniform(0.7, 1.4))
  V, F, W, info = _mesh_character(b, cfg, target)
  joints = np.asarray(b.pos) * scale
  V = V * scale
  shift = np.array([0.0, -V[:, 1].min(), -0.5 * (V[:, 2].min() + V[:, 2].max())])
  V = V + shift
  joints = joints + shift
  skeleton = Skeleton(joints, np.asarray(b.parents), tuple(b.names))
  rig = Rig(skeleton, W)
  extent = float(np.max(V.max(0) - V.min(0)))
  br = info["bone_radii"] * scale
  name = character_name(seed, category)
  meta = {
      "name": name, "category": category, "seed": int(seed), "variant": b.variant,
      "generator": "jaxskel.data.procedural", "generator_version": GENERATOR_VERSION,
      "num_joints": int(skeleton.num_joints), "num_vertices": int(len(V)),
      "num_faces": int(len(F)), "num_components": _components(F, len(V)),
      "target_faces": int(target), "remesh": cfg.remesh, "end_joints": bool(b.ends),
      "fine_parts": dict(sorted(b.fine.items())),
      "traits": dict(sorted(b.traits.items())),
      "shells": info["shells"],
      "open_shells": sum(1 for sh in info["shells"] if not sh["closed"]),
      "asymmetric_joints": sorted(b.asymmetric),
      "forward": list(b.forward) if b.forward else None,
      "bone_radius_p05": float(np.percentile(br, 5) / extent) if len(br) else None,
      "height": float(V[:, 1].max()), "extent": extent,
      "config": {k: (list(v) if isinstance(v, tuple) else v)
                 for k, v in dataclasses.asdict(cfg).items()},
  }
  if "marching_cubes_faces" in info:
    meta["marching_cubes_faces"] = info["marching_cubes_faces"]
  return Character(name, category, int(seed), Mesh(V, F), rig, meta)


def character_paths(out_dir: str | os.PathLike, name: str) -> list[Path]:
  """The three files of a character: NAME.obj, NAME_rig.txt, NAME.json."""
  out = Path(out_dir)
  return [out / f"{name}.obj", out / f"{name}_rig.txt", out / f"{name}.json"]


def write_character(character: Character, out_dir: str | os.PathLike) -> list[Path]:
  """Writes NAME.obj, NAME_rig.txt (rig_info with skin lines) and NAME.json (metadata), each
  atomically; the JSON last, so its presence marks a complete character."""
  obj, rig, meta = character_paths(out_dir, character.name)
  atomic.write_text(obj, format_obj(character.mesh.vertices, character.mesh.faces))
  atomic.write_text(rig, format_rig_info(character.rig))
  atomic.write_text(meta, json.dumps(character.meta, indent=2, sort_keys=True) + "\n")
  return [obj, rig, meta]


def generate_many(n: int, seed: int, *, category: str | None = None,
                  out_dir: str | os.PathLike,
                  cfg: ProceduralConfig = ProceduralConfig(),
                  progress: Callable[[int, Character | None, list[Path]], None] | None = None
                  ) -> list[Path]:
  """Generates characters 0..n-1 of run `seed` (character i uses ``derive_seed(seed, i)``)
  into `out_dir` and returns their files, three per character in order.  Characters whose
  three files already exist are skipped, so an interrupted run resumes where it stopped.
  `progress(i, character or None if skipped, paths)` is called after each one."""
  if n < 0 or n > 1_000_000:
    raise InputError(None, f"n must be in 0..1000000, got {n}")
  if category is not None and category not in CATEGORIES:
    raise InputError(None, f"unknown category {category!r}; choose from {', '.join(CATEGORIES)}")
  out: list[Path] = []
  for i in range(n):
    s = derive_seed(seed, i)
    cat = category or pick_category(s, cfg)
    paths = character_paths(out_dir, character_name(s, cat))
    if all(p.is_file() for p in paths):
      ch = None
    else:
      ch = generate(s, category=cat, cfg=cfg)
      paths = write_character(ch, out_dir)
    out += paths
    if progress is not None:
      progress(i, ch, paths)
  return out
