"""The robot builder: rigid parts (rounded boxes, spheres, tubes) that stay separate closed
components, each weighted to one joint."""

from __future__ import annotations

import numpy as np

from jaxskel.data.procedural import traits as _traits
from jaxskel.data.procedural.builder import _Builder
from jaxskel.data.procedural.parts import _dir, _frame, _unit


def _build_robot(b: _Builder) -> None:
  """Robots and toys: rigid parts (rounded boxes, balls at the joints), one component each."""
  variant = b.pick(("biped", "biped", "toy", "quadruped", "hexapod"))
  b.variant = variant
  b.rigid_only = True
  n = b.box_n
  toy = variant == "toy"
  rnd = b.u(0.5, 0.8) if toy else b.u(0.08, 0.35)
  t = b.u(0.8, 1.3) * (1.2 if toy else 1.0)
  sn = max(6, n + 3)

  def ball(j: int, r: float) -> None:
    b.sphere(j, b.L(j), r, n=sn)

  def limb(j: int, k: int, w: float, lateral=(0.0, 0.0, 1.0), overlap: float = 0.0) -> None:
    b.box_seg(j, b.L(j), b.L(k), w, w * b_ratio, lateral=lateral, overlap=overlap,
              rounding=rnd, n=n)

  b_ratio = b.u(0.7, 1.0)
  if variant in ("biped", "toy"):
    leg = b.u(0.32, 0.45) if not toy else b.u(0.25, 0.35)
    head_h = b.u(0.12, 0.18) if not toy else b.u(0.2, 0.28)
    hw, cw, cd = 0.09 * t, b.u(0.1, 0.15) * t, b.u(0.06, 0.09) * t
    hips = b.joint("hips", None, (0.0, leg + 0.05, 0.0))
    b.box(hips, b.L(hips), (hw, 0.045 * t, cd * 0.8), rounding=rnd, n=n)
    top = 1.0 - head_h
    chest_y = leg + 0.05 + (top - leg - 0.05) * b.u(0.5, 0.65)
    prev = hips
    if b.chance(0.6):
      prev = b.joint("spine1", hips, (0.0, (leg + chest_y) / 2 + 0.02, 0.0))
      b.box(hips, (b.L(hips) + b.L(prev)) / 2, (hw * 0.7, (chest_y - leg) * 0.3, cd * 0.6),
            rounding=rnd, n=n)
    chest = b.joint("chest", prev, (0.0, chest_y, 0.0))
    ch = (top - 0.03 - chest_y)
    b.box(prev, (b.L(prev) + b.L(chest)) / 2, (hw * 0.6, np.linalg.norm(b.L(chest) - b.L(prev))
                                               * 0.5, cd * 0.55), rounding=rnd, n=n)
    b.box(chest, b.L(chest) + (0.0, ch * 0.45, 0.0), (cw, ch * 0.6, cd), rounding=rnd, n=n)
    neck = b.joint("neck", chest, (0.0, top - 0.03, 0.0))
    head = b.joint("head", neck, (0.0, top, 0.0))
    b.box_seg(neck, b.L(neck) - (0.0, 0.02, 0.0), b.L(head) + (0.0, 0.01, 0.0), 0.025 * t,
              0.025 * t, rounding=0.5, n=max(2, n - 1))
    hw2, hd2 = head_h * b.u(0.4, 0.6), head_h * b.u(0.35, 0.5)
    hc = b.L(head) + (0.0, head_h * 0.5, 0.0)
    if toy and b.chance(0.5):
      b.sphere(head, hc, head_h * 0.5, n=sn + 4, radii=(hw2, head_h * 0.5, hd2))
    else:
      b.box(head, hc, (hw2, head_h * 0.5, hd2), rounding=rnd, n=n)
    b.box(head, hc + (0.0, head_h * 0.08, hd2 * 0.95), (hw2 * 0.7, head_h * 0.12, hd2 * 0.12),
          rounding=0.4, n=max(2, n - 1))  # visor: the face is at +z
    b.end("head_end", head, hc + (0.0, head_h * 0.3, 0.0))
    ant = b.fine_state("antenna", 0.5)
    if ant != "absent":
      a0 = hc + (0.0, head_h * 0.45, 0.0)
      a1 = a0 + (0.0, head_h * 0.5, -head_h * 0.1)
      owner = head
      if ant == "rigged":
        owner = b.joint("antenna1", head, a0 + (0.0, head_h * 0.03, 0.0))
        b.end("antenna_end", owner, a1)
      b.box_seg(owner, a0 - (0.0, head_h * 0.05, 0.0), a1, 0.008, 0.008, rounding=0.5, n=2)
      b.sphere(owner, a1, 0.02, n=sn)
    # arms
    ua, fa = b.u(0.14, 0.18), b.u(0.13, 0.17)
    theta = b.u(10, 60)
    aw = 0.03 * t
    claws = b.fine_state("fingers", 0.6)
    ncl = b.randint(2, 3)

    def arm(sx: float, tag: str) -> None:
      sh = b.joint("shoulder", chest, (cw + aw * 0.8, chest_y + ch * 0.85, 0.0))
      d = _dir(0.0, -theta)
      el = b.joint("elbow", sh, b.L(sh) + d * ua)
      wr = b.joint("wrist", el, b.L(el) + _dir(8.0, -theta - 10) * fa)
      ball(sh, aw * 1.5)
      limb(sh, el, aw)
      ball(el, aw * 1.15)
      limb(el, wr, aw * 0.9)
      dh = _unit(b.L(wr) - b.L(el))
      hand_c = b.L(wr) + dh * 0.03
      b.box_seg(wr, b.L(wr) - dh * 0.01, b.L(wr) + dh * 0.06, aw * 1.1, aw * 0.7,
                lateral=(0.0, 0.0, 1.0), rounding=rnd, n=n)
      HF = _frame(dh, (0.0, 0.0, 1.0))
      _traits.record_hand(b, wr, b.L(wr) + dh * 0.025, dh, HF[:, 0], HF[:, 1], length=0.07,
                          width=aw * 1.1, thick=aw * 0.7)
      if claws == "absent":
        b.end("hand_end", wr, hand_c + dh * 0.02)
        return
      for k in range(ncl):
        off = (k - (ncl - 1) / 2) * aw * 0.8
        c0 = b.L(wr) + dh * 0.06 + np.array([0.0, 0.0, off])
        c1 = c0 + dh * 0.04
        c2 = c1 + _unit(dh + (0.0, -0.3, 0.0)) * 0.03
        if claws == "rigged":
          j1 = b.joint(f"claw{k + 1}_1", wr, c0)
          j2 = b.joint(f"claw{k + 1}_2", j1, c1)
          b.end(f"claw{k + 1}_end", j2, c1 + (c2 - c1) * 0.7)
          o1, o2 = j1, j2
          c0, c1 = b.L(j1), b.L(j2)
        else:
          o1 = o2 = wr
        b.box_seg(o1, c0 - dh * 0.008, c1, aw * 0.28, aw * 0.28, rounding=0.4, n=2,
                  overlap=aw * 0.15)
        b.box_seg(o2, c1, c2, aw * 0.24, aw * 0.24, rounding=0.4, n=2, overlap=aw * 0.1)

    b.pair(arm)
    lw = 0.04 * t
    fl = b.u(0.1, 0.16)

    def legf(sx: float, tag: str) -> None:
      x = hw * 0.6
      hip = b.joint("hip", hips, (x, leg, 0.0))
      kn = b.joint("knee", hip, (x, leg * 0.52, 0.015))
      an = b.joint("ankle", kn, (x, 0.05, 0.0))
      toe = b.joint("toe", an, (x, 0.025, fl * 0.6))
      ball(hip, lw * 1.2)
      limb(hip, kn, lw)
      ball(kn, lw * 1.05)
      limb(kn, an, lw * 0.9)
      ball(an, lw * 0.8)
      b.box(an, (x, 0.028, fl * 0.15), (lw * 1.1, 0.028, fl * 0.4), rounding=rnd, n=n)
      b.box(toe, (x, 0.022, fl * 0.72), (lw * 1.05, 0.022, fl * 0.22), rounding=rnd, n=n)
      b.end("toe_end", toe, (x, 0.022, fl * 0.85))

    b.pair(legf)
    b.forward = ("ankle.L", "toe.L")
    return
  # four or six legs: a horizontal body
  L = b.u(0.4, 0.6)
  lh = b.u(0.25, 0.4)
  bw, bh = b.u(0.1, 0.15) * t, b.u(0.07, 0.11) * t
  y = lh + bh * 0.5
  if variant == "quadruped":
    root = b.joint("hips", None, (0.0, y, -L / 2))
    prev = root
    if b.chance(0.5):
      prev = b.joint("spine1", root, (0.0, y, 0.0))
    chest = b.joint("chest", prev, (0.0, y, L / 2))
    b.box(root, (0.0, y, -L / 4 - 0.01), (bw, bh, L / 4 + 0.05), rounding=rnd, n=n)
    b.box(chest if prev == root else prev, (0.0, y, L / 4 + 0.01), (bw, bh, L / 4 + 0.05),
          rounding=rnd, n=n)
    neck = b.joint("neck", chest, (0.0, y + bh * 0.8, L / 2 + 0.03))
    head = b.joint("head", neck, (0.0, y + bh * 0.8 + 0.08, L / 2 + 0.08))
    b.box_seg(neck, b.L(neck), b.L(head), 0.03, 0.03, rounding=0.5, n=max(2, n - 1))
    hs = b.u(0.06, 0.09)
    b.box(head, b.L(head) + (0.0, 0.0, hs * 0.8), (hs * 0.9, hs * 0.8, hs * 1.3), rounding=rnd, n=n)
    b.box(head, b.L(head) + (0.0, hs * 0.2, hs * 2.1), (hs * 0.6, hs * 0.15, hs * 0.05),
          rounding=0.4, n=2)
    b.end("head_end", head, b.L(head) + (0.0, 0.0, hs * 1.6))
    mounts = [(chest, "front", L / 2 - 0.04), (root, "back", -L / 2 + 0.04)]
    if b.chance(0.5):
      t1 = b.joint("tail1", root, (0.0, y + bh * 0.5, -L / 2 - 0.04))
      t2 = b.joint("tail2", t1, (0.0, y + bh * 0.5 + 0.06, -L / 2 - 0.12))
      b.end("tail_end", t2, (0.0, y + bh * 0.5 + 0.09, -L / 2 - 0.18))
      b.box_seg(t1, b.L(t1), b.L(t2), 0.015, 0.015, rounding=0.5, n=2, overlap=0.01)
      b.box_seg(t2, b.L(t2), b.L(t2) + (0.0, 0.04, -0.08), 0.012, 0.012, rounding=0.5, n=2)
  else:
    root = b.joint("body", None, (0.0, y, 0.0))
    b.box(root, (0.0, y, 0.0), (bw, bh, L / 2), rounding=rnd, n=n)
    head = b.joint("head", root, (0.0, y + bh * 0.3, L / 2))
    hs = b.u(0.05, 0.08)
    b.box(head, b.L(head) + (0.0, 0.0, hs * 0.6), (hs * 1.2, hs * 0.7, hs), rounding=rnd, n=n)
    b.end("head_end", head, b.L(head) + (0.0, 0.0, hs * 1.2))
    mounts = [(root, "leg1", L * 0.35), (root, "leg2", 0.0), (root, "leg3", -L * 0.35)]
  lw = 0.025 * t
  six = variant == "hexapod"

  for parent, nm, z in mounts:
    def legf(sx: float, tag: str, parent=parent, nm=nm, z=z) -> None:
      x = bw + lw
      hip = b.joint(f"{nm}_hip", parent, (x, y - bh * 0.3, z))
      if six:
        kn = b.joint(f"{nm}_knee", hip, (x + 0.12, y + 0.06, z + z * 0.2))
        ft = b.joint(f"{nm}_foot", kn, (x + 0.2, 0.03, z + z * 0.3))
      else:
        kn = b.joint(f"{nm}_knee", hip, (x, lh * 0.5, z + (0.03 if nm == "back" else -0.02)))
        ft = b.joint(f"{nm}_foot", kn, (x, 0.03, z))
      ball(hip, lw * 1.4)
      limb(hip, kn, lw, lateral=(1.0, 0.0, 0.0))
      ball(kn, lw * 1.1)
      limb(kn, ft, lw * 0.85, lateral=(1.0, 0.0, 0.0))
      b.box(ft, b.L(ft) + (0.0, -0.005, 0.01), (lw * 1.2, 0.025, lw * 1.6), rounding=rnd, n=n)
      b.end(f"{nm}_end", ft, b.L(ft) + (0.0, -0.005, lw * 1.2))

    b.pair(legf)
  b.forward = (b.names[0], "head")
