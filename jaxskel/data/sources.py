"""Where a dataset's characters come from: `Item` (a named character with its split identity and
a loader) and the item lists of each source (a folder of OBJ + rig_info files, RigNet's layout,
glTF files, the procedural generator, MakeHuman)."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Callable

from jaxskel.errors import InputError, JaxskelError


SOURCES = ("procedural", "makehuman", "rignet", "gltf", "folder")


@dataclasses.dataclass(frozen=True)
class Item:
  """A character to process: name, identity (split key), category, source and a loader."""

  name: str
  identity: str
  category: str
  source: str
  load: Callable[[], tuple]  # → (Mesh, Rig) or (Mesh, Rig, {"category": ...})
  meta: dict = dataclasses.field(default_factory=dict)


def _folder_item(obj: Path, source: str) -> Item | None:
  from jaxskel.io import meshes, rig

  rig_path = obj.with_name(obj.stem + "_rig.txt")
  meta_path = obj.with_suffix(".json")
  meta = {}
  if meta_path.exists():
    try:
      meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
      meta = {}
  name = obj.stem
  load = functools.partial(_load_obj_rig, str(obj), str(rig_path))
  meta = {**meta, "root": str(obj.parent.resolve()), "path": obj.name}

  identity = str(meta.get("identity") or (f"makehuman_body_{meta['seed']}" if meta.get(
      "source") == "makehuman" and "seed" in meta else name))
  return Item(name, identity, str(meta.get("category", "unknown")), str(meta.get("source", source)),
              load, meta)


def _load_obj_rig(obj: str, rig_path: str):
  """Loads NAME.obj with its rig_info (vertex order kept so the skin lines match)."""
  from jaxskel.io import meshes, rig

  if not os.path.exists(rig_path):
    raise InputError(obj, f"no rig file {os.path.basename(rig_path)} beside it (unrigged)")
  mesh = meshes.load_mesh(obj, cfg=meshes.LoadConfig(weld=False, drop_degenerate=False))
  return mesh, rig.read_rig_info(rig_path, num_vertices=len(mesh.vertices))


def _load_gltf(path: str):
  from jaxskel.io.rigged import import_rig

  mesh, r, _ = import_rig(path, clean=True)
  return mesh, r


def _load_procedural(seed: int, category: str | None):
  from jaxskel.data import procedural

  ch = procedural.generate(seed, category=category)
  return ch.mesh, ch.rig, {"category": ch.category}


def _load_makehuman(body: int, rig: str):
  from jaxskel.data import makehuman

  ch = makehuman.generate(body, rig=rig)
  return ch.mesh, ch.rig


def folder_items(directory: str | os.PathLike, source: str = "folder", *,
                 split_by: str = "identity") -> list[Item]:
  """Every NAME.obj in a folder (with NAME_rig.txt and optionally NAME.json).  split_by
  "template": characters whose rigs share a joint-name set share a split (their identity is
  the template), as for artist packs that reuse one rig."""
  d = Path(directory)
  if not d.is_dir():
    raise InputError(d, "not a directory")
  if split_by not in ("identity", "template"):
    raise JaxskelError(f"split_by {split_by!r}: 'identity' or 'template'")
  items = [it for it in (_folder_item(p, source) for p in sorted(d.glob("*.obj"))) if it]
  if split_by == "template":
    out = []
    for it in items:
      names = _rig_joint_names(str(d / f"{it.name}_rig.txt"))
      template = template_of(names) if names else it.name
      out.append(dataclasses.replace(it, identity=f"template_{template}",
                                     meta={**it.meta, "template": template}))
    items = out
  return items


def _rig_joint_names(path: str) -> tuple[str, ...]:
  """The joint names of a rig_info file, () when it does not read as one."""
  from jaxskel.io import rig

  try:
    return rig.read_rig_info(path).skeleton.names
  except JaxskelError:
    return ()


def rignet_items(directory: str | os.PathLike) -> list[Item]:
  """RigNet's ModelsResource-RigNetv1 layout: obj/ID.obj, rig_info/ID.txt and split lists
  (train_final.txt, val_final.txt, test_final.txt); the split lists, when present, are kept
  as the identities' split (meta['split'])."""
  from jaxskel.io import meshes, rig

  d = Path(directory)
  if not (d / "obj").is_dir() or not (d / "rig_info").is_dir():
    raise InputError(d, "not a RigNet dataset folder (expected obj/ and rig_info/)")
  split_of = {}
  for split, fname in (("train", "train_final.txt"), ("val", "val_final.txt"),
                       ("test", "test_final.txt")):
    f = d / fname
    if f.exists():
      for line in f.read_text().split():
        split_of[line.strip()] = split
  out = []
  for obj in sorted((d / "obj").glob("*.obj")):
    rig_path = d / "rig_info" / f"{obj.stem}.txt"
    load = functools.partial(_load_obj_rig, str(obj), str(rig_path))

    meta = {"split": split_of[obj.stem]} if obj.stem in split_of else {}
    out.append(Item(f"rignet_{obj.stem}", f"rignet_{obj.stem}", "rignet", "rignet", load, meta))
  return out


def template_of(names) -> str:
  """A skeleton template's label: a hash of its sorted joint-name set (characters of one pack
  that share a rig share it)."""
  return hashlib.sha256("\n".join(sorted(names)).encode()).hexdigest()[:12]


def gltf_items(directory: str | os.PathLike) -> list[Item]:
  """Every skinned .glb / .gltf under `directory` (recursively).  A character's name is its
  path below the folder joined by ``_``; its identity (the split key) is its skeleton
  template, so characters of one pack that share a rig land in one split and validation
  measures rigs the model never saw.  Files that do not import are kept as items (the build
  logs and skips them)."""
  d = Path(directory)
  if not d.is_dir():
    raise InputError(d, "not a directory")
  out = []
  paths = sorted(p for p in d.rglob("*") if p.suffix.lower() in (".glb", ".gltf") and p.is_file())
  for p in paths:
    rel = p.relative_to(d).with_suffix("")
    name = "_".join(rel.parts)
    load = functools.partial(_load_gltf, str(p))
    try:
      _, r = _load_gltf(str(p))
      template = template_of(r.skeleton.names)
    except JaxskelError:
      template = name
    out.append(Item(name, f"template_{template}", "gltf", "gltf", load,
                    {"root": str(d.resolve()), "path": str(rel.with_suffix(p.suffix)),
                     "template": template}))
  return out


def procedural_items(n: int, seed: int, category: str | None = None) -> list[Item]:
  from jaxskel.data import procedural

  out = []
  for i in range(n):
    s = procedural.derive_seed(seed, i)
    load = functools.partial(_load_procedural, s, category)

    out.append(Item(f"procedural_{s}", f"procedural_{s}", category or "procedural",
                    "procedural", load, {"seed": s,
                                         "generator_version": procedural.GENERATOR_VERSION}))
  return out


def makehuman_items(n: int, seed: int, rig: str | None = None) -> list[Item]:
  from jaxskel.data import makehuman

  rigs = [rig] if rig else list(makehuman.RIGS)
  out = []
  for i in range(n):
    body = seed + i
    for r in rigs:
      load = functools.partial(_load_makehuman, body, r)
      out.append(Item(makehuman.character_name(r, body), f"makehuman_body_{body}", "humanoid",
                      "makehuman", load, {"seed": body, "rig": r}))
  return out
