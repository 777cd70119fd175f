"""The category builders of the procedural zoo (`_BUILDERS`: one function per category of
`CATEGORIES`, each drawing a whole skeleton and its parts into a `_Builder`)."""

from __future__ import annotations

import math

import numpy as np

from jaxskel.data.procedural.builder import _Builder
from jaxskel.data.procedural.builders_body import (_animal_head, _animal_head_params, _eye_pair,
                                                   _flat_chain, _quad_body, _quad_params, _tail,
                                                   _tail_params, _upright)
from jaxskel.data.procedural.builders_robot import _build_robot
from jaxskel.data.procedural.parts import (_bent_points, _dir, _end_point, _frame, _tube,
                                           _unit)
from jaxskel.data.procedural.wings import add_wings


def _build_humanoid(b: _Builder) -> None:
  b.variant = "human"
  _upright(b, "human")


def _build_biped(b: _Builder) -> None:
  b.variant = "creature"
  _upright(b, "creature")


def _build_quadruped(b: _Builder) -> None:
  variant = b.pick(("upright", "upright", "heavy", "sprawl"))
  b.variant = variant
  Q = _quad_params(b, variant)
  H = _animal_head_params(b, 1.0 if variant != "heavy" else 1.2)
  hips, chest = _quad_body(b, Q)
  rc = Q["rc"]
  n = b.randint(1, 4)
  alpha = b.u(15, 60) if variant != "sprawl" else b.u(0, 20)
  length = b.u(0.1, 0.3) * (2.0 if b.chance(0.08) else 1.0)
  d = (0.0, math.sin(math.radians(alpha)), math.cos(math.radians(alpha)))
  base = b.L(chest) + (0.0, rc * 0.45, rc * 0.55)
  pts = _bent_points(base, d, length, n, (1.0, 0.0, 0.0), b.u(0, 30))
  radii = list(np.linspace(rc * 0.58, rc * 0.42, n + 1))
  necks = b.chain("neck", chest, pts, radii, end=False)
  b.bone(chest, necks[0], rc * 0.7, radii[0])
  hd = _unit((0.0, -math.sin(math.radians(b.u(0, 40))), 1.0))
  head = _animal_head(b, necks[-1], pts[-1], hd, H)
  b.bone(necks[-1], head, radii[-2], radii[-1])
  if b.chance(0.85):
    long = variant == "sprawl"
    TP = _tail_params(b, n=(2, 9), length=(0.5, 1.0) if long else (0.15, 0.7),
                      r0=Q["rh"] * (0.6 if long else 0.4), pitch0=(-30, 10),
                      bend=(-3, 3) if long else (-5, 12))
    _tail(b, hips, b.L(hips) + (0.0, Q["rh"] * 0.2, -Q["rh"] * 1.0), TP)
  if b.traits.get("wings"):  # a pegasus / a dragon
    add_wings(b, chest, b.L(chest) + (rc * 0.3, rc * 0.75, -rc * 0.3), b.traits["wings"],
              b.trng.uniform(0.5, 0.9))
  b.forward = ("hips", "head")


def _build_bird(b: _Builder) -> None:
  leg_h = b.u(0.12, 0.3)
  bz = b.u(0.2, 0.28)
  by = bz * b.u(0.6, 0.8)
  bw = by * b.u(0.75, 0.95)
  tilt = math.radians(b.u(10, 45))
  a = np.array([0.0, math.sin(tilt), math.cos(tilt)])
  upv = np.array([0.0, math.cos(tilt), -math.sin(tilt)])
  bc = np.array([0.0, leg_h + by * 0.9, 0.0])
  F = _frame(a, (1.0, 0.0, 0.0))
  spread = b.chance(0.55)
  b.variant = "spread" if spread else "folded"
  hips = b.joint("hips", None, bc - a * bz * 0.3 - upv * by * 0.15)
  prev = hips
  if b.chance(0.5):
    prev = b.joint("spine1", hips, bc + a * bz * 0.08)
  chest = b.joint("chest", prev, bc + a * bz * 0.45 + upv * by * 0.1)
  b.ell(hips, bc - a * bz * 0.25, (bw, by, bz * 0.8), F)
  b.ell(chest, bc + a * bz * 0.25, (bw * 0.95, by * 0.92, bz * 0.75), F)
  if prev != hips:
    b.ell(prev, bc, (bw * 0.98, by * 0.98, bz * 0.5), F)
  b._touch(hips, by)
  b._touch(chest, by)
  # neck and head
  n = b.randint(1, 4)
  nl = b.u(0.1, 0.28) * (1.8 if b.chance(0.15) else 1.0)
  base = bc + a * bz * 0.7 + upv * by * 0.35
  pts = _bent_points(base, (0.0, 0.85, 0.5), nl, n, (1.0, 0.0, 0.0), b.u(-40, 10))
  rn = by * b.u(0.28, 0.38)
  radii = list(np.linspace(rn * 1.2, rn * 0.8, n + 1))
  necks = b.chain("neck", chest, pts, radii, end=False)
  b.bone(chest, necks[0], rn * 1.4, radii[0])
  hr = b.u(0.055, 0.085)
  hpos = pts[-1]
  head = b.joint("head", necks[-1], hpos)
  b.bone(necks[-1], head, radii[-2], radii[-1])
  fwd = _unit((0.0, -0.15, 1.0))
  hc = hpos + fwd * hr * 0.4 + np.array([0.0, hr * 0.3, 0.0])
  b.ell(head, hc, (hr * 0.85, hr * 0.9, hr * 1.05))
  b._touch(head, hr * 0.6)
  b.end("head_end", head, hc + (0.0, hr * 0.5, 0.0))
  bl = b.u(0.05, 0.18)
  beak_a = hc + fwd * hr * 0.8
  beak_b = hc + fwd * (hr + bl) + np.array([0.0, -bl * b.u(0.0, 0.3), 0.0])
  if b.fine_state("beak", 0.4, 1.0) == "rigged":
    beak = b.joint("beak", head, beak_a)
    te = b.end("beak_end", beak, beak_a + (beak_b - beak_a) * 0.8)
    if te is None:
      b.cone(beak, beak_a, beak_b, hr * 0.42, hr * 0.07)
    else:
      b.bone(beak, te, hr * 0.42, hr * 0.1)
      b.cone(te, b.L(te), beak_b, hr * 0.1, hr * 0.07)
  else:
    b.cone(head, beak_a, beak_b, hr * 0.42, hr * 0.07)
  if b.chance(0.2):
    b.ell_seg(head, hc + (0.0, hr * 0.7, hr * 0.2), hc + (0.0, hr * 1.2, -hr * 0.6), hr * 0.5,
              hr * 0.12, lateral=(0.0, 0.0, 1.0))
  _eye_pair(b, head, hc, (hr * 0.72, hr * 0.2, hr * 0.45), hr * 0.22,
            b.fine_state("eyes", 0.5, 0.25))
  # legs and toes
  toes = b.fine_state("toes", 0.7)
  tl = b.u(0.08, 0.13)
  hallux = b.chance(0.8)
  rl = b.u(0.012, 0.02)

  def leg(sx: float, tag: str) -> None:
    x = bw * 0.42
    hip = b.joint("hip", hips, (x, leg_h + by * 0.55, bc[2] - bz * 0.1))
    knee = b.joint("knee", hip, (x, leg_h + by * 0.2, bc[2] + bz * 0.12))
    ankle = b.joint("ankle", knee, (x, leg_h * 0.5, bc[2] - bz * 0.08))
    foot = b.joint("foot", ankle, (x, max(rl, 0.015), bc[2]))
    b.bone(hip, knee, by * 0.3, rl * 1.8)
    b.bone(knee, ankle, rl * 1.6, rl)
    b.bone(ankle, foot, rl, rl * 0.9)
    fp = b.L(foot)
    if toes == "absent":
      b.ell(foot, fp + (0.0, 0.0, tl * 0.4), (tl * 0.35, max(rl, 0.012), tl * 0.6))
      b.end("foot_end", foot, fp + (0.0, 0.0, tl * 0.5))
      return
    specs = [("toe_outer", 60.0, 1.0), ("toe_mid", 90.0, 1.1), ("toe_inner", 120.0, 0.95)]
    if hallux:
      specs.append(("toe_back", -90.0, 0.6))
    for nm, yaw, k in specs:
      d = _dir(yaw, -2)
      p0 = fp + d * rl * 0.8
      pts = [p0, p0 + d * tl * k * 0.5, p0 + d * tl * k]
      rr = [rl * 0.9, rl * 0.8, rl * 0.7]
      if toes == "rigged":
        b.chain(nm, foot, pts, rr)
      else:
        b.chain(nm, None, pts, rr, rigged=False, owner=foot)

  b.pair(leg)
  # wings
  span = b.u(0.4, 0.8)
  tip = b.fine_state("wing_tip", 0.7)
  chords = (0.16 * span, 0.24 * span, 0.32 * span)
  thick = max(0.012, by * 0.08)
  rw = max(0.014, by * 0.12)
  sh_p = b.L(chest) + np.array([bw * 0.8, by * 0.25, -bz * 0.05])
  lift = b.u(-0.1, 0.25)

  def wing(sx: float, tag: str) -> None:
    sh = b.joint("shoulder", chest, sh_p)
    if spread:
      el = b.joint("elbow", sh, b.L(sh) + np.array([0.3, 0.02 + lift * 0.3, -0.06]) * span)
      wr = b.joint("wrist", el, b.L(el) + np.array([0.33, lift * 0.2, 0.06]) * span)
      end_p = b.L(wr) + np.array([0.37, -0.03, -0.08]) * span
      lat = (0.0, 0.0, 1.0)
      offs = [np.array([0.0, 0.0, -c * 0.42]) for c in chords]
    else:  # folded along the body's side, the tip toward the tail
      el = b.joint("elbow", sh, b.L(sh) - a * bz * 0.45 - upv * by * 0.3 + (0.01, 0.0, 0.0))
      wr = b.joint("wrist", el, b.L(el) + a * bz * 0.2 + upv * by * 0.12)
      end_p = b.L(wr) - a * bz * 1.35 - upv * by * 0.05 + (0.01, 0.0, 0.0)
      lat = upv
      offs = [np.zeros(3)] * 3
    b.bone(sh, el, rw, rw * 0.85)
    b.bone(el, wr, rw * 0.85, rw * 0.7)
    js = [sh, el, wr]
    if tip == "rigged":
      mid = b.joint("wingtip", wr, b.L(wr) + (end_p - b.L(wr)) * 0.5)
      b.end("wingtip_end", mid, b.L(mid) + (end_p - b.L(mid)) * 0.8)
      b.bone(wr, mid, rw * 0.7, rw * 0.55)
      b.cone(mid, b.L(mid), end_p, rw * 0.55, rw * 0.4)
    else:
      b.cone(wr, b.L(wr), end_p, rw * 0.7, rw * 0.4)
      b.end("wing_end", wr, b.L(wr) + (end_p - b.L(wr)) * 0.85)
    pts = [b.L(sh), b.L(el), b.L(wr), end_p]
    if spread:
      for k in range(3):
        b.ell_seg(js[k], pts[k], pts[k + 1], chords[k] * 0.5, thick, lateral=lat, extend=1.15,
                  offset=offs[k])
    else:
      b.ell_seg(wr, pts[0] - a * bz * 0.1, end_p, by * 0.45, thick * 1.3, lateral=lat,
                extend=1.05, offset=upv * by * 0.05)

  b.pair(wing)
  # tail with a fan of feathers
  nt = b.randint(1, 3)
  fan = b.u(0.1, 0.3)
  start = bc - a * bz * 0.7 + upv * by * 0.1
  d = _unit(-a - upv * b.u(0.0, 0.5))
  pts = [start + d * 0.035 * i for i in range(nt + 1)]
  js = b.chain("tail", hips, pts, [by * 0.3] * (nt + 1), end=False)
  b.bone(hips, js[0], by * 0.4, by * 0.3)
  fan_end = pts[-1] + d * fan
  te = b.end("tail_end", js[-1], pts[-1] + d * fan * 0.6)
  if te is not None:
    b.bone(js[-1], te, by * 0.25, by * 0.15)
  b.ell_seg(js[-1], pts[-1] - d * 0.02, fan_end, fan * b.u(0.3, 0.6), max(0.01, by * 0.06),
            lateral=(1.0, 0.0, 0.0))
  b.forward = ("hips", "head")


def _build_fish(b: _Builder) -> None:
  hmax = b.u(0.1, 0.25)
  wmax = hmax * b.u(0.35, 0.65)
  yc = hmax * 1.05
  z_tip, z_ped = 0.45, -0.28
  b.variant = b.pick(("forked", "rounded"))

  def prof(z: float) -> float:
    s = (z_tip - z) / (z_tip - z_ped)
    return max(0.16, math.sin(math.pi * min(max(s, 0.0), 1.0) ** 0.62) ** 0.7)

  body = b.joint("body", None, (0.0, yc, 0.08))
  head = b.joint("head", body, (0.0, yc, 0.26))
  tip_p = np.array([0.0, yc, 0.41])
  b.end("head_end", head, tip_p)
  n = b.randint(3, 7)
  zs = np.linspace(0.08, z_ped, n + 1)[1:]
  spine, prev = [], body
  for i, z in enumerate(zs):
    prev = b.joint(f"spine{i + 1}", prev, (0.0, yc, z))
    spine.append(prev)
  # body volume: ellipsoids a segment, with the profile's height and width
  segs = [(body, b.L(body), b.L(head)), (head, b.L(head), tip_p)]
  prev = body
  for j in spine:
    segs.append((prev, b.L(prev), b.L(j)))
    prev = j
  for owner, pa, pc in segs:
    zm = 0.5 * (pa[2] + pc[2])
    b.ell_seg(owner, pa, pc, wmax * prof(zm), hmax * prof(zm), extend=2.0)
    b._touch(owner, hmax * prof(zm) * 0.6)
  # tail fin
  ped = b.L(spine[-1])
  fin_state = b.fine_state("tail_fin", 1.0, 0.5)
  fl, fh = b.u(0.14, 0.24), b.u(0.1, 0.2) + hmax * 0.4
  thin = 0.008
  owner = spine[-1]
  if fin_state == "rigged":
    owner = b.joint("tailfin", spine[-1], ped + (0.0, 0.0, -0.05))
    b.end("tailfin_end", owner, ped + (0.0, 0.0, -0.03 - fl * 0.3))
    b._touch(owner, hmax * 0.2)
  fin0 = ped + (0.0, 0.0, -0.03)
  b.ell(owner, fin0 + (0.0, 0.0, -fl * 0.25), (thin * 1.5, fh * 0.3, fl * 0.32))
  if b.variant == "forked":
    for sgn in (1.0, -1.0):
      b.ell_seg(owner, fin0, fin0 + (0.0, sgn * fh, -fl), fl * 0.2, thin,
                lateral=(0.0, -sgn * fl, -fh), extend=1.1)
  else:
    b.ell(owner, fin0 + (0.0, 0.0, -fl * 0.5), (thin, fh * 0.75, fl * 0.6))
  b.ell_seg(owner, ped + (0.0, 0.0, 0.02), fin0 + (0.0, 0.0, -0.04), hmax * 0.12, hmax * 0.22,
            extend=1.4)
  # dorsal, pectoral and pelvic fins
  fins = b.fine_state("fins", 0.9)
  if fins != "absent":
    zd = b.u(-0.1, 0.05)
    under = min(spine, key=lambda j: abs(b.L(j)[2] - zd))
    top = np.array([0.0, yc + hmax * prof(zd) * 0.8, zd])
    dh, dl = b.u(0.05, 0.12), b.u(0.1, 0.22)
    _flat_chain(b, "dorsal", under, [top, top + (0.0, dh * 0.7, -dl * 0.5), top + (0.0, dh, -dl)],
                [dl * 0.6, dl * 0.45, dl * 0.2], [thin] * 3, rigged=fins == "rigged",
                owner=under, normal=(1.0, 0.0, 0.0))
    pl = b.u(0.08, 0.16)
    zp = 0.17
    base = np.array([wmax * prof(zp) * 0.7, yc - hmax * prof(zp) * 0.35, zp])
    dp = _unit((0.55, -0.35, -0.75))
    pelvic = b.chance(0.5)

    def pectoral(sx: float, tag: str) -> None:
      pts = [base, base + dp * pl * 0.5, base + dp * pl]
      _flat_chain(b, "pectoral", body, pts, [pl * 0.35, pl * 0.3, pl * 0.15], [thin] * 3,
                  rigged=fins == "rigged", owner=body, normal=(0.3, 1.0, 0.0))
      if pelvic:
        pz = -0.02
        pb = np.array([wmax * prof(pz) * 0.4, yc - hmax * prof(pz) * 0.85, pz])
        b.ell_seg(body if not spine else spine[0], pb, pb + (0.04, -0.04, -0.06), 0.025, thin,
                  lateral=(0.0, 1.0, -1.0))

    b.pair(pectoral)
  if b.chance(0.3):
    jaw = b.joint("jaw", head, (0.0, yc - hmax * 0.2, 0.28))
    b.ell_seg(jaw, b.L(jaw), tip_p + (0.0, -hmax * 0.35, -0.02), wmax * 0.45, hmax * 0.25,
              extend=1.2)
  zc = 0.33
  ex = wmax * prof(zc) * 0.78
  _eye_pair(b, head, (0.0, 0.0, 0.0), (ex, yc + hmax * prof(zc) * 0.25, zc),
            max(0.012, hmax * 0.12), b.fine_state("eyes", 0.6, 0.25))
  b.forward = ("body", "head")


def _build_snake(b: _Builder) -> None:
  variant = b.pick(("snake", "snake", "cobra", "worm", "caterpillar"))
  b.variant = variant
  worm = variant in ("worm", "caterpillar")
  n = b.randint(8, 20) if not worm else b.randint(5, 14)
  rmax = b.u(0.025, 0.045) if not worm else b.u(0.04, 0.07)
  rise = b.u(0.15, 0.35) if variant == "cobra" else 0.0
  hump_a = b.u(0.0, 0.05) if b.chance(0.5) else 0.0
  hump_f, hump_p = b.u(1.0, 3.0), b.u(0.0, 2 * math.pi)

  def radius(s: float) -> float:
    if worm:
      return rmax * (1.0 - 0.45 * abs(2 * s - 1) ** 6)
    return rmax * (0.22 + 0.78 * math.sin(math.pi * min(1.0, (s + 0.08) / 1.05)) ** 0.6)

  def centre(s: float) -> np.ndarray:
    y = radius(s) + hump_a * max(0.0, math.sin(2 * math.pi * hump_f * s + hump_p))
    if rise:
      y += rise * max(0.0, 1.0 - s / 0.35) ** 2
    return np.array([0.0, y, 0.5 - s])

  s_head, s0 = 0.04, 0.1
  ss = np.linspace(s0, 0.98, n)
  spine = b.chain("spine", None, [centre(s) for s in ss] + [centre(1.0)],
                  [radius(s) for s in ss] + [radius(1.0) * 0.8])
  hp = centre(s_head) + ((0.0, 0.0, 0.0) if not rise else (0.0, 0.0, 0.0))
  if rise:
    hp = np.array([0.0, centre(s0)[1] + 0.01, centre(s0)[2] + 0.06])
  head = b.joint("head", spine[0], hp)
  b.bone(spine[0], head, radius(s0), radius(s_head))
  if worm:
    b.end("head_end", head, hp + (0.0, 0.0, radius(0.0) * 0.6))
    b.ell(head, hp, (radius(0.0) * 1.05, radius(0.0) * 1.0, radius(0.0) * 1.1))
    for j in spine:
      r = radius(0.5 - b.L(j)[2])
      b.ell(j, b.L(j), (r * 1.1, r * 1.08, (0.88 / n) * 0.45))
    if variant == "caterpillar":
      legs = [j for k, j in enumerate(spine[:-1]) if k < 3 or k >= len(spine) - 4]

      def stubs(sx: float, tag: str) -> None:
        for j in legs:
          p = b.L(j)
          r = radius(0.5 - p[2])
          b.cone(j, p + (r * 0.5, -r * 0.3, 0.0), (r * 0.7, 0.008, p[2]), r * 0.28, r * 0.2)

      b.pair(stubs)
  else:
    hr = rmax * b.u(1.1, 1.5)
    fwd = np.array([0.0, 0.0, 1.0])
    hc = hp + fwd * hr * 0.5
    b.ell(head, hc, (hr, hr * 0.7, hr * 1.6))
    b._touch(head, hr * 0.7)
    b.end("head_end", head, hc + fwd * hr * 1.1)
    if b.chance(0.35):
      jaw = b.joint("jaw", head, hp + (0.0, -hr * 0.25, 0.0))
      b.ell(jaw, hc + (0.0, -hr * 0.3, hr * 0.2), (hr * 0.8, hr * 0.35, hr * 1.35))
    if variant == "cobra":
      k = min(range(len(spine)), key=lambda i: abs(ss[i] - 0.16))
      p = b.L(spine[k])
      b.ell(spine[k], p + (0.0, 0.0, -0.01), (rmax * 2.6, rmax * 2.2, rmax * 0.5),
            _frame((0.0, 0.3, 1.0)))
    _eye_pair(b, head, hc, (hr * 0.7, hr * 0.35, hr * 0.6), max(0.008, hr * 0.22),
              b.fine_state("eyes", 0.5, 0.2))
  b.forward = ("spine1", "head")


def _build_insect(b: _Builder) -> None:
  spider = b.chance(0.4)
  b.variant = "spider" if spider else "insect"
  body_y = b.u(0.12, 0.22)
  rf = b.u(0.012, 0.02)
  if spider:
    cl = b.u(0.08, 0.12)
    cw, ch = cl * b.u(0.75, 0.95), cl * b.u(0.55, 0.75)
    root = b.joint("body", None, (0.0, body_y, 0.0))
    b.ell(root, (0.0, body_y, 0.0), (cw, ch, cl))
    b._touch(root, ch)
    head = b.joint("head", root, (0.0, body_y + ch * 0.15, cl * 0.7))
    b.ell(head, (0.0, body_y + ch * 0.1, cl * 0.85), (cw * 0.6, ch * 0.7, cl * 0.4))
    b.end("head_end", head, (0.0, body_y + ch * 0.1, cl * 1.05))
    al = b.u(0.12, 0.22)
    ab = b.joint("abdomen", root, (0.0, body_y + 0.01, -cl * 0.85))
    ac = np.array([0.0, body_y + al * 0.35, -cl - al * 0.8])
    b.ell(ab, ac, (al * b.u(0.7, 0.9), al * b.u(0.65, 0.85), al))
    b.bone(root, ab, ch * 0.5, ch * 0.4)
    b._touch(ab, al * 0.5)
    b.end("abdomen_end", ab, ac + (0.0, 0.0, -al * 0.7))
    yaws = [b.u(55, 70), b.u(20, 35), b.u(-25, -10), b.u(-65, -45)]
    zs = [cl * 0.6, cl * 0.2, -cl * 0.2, -cl * 0.6]
    knee_up, femur = b.u(0.1, 0.22), b.u(0.16, 0.26)
    hw = cw
    palps = b.fine_state("palps", 0.6)
    if palps != "absent":
      pb = np.array([cw * 0.3, body_y - ch * 0.2, cl * 1.0])

      def palp(sx: float, tag: str) -> None:
        pts = [pb, pb + (0.02, 0.02, 0.05), pb + (0.03, -0.02, 0.09)]
        b.chain("palp", head, pts, [rf * 0.8] * 3, rigged=palps == "rigged", owner=head)

      b.pair(palp)
  else:
    tl = b.u(0.06, 0.1)
    tw, th = tl * b.u(0.6, 0.9), tl * b.u(0.55, 0.8)
    root = b.joint("thorax", None, (0.0, body_y, 0.0))
    b.ell(root, (0.0, body_y, 0.0), (tw, th, tl))
    b._touch(root, th)
    hr = b.u(0.04, 0.065)
    head = b.joint("head", root, (0.0, body_y + 0.01, tl + hr * 0.3))
    hc = np.array([0.0, body_y + 0.01, tl + hr * 1.0])
    b.ell(head, hc, (hr * 0.95, hr * 0.85, hr))
    b.bone(root, head, th * 0.5, hr * 0.5)
    b.end("head_end", head, hc + (0.0, 0.0, hr * 0.6))
    n_ab = b.randint(1, 3)
    al, aw = b.u(0.12, 0.25), b.u(0.06, 0.1)
    a0 = np.array([0.0, body_y, -tl * 0.9])
    pts = [a0 + (0.0, al * 0.15 * i / n_ab, -al * 1.6 * i / n_ab) for i in range(n_ab + 1)]
    radii = [aw * (1.0 - 0.35 * (i / n_ab) ** 2) for i in range(n_ab + 1)]
    abd = b.chain("abdomen", root, pts, [r * 0.5 for r in radii])
    b.bone(root, abd[0], th * 0.5, radii[0] * 0.5)
    for i in range(n_ab):
      b.ell_seg(abd[i], pts[i], pts[i + 1], radii[i], radii[i] * 0.85, extend=1.35)
    antennae = b.fine_state("antennae", 0.75)
    alen = b.u(0.1, 0.25)
    nseg = b.randint(2, 3)
    if antennae != "absent":
      ab0 = hc + np.array([hr * 0.35, hr * 0.55, hr * 0.6])

      def antenna(sx: float, tag: str) -> None:
        pts = _bent_points(ab0, (0.35, 0.6, 0.7), alen, nseg, (1.0, 0.0, 0.0), 30)
        b.chain("antenna", head, pts, [rf * 0.55] * (nseg + 1), rigged=antennae == "rigged",
                owner=head)

      b.pair(antenna)
    _eye_pair(b, head, hc, (hr * 0.65, hr * 0.3, hr * 0.5), hr * 0.35,
              b.fine_state("eyes", 0.6, 0.0))
    yaws = [b.u(35, 55), b.u(-5, 10), b.u(-55, -35)]
    zs = [tl * 0.6, 0.0, -tl * 0.6]
    knee_up, femur = b.u(0.03, 0.12), b.u(0.12, 0.2)
    hw = tw
  tibia = femur * b.u(1.0, 1.4)
  tarsus = femur * b.u(0.3, 0.6)
  for i, (yaw, z) in enumerate(zip(yaws, zs)):
    def leg(sx: float, tag: str, yaw=yaw, z=z, i=i) -> None:
      h = _dir(yaw, 0.0)
      p0 = np.array([hw * 0.7, body_y - 0.01, z])
      hip = b.joint(f"leg{i + 1}_hip", root, p0)
      kn = b.joint(f"leg{i + 1}_knee", hip, p0 + h * femur * 0.8 + (0.0, knee_up, 0.0))
      an_p = b.L(kn) + h * tibia * 0.45
      an_p[1] = rf * 2.5
      an = b.joint(f"leg{i + 1}_ankle", kn, an_p)
      tip = b.L(an) + h * tarsus
      tip[1] = rf * 0.8
      b.bone(hip, kn, rf * 1.2, rf)
      b.bone(kn, an, rf, rf * 0.8)
      b.end(f"leg{i + 1}_end", an, _end_point(b.L(an), tip, rf * 0.7))
      b.cone(an, b.L(an), tip, rf * 0.85, rf * 0.7)

    b.pair(leg)
  b.forward = (b.names[0], "head")


def _build_fantasy(b: _Builder) -> None:
  variant = b.pick(("multi_arm", "multi_head", "winged", "centaur", "naga"))
  b.variant = variant
  style = b.pick(("human", "creature"))
  if variant == "multi_arm":
    _upright(b, style, arm_pairs=b.randint(2, 3))
  elif variant == "multi_head":
    _upright(b, style, heads=b.randint(2, 3))
  elif variant == "winged":
    _upright(b, style, wings=True)
  elif variant == "centaur":
    _upright(b, "human", lower="horse")
  else:
    _upright(b, style, lower="snake")


# Unrigged extras of the blobs (generator 1.2), drawn from their own stream (`b.arng`): what
# the artists' chain-rigged blobs carry and the chain ignores (train-artist's AnimMonster and
# Platformer characters, real game blobs): a hat, spikes, cactus arms.  Each rate is its own.
BLOB_EXTRAS = dict(hat=0.3, spikes=0.25, cactus_arms=0.2)
HATS = ("sombrero", "top_hat", "helmet")


# The artists' blob chain (generator 1.3; 1.4: one template scaled to the body), measured on
# train-artist's AnimMonster and Platformer blobs (templates T6 and T12, 10 characters): the
# root `head` at 24-36 % of the height, `body` below it at the floor (0-5 %), `head2` at twice
# and `head3` at 2.8 times the head's height (ratios 1.92-2.07 and 2.61-3.04 over the ten: one
# rig scaled to each body), all on the axis; a `mouth` off `body` at about a quarter of the
# head's height, towards the front (9 of 10 have one; eyebrows, which 7 have, need a face this
# generator does not model).  Heights are multiples of `head`, which is BLOB_SCALE of the
# stacked body's height (hats, spikes and ears on top add height, as the artists' horns do).
BLOB_TEMPLATE = dict(body=0.08, head=1.0, head2=2.0, head3=2.8)
BLOB_SCALE = (0.28, 0.34)
BLOB_MOUTH = dict(p=0.5, height=0.26, front=0.7)


def _build_blob(b: _Builder) -> None:
  """Blobs: 2-4 stacked parts (pear, round, tall, mushroom) with unrigged feet, arms, ears and
  (since 1.2) hats, spikes and cactus arms, rigged by `b.cfg.blob_rig`: the artists' chain
  (`BLOB_TEMPLATE`, since 1.3) or generator 1.2's vertical chain of 2-4 joints from the floor up."""
  n = b.randint(2, 4)
  shape = b.pick(("pear", "round", "tall", "mushroom"))
  b.variant = shape
  w0 = b.u(0.28, 0.6)
  prof = {"pear": [1.0, 0.8, 0.65, 0.55], "round": [0.9, 1.0, 0.95, 0.8],
          "tall": [0.7, 0.68, 0.66, 0.64], "mushroom": [0.55, 0.6, 1.1, 1.25]}[shape]
  widths = np.interp(np.linspace(0, 3, n), range(4), prof) * w0 * np.array(
      [b.u(0.9, 1.1) for _ in range(n)])
  edges = np.linspace(0.0, 1.0, n + 1)
  bh = 1.0 / n
  depth = b.u(0.75, 1.0)
  if b.cfg.blob_rig == "artist":
    js = _blob_artist_chain(b, n, widths, edges, bh, depth)
  else:
    names = ("body", "head", "head2", "head3")
    js, prev = [], None
    for i in range(n):
      # the root near the floor (the bottom of the first part is 0.22 bh below its edge), as
      # the artists put it; the others a third into their part
      prev = b.joint(names[i], prev, (0.0, edges[i] + bh * 0.35 if i else 0.04 - 0.22 * bh,
                                      0.0))
      js.append(prev)
      b.ell(prev, (0.0, edges[i] + bh * 0.5, 0.0), (widths[i], bh * 0.72, widths[i] * depth))
      b._touch(prev, widths[i] * 0.5)
    b.end("top", js[-1], (0.0, 1.0 - bh * 0.2, 0.0))
  top = js[-1]
  eye_y = 0.55 if n > 2 else 0.6
  owner = js[min(n - 1, int(eye_y / bh))]
  wy = float(np.interp(eye_y, edges[:-1] + bh * 0.5, widths))
  er = w0 * b.u(0.12, 0.22)
  x = wy * 0.35
  zs = wy * depth * math.sqrt(max(0.05, 1 - 0.35 ** 2 - ((eye_y - (int(eye_y / bh) + 0.5) * bh)
                                                         / (bh * 0.72)) ** 2))
  _eye_pair(b, owner, (0.0, 0.0, 0.0), (x, eye_y, zs - er * 0.3), er, b.fine_state("eyes", 0.75,
                                                                                    0.0))
  if b.chance(0.6):  # a mouth or nose bump at the front
    b.ell(owner, (0.0, eye_y - 0.12, wy * depth * 0.85), (wy * 0.25, 0.04, wy * 0.2))
  if b.chance(0.5):  # stubby feet, unrigged
    fw = w0 * b.u(0.2, 0.3)
    base = b.names.index("body")   # the floor joint

    def foot(sx: float, tag: str) -> None:
      b.ell(base, (widths[0] * 0.45, fw * 0.45, widths[0] * 0.35), (fw, fw * 0.5, fw * 1.3))

    b.pair(foot)
  extras = _blob_extras(b, js, widths, edges, bh, depth)
  if b.chance(0.4) and n >= 2 and "cactus_arms" not in extras:  # little arms
    mid = js[n // 2 - (1 if n == 2 else 0)]
    y = b.L(mid)[1]
    wm = float(np.interp(y, edges[:-1] + bh * 0.5, widths))
    al = w0 * b.u(0.3, 0.6)

    def arm(sx: float, tag: str) -> None:
      p0 = np.array([wm * 0.8, y, 0.0])
      b.cone(mid, p0, p0 + np.array([al, -al * 0.6, al * 0.2]), w0 * 0.1, w0 * 0.08)

    b.pair(arm)
  if b.chance(0.4):  # ears or antennae on top, unrigged
    el = b.u(0.1, 0.25)

    def ear(sx: float, tag: str) -> None:
      p0 = np.array([widths[-1] * 0.4, 1.0 - bh * 0.25, 0.0])
      b.ell_seg(top, p0, p0 + np.array([el * 0.4, el, -0.02]), el * 0.25, el * 0.1, extend=1.2)

    b.pair(ear)
  b.forward = None


def _blob_artist_chain(b: _Builder, n: int, widths, edges, bh: float, depth: float) -> list[int]:
  """The artists' chain (`BLOB_TEMPLATE` scaled by a draw from `BLOB_SCALE`) on the stacked
  parts, at fractions of their height; returns each part's owner (the chain joint nearest its
  centre).  A joint that owns no part owns a pad inside the part at its height, so that every
  joint carries skin weights."""
  lo, height = -0.22 * bh, 1.0 + 0.44 * bh
  scale = b.u(*BLOB_SCALE)
  y = {k: lo + height * min(0.95, scale * f) for k, f in BLOB_TEMPLATE.items()}
  head = b.joint("head", None, (0.0, y["head"], 0.0))
  body = b.joint("body", head, (0.0, y["body"], 0.0))
  head2 = b.joint("head2", head, (0.0, y["head2"], 0.0))
  head3 = b.joint("head3", head2, (0.0, y["head3"], 0.0))
  chain = np.array([body, head, head2, head3])
  heights = np.array([y["body"], y["head"], y["head2"], y["head3"]])
  centres = edges[:-1] + bh * 0.5
  owners = [int(chain[np.argmin(np.abs(heights - c))]) for c in centres]
  for i in range(n):
    b.ell(owners[i], (0.0, centres[i], 0.0), (widths[i], bh * 0.72, widths[i] * depth))
  for j, h in zip(chain, heights):   # a pad for each joint that owns no part
    if int(j) in owners:
      continue
    yc = float(np.clip(h, centres[0] - bh * 0.432, centres[-1] + bh * 0.432))
    i = int(np.argmin(np.abs(centres - yc)))
    r = 0.6 * math.sqrt(max(0.1, 1.0 - ((yc - centres[i]) / (bh * 0.72)) ** 2))
    b.ell(int(j), (0.0, yc, 0.0), (widths[i] * r, bh * 0.25, widths[i] * depth * r))
  for j, h in zip(chain, heights):
    b._touch(int(j), 0.5 * float(np.interp(h, centres, widths)))
  if b.chance(BLOB_MOUTH["p"]):   # a rigged jaw bump at the low front
    ym = lo + height * scale * BLOB_MOUTH["height"]
    zf = widths[0] * depth * math.sqrt(max(0.05, 1.0 - ((ym - centres[0]) / (bh * 0.72)) ** 2))
    mouth = b.joint("mouth", body, (0.0, ym, zf * BLOB_MOUTH["front"]))
    b.ell(mouth, (0.0, ym, zf * 0.92), (widths[0] * 0.45, bh * 0.08, widths[0] * depth * 0.2))
    b._touch(mouth, widths[0] * 0.15)
  return owners


def _blob_extras(b: _Builder, js: list[int], widths, edges, bh: float, depth: float) -> dict:
  """Hats and spikes (separate closed shells) and cactus arms (blended), all unrigged, owned
  by the chain joint they sit on (`js`: each part's owner); recorded in ``b.traits``.  A fixed
  number of draws from `b.arng`, so that each extra's presence does not move the others."""
  r = b.arng
  u = r.random(8)
  n = len(js)
  top, wt = js[-1], float(widths[-1])
  cy = float(edges[n - 1] + bh * 0.5)          # centre of the top part
  hy = bh * 0.72                               # its half height
  y_top = cy + hy
  out = {}
  if u[0] < BLOB_EXTRAS["hat"]:
    kind = HATS[min(int(u[3] * len(HATS)), len(HATS) - 1)]
    out["hat"] = kind
    if kind == "helmet":                       # a cap over the top part, interpenetrating it
      c = np.array([0.0, cy + hy * r.uniform(0.25, 0.45), 0.0])
      b.sphere(top, c, wt, n=10, radii=(wt * 1.08, hy * 0.75, wt * depth * 1.08))
    else:
      sombrero = kind == "sombrero"
      brim_r = wt * (r.uniform(1.6, 2.4) if sombrero else r.uniform(1.1, 1.4))
      y0 = y_top - hy * r.uniform(0.15, 0.35)
      v, f, _ = _tube([(0.0, y0, 0.0), (0.0, y0 + 0.03, 0.0)], [brim_r, brim_r],
                      sections=20, caps="flat")
      b.rigid_mesh(top, v, f)
      wc = wt * r.uniform(0.55, 0.8)
      hc = r.uniform(0.25, 0.45) if sombrero else r.uniform(0.35, 0.6)
      v, f, _ = _tube([(0.0, y0 - 0.05, 0.0), (0.0, y0 + hc, 0.0)],
                      [wc, wc * (0.8 if sombrero else 1.0)], sections=14,
                      caps="round" if sombrero else "flat")
      b.rigid_mesh(top, v, f)
  if u[1] < BLOB_EXTRAS["spikes"]:
    k = int(6 + u[4] * 13)                     # 6-18 spikes on the upper half of the top part
    out["spikes"] = k
    radii = np.array([wt, hy, wt * depth])
    for _ in range(k):
      az, el = r.uniform(0, 2 * np.pi), r.uniform(0.15, 1.45)
      d = np.array([np.cos(el) * np.cos(az), np.sin(el), np.cos(el) * np.sin(az)])
      base = np.array([0.0, cy, 0.0]) + d / math.sqrt(float(np.sum((d / radii) ** 2)))
      length, rb = r.uniform(0.15, 0.5), r.uniform(0.03, 0.07)
      v, f, _ = _tube([base - d * rb * 2.0, base + d * length], [rb, rb * 0.12], sections=6)
      b.rigid_mesh(top, v, f)
  if u[2] < BLOB_EXTRAS["cactus_arms"]:
    out["cactus_arms"] = True
    i = int(n * u[5])                         # the part the arms grow from
    y = float(edges[i] + bh * r.uniform(0.3, 0.6))
    wm = float(widths[i])
    ra = wm * r.uniform(0.15, 0.25)
    for sx in (1.0, -1.0):
      p0 = np.array([sx * wm * 0.6, y, 0.0])
      p1 = p0 + np.array([sx * wm * r.uniform(0.5, 0.9), r.uniform(-0.02, 0.05), 0.0])
      p2 = p1 + np.array([0.0, r.uniform(0.15, 0.35), r.uniform(-0.03, 0.03)])
      b.cone(js[i], p0, p1, ra, ra)
      b.cone(js[i], p1, p2, ra, ra * 0.85)
  b.traits.update(out)
  return out


_BUILDERS = {"humanoid": _build_humanoid, "biped": _build_biped, "quadruped": _build_quadruped,
             "bird": _build_bird, "fish": _build_fish, "snake": _build_snake,
             "insect": _build_insect, "fantasy": _build_fantasy, "robot": _build_robot,
             "blob": _build_blob}
