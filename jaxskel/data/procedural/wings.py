"""Wings of the procedural characters: membrane wings (bats, dragons, demons) and feathered
wings (a trait of non-birds), drawn into a `_Builder` on both sides."""

from __future__ import annotations

import math

import numpy as np

from jaxskel.data.procedural.builder import _Builder
from jaxskel.data.procedural.parts import _unit


def _wing_params(b: _Builder, span: float, kind: str) -> dict:
  return dict(kind=kind, span=span, lift=b.u(0.0, 0.5), sweep=b.u(0.0, 0.3),
              chord=span * b.u(0.25, 0.4), r=max(0.012, span * 0.03),
              tip=b.fine_state("wing_tip"), fingers=b.randint(2, 3))


def _bat_wing(b: _Builder, parent: int, root, P: dict) -> None:
  """A membrane wing (bat, dragon, demon): up-out from the back, membrane hanging below."""
  s, r = P["span"], P["r"]
  root = np.asarray(root, np.float64)
  w1 = b.joint("wing1", parent, root)
  p2 = root + np.array([0.28, 0.2 + 0.2 * P["lift"], -0.12 - 0.1 * P["sweep"]]) * s
  w2 = b.joint("wing2", w1, p2)
  p3 = p2 + np.array([0.38, 0.06 + 0.1 * P["lift"], -0.05 - 0.1 * P["sweep"]]) * s
  w3 = b.joint("wing3", w2, p3)
  b.bone(w1, w2, r * 1.2, r)
  b.bone(w2, w3, r, r * 0.8)
  down = np.array([0.0, -1.0, -0.2])
  b.ell_seg(w1, b.L(w1), b.L(w2), P["chord"] * 0.35, max(r * 0.45, 0.006), lateral=down,
            extend=1.1, offset=down * P["chord"] * 0.3)
  # wing fingers fan out from the wrist with the membrane between them
  rigged = P["tip"] == "rigged"
  for k in range(P["fingers"]):
    ang = math.radians(-15 - 55 * k / max(1, P["fingers"] - 1))
    fd = _unit(np.array([math.cos(ang), math.sin(ang), -0.15]))
    tip = b.L(w3) + fd * s * (0.45 - 0.08 * k)
    pts = [b.L(w3), b.L(w3) + (tip - b.L(w3)) * 0.55, tip]
    if rigged:
      js = b.chain(f"wingfinger{k + 1}", w3, pts, [r * 0.8, r * 0.6, r * 0.45])
      owners = js + [js[-1]]
    else:
      b.chain("x", None, pts, [r * 0.8, r * 0.6, r * 0.45], rigged=False, owner=w3)
      owners = [w3, w3]
    mid = b.L(w3) + (tip - b.L(w3)) * 0.5 + down * P["chord"] * 0.22
    b.ell_seg(owners[0], b.L(w3) + down * P["chord"] * 0.1, tip, P["chord"] * 0.42,
              max(r * 0.4, 0.006), lateral=down, extend=0.55,
              offset=(mid - (b.L(w3) + tip) / 2) * 0.6)
  b.ell_seg(w2, b.L(w2), b.L(w3), P["chord"] * 0.45, max(r * 0.45, 0.006), lateral=down,
            extend=1.05, offset=down * P["chord"] * 0.4)


def feather_wing(b, parent: int, root, P: dict) -> None:
  """A feathered wing on a non-bird: three bones up-out from the back, a row of flat feather
  ellipsoids hanging back and down from them (owned by the bone they hang from)."""
  s, r = P["span"], P["r"]
  root = np.asarray(root, np.float64)
  w1 = b.joint("wing1", parent, root)
  p2 = root + np.array([0.3, 0.22 + 0.2 * P["lift"], -0.1 - 0.1 * P["sweep"]]) * s
  w2 = b.joint("wing2", w1, p2)
  p3 = p2 + np.array([0.36, 0.04 + 0.1 * P["lift"], -0.04 - 0.1 * P["sweep"]]) * s
  w3 = b.joint("wing3", w2, p3)
  tip = p3 + np.array([0.3, -0.02, -0.06]) * s
  b.bone(w1, w2, r * 1.2, r)
  b.bone(w2, w3, r, r * 0.8)
  b.cone(w3, b.L(w3), tip, r * 0.8, r * 0.5)
  b.end("wing_end", w3, b.L(w3) + (tip - b.L(w3)) * 0.8)
  thick = max(r * 0.35, 0.005)
  bones = [(w1, b.L(w1), b.L(w2)), (w2, b.L(w2), b.L(w3)), (w3, b.L(w3), tip)]
  n_f = 7
  for k in range(n_f):
    f = (k + 0.5) / n_f
    seg = min(int(f * 3), 2)
    owner, a, c = bones[seg]
    g = f * 3 - seg
    base = a + (c - a) * g
    length = P["chord"] * (1.0 + 0.6 * f)          # longer primaries toward the tip
    d = _unit(np.array([0.25 * f, -1.0, -0.45 - 0.5 * f]))
    b.ell_seg(owner, base - d * r, base + d * length, P["chord"] * 0.22, thick,
              lateral=c - a, extend=1.05)


def add_wings(b, parent: int, root, kind: str, span: float) -> None:
  WP = _wing_params(b, span, "bat" if kind == "bat" else "feather")
  fn = _bat_wing if kind == "bat" else feather_wing
  b.pair(lambda sx, tag: fn(b, parent, root, WP))
