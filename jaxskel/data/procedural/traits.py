"""Game-character traits of the procedural zoo (`jaxskel.data.procedural`).

Real low-poly game characters (Quaternius, KayKit, Kenney...) differ from the base zoo: chibi
proportions, wings and antlers on any creature, floating eyes, hands and feet (Rayman-like),
props held in a hand, clothes and capes as separate, often open shells that interpenetrate the
body.  Each trait is a seeded random choice made from its own stream
(``default_rng([seed, category, 0x7EA17])``), with per-category rates (`RATES`), so the
ordinary characters stay the majority.  `draw` picks the traits before the category builder
runs (the builders read ``b.traits``); `finish` adds the props after it; `cloth_shells` makes
the clothes once the body is meshed (their skin weights are copied from the nearest body
vertices, as artists transfer weights).  The wings themselves are drawn by
`jaxskel.data.procedural.wings` (which the base zoo's winged creatures share).

Shell rules: every joint lies inside the union of the closed shells (floating hands and feet
are their own implicit components with their joint inside; a prop is skinned to the hand, or
to one joint inside its grip); clothes are open shells, listed in ``meta["shells"]`` with
``closed: false``, and never the only thing around a joint.
"""

from __future__ import annotations

import numpy as np

from jaxskel.data.procedural.builder import raw_parts
from jaxskel.data.procedural.parts import _Parts, _bent_points, _frame, _tube, _unit, _uv_sphere

# Per-category probability of each trait.  floating_feet is conditional on floating hands
# (a character with floating feet and real arms is rare: `floating_feet_alone`).
RATES: dict[str, dict[str, float]] = {
    "humanoid": dict(chibi=0.2, wings=0.05, antlers=0.03, floating_hands=0.08,
                     floating_feet=0.6, floating_feet_alone=0.02, floating_eyes=0.08,
                     prop=0.22, clothes=0.22),
    "biped": dict(chibi=0.18, wings=0.1, antlers=0.1, floating_hands=0.08, floating_feet=0.6,
                  floating_feet_alone=0.02, floating_eyes=0.08, prop=0.15, clothes=0.1),
    "fantasy": dict(chibi=0.12, wings=0.0, antlers=0.1, floating_hands=0.06, floating_feet=0.5,
                    floating_feet_alone=0.0, floating_eyes=0.08, prop=0.25, clothes=0.15),
    "quadruped": dict(wings=0.1, antlers=0.15, floating_eyes=0.08),
    "blob": dict(floating_eyes=0.3),
    "robot": dict(prop=0.2),
}
TRAITS = ("chibi", "wings", "antlers", "floating_hands", "floating_feet", "floating_eyes",
          "prop", "clothes")
PROPS = ("sword", "staff", "gun", "sword_shield")
CLOTHES = ("skirt", "robe", "cape", "hood", "cape_hood")


def draw(b, category: str) -> dict:
  """The traits of one character (only those present, with their kinds)."""
  r = b.trng
  u = r.random(12)          # a fixed number of draws, whatever the category
  rate = RATES.get(category, {})
  T: dict = {}
  if u[0] < rate.get("chibi", 0.0):
    T["chibi"] = True
  if u[1] < rate.get("wings", 0.0):
    T["wings"] = "feather" if u[9] < 0.5 else "bat"
  if u[2] < rate.get("antlers", 0.0):
    T["antlers"] = True
  hands = u[3] < rate.get("floating_hands", 0.0) * (1.5 if "chibi" in T else 1.0)
  if hands:
    T["floating_hands"] = True
  if (u[4] < rate.get("floating_feet", 0.0)) if hands else (
      u[4] < rate.get("floating_feet_alone", 0.0)):
    T["floating_feet"] = True
  if u[5] < rate.get("floating_eyes", 0.0):
    T["floating_eyes"] = True
  if u[6] < rate.get("prop", 0.0):
    T["prop"] = PROPS[min(int(u[10] * len(PROPS)), len(PROPS) - 1)]
  if u[7] < rate.get("clothes", 0.0):
    T["clothes"] = CLOTHES[min(int(u[11] * len(CLOTHES)), len(CLOTHES) - 1)]
  if "wings" in T and "clothes" in T and "cape" in T["clothes"]:
    T["clothes"] = "hood"    # a cape would hide (and cut through) the wings
  b.prop_joint = bool(u[8] < 0.3)
  return T


# ============================================================================== geometry helpers


def current_parts(b):
  """The implicit parts built so far, in world coordinates (not thickened)."""
  if len(b.cones) + len(b.ells) == 0:
    return None
  return raw_parts(b, b.cfg.blend)


def clear_of_body(b, pts_local, margin: float, push, step: float = 0.01,
                  max_steps: int = 40) -> np.ndarray:
  """The offset (left frame) that moves the points `pts_local` (current frame) along `push`
  until every one is at least `margin` from the implicit parts built so far."""
  parts = current_parts(b)
  off = np.zeros(3)
  if parts is None:
    return off
  push = _unit(push)
  pts_local = np.asarray(pts_local, np.float64).reshape(-1, 3)
  for _ in range(max_steps):
    d = parts.distances(b.M(pts_local + off)).min()
    if d >= margin:
      break
    off = off + push * max(step, 0.5 * (margin - d))
  return off


# ================================================================================= antlers


def antler_pair(b, head: int, origin, base, d, *, length: float, radius: float,
                curl: float, state: str) -> None:
  """Branching antlers (instead of horns): a main beam of tubes with 2-4 tines branching up
  and forward, every branch its own closed tube overlapping the beam; rigged antlers have one
  joint inside the beam."""
  del state, curl
  r = b.trng
  length = length * r.uniform(1.1, 1.8)
  radius = radius * r.uniform(0.6, 0.85)
  n_tines = int(r.integers(2, 5))
  lean = r.uniform(-30, 10)
  tine_len = [r.uniform(0.3, 0.55) for _ in range(n_tines)]
  tine_at = np.sort(r.uniform(0.25, 0.9, n_tines))
  rigged = r.random() < 0.35
  origin, base = np.asarray(origin, np.float64), np.asarray(base, np.float64)
  d = _unit(np.asarray(d, np.float64) * (1.0, 1.0, 0.0) + (0.0, 0.0, -0.3))

  def antler(sx: float, tag: str) -> None:
    flip = np.array([sx, 1.0, 1.0])
    dd = d * flip
    start = origin + base * flip - dd * radius * 1.2
    pts = _bent_points(start, dd, length, 8, (0.0, 0.0, 1.0), -sx * (50.0 + lean))
    radii = np.linspace(radius, radius * 0.3, len(pts))
    owner = head
    if rigged:
      owner = b.joint("antler" + tag, head, pts[2])
      b._touch(owner, radius * 0.8)
      b.end("antler_end" + tag, owner, pts[-2])
    v, f, _ = _tube(np.asarray(pts), radii, sections=8)
    b.rigid_mesh(owner, v, f, kind="antler")
    for k in range(n_tines):
      t = tine_at[k] * (len(pts) - 1)
      i = min(int(t), len(pts) - 2)
      p0 = pts[i] + (pts[i + 1] - pts[i]) * (t - i)
      rr = float(np.interp(t, np.arange(len(pts)), radii))
      td = _unit(np.array([0.2 * sx, 1.0, 0.6 if k % 2 == 0 else -0.2]))
      tp = _bent_points(p0 - td * rr * 0.5, td, length * tine_len[k], 4, (1.0, 0.0, 0.0),
                        -20.0)
      tv, tf, _ = _tube(np.asarray(tp), np.linspace(rr * 0.85, rr * 0.25, len(tp)),
                        sections=6)
      b.rigid_mesh(owner, tv, tf, kind="antler")

  b.pair(antler)


# ============================================================================ floating eyes


def float_eye(b, c_local, radius: float) -> np.ndarray:
  """Moves an eye centre (current frame) out of the head until the sphere clears it by a
  small gap: the eye becomes a separate shell sitting in front of the head."""
  parts = current_parts(b)
  if parts is None:
    return c_local
  c = np.asarray(c_local, np.float64)
  eps = 0.25 * radius
  g = np.zeros(3)
  for a in range(3):
    e = np.zeros(3)
    e[a] = eps
    g[a] = (parts.value(b.M(c + e)[None])[0] - parts.value(b.M(c - e)[None])[0])
  out = _unit(g) if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
  off = clear_of_body(b, c[None], radius * 1.3, out, step=0.2 * radius)
  return c + off


# ==================================================================================== props


def _world_dir(b, v) -> np.ndarray:
  v = np.array(v, np.float64)
  if b._side < 0:
    v[0] = -v[0]
  return v


def record_hand(b, wr: int, centre_local, along, thumb, back, *, length: float, width: float,
                thick: float) -> None:
  """Remembers a hand (world frame) for the props."""
  b.hands.append(dict(joint=wr, side=b._side, centre=b.M(centre_local),
                      along=_world_dir(b, along), thumb=_world_dir(b, thumb),
                      back=_world_dir(b, back), length=length, width=width, thick=thick))


def _hand(b, side: int):
  for h in b.hands:
    if h["side"] == side:
      return h
  return None


def finish(b) -> None:
  """Adds the props (after the builder): a weapon in the right hand, a shield on the left."""
  kind = b.traits.get("prop")
  if not kind:
    return
  right, left = _hand(b, -1), _hand(b, 1)
  if right is None:
    b.traits.pop("prop")
    return
  r = b.trng
  weapon = "sword" if kind == "sword_shield" else kind
  b.shell_kind = "prop/" + weapon
  _weapon(b, right, weapon, r)
  if kind == "sword_shield" and left is not None:
    b.shell_kind = "prop/shield"
    _shield(b, left, r)
  b.shell_kind = "body"


def _prop_owner(b, hand: dict, name: str, grip) -> int:
  if b.prop_joint:
    j = b.joint(name, hand["joint"], grip)
    b.asymmetric.append(name)
    return j
  return hand["joint"]


def _weapon(b, H: dict, kind: str, r) -> None:
  c, s, n, d2 = H["centre"], H["thumb"], H["back"], H["along"]
  th = H["thick"]
  grip_r = max(0.6 * th, 0.006)
  if kind == "sword":
    a = _unit(s + np.array([0.0, r.uniform(0.3, 0.9), 0.0]))
    blade = r.uniform(0.3, 0.5)
    bw = r.uniform(0.018, 0.03)
    owner = _prop_owner(b, H, "prop.R", c)
    g0, g1 = c - a * H["width"] * 1.4, c + a * H["width"] * 1.3
    v, f, _ = _tube(np.linspace(g0, g1, 6), [grip_r] * 6, sections=8)
    b.rigid_mesh(owner, v, f)
    b.box_seg(owner, g1 - a * 0.006, g1 + a * 0.012, bw * 2.2, grip_r * 1.3,
              lateral=_unit(np.cross(a, n)), rounding=0.4, n=2)
    b.box_seg(owner, g1, g1 + a * blade, bw, max(0.004, grip_r * 0.45),
              lateral=_unit(np.cross(a, n)), rounding=0.3, n=2)
    b.sphere(owner, g0 - a * grip_r, grip_r * 1.5, n=6)
  elif kind == "staff":
    up = np.array([0.0, 1.0, 0.0])
    low = max(0.02, c[1] - r.uniform(0.3, 0.6))
    top = c[1] + r.uniform(0.25, 0.45)
    owner = _prop_owner(b, H, "prop.R", c)
    p0, p1 = np.array([c[0], low, c[2]]), np.array([c[0], top, c[2]])
    v, f, _ = _tube(np.stack([p0, c, p1]), [grip_r * 0.9, grip_r, grip_r * 0.9],
                    sections=8)
    b.rigid_mesh(owner, v, f)
    b.sphere(owner, p1 + up * grip_r * 2.0, grip_r * r.uniform(2.5, 3.5), n=8)
  else:  # gun: a grip in the fist, a barrel forward above it
    owner = _prop_owner(b, H, "prop.R", c)
    fwd = _unit(np.array([0.0, 0.0, 1.0]) + 0.2 * s)
    L = r.uniform(0.12, 0.22)
    b.box_seg(owner, c - n * th * 0.3 - d2 * H["length"] * 0.25,
              c - n * th * 0.3 + d2 * H["length"] * 0.25, grip_r * 1.4, grip_r * 0.9,
              lateral=fwd, rounding=0.3, n=2)
    top = c + n * th * 0.6
    b.box_seg(owner, top - fwd * L * 0.2, top + fwd * L, grip_r * 1.6, grip_r * 1.2,
              lateral=_unit(np.cross(fwd, np.array([0.0, 1.0, 0.0]))), rounding=0.3, n=2)


def _shield(b, H: dict, r) -> None:
  c, nrm = H["centre"], H["back"]
  rad = r.uniform(0.1, 0.16)
  half_t = max(0.008, H["thick"] * 0.5)
  owner = _prop_owner(b, H, "shield.L", c)
  centre = c + nrm * (H["thick"] * 0.9 + half_t * 0.5)
  F = _frame(nrm, (0.0, 1.0, 0.0))
  if r.random() < 0.5:
    b.sphere(owner, centre, rad, n=10, radii=(rad, rad, half_t), R=F)
  else:
    b.box(owner, centre, (rad * 0.8, rad, half_t), R=F, rounding=0.4, n=4)


# ================================================================================== clothes


def _outer_radius(parts, centres, dirs, rmax: float, iterations: int = 24) -> np.ndarray:
  """For rays centres[i] + t·dirs[i] (t in 0..rmax), about the largest t inside the parts (0 if
  none): sphere tracing inward from t = rmax (distances taken as 1.5-Lipschitz)."""
  t = np.full(len(centres), float(rmax))
  live = np.ones(len(centres), bool)
  floor = 0.004 * rmax
  for _ in range(iterations):
    idx = np.flatnonzero(live)
    if not len(idx):
      break
    d = parts.value(centres[idx] + t[idx, None] * dirs[idx])
    hit = d <= 0
    live[idx[hit]] = False
    t[idx[~hit]] -= np.maximum(d[~hit] / 1.5, floor)
    gone = idx[~hit][t[idx[~hit]] <= 0]
    t[gone] = 0.0
    live[gone] = False
  return np.maximum(t, 0.0)


def _grid_faces(rows: int, cols: int, wrap: bool) -> np.ndarray:
  faces = []
  cc = cols if wrap else cols - 1
  for i in range(rows - 1):
    for j in range(cc):
      a, bb = i * cols + j, i * cols + (j + 1) % cols
      c, d = a + cols, bb + cols
      faces += [[a, c, d], [a, d, bb]]
  return np.asarray(faces, np.int64)


def _orient_out(v, f, centre_fn) -> np.ndarray:
  """Flips the sheet so its normals point away from centre_fn(points) on average."""
  fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
  c = v[f].mean(1)
  return f if np.sum(fn * (c - centre_fn(c))) >= 0 else f[:, ::-1]


def cloth_shells(b, parts, rows: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
  """The clothes of a character as open sheets (name, vertices, faces), in builder units."""
  kind = b.traits.get("clothes")
  B = b.body
  if not kind or not B:
    return []
  out = []
  r = np.random.default_rng([int(b.seed), int(b.category_index), 0xC107])
  parts = _torso_and_legs(b, parts)
  if kind in ("skirt", "robe"):
    out.append((kind, *_skirt(B, parts, rows, kind == "robe", r)))
  if kind in ("cape", "cape_hood"):
    out.append(("cape", *_cape(B, parts, rows, r)))
  if kind in ("hood", "cape_hood") and "head_c" in B:
    out.append(("hood", *_hood(B, rows, r)))
  return out


_DRAPED = ("hips", "spine", "chest", "hip", "knee", "ankle", "toe", "foot")


def _torso_and_legs(b, parts):
  """The parts clothes drape over: the torso and legs (not the arms, hands, tail or wings,
  which would pull a skirt or a cape out to them)."""
  keep = np.array([b.names[o].split(".")[0].rstrip("0123456789_") in _DRAPED
                   for o in parts.owner])
  C = parts.num_cones
  kc, ke = keep[:C], keep[C:]
  return _Parts(parts.ca[kc], parts.cb[kc], parts.cra[kc], parts.crb[kc], parts.ec[ke],
                  parts.eR[ke], parts.er[ke], parts.owner[keep], parts.size[keep], parts.blend)


def _skirt(B, parts, rows, robe: bool, r):
  cols = 2 * rows + 4
  y_top = B["hips_y"] + (B["chest_y"] - B["hips_y"]) * r.uniform(0.3, 0.5)
  y_bot = (r.uniform(0.03, 0.07) if robe else B["leg"] * r.uniform(0.45, 0.7))
  ys = np.linspace(y_top, y_bot, rows)
  ang = np.linspace(0.0, 2 * np.pi, cols, endpoint=False)
  dirs = np.stack([np.cos(ang), np.zeros(cols), np.sin(ang)], 1)
  rmax = 3.0 * max(B["hw"], B["cd"]) + 0.2
  R = np.empty((rows, cols))
  for i, y in enumerate(ys):
    c = np.tile([0.0, y, B["z"]], (cols, 1))
    R[i] = _outer_radius(parts, c, dirs, rmax)
  # the top row hugs the waist (tucked in a little); lower rows drape outside everything
  # above them and flare
  flare = r.uniform(0.02, 0.08)
  top = np.maximum(R[0], 0.5 * B["ww"])
  S = np.empty_like(R)
  S[0] = top * 0.97
  run = top.copy()
  for i in range(1, rows):
    run = np.maximum(run, R[i])
    S[i] = run * 1.06 + 0.012 + flare * (i / (rows - 1)) ** 1.5
  # smooth around the ring so the legs do not show as bumps
  for _ in range(3):
    S[1:] = 0.5 * S[1:] + 0.25 * (np.roll(S[1:], 1, 1) + np.roll(S[1:], -1, 1))
  v = (np.array([0.0, 0.0, B["z"]])[None, None, :] + S[:, :, None] * dirs[None] +
       ys[:, None, None] * np.array([0.0, 1.0, 0.0])).reshape(-1, 3)
  f = _grid_faces(rows, cols, wrap=True)
  f = _orient_out(v, f, lambda c: np.stack([np.zeros(len(c)), c[:, 1],
                                            np.full(len(c), B["z"])], 1))
  return v, f


def _cape(B, parts, rows, r):
  cols = rows
  half_w = B["cw"] * r.uniform(1.0, 1.3)
  y_top = B["neck_y"] + 0.01
  y_bot = max(0.03, B["leg"] * r.uniform(0.15, 0.8))
  ys = np.linspace(y_top, y_bot, rows)
  xs = np.linspace(-half_w, half_w, cols)
  X, Y = np.meshgrid(xs, ys)
  c = np.stack([X.ravel(), Y.ravel(), np.full(X.size, B["z"])], 1)
  back = np.tile([0.0, 0.0, -1.0], (len(c), 1))
  depth = _outer_radius(parts, c, back, 3.0 * B["cd"] + 0.2).reshape(rows, cols)
  depth = np.maximum(depth, B["cd"] * 0.3)
  D = np.empty_like(depth)
  D[0] = depth[0] * 0.9
  run = depth[0].copy()
  for i in range(1, rows):
    run = np.maximum(run, depth[i])
    D[i] = run * 1.05 + 0.015 + 0.04 * (i / (rows - 1))
  # curl the sides forward around the shoulders, a little
  curl = (np.abs(xs) / half_w) ** 2 * B["cd"] * 0.6
  for _ in range(2):
    D[:, 1:-1] = 0.5 * D[:, 1:-1] + 0.25 * (D[:, :-2] + D[:, 2:])
  Z = B["z"] - D + curl[None, :]
  v = np.stack([X, Y, Z], -1).reshape(-1, 3)
  f = _grid_faces(rows, cols, wrap=False)
  f = _orient_out(v, f, lambda p: np.stack([p[:, 0], p[:, 1], np.full(len(p), B["z"])], 1))
  return v, f


def _hood(B, rows, r):
  c, radii = B["head_c"], B["head_r"]
  v, f = _uv_sphere(np.zeros(3), 1.0, max(8, rows // 2 + 4))
  keep_v = ~((v[:, 2] > r.uniform(0.1, 0.3)) & (v[:, 1] < 0.7)) & (v[:, 1] > -0.8)
  f = f[keep_v[f].all(1)]
  used = np.zeros(len(v), bool)
  used[f.reshape(-1)] = True
  remap = np.cumsum(used) - 1
  s = np.asarray(radii) * r.uniform(1.3, 1.5) + 0.01
  v = v[used] * s + c + np.array([0.0, radii[1] * 0.1, -radii[2] * 0.15])
  return v, remap[f]
