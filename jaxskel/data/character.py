"""The value every character generator returns."""

from __future__ import annotations

import dataclasses

from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Rig


@dataclasses.dataclass(frozen=True, eq=False)
class Character:
  """One rigged character: mesh in y-up metres facing +z on y = 0, rig (skeleton + N × J skin
  weights) and JSON-ready metadata (what the generators' `write_character` writes as NAME.json)."""

  name: str
  category: str
  seed: int
  mesh: Mesh
  rig: Rig
  meta: dict

  @property
  def skeleton(self):
    return self.rig.skeleton
