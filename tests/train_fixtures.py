"""A tiny dataset for training tests: capsule humanoids of varied proportions at 16³."""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxskel.binding import bind_skin
from jaxskel.data import dataset
from jaxskel.examples import capsule_humanoid
from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Rig

RESOLUTION = 16


def _loader(k: int):
  def load():
    mesh, sk = capsule_humanoid(sections=8)
    f = np.array([1.0 + 0.15 * k, 1.0 - 0.05 * k, 1.0 + 0.1 * (k % 2)])
    m = Mesh(mesh.vertices * f, mesh.faces)
    s = dataclasses.replace(sk, joints=sk.joints * f)
    return m, Rig(s, bind_skin(m.vertices, m.faces, s))
  return load


def build_tiny(out_dir, *, n: int = 5, augment: int = 1) -> str:
  items = []
  for k in range(n):
    split = "val" if k == n - 1 else "train"
    items.append(dataset.Item(f"humanoid_{k}", f"humanoid_{k}", "humanoid", "test", _loader(k),
                              {"split": split}))
  cfg = dataset.BuildConfig(resolution=RESOLUTION, augment=augment)
  dataset.build(items, out_dir, cfg=cfg, log=lambda m: None)
  return str(out_dir)
