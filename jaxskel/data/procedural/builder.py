"""The collector every category builder draws into (`_Builder`: joints, implicit and rigid
parts, mirrored sides, random draws) and its parts packed as arrays for meshing."""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator, Sequence

import numpy as np

from jaxskel.data.procedural.config import ProceduralConfig
from jaxskel.data.procedural.parts import (_Parts, _end_point, _frame, _rounded_box,
                                           _uv_sphere)


_SIDE_SUFFIX = {1: ".L", -1: ".R"}


class _Builder:
  """Collects joints and parts.  Inside `side(s)` coordinates are given for the left side
  (x > 0) and mirrored for s = -1; joints get the side suffix and a small random jitter."""

  def __init__(self, rng: np.random.Generator, cfg: ProceduralConfig):
    self.rng = rng
    self.cfg = cfg
    self.names: list[str] = []
    self.parents: list[int] = []
    self.pos: list[np.ndarray] = []
    self.jrad: list[float] = []
    self.cones: list[tuple] = []     # (owner, a, b, ra, rb)
    self.ells: list[tuple] = []      # (owner, c, R, radii)
    self.rigid: list[tuple] = []     # (vertices, faces, weights {joint: per-vertex array})
    self.rigid_kind: list[str] = []  # per rigid mesh: "body", "eye", "prop", "antler"
    self.shell_kind = "body"
    self.traits: dict = {}           # game-character traits (`traits.draw`)
    self.trng = np.random.default_rng(0)  # the traits' own random stream
    self.prop_joint = False
    self.hands: list[dict] = []      # hands seen by `_arm` (for props)
    self.body: dict = {}             # torso / head measures (for clothes)
    self.asymmetric: list[str] = []  # joints with no mirror (props)
    self.seed = 0
    self.category_index = 0
    self.bone_radii: list[float] = []
    self.fine: dict[str, str] = {}
    self.ends = bool(rng.random() < cfg.end_joint_prob)
    self.variant = ""
    self.forward: tuple[str, str] | None = None
    self.rigid_only = False
    self.box_n = 4                   # subdivisions of a rigid box's side (set from the budget)
    self._side = 0
    self._rfac = 1.0
    self._off = np.zeros(3)

  # ---- random draws
  def u(self, lo: float, hi: float) -> float:
    return float(self.rng.uniform(lo, hi))

  def chance(self, p: float) -> bool:
    return bool(self.rng.random() < p)

  def randint(self, lo: int, hi: int) -> int:
    """Uniform integer in lo..hi inclusive."""
    return int(self.rng.integers(lo, hi + 1))

  def pick(self, options: Sequence):
    return options[int(self.rng.integers(len(options)))]

  def fine_state(self, kind: str, p_present: float | None = None,
                 p_rigged: float | None = None) -> str:
    """'absent', 'geometry' (modelled, weighted to the parent) or 'rigged'; drawn once a kind."""
    if kind not in self.fine:
      p = self.cfg.fine_prob if p_present is None else p_present
      q = self.cfg.fine_rigged_prob if p_rigged is None else p_rigged
      self.fine[kind] = ("absent" if not self.chance(p) else
                         "rigged" if self.chance(q) else "geometry")
    return self.fine[kind]

  # ---- sides
  @contextlib.contextmanager
  def side(self, s: int) -> Iterator[None]:
    """Builds one side: left-frame coordinates are mirrored for s = -1, and the whole side is
    shifted by a small random offset and its radii scaled by a small random factor (the
    character's asymmetries); each joint gets a further, smaller jitter."""
    prev = self._side, self._rfac, self._off
    a = self.cfg.asymmetry
    self._side = s
    self._rfac = 1.0 + float(np.clip(self.rng.normal(0.0, 6 * a), -15 * a, 15 * a))
    self._off = np.clip(self.rng.normal(0.0, a, 3), -2.5 * a, 2.5 * a)
    try:
      yield
    finally:
      self._side, self._rfac, self._off = prev

  def pair(self, fn: Callable[[float, str], None]) -> None:
    """Builds a left/right pair: fn(sx, tag) draws the left one with x offsets multiplied by sx.
    At the centre the two sides are mirrored copies; on an already sided part (a side head)
    they are the outer and inner copies of that part."""
    if self._side == 0:
      for s in (1, -1):
        with self.side(s):
          fn(1.0, "")
    else:
      fn(1.0, "_out")
      fn(-1.0, "_in")

  def M(self, p) -> np.ndarray:
    """Current (left) frame to world."""
    p = np.array(p, np.float64)
    if self._side:
      if self._side < 0:
        p[..., 0] = -p[..., 0]
      p = p + self._off
    return p

  def L(self, j: int) -> np.ndarray:
    """Joint position in the current (left) frame (the inverse of `M`)."""
    p = np.array(self.pos[j], np.float64)
    if self._side:
      p = p - self._off
      if self._side < 0:
        p[0] = -p[0]
    return p

  def r(self, radius: float) -> float:
    return float(radius) * self._rfac

  # ---- joints
  def joint(self, name: str, parent: int | None, p, radius: float = 0.0) -> int:
    p = self.M(p)
    if self._side:
      name = name + _SIDE_SUFFIX[self._side]
      a = self.cfg.asymmetry * 0.3
      p = p + np.clip(self.rng.normal(0.0, a, 3), -2.5 * a, 2.5 * a)
    else:
      p[0] = 0.0 if abs(p[0]) < 1e-12 else p[0]
    if name in self.names:
      raise AssertionError(f"duplicate joint {name}")
    self.names.append(name)
    self.parents.append(-1 if parent is None else int(parent))
    self.pos.append(p)
    self.jrad.append(float(radius))
    return len(self.names) - 1

  def end(self, name: str, parent: int, p) -> int | None:
    return self.joint(name, parent, p) if self.ends else None

  def _touch(self, j: int, r: float) -> None:
    self.jrad[j] = max(self.jrad[j], float(r))

  # ---- implicit parts (coordinates in the current frame)
  def cone(self, owner: int, a, b, ra: float, rb: float) -> None:
    self.cones.append((owner, self.M(a), self.M(b), self.r(ra), self.r(rb)))

  def bone(self, ja: int, jb: int, ra: float, rb: float, owner: int | None = None) -> None:
    """Round cone between two joints, owned by `ja` (the bone's joint) unless told."""
    self.cones.append((ja if owner is None else owner, self.pos[ja], self.pos[jb], self.r(ra),
                       self.r(rb)))
    self._touch(ja, self.r(ra))
    self._touch(jb, self.r(rb))
    self.bone_radii.append(self.r(min(ra, rb)))

  def ell(self, owner: int, c, radii, R=None) -> None:
    R = np.eye(3) if R is None else np.asarray(R, np.float64)
    if self._side < 0:
      R = R.copy()
      R[0, :] = -R[0, :]
    self.ells.append((owner, self.M(c), R, np.array([self.r(x) for x in radii])))

  def ell_seg(self, owner: int, a, b, rw: float, rt: float, *, lateral=(1.0, 0.0, 0.0),
              extend: float = 1.0, offset=(0.0, 0.0, 0.0)) -> None:
    """Ellipsoid along segment a→b (half-length |ab|/2·extend): radius rw along `lateral`
    (made perpendicular to the segment), rt along the third axis."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    F = _frame(b - a, lateral)
    half = max(np.linalg.norm(b - a) / 2 * extend, 1e-4)
    self.ell(owner, (a + b) / 2 + np.asarray(offset), (rw, rt, half), F)

  # ---- rigid parts (closed meshes; coordinates in the current frame)
  def rigid_mesh(self, owner: int | dict, v, f, kind: str | None = None) -> None:
    self.rigid_kind.append(kind or self.shell_kind)
    v = self.M(v)
    f = np.asarray(f, np.int64)
    if self._side < 0:
      f = f[:, ::-1]
    if not isinstance(owner, dict):
      owner = {int(owner): np.ones(len(v))}
    self.rigid.append((v, f, owner))

  def box(self, owner, center, half, *, R=None, rounding: float = 0.3, n: int = 4) -> None:
    half = np.asarray([self.r(h) for h in half])
    v, f = _rounded_box(np.zeros(3), np.eye(3) if R is None else R, half,
                        rounding * float(half.min()), n)
    self.rigid_mesh(owner, v + np.asarray(center, np.float64), f)

  def box_seg(self, owner, a, b, w: float, d: float, *, lateral=(1.0, 0.0, 0.0),
              overlap: float = 0.0, rounding: float = 0.3, n: int = 4) -> None:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    F = _frame(b - a, lateral)
    half = (w, d, np.linalg.norm(b - a) / 2 + overlap)
    self.box(owner, (a + b) / 2, half, R=F, rounding=rounding, n=n)

  def sphere(self, owner, c, radius: float, n: int = 8, radii=None, R=None) -> None:
    v, f = _uv_sphere(np.zeros(3), self.r(radius), n,
                      None if radii is None else [self.r(x) for x in radii], R)
    self.rigid_mesh(owner, v + np.asarray(c, np.float64), f)

  # ---- helpers
  def chain(self, name: str, parent: int | None, pts, radii, *, rigged: bool = True,
            owner: int | None = None, first: int = 1, end: bool = True) -> list[int]:
    """Joints name{first}.. at pts[:-1], bones between consecutive points; pts[-1] is the
    tip (an end joint ``name_end`` when the character has end joints).  When not rigged the
    cones are owned by `owner` and no joint is made."""
    pts = [np.asarray(p, np.float64) for p in pts]
    if not rigged:
      for i in range(len(pts) - 1):
        self.cone(owner, pts[i], pts[i + 1], radii[i], radii[i + 1])
      return []
    js = []
    prev = parent
    sep = "_" if name[-1:].isdigit() else ""
    for i, p in enumerate(pts[:-1]):
      prev = self.joint(f"{name}{sep}{first + i}", prev, p)
      js.append(prev)
    # the end joint sits a little inside the tip, as artists place it
    tip = (self.end(f"{name}_end", js[-1], _end_point(pts[-2], pts[-1], radii[-1])) if end
           else None)
    for i in range(len(js)):
      if i + 1 < len(js):
        self.bone(js[i], js[i + 1], radii[i], radii[i + 1])
      else:
        self.cone(js[i], self.L(js[i]), pts[i + 1], radii[i], radii[i + 1])
        self._touch(js[i], self.r(radii[i]))
        self.bone_radii.append(self.r(min(radii[i], radii[i + 1])))
        if tip is not None:
          self._touch(tip, self.r(radii[i + 1]))
    return js
# ============================================================ the parts as arrays


def raw_parts(b: _Builder, blend: float) -> _Parts:
  """The builder's implicit parts as arrays, unit sizes, not thickened."""
  C, E = len(b.cones), len(b.ells)
  ca = np.array([c[1] for c in b.cones]).reshape(C, 3)
  cb = np.array([c[2] for c in b.cones]).reshape(C, 3)
  cra = np.array([c[3] for c in b.cones], np.float64)
  crb = np.array([c[4] for c in b.cones], np.float64)
  ec = np.array([e[1] for e in b.ells]).reshape(E, 3)
  eR = np.array([e[2] for e in b.ells]).reshape(E, 3, 3)
  er = np.array([e[3] for e in b.ells]).reshape(E, 3)
  owner = np.array([c[0] for c in b.cones] + [e[0] for e in b.ells], np.int64)
  return _Parts(ca, cb, cra, crb, ec, eR, er, owner, np.ones(C + E), blend)


def _pack(b: _Builder, cfg: ProceduralConfig) -> tuple[_Parts, float]:
  """Packs the implicit parts, thickening those thinner than `min_radius_cells` grid cells;
  returns the parts and the grid spacing."""
  C, E = len(b.cones), len(b.ells)
  probe = raw_parts(b, cfg.blend)
  ca, cb, cra, crb, ec, eR, er, owner = (probe.ca, probe.cb, probe.cra, probe.crb, probe.ec,
                                         probe.eR, probe.er, probe.owner)
  lo, hi = probe.bounds()
  h = float(np.max(hi - lo)) / cfg.resolution
  rmin = cfg.min_radius_cells * h
  cra, crb = np.maximum(cra, rmin), np.maximum(crb, rmin)
  er = np.maximum(er, rmin)
  size = np.concatenate([0.5 * (cra + crb), np.median(er, axis=1) if E else np.zeros(0)])
  if E:  # a flat part (fin, ear, membrane) blends at the scale of its thickness, not its span
    size[C:] = np.minimum(size[C:], 2.5 * er.min(1))
  return _Parts(ca, cb, cra, crb, ec, eR, er, owner, size, cfg.blend), h
