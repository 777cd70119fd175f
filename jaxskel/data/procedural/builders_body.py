"""Body pieces shared by the category builders: heads, ears, horns, eyes, arms and hands, legs
and feet, tails, upright torsos and quadruped bodies.

Every `*_params` function draws all the random choices of a piece at the centre, so the
builders that run inside `_Builder.pair` are deterministic and the two sides match (apart from
the jitter `_Builder` adds on purpose)."""

from __future__ import annotations

import math

import numpy as np

from jaxskel.data.procedural import traits as _traits
from jaxskel.data.procedural.builder import _Builder
from jaxskel.data.procedural.parts import _bent_points, _dir, _frame, _rot, _tube, _unit
from jaxskel.data.procedural.wings import _bat_wing, _wing_params, feather_wing


def _head_params(b: _Builder, head_h: float, human: bool) -> dict:
  P = dict(head_h=head_h, human=human,
           hw=head_h * (b.u(0.36, 0.42) if human else b.u(0.42, 0.58)),
           hd=head_h * (b.u(0.42, 0.5) if human else b.u(0.40, 0.52)),
           jaw=b.chance(0.25 if human else 0.45),
           nose=b.chance(0.5 if human else 0.6),
           nose_size=(b.u(0.12, 0.22), b.u(0.08, 0.14), b.u(0.15, 0.35)))
  P["ears"] = b.fine_state("ears", 0.35 if human else 0.8)
  if human:
    P.update(ear_len=head_h * b.u(0.2, 0.3), ear_alpha=b.u(70, 95), ear_width=b.u(0.5, 0.7),
             ear_droop=0.0)
  else:
    P.update(ear_len=head_h * b.u(0.35, 1.4), ear_alpha=b.u(5, 80), ear_width=b.u(0.25, 0.45),
             ear_droop=b.u(-25, 25))
  P["ear_segments"] = b.randint(2, 3)
  P["horns"] = b.fine_state("horns", 0.1 if human else 0.35, 0.35)
  P.update(horn_len=head_h * b.u(0.3, 0.9), horn_r=head_h * b.u(0.06, 0.11),
           horn_curl=b.u(-60, 80), horn_out=b.u(0.2, 1.0))
  P["eyes"] = b.fine_state("eyes", 0.55, 0.3)
  P["eye_r"] = head_h * (b.u(0.07, 0.1) if human else b.u(0.08, 0.17))
  return P


def _flat_chain(b: _Builder, name: str, parent: int, pts, widths, thick, *, rigged: bool,
                owner: int, normal=(0.0, 0.0, 1.0)) -> list[int]:
  """A flattened appendage (ear, fin, crest): ellipsoids along `pts`, thin along `normal`,
  with a thin bone chain inside when rigged."""
  pts = [np.asarray(p, np.float64) for p in pts]
  js = b.chain(name, parent, pts, [0.6 * x for x in thick]) if rigged else []
  for i in range(len(pts) - 1):
    lat = np.cross(pts[i + 1] - pts[i], normal)
    o = js[i] if rigged else owner
    b.ell_seg(o, pts[i], pts[i + 1], 0.5 * (widths[i] + widths[i + 1]),
              0.5 * (thick[i] + thick[i + 1]), lateral=lat, extend=1.25)
  return js


def _ear_pair(b: _Builder, head: int, origin, base, d, *, length: float, width: float, n: int,
              droop: float, state: str, normal=(0.0, 0.0, 1.0)) -> None:
  """Ears at origin + base (base and d given for the left ear), bending `droop` degrees out."""
  if state == "absent":
    return
  origin, base, d = (np.asarray(x, np.float64) for x in (origin, base, d))

  def ear(sx: float, tag: str) -> None:
    flip = np.array([sx, 1.0, 1.0])
    pts = _bent_points(origin + base * flip, d * flip, length, n, (0.0, 0.0, 1.0), -sx * droop)
    widths = [width * (1.0 - 0.55 * i / n) for i in range(n + 1)]
    thick = [max(0.28 * w, 0.004) for w in widths]
    _flat_chain(b, "ear" + tag, head, pts, widths, thick, rigged=state == "rigged", owner=head,
                normal=normal)

  b.pair(ear)


def _horn_pair(b: _Builder, head: int, origin, base, d, *, length: float, radius: float,
               curl: float, state: str) -> None:
  """Curved horns: separate closed tubes; when rigged, two joints blended along the horn."""
  if state == "absent":
    return
  origin, base, d = np.asarray(origin, np.float64), np.asarray(base, np.float64), _unit(d)

  def horn(sx: float, tag: str) -> None:
    flip = np.array([sx, 1.0, 1.0])
    dd = d * flip
    pts = _bent_points(origin + base * flip - dd * radius, dd, length, 9, (1.0, 0.0, 0.0), -curl)
    radii = np.linspace(radius, radius * 0.12, len(pts))
    v, f, arc = _tube(np.asarray(pts), radii, sections=12)
    if state == "rigged":
      h1 = b.joint("horn1" + tag, head, pts[1])
      h2 = b.joint("horn2" + tag, h1, pts[5])
      b.end("horn_end" + tag, h2, pts[8])
      w2 = np.clip((arc - 0.35) / 0.2, 0.0, 1.0)
      owner = {h1: 1.0 - w2, h2: w2}
      b._touch(h1, radius)
      b._touch(h2, radius * 0.6)
    else:
      owner = head
    b.rigid_mesh(owner, v, f)

  b.pair(horn)


def _eye_pair(b: _Builder, head: int, origin, centre, radius: float, state: str) -> None:
  """Eyeballs: separate spheres (as in most game characters), rigged or weighted to the head."""
  floating = bool(b.traits.get("floating_eyes"))
  if floating and state == "absent":
    state = b.fine["eyes"] = "geometry"
  if state == "absent":
    return
  origin, centre = np.asarray(origin, np.float64), np.asarray(centre, np.float64)

  def eye(sx: float, tag: str) -> None:
    c = origin + centre * np.array([sx, 1.0, 1.0])
    if floating:  # a separate shell in front of the head, clear of it
      c = _traits.float_eye(b, c, radius)
    owner = head
    if state == "rigged":
      owner = b.joint("eye" + tag, head, c)
      c = b.L(owner)
    b.sphere(owner, c, radius, n=8)
    b.rigid_kind[-1] = "eye"

  b.pair(eye)


def _head_up(b: _Builder, parent: int, base, P: dict, tag: str = "") -> int:
  """An upright head (humanoids, bipeds): the skull sits above the head joint at `base`."""
  head_h, hw, hd, human = P["head_h"], P["hw"], P["hd"], P["human"]
  head = b.joint("head" + tag, parent, base)
  c = b.L(head) + np.array([0.0, head_h * 0.5, head_h * 0.04])
  b.ell(head, c, (hw, head_h * 0.5, hd))
  if not tag and b._side == 0:
    b.body["head_c"], b.body["head_r"] = b.M(c), (hw, head_h * 0.5, hd)
  b._touch(head, 0.5 * hw)
  b.end("head_end" + tag, head, c + (0.0, head_h * 0.36, 0.0))
  if P["jaw"]:
    jaw = b.joint("jaw" + tag, head, c + (0.0, -head_h * 0.12, -hd * 0.15))
    b.ell(jaw, c + (0.0, -head_h * 0.3, hd * 0.3), (hw * 0.72, head_h * 0.2, hd * 0.68))
    b.end("jaw_end" + tag, jaw, c + (0.0, -head_h * 0.34, hd * 0.72))
  if P["nose"]:
    nx, ny, nz = P["nose_size"]
    b.ell(head, c + (0.0, -head_h * 0.04, hd * 0.92), (hw * nx, head_h * ny, hd * nz))
  a = math.radians(P["ear_alpha"])
  _ear_pair(b, head, c, (hw * 0.75, head_h * (0.08 if human else 0.28), -hd * 0.15),
            (math.sin(a), math.cos(a), -0.15), length=P["ear_len"],
            width=P["ear_len"] * P["ear_width"], n=P["ear_segments"], droop=P["ear_droop"],
            state=P["ears"])
  horns = _traits.antler_pair if b.traits.get("antlers") else _horn_pair
  horns(b, head, c, (hw * 0.45, head_h * 0.36, -hd * 0.05), (P["horn_out"], 1.0, 0.1),
             length=P["horn_len"], radius=P["horn_r"], curl=P["horn_curl"], state=P["horns"])
  x, y = hw * 0.42, head_h * 0.08
  zs = hd * math.sqrt(max(0.05, 1 - (x / hw) ** 2 - (y / (head_h / 2)) ** 2))
  _eye_pair(b, head, c, (x, y, zs - P["eye_r"] * 0.45), P["eye_r"], P["eyes"])
  return head


_FINGERS = {3: ("thumb", "index", "middle"), 4: ("thumb", "index", "middle", "pinky"),
            5: ("thumb", "index", "middle", "ring", "pinky")}


def _arm_params(b: _Builder, t: float, human: bool, scale: float = 1.0) -> dict:
  ua = b.u(0.15, 0.18) * scale
  hs = (b.u(0.9, 1.1) if human else b.u(1.0, 1.5)) * scale ** 0.5
  P = dict(clavicle=b.chance(0.7), ua=ua, fa=ua * b.u(0.85, 1.0),
           ra=0.036 * t * b.u(0.85, 1.15), rf=0.029 * t, rw=0.023 * t,
           theta=b.u(0, 50), phi=b.u(0, 12), bend=b.u(3, 20), muscle=b.chance(0.5),
           hs=hs, palm_len=0.065 * hs, palm_w=0.04 * hs * t ** 0.5,
           fingers=b.fine_state("fingers", 0.8 if human else 0.6),
           n_fingers=5 if human and b.chance(0.8) else b.randint(3, 5),
           n_seg=3 if human else b.randint(2, 3), curl=b.u(3, 15), spread=b.u(5, 14),
           finger_r=0.0105 * hs * t ** 0.5)
  P["finger_len"] = [b.u(0.9, 1.1) for _ in range(5)]
  return P


def _arm(b: _Builder, parent: int, shoulder, P: dict, prefix: str = "") -> None:
  """One arm from `shoulder` (left frame): clavicle, shoulder, elbow, wrist, hand, fingers."""
  sh = np.asarray(shoulder, np.float64)
  d = _dir(P["phi"], -P["theta"])
  side_axis = _unit(np.cross(d, (0.0, 1.0, 0.0)))
  d2 = _rot(np.cross(d, side_axis), math.radians(P["bend"])) @ d
  if d2[2] < d[2]:
    d2 = _rot(np.cross(d, side_axis), -math.radians(P["bend"])) @ d
  if P.get("floating"):  # a floating hand (no arm): its own component, clear of the body
    w = sh + d * P["ua"] + d2 * P["fa"]
    reach = P["palm_len"] + 0.1 * P["hs"]
    axis_pts = w[None] + d2[None] * np.linspace(-0.2, 1.0, 6)[:, None] * reach
    w = w + _traits.clear_of_body(b, axis_pts, 1.3 * P["palm_w"] + 0.03, (1.0, -0.25, 0.0))
    wr = b.joint(prefix + "hand", parent, w)
  else:
    if P["clavicle"]:
      par = b.joint(prefix + "clavicle", parent, (0.03, sh[1] + 0.005, sh[2] + 0.01))
    else:
      par = parent
    shj = b.joint(prefix + "shoulder", par, sh)
    if P["clavicle"]:
      b.bone(par, shj, P["ra"] * 0.9, P["ra"])
    elbow_p = b.L(shj) + d * P["ua"]
    el = b.joint(prefix + "elbow", shj, elbow_p)
    b.bone(shj, el, P["ra"], P["rf"])
    if P["muscle"]:
      b.ell_seg(shj, b.L(shj) + d * P["ua"] * 0.2, b.L(shj) + d * P["ua"] * 0.75,
                P["ra"] * 1.15, P["ra"] * 1.05, lateral=(0.0, 0.0, 1.0))
    wr = b.joint(prefix + "wrist", el, b.L(el) + d2 * P["fa"])
    b.bone(el, wr, P["rf"], P["rw"])
    b.ell_seg(el, b.L(el) + d2 * P["fa"] * 0.1, b.L(el) + d2 * P["fa"] * 0.6, P["rf"] * 1.1,
              P["rf"] * 1.0, lateral=(0.0, 0.0, 1.0))
  # hand frame: d2 along the hand, s toward the thumb (front), n the back of the hand
  s = _unit(np.cross(d2, (0.0, 1.0, 0.0)))
  if s[2] < 0:
    s = -s
  n = _unit(np.cross(s, d2))
  w0 = b.L(wr)
  pl, pw = P["palm_len"], P["palm_w"]
  thick = max(0.45 * pw, 0.012)
  state = P["fingers"]
  R = np.stack([s, n, d2], 1)
  if not prefix:
    _traits.record_hand(b, wr, w0 + d2 * pl * 0.5, d2, s, n, length=pl, width=pw, thick=thick)
  if state == "absent":  # mitten hand
    b.ell(wr, w0 + d2 * pl * 0.6, (pw * 1.1, thick * 1.2, pl * 0.85), R)
    b.end(prefix + "hand_end", wr, w0 + d2 * pl * 1.1)
    return
  b.ell(wr, w0 + d2 * pl * 0.5, (pw, thick, pl * 0.6), R)
  names = _FINGERS[P["n_fingers"]]
  rigged = state == "rigged"
  rf = P["finger_r"]
  base_lens = {"thumb": 0.028, "index": 0.03, "middle": 0.033, "ring": 0.031, "pinky": 0.025}
  others = [nm for nm in names if nm != "thumb"]
  offs = np.linspace(0.75, -0.75, len(others)) * pw
  for i, nm in enumerate(names):
    seglen = base_lens[nm] * P["hs"] * P["finger_len"][i]
    if nm == "thumb":
      start = w0 + d2 * pl * 0.2 + s * pw * 0.75 - n * thick * 0.3
      fd = _unit(d2 * 0.55 + s * 0.8 - n * 0.25)
      nseg = 2 if P["n_seg"] == 2 else 3
    else:
      start = w0 + d2 * pl * 0.95 + s * offs[i - 1]
      fd = _rot(n, math.radians(P["spread"]) * offs[i - 1] / pw) @ d2
      nseg = P["n_seg"]
    curl = _rot(s if nm != "thumb" else -n, -math.radians(P["curl"]))
    pts, p = [start], start
    for k in range(nseg):
      p = p + fd * seglen * (1.0 - 0.12 * k)
      pts.append(p)
      fd = curl @ fd
    radii = [rf * (1.0 - 0.1 * k) for k in range(nseg + 1)]
    if rigged:
      b.chain(prefix + nm, wr, pts, radii)
    else:
      b.chain(prefix + nm, wr, pts, radii, rigged=False, owner=wr)


def _leg_params(b: _Builder, t: float, human: bool, hip_y: float, hip_x: float) -> dict:
  return dict(hip_y=hip_y, hip_x=hip_x, digitigrade=(not human) and b.chance(0.3),
              splay=b.u(0.0, 0.02), knee_fwd=b.u(0.005, 0.03),
              foot_len=b.u(0.13, 0.16) if human else b.u(0.1, 0.2),
              rt=0.062 * t * b.u(0.9, 1.15), rk=0.042 * t, ra=0.03 * t,
              foot_w=0.035 * t ** 0.5, muscle=b.chance(0.6))


def _foot(b: _Builder, an: int, toe: int, ax: float, foot_h: float, fl: float, P: dict) -> None:
  """A foot: heel to the ball (on the ankle or floating foot joint), then the toes."""
  b.ell(an, (ax, foot_h * 0.55, fl * 0.12), (P["foot_w"], foot_h * 0.55, fl * 0.45))
  tip = (ax, foot_h * 0.45, fl * 0.85)
  te = b.end("toe_end", toe, tip)
  if te is None:
    b.cone(toe, b.L(toe), tip, foot_h * 0.5, foot_h * 0.42)
    b._touch(toe, foot_h * 0.5)
  else:
    b.bone(toe, te, foot_h * 0.5, foot_h * 0.42)
  b.ell(toe, (ax, foot_h * 0.45, fl * 0.68), (P["foot_w"] * 1.05, foot_h * 0.45, fl * 0.2))


def _leg(b: _Builder, hips: int, P: dict) -> None:
  hx, hy, fl = P["hip_x"], P["hip_y"], P["foot_len"]
  ax = hx + P["splay"]
  foot_h = max(P["ra"] * 1.1, 0.025)
  if P.get("floating"):  # a floating foot (no leg), its joint inside the heel
    an = b.joint("foot", hips, (ax, foot_h * 0.6, fl * 0.1))
    toe = b.joint("toe", an, (ax, foot_h * 0.55, fl * 0.55))
    b._touch(an, foot_h * 0.5)
    _foot(b, an, toe, ax, foot_h, fl, P)
    return
  hip = b.joint("hip", hips, (hx, hy, 0.0))
  b.bone(hips, hip, P["rt"] * 0.9, P["rt"])
  if P["digitigrade"]:
    kn = b.joint("knee", hip, (hx + P["splay"] * 0.5, hy * 0.6, 0.07))
    an = b.joint("ankle", kn, (ax, hy * 0.28, -0.05))
    toe = b.joint("toe", an, (ax, foot_h * 0.9, fl * 0.35))
    b.bone(hip, kn, P["rt"], P["rk"])
    b.bone(kn, an, P["rk"], P["ra"])
    b.bone(an, toe, P["ra"], P["ra"] * 0.9)
    tip = (ax, foot_h * 0.7, fl * 0.7)
    te = b.end("toe_end", toe, tip)
    if te is None:
      b.cone(toe, b.L(toe), tip, P["ra"], P["ra"] * 0.8)
    else:
      b.bone(toe, te, P["ra"], P["ra"] * 0.8)
    b.ell(toe, (ax, foot_h * 0.75, fl * 0.5), (P["foot_w"] * 1.3, foot_h * 0.75, fl * 0.32))
    return
  kn = b.joint("knee", hip, (hx + P["splay"] * 0.5, (hy + foot_h) * 0.5 + 0.01, P["knee_fwd"]))
  an = b.joint("ankle", kn, (ax, foot_h, -0.01))
  toe = b.joint("toe", an, (ax, foot_h * 0.55, fl * 0.55))
  b.bone(hip, kn, P["rt"], P["rk"])
  b.bone(kn, an, P["rk"], P["ra"])
  if P["muscle"]:
    b.ell_seg(hip, b.L(hip) * (1, 1, 0) + (0, -0.05, 0.01), b.L(kn) + (0, 0.08, 0),
              P["rt"] * 1.12, P["rt"] * 1.1)
    b.ell_seg(kn, b.L(kn) + (0, -0.04, -0.012), b.L(kn) + (0, -0.18, -0.01),
              P["rk"] * 1.15, P["rk"] * 1.2)
  _foot(b, an, toe, ax, foot_h, fl, P)


def _tail_params(b: _Builder, *, n: tuple[int, int], length: tuple[float, float], r0: float,
                 pitch0: tuple[float, float] = (-40, -10),
                 bend: tuple[float, float] = (-5, 15)) -> dict:
  state = b.fine_state("tail_tip")
  return dict(n=b.randint(*n), length=b.u(*length), r0=r0, pitch0=b.u(*pitch0),
              bend=b.u(*bend), tip=state, tip_n=b.randint(1, 3), taper=b.u(0.15, 0.35))


def _tail(b: _Builder, parent: int, start, P: dict, name: str = "tail") -> list[int]:
  """A tail from `start` backwards (-z), bending up by P['bend'] degrees a segment."""
  n = P["n"]
  extra = P["tip_n"] if P["tip"] != "absent" else 0
  total = n + extra
  seg = P["length"] / total
  d = _unit((0.0, math.sin(math.radians(P["pitch0"])), -math.cos(math.radians(P["pitch0"]))))
  pts, p = [np.asarray(start, np.float64)], np.asarray(start, np.float64)
  for _ in range(total):
    p = p + d * seg
    pts.append(p)
    d = _rot((1.0, 0.0, 0.0), -math.radians(P["bend"])) @ d
  radii = list(P["r0"] * (1.0 - (1.0 - P["taper"]) * np.linspace(0, 1, total + 1) ** 0.8))
  if P["tip"] == "rigged" or extra == 0:
    js = b.chain(name, parent, pts, radii)
  else:
    js = b.chain(name, parent, pts[:n + 1], radii[:n + 1], end=False)
    b.chain(name, parent, pts[n:], radii[n:], rigged=False, owner=js[-1])
  return js


def _upper(b: _Builder, base: int, P: dict, spine_name: str = "spine") -> int:
  """Torso from joint `base` up to the chest, then arms, neck(s), head(s) and wings."""
  t, human = P["t"], P["human"]
  b0 = b.L(base)
  head_base = P["top"] - P["head_h"]
  neck_base = head_base - P["neck_len"]
  torso = neck_base - b0[1]
  chest_y = b0[1] + torso * b.u(0.6, 0.72)
  cw, cd, ww, hw = P["cw"], P["cd"], P["ww"], P["hw"]
  n_sp = b.randint(1, 3)
  seq = [base]
  for i, y in enumerate(np.linspace(b0[1], chest_y, n_sp + 2)[1:-1]):
    seq.append(b.joint(f"{spine_name}{i + 1}", seq[-1], (0.0, y, b0[2] + 0.004 * (i + 1))))
  chest = b.joint("chest", seq[-1], (0.0, chest_y, b0[2] + 0.008))
  seq.append(chest)
  # torso: one ellipsoid a segment, hips → waist → chest widths
  for k in range(len(seq) - 1):
    f = (k + 0.5) / (len(seq) - 1)
    w = np.interp(f, [0.0, 0.45, 1.0], [hw, ww, cw * 0.95])
    d = np.interp(f, [0.0, 0.45, 1.0], [cd, cd * 0.9, cd])
    b.ell_seg(seq[k], b.L(seq[k]), b.L(seq[k + 1]), w, d, extend=1.7)
    b._touch(seq[k], max(w, d))
  if P["belly"] > 0.15:
    owner = seq[1] if len(seq) > 2 else base
    y = b0[1] + (chest_y - b0[1]) * 0.4
    b.ell(owner, (0.0, y, b0[2] + cd * 0.25 * P["belly"]),
          (ww * (0.95 + 0.2 * P["belly"]), (chest_y - b0[1]) * 0.45, cd * (1 + 0.45 * P["belly"])))
  b.ell(chest, (0.0, (chest_y + neck_base) / 2, b0[2]),
        (cw, (neck_base - chest_y) * 0.62 + 0.02, cd * 1.1))
  b._touch(chest, cw)
  # arms
  sh_y = neck_base - 0.012 - cd * 0.25
  for k, AP in enumerate(P["arms"]):
    prefix = "" if k == 0 else f"arm{k + 1}_"
    y = sh_y - k * P["arm_drop"]
    parent = chest if y > chest_y - 0.03 or len(seq) < 3 else seq[-2]
    shoulder = (cw * 0.95, y, b0[2])
    b.pair(lambda sx, tag, AP=AP, prefix=prefix, parent=parent, shoulder=shoulder:
           _arm(b, parent, shoulder, AP, prefix))
  # wings
  if P["wings"] is not None:
    WP = P["wings"]
    root = (cw * 0.35, chest_y + 0.03, b0[2] - cd * 0.8)
    wing = _bat_wing if WP["kind"] == "bat" else feather_wing
    b.pair(lambda sx, tag: wing(b, chest, root, WP))
  if "hips_y" in b.body:
    b.body.update(chest_y=chest_y, neck_y=neck_base)
  # neck(s) and head(s)
  nr = (0.032 if human else 0.045) * t
  HP = P["headp"]
  heads = P["heads"]

  def neck_head(x0: float, lean: float, tag: str = "") -> None:
    d = _unit((math.sin(math.radians(lean)), math.cos(math.radians(lean)), 0.02))
    start = np.array([x0, neck_base - 0.01, b0[2]])
    length = head_base - neck_base + 0.01 + (0.04 if x0 else 0.0)
    n = P["neck_n"]
    js = []
    prev = chest
    for i in range(n):
      prev = b.joint(f"neck{i + 1}{tag}", prev,
                     start + d * length * i / n)
      js.append(prev)
    b.bone(chest, js[0], nr * 1.15, nr * 1.05)
    head = _head_up(b, js[-1], start + d * length, HP, tag)
    for i in range(n):
      nxt = js[i + 1] if i + 1 < n else head
      b.bone(js[i], nxt, nr, nr * 0.95)

  if heads % 2 == 1:
    neck_head(0.0, 0.0)
  if heads >= 2:
    b.pair(lambda sx, tag: neck_head(cw * 0.55, P["head_lean"], "_side"))
  return chest


def _upright(b: _Builder, style: str, *, arm_pairs: int = 1, heads: int = 1, wings: bool = False,
             lower: str = "legs") -> None:
  """Humanoids ("human") and bipedal creatures ("creature"), and the fantasy variants."""
  human = style == "human"
  T = b.traits
  if lower != "legs":  # chibi proportions and floating limbs need legs
    for k in ("chibi", "floating_hands", "floating_feet", "clothes"):
      T.pop(k, None)
  chibi = bool(T.get("chibi"))
  t = b.u(0.85, 1.25) if human else b.u(1.0, 1.7)
  head_h = (b.u(0.12, 0.145) if human else b.u(0.17, 0.28)) * (0.8 if heads > 1 else 1.0)
  if chibi:  # a big head on a small body: the head 1/3 to 1/2 of the height, stubby limbs
    t *= b.trng.uniform(1.05, 1.3)
    head_h = b.trng.uniform(0.33, 0.5) * (0.8 if heads > 1 else 1.0)
  cw = b.u(0.085, 0.115) * t
  P = dict(t=t, human=human, top=1.0, head_h=head_h,
           neck_len=b.u(0.025, 0.045) if human else b.u(0.005, 0.03),
           cw=cw, cd=b.u(0.055, 0.07) * t, ww=cw * b.u(0.7, 0.9), hw=cw * b.u(0.75, 1.0),
           belly=b.u(0.0, 0.3) if human else b.u(0.2, 1.0), heads=heads,
           head_lean=b.u(15, 35), neck_n=b.randint(1, 2), arm_drop=b.u(0.06, 0.09))
  arm_scale = 1.0 if human else b.u(0.8, 1.2)
  if chibi:
    arm_scale *= b.trng.uniform(0.5, 0.7)
    P["neck_len"] *= 0.4
  P["arms"] = [_arm_params(b, t, human, arm_scale * (1 - 0.1 * k)) for k in range(arm_pairs)]
  for AP in P["arms"][1:]:  # extra arms: fingers modelled at most, not rigged
    AP["fingers"] = "geometry" if AP["fingers"] == "rigged" else AP["fingers"]
  if T.get("floating_hands"):
    for AP in P["arms"]:
      AP["floating"] = True
      AP["theta"] = min(AP["theta"], 35.0)
  P["wings"] = _wing_params(b, b.u(0.45, 0.8), "bat") if wings else None
  if T.get("wings") and P["wings"] is None:
    P["wings"] = _wing_params(b, b.trng.uniform(0.45, 0.8), T["wings"])
  elif wings and b.trng.random() < 0.4:  # the winged variant: sometimes feathered
    P["wings"]["kind"] = "feather"
  P["headp"] = _head_params(b, head_h, human)
  if lower == "legs":
    leg = b.u(0.44, 0.5) if human else b.u(0.2, 0.38)
    if chibi:
      leg = b.trng.uniform(0.15, 0.24)
    hips = b.joint("hips", None, (0.0, leg + 0.03, 0.0))
    LP = _leg_params(b, t, human, leg, P["hw"] * 0.58)
    if T.get("floating_feet"):
      LP["floating"] = True
    b.body.update(hips_y=leg + 0.03, leg=leg, hw=P["hw"], cd=P["cd"], ww=P["ww"], cw=P["cw"],
                  z=0.0)
    b.ell(hips, (0.0, leg + 0.02, 0.0), (P["hw"] * 1.05, 0.06 * t, P["cd"] * 1.05))
    b.pair(lambda sx, tag: _leg(b, hips, LP))
    b.forward = ("foot.L", "toe.L") if LP.get("floating") else ("ankle.L", "toe.L")
    if b.chance(0.08 if human else 0.5):
      TP = _tail_params(b, n=(2, 8), length=(0.25, 0.7), r0=0.045 * t)
      _tail(b, hips, (0.0, leg - 0.01, -P["cd"] * 0.8), TP)
    _upper(b, hips, P)
  elif lower == "snake":  # naga: a snake's body instead of legs
    hy = b.u(0.25, 0.35)
    hips = b.joint("hips", None, (0.0, hy, 0.0))
    r0 = P["hw"] * 1.05
    b.ell(hips, (0.0, hy, 0.0), (r0, 0.07 * t, P["cd"] * 1.05))
    n = b.randint(6, 14)
    length = b.u(0.9, 1.4)
    s = np.linspace(0.0, 1.0, n + 1)
    ground = np.clip(s / 0.25, 0.0, 1.0)
    pts = [(0.0, hy * (1 - g) + r0 * 0.8 * g * (1 - 0.7 * si), -length * si * (1 - 0.2 * (1 - g)))
           for si, g in zip(s, ground)]
    radii = list(r0 * (1.0 - 0.75 * s ** 1.3))
    js = b.chain("tail", hips, pts[1:], radii[1:])
    b.bone(hips, js[0], r0, r0)
    b.forward = ("tail2", "hips")
    _upper(b, hips, P)
  elif lower == "horse":  # centaur: a quadruped body, the human torso rising from its withers
    Q = _quad_params(b, "upright", scale=0.75)
    hips, withers = _quad_body(b, Q, names=("hips", "back", "withers"))
    P["cw"] = min(P["cw"], Q["rc"] * 0.95)
    b.forward = ("hips", "withers")
    _upper(b, withers, P, spine_name="waist")
  else:
    raise AssertionError(lower)


def _quad_params(b: _Builder, variant: str, scale: float = 1.0) -> dict:
  t = {"upright": b.u(0.8, 1.2), "heavy": b.u(1.4, 1.9), "sprawl": b.u(0.8, 1.1)}[variant]
  lh = {"upright": b.u(0.3, 0.55), "heavy": b.u(0.25, 0.4), "sprawl": b.u(0.05, 0.1)}[variant]
  rc = 0.085 * t * scale
  Q = dict(variant=variant, t=t, L=b.u(0.35, 0.55) * scale, lh=lh * scale, rc=rc,
           rh=rc * b.u(0.8, 1.0), arch=b.u(-0.02, 0.05) * scale, n_sp=b.randint(1, 3),
           scapula=b.chance(0.5), toe=b.chance(0.6), belly=b.u(0.0, 0.4),
           leg_r=b.u(0.3, 0.4) * (1.3 if variant == "heavy" else 1.0),
           splay=b.u(0.0, 0.03) * scale, toes=b.fine_state("toes", 0.6 if variant == "sprawl"
                                                             else 0.0))
  Q["body_y"] = Q["lh"] + rc * (0.6 if variant != "sprawl" else 1.1)
  return Q


def _quad_body(b: _Builder, Q: dict, names=("hips", "spine", "chest")) -> tuple[int, int]:
  """Horizontal body from the hips (root, at -z) to the chest (+z), with four legs."""
  L, rc, rh, y = Q["L"], Q["rc"], Q["rh"], Q["body_y"]
  hips = b.joint(names[0], None, (0.0, y, -L / 2))
  seq = [hips]
  for i in range(Q["n_sp"]):
    f = (i + 1) / (Q["n_sp"] + 1)
    seq.append(b.joint(f"{names[1]}{i + 1}", seq[-1],
                       (0.0, y + Q["arch"] * math.sin(math.pi * f), -L / 2 + L * f)))
  chest = b.joint(names[2], seq[-1], (0.0, y + Q["arch"] * 0.3, L / 2))
  seq.append(chest)
  for k in range(len(seq) - 1):
    f = (k + 0.5) / (len(seq) - 1)
    r = rh + (rc - rh) * f
    b.ell_seg(seq[k], b.L(seq[k]), b.L(seq[k + 1]), r * 0.95, r * (1.02 + 0.15 * Q["belly"]),
              extend=1.7, offset=(0.0, -r * 0.1 * Q["belly"], 0.0))
    b._touch(seq[k], r)
  b.ell(hips, b.L(hips) + (0.0, 0.0, -rh * 0.2), (rh * 0.95, rh, rh * 1.25))
  b.ell(chest, b.L(chest) + (0.0, -rc * 0.1, 0.0), (rc * 0.92, rc * 1.1, rc * 1.2))
  b._touch(chest, rc)
  b._touch(hips, rh)
  b.pair(lambda sx, tag: _quad_leg(b, chest, "front", Q))
  b.pair(lambda sx, tag: _quad_leg(b, hips, "back", Q))
  return hips, chest


def _quad_leg(b: _Builder, parent: int, kind: str, Q: dict) -> None:
  front = kind == "front"
  rc = Q["rc"] if front else Q["rh"]
  top = b.L(parent)
  lh, r0 = Q["lh"], Q["leg_r"] * rc
  z = top[2] + (-0.1 * rc if front else 0.15 * rc)
  x = rc * 0.55 + Q["splay"]
  name = lambda s: f"{kind}_{s}"  # noqa: E731
  par = parent
  if Q["scapula"] and front:
    par = b.joint(name("shoulder"), parent, (x * 0.6, top[1] + rc * 0.25, z + 0.02))
  if Q["variant"] == "sprawl":
    up = b.joint(name("upperleg"), par, (rc * 0.7, top[1] - rc * 0.1, z))
    lo = b.joint(name("lowerleg"), up, (rc * 0.7 + 0.11, top[1] - rc * 0.05,
                                         z + (0.03 if front else -0.02)))
    ft = b.joint(name("foot"), lo, (rc * 0.7 + 0.14, max(r0 * 0.6, 0.02),
                                     z + (0.06 if front else -0.01)))
    r_up, r_lo, r_ft = r0 * 1.1, r0 * 0.8, r0 * 0.6
  else:
    up = b.joint(name("upperleg"), par, (x, top[1] - rc * 0.35, z))
    knee_z = z + (0.02 if front else 0.06)
    lo = b.joint(name("lowerleg"), up, (x, lh * 0.55, knee_z))
    ft = b.joint(name("foot"), lo, (x, lh * (0.12 if front else 0.28),
                                     knee_z + (0.01 if front else -0.09)))
    r_up, r_lo, r_ft = r0, r0 * 0.62, r0 * 0.48
  if par != parent:
    b.bone(par, up, r_up * 0.9, r_up)
  b.bone(up, lo, r_up, r_lo)
  b.bone(lo, ft, r_lo, r_ft)
  # thigh / haunch mass
  b.ell_seg(up, b.L(up) + (0.0, 0.02, 0.0), b.L(up) + (b.L(lo) - b.L(up)) * 0.6,
            r_up * (1.25 if not front else 1.1), r_up * (1.45 if not front else 1.15),
            lateral=(1.0, 0.0, 0.0), extend=1.2)
  foot_y = max(r_ft * 0.8, 0.015)
  paw = np.array([b.L(ft)[0], foot_y, b.L(ft)[2] + r_ft * 1.2])
  if Q["toes"] in ("rigged", "geometry") and Q["variant"] == "sprawl":
    for k, yaw in enumerate((35, 65, 95)):
      d = _dir(yaw, -5)
      pts = [b.L(ft), b.L(ft) * (1, 0, 1) + (0, foot_y, 0) + d * 0.04,
             b.L(ft) * (1, 0, 1) + (0, foot_y * 0.8, 0) + d * 0.075]
      rr = [r_ft * 0.55, r_ft * 0.45, r_ft * 0.35]
      if Q["toes"] == "rigged":
        b.chain(name(f"toe{k + 1}"), ft, pts, rr)
      else:
        b.chain("x", None, pts, rr, rigged=False, owner=ft)
    return
  if Q["toe"]:
    toe = b.joint(name("toe"), ft, paw)
    b.bone(ft, toe, r_ft, r_ft * 0.9)
    b.end(name("toe_end"), toe, paw + (0.0, 0.0, r_ft * 0.9))
    b.ell(toe, paw + (0.0, 0.0, r_ft * 0.2), (r_ft * 1.15, foot_y, r_ft * 1.6))
  else:
    b.cone(ft, b.L(ft), paw, r_ft, r_ft * 0.9)
    b.ell(ft, paw + (0.0, 0.0, r_ft * 0.2), (r_ft * 1.15, foot_y, r_ft * 1.6))
    b.end(name("foot_end"), ft, paw + (0.0, 0.0, r_ft * 0.6))


def _animal_head(b: _Builder, parent: int, pos, d, P: dict) -> int:
  """A head extending forward along `d` from the head joint (quadrupeds, snakes...)."""
  pos = np.asarray(pos, np.float64)
  d = _unit(d)
  F = _frame(d, (1.0, 0.0, 0.0))
  up = F[:, 1]
  hl, hw, hh = P["hl"], P["hw"], P["hh"]
  head = b.joint("head", parent, pos)
  b.ell(head, pos + d * hl * 0.3 + up * hh * 0.15, (hw, hh, hl * 0.42), F)
  b._touch(head, hh)
  b.cone(head, pos + d * hl * 0.4, pos + d * hl * 0.92 - up * hh * 0.1, hh * 0.72 * P["snout"],
         hh * 0.48 * P["snout"])
  b.end("head_end", head, pos + d * hl * 0.78)
  if P["jaw"]:
    jaw = b.joint("jaw", head, pos + d * hl * 0.15 - up * hh * 0.3)
    b.ell_seg(jaw, b.L(jaw) + d * hl * 0.1, pos + d * hl * 0.88 - up * hh * 0.5,
              hw * 0.55, hh * 0.32 * P["snout"], lateral=F[:, 0], extend=1.1)
    b.end("jaw_end", jaw, pos + d * hl * 0.75 - up * hh * 0.45)
  top = pos + d * hl * 0.12 + up * hh * 0.75
  ea = math.radians(P["ear_alpha"])
  _ear_pair(b, head, top, (hw * 0.55, 0.0, 0.0), (math.sin(ea), math.cos(ea), -0.3),
            length=P["ear_len"], width=P["ear_len"] * P["ear_width"], n=P["ear_segments"],
            droop=P["ear_droop"], state=P["ears"], normal=d)
  horns = _traits.antler_pair if b.traits.get("antlers") else _horn_pair
  horns(b, head, top, (hw * 0.35, 0.0, hl * 0.1), (0.6, 1.0, -0.2), length=P["horn_len"],
             radius=P["horn_r"], curl=P["horn_curl"], state=P["horns"])
  eye_c = d * hl * 0.42 + up * hh * 0.4 + F[:, 0] * hw * 0.72
  _eye_pair(b, head, pos, eye_c, P["eye_r"], P["eyes"])
  return head


def _animal_head_params(b: _Builder, scale: float) -> dict:
  hl = b.u(0.14, 0.24) * scale
  return dict(hl=hl, hw=hl * b.u(0.3, 0.42), hh=hl * b.u(0.28, 0.38), snout=b.u(0.8, 1.1),
              jaw=b.chance(0.4), ears=b.fine_state("ears", 0.75),
              ear_len=hl * b.u(0.25, 0.7), ear_width=b.u(0.3, 0.5), ear_alpha=b.u(10, 60),
              ear_droop=b.pick((0.0, 0.0, b.u(40, 110))), ear_segments=b.randint(1, 3),
              horns=b.fine_state("horns", 0.3, 0.35), horn_len=hl * b.u(0.4, 1.2),
              horn_r=hl * b.u(0.07, 0.12), horn_curl=b.u(-30, 90),
              eyes=b.fine_state("eyes", 0.5, 0.25), eye_r=hl * b.u(0.08, 0.13))
