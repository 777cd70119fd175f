"""Geometry of the procedural characters' parts: small vector maths, the implicit parts (round
cones and ellipsoids, smoothly unioned into one sampled distance field) and the rigid closed
primitives (rounded boxes, spheres, tubes) of robots, eyes, horns and props."""

from __future__ import annotations

import dataclasses
import math

import numpy as np


# =============================================================================== small maths


def _unit(v) -> np.ndarray:
  v = np.asarray(v, np.float64)
  n = np.linalg.norm(v)
  return v / n if n > 0 else v


def _rot(axis, angle: float) -> np.ndarray:
  """Rotation matrix about `axis` by `angle` radians (Rodrigues)."""
  k = _unit(axis)
  K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
  return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _frame(axis, lateral=(1.0, 0.0, 0.0)) -> np.ndarray:
  """3 × 3 matrix with columns (u, v, axis): u is `lateral` made perpendicular to `axis`."""
  z = _unit(axis)
  for hint in (lateral, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
    u = np.asarray(hint, np.float64) - np.dot(hint, z) * z
    if np.linalg.norm(u) > 1e-6:
      break
  u = _unit(u)
  return np.stack([u, np.cross(z, u), z], axis=1)


def _end_point(a, tip, r: float) -> np.ndarray:
  """Where an end joint goes on segment a→tip: inside the tip by 1.5 radii, or by a fifth of
  the segment if that is more (at most 60 % of it)."""
  a, tip = np.asarray(a, np.float64), np.asarray(tip, np.float64)
  seg = tip - a
  n = float(np.linalg.norm(seg))
  back = min(max(0.2 * n, 1.5 * r), 0.6 * n)
  return tip - seg / max(n, 1e-12) * back


def _dir(yaw: float, pitch: float) -> np.ndarray:
  """Unit vector: yaw about +y from +x toward +z... measured in degrees; pitch up from the x-z
  plane.  _dir(0, 0) = +x, _dir(90, 0) = +z, _dir(0, -90) = -y."""
  a, b = math.radians(yaw), math.radians(pitch)
  return np.array([math.cos(b) * math.cos(a), math.sin(b), math.cos(b) * math.sin(a)])


def _bent_points(start, d, length: float, n: int, axis, bend_deg: float) -> list[np.ndarray]:
  """n + 1 points from `start` along `d`, turning by bend_deg about `axis` in total."""
  R = _rot(axis, math.radians(bend_deg) / max(n, 1))
  pts, p, d = [np.asarray(start, np.float64)], np.asarray(start, np.float64), _unit(d)
  for _ in range(n):
    p = p + d * length / n
    pts.append(p)
    d = R @ d
  return pts
# ==================================================================== implicit surface field


def _smin(d: np.ndarray, k: np.ndarray) -> np.ndarray:
  """Smooth union over the last axis: starting from the nearest part, every other part is
  blended in (polynomial smooth minimum) with width min(k_nearest, k_part).  A part farther
  than the nearest by more than its k changes nothing, which makes pruning distant parts
  exact."""
  if d.shape[-1] == 1:
    return d[..., 0]
  kb = np.broadcast_to(k, d.shape)
  i0 = np.argmin(d, axis=-1)[..., None]
  acc = np.take_along_axis(d, i0, -1)[..., 0]
  k0 = np.take_along_axis(kb, i0, -1)[..., 0]
  i0 = i0[..., 0]
  for t in range(d.shape[-1]):
    kt = np.minimum(kb[..., t], k0)
    h = np.maximum(kt - np.abs(acc - d[..., t]), 0.0) / kt
    h[i0 == t] = 0.0
    acc = acc - h * h * kt * 0.25
  return acc


@dataclasses.dataclass
class _Parts:
  """Implicit parts packed as arrays: round cones and oriented ellipsoids."""

  ca: np.ndarray      # (C, 3) cone start
  cb: np.ndarray      # (C, 3) cone end
  cra: np.ndarray     # (C,) radius at start
  crb: np.ndarray     # (C,) radius at end
  ec: np.ndarray      # (E, 3) ellipsoid centre
  eR: np.ndarray      # (E, 3, 3) columns: the ellipsoid's axes in world coordinates
  er: np.ndarray      # (E, 3) radii along those axes
  owner: np.ndarray   # (C + E,) joint owning each part (cones first)
  size: np.ndarray    # (C + E,) a radius for each part (blend and weight widths)
  blend: float

  @property
  def num_cones(self) -> int:
    return len(self.ca)

  @property
  def k(self) -> np.ndarray:
    return self.blend * self.size

  def bounds(self) -> tuple[np.ndarray, np.ndarray]:
    lo = [np.minimum(self.ca - self.cra[:, None], self.cb - self.crb[:, None]).min(0)] if len(
        self.ca) else []
    hi = [np.maximum(self.ca + self.cra[:, None], self.cb + self.crb[:, None]).max(0)] if len(
        self.ca) else []
    if len(self.ec):
      ext = np.abs(self.eR * self.er[:, None, :]).sum(2)  # half-extent of the rotated box
      lo.append((self.ec - ext).min(0))
      hi.append((self.ec + ext).max(0))
    return np.min(lo, axis=0), np.max(hi, axis=0)

  # ---- distances. pts (..., n, 3); parameter arrays with matching leading dims and K parts.

  @staticmethod
  def _cone_d(pts, a, b, ra, rb):
    ba = b - a
    l2 = np.maximum(np.sum(ba * ba, -1), 1e-18)
    rr = ra - rb
    a2 = np.maximum(l2 - rr * rr, 1e-18)
    il2 = 1.0 / l2
    pp = np.sum(pts * pts, -1)[..., None]
    y = pts @ np.swapaxes(ba, -1, -2) - np.sum(a * ba, -1)[..., None, :]
    pa2 = pp - 2.0 * (pts @ np.swapaxes(a, -1, -2)) + np.sum(a * a, -1)[..., None, :]
    l2 = l2[..., None, :]
    rr = rr[..., None, :]
    a2 = a2[..., None, :]
    il2 = il2[..., None, :]
    x2 = np.maximum(l2 * (l2 * pa2 - y * y), 0.0)
    z = y - l2
    y2 = y * y * l2
    z2 = z * z * l2
    kk = np.sign(rr) * rr * rr * x2
    d1 = np.sqrt(x2 + z2) * il2 - rb[..., None, :]
    d2 = np.sqrt(x2 + y2) * il2 - ra[..., None, :]
    d3 = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - ra[..., None, :]
    return np.where(np.sign(z) * a2 * z2 > kk, d1, np.where(np.sign(y) * a2 * y2 < kk, d2, d3))

  @staticmethod
  def _ell_d(pts, c, R, r):
    # q = R^T (p - c) per part, kept as three (..., n, K) arrays
    K = c.shape[-2]
    M = np.swapaxes(R, -1, -2).reshape(R.shape[:-3] + (K * 3, 3))  # rows: axis vectors
    q = pts @ np.swapaxes(M, -1, -2)
    off = np.einsum("...kij,...ki->...kj", R, c)
    r = r[..., None, :, :]
    k0 = np.zeros(q.shape[:-1] + (K,))
    k1 = np.zeros_like(k0)
    for a in range(3):
      qa = q[..., a::3] - off[..., None, :, a]
      qa /= r[..., a]
      k0 += qa * qa
      qa /= r[..., a]
      k1 += qa * qa
    np.sqrt(k0, out=k0)
    np.sqrt(k1, out=k1)
    return np.where(k1 > 1e-12, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -r.min(-1))

  def distances(self, pts: np.ndarray) -> np.ndarray:
    """(N, C + E) distance estimate from each point to each part (negative inside)."""
    pts = np.asarray(pts, np.float64)
    out = np.empty((len(pts), len(self.owner)))
    step = max(1, 400_000 // max(1, len(self.owner)))
    C = self.num_cones
    for s in range(0, len(pts), step):
      p = pts[s:s + step]
      if C:
        out[s:s + step, :C] = self._cone_d(p, self.ca, self.cb, self.cra, self.crb)
      if len(self.ec):
        out[s:s + step, C:] = self._ell_d(p, self.ec, self.eR, self.er)
    return out

  def value(self, pts: np.ndarray) -> np.ndarray:
    return _smin(self.distances(pts), self.k)

  def gradient(self, pts: np.ndarray, eps: float) -> np.ndarray:
    g = np.empty((len(pts), 3))
    for a in range(3):
      e = np.zeros(3)
      e[a] = eps
      g[:, a] = (self.value(pts + e) - self.value(pts - e)) / (2 * eps)
    return g

  def project(self, pts: np.ndarray, eps: float, iterations: int = 2) -> np.ndarray:
    """Moves points onto the zero level set by Newton steps along the gradient."""
    x = np.asarray(pts, np.float64).copy()
    for _ in range(iterations):
      f = self.value(x)
      g = self.gradient(x, eps)
      g2 = np.maximum(np.sum(g * g, 1), 1e-12)
      step = (f / g2)[:, None] * g
      n = np.linalg.norm(step, axis=1, keepdims=True)
      x -= step * np.minimum(1.0, 2 * eps / np.maximum(n, 1e-30) * 4)  # at most 8 eps a step
    return x

  # ---- the sampled grid

  def _padded(self):
    """Parameter arrays with one far-away dummy part appended to each kind."""
    if not hasattr(self, "_pad"):
      far = np.full((1, 3), 1e4)
      C = self.num_cones
      self._pad = (np.concatenate([self.ca, far]), np.concatenate([self.cb, far + 1e-3]),
                   np.concatenate([self.cra, [1e-4]]), np.concatenate([self.crb, [1e-4]]),
                   np.concatenate([self.ec, far]), np.concatenate([self.eR, np.eye(3)[None]]),
                   np.concatenate([self.er, np.full((1, 3), 1e-4)]),
                   np.concatenate([self.k[:C], [1e-4]]), np.concatenate([self.k[C:], [1e-4]]))
    return self._pad

  def _grouped(self, pts: np.ndarray, rel: np.ndarray, budget: int = 1_500_000):
    """For points pts (B, m, 3) in B blocks and the parts `rel` (B, P) that may matter to each
    block, yields (sel, index, d, k): blocks `sel`, their parts' indices (len(sel), K; P for
    padding), distances (len(sel), m, K) and blend widths (len(sel), 1, K)."""
    C, E = self.num_cones, len(self.ec)
    P = C + E
    ca, cb, cra, crb, ec, eR, er, kc, ke = self._padded()
    rc, re_ = rel[:, :C], rel[:, C:]
    nc, ne = rc.sum(1), re_.sum(1)
    keys = nc * (E + 1) + ne
    order = np.argsort(keys, kind="stable")
    bounds = np.flatnonzero(np.diff(keys[order])) + 1
    for members in np.split(order, bounds):
      Kc, Ke = max(int(nc[members[0]]), 1), max(int(ne[members[0]]), 1)
      step = max(1, budget // (pts.shape[1] * (Kc + Ke)))
      for s0 in range(0, len(members), step):
        sel = members[s0:s0 + step]
        ic = np.argsort(~rc[sel], axis=1, kind="stable")[:, :Kc]
        ic = np.where(np.take_along_axis(rc[sel], ic, 1), ic, C)
        ie = np.argsort(~re_[sel], axis=1, kind="stable")[:, :Ke]
        ie = np.where(np.take_along_axis(re_[sel], ie, 1), ie, E)
        p = pts[sel]
        d = np.concatenate([self._cone_d(p, ca[ic], cb[ic], cra[ic], crb[ic]),
                            self._ell_d(p, ec[ie], eR[ie], er[ie])], -1)
        index = np.concatenate([np.where(ic < C, ic, P), np.where(ie < E, C + ie, P)], 1)
        k = np.concatenate([kc[ic], ke[ie]], -1)[:, None, :]
        yield sel, index, d, k

  def sample_grid(self, origin: np.ndarray, h: float, shape: tuple[int, int, int],
                  block: int = 4, group: int = 4) -> np.ndarray:
    """Field values on the grid origin + h·(i, j, k) (`shape` a multiple of block·group).

    Exact in blocks of block³ nodes near the surface, each evaluated with only the parts that
    can reach it; elsewhere a value of the right sign (the nearest part's distance at the
    centre of the block, or of its superblock of group³ blocks when far from the surface).
    Distances are treated as 1.5-Lipschitz (ellipsoid distances are estimates)."""
    P = len(self.owner)
    kq = 0.25 * float(self.k.max(initial=0.0))
    S = block * group
    ng = [s // S for s in shape]
    nb = [n * group for n in ng]
    ii = [np.arange(n) * S + (S - 1) / 2 for n in ng]
    cA = origin + h * np.stack(np.meshgrid(*ii, indexing="ij"), -1).reshape(-1, 3)
    rhoA = 1.5 * math.sqrt(3) * (S - 1) / 2 * h
    dA = self.distances(cA)
    mA = dA.min(1)
    # the volume is kept as (blocks, block³ nodes) and reordered at the end
    bval = np.repeat(np.repeat(np.repeat(mA.reshape(ng), group, 0), group, 1), group, 2)
    vb = np.repeat(bval.reshape(-1, 1), block ** 3, axis=1)
    candA = np.flatnonzero((mA >= -(rhoA + 2 * h)) & (mA <= rhoA + 2 * h + kq))

    def finish() -> np.ndarray:
      return vb.reshape(nb + [block] * 3).transpose(0, 3, 1, 4, 2, 5).reshape(shape)

    if len(candA) == 0:
      return finish()
    relA = dA[candA] <= mA[candA, None] + 2 * rhoA + self.k[None, :]
    # level B: the centres of the blocks inside candidate superblocks
    sub = np.stack(np.meshgrid(*[np.arange(group)] * 3, indexing="ij"), -1).reshape(-1, 3)
    ga = np.stack(np.unravel_index(candA, ng), -1)
    bidx = (ga[:, None, :] * group + sub[None]).reshape(-1, 3)
    bflat = np.ravel_multi_index(tuple(bidx.T), nb)
    relB = np.repeat(relA, len(sub), axis=0)
    cB = (origin + h * (bidx * block + (block - 1) / 2))[:, None, :]
    dB = np.full((len(bidx), P + 1), np.inf)
    for sel, index, d, _ in self._grouped(cB, relB):
      dB[sel[:, None], index] = d[:, 0, :]
    dB = dB[:, :P]
    mB = dB.min(1)
    rho = 1.5 * math.sqrt(3) * (block - 1) / 2 * h
    is_surf = (mB >= -(rho + 2 * h)) & (mB <= rho + 2 * h + kq)
    vb[bflat[~is_surf]] = mB[~is_surf, None]
    surface = np.flatnonzero(is_surf)
    if len(surface) == 0:
      return finish()
    relC = dB[surface] <= mB[surface, None] + 2 * rho + self.k[None, :]
    local = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = origin + h * (bidx[surface][:, None, :] * block + local[None])
    sflat = bflat[surface]
    for sel, _, d, k in self._grouped(pts, relC):
      vb[sflat[sel]] = _smin(d, k)
    return finish()
# ======================================================================== rigid primitives


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
  return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)


def _grid_cube(n: int) -> tuple[np.ndarray, np.ndarray]:
  """Closed surface of [-1, 1]³, n × n quads a side, spaced densely toward the edges."""
  t = np.sin(np.linspace(-np.pi / 2, np.pi / 2, n + 1))
  verts, faces = [], []
  base = 0
  for axis in range(3):
    for sgn in (1.0, -1.0):
      u, w = np.meshgrid(t, t, indexing="ij")
      p = np.zeros(u.shape + (3,))
      a1, a2 = (axis + 1) % 3, (axis + 2) % 3
      p[..., axis] = sgn
      p[..., a1] = u
      p[..., a2] = w
      idx = base + np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
      q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
      tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
      if sgn < 0:
        tri = tri[:, ::-1]
      verts.append(p.reshape(-1, 3))
      faces.append(tri)
      base += (n + 1) ** 2
  v = np.concatenate(verts)
  f = np.concatenate(faces)
  _, first, inv = np.unique(np.round(v, 9), axis=0, return_index=True, return_inverse=True)
  order = np.argsort(first)
  rank = np.empty_like(order)
  rank[order] = np.arange(len(order))
  return v[first[order]], rank[inv.reshape(-1)][f]


def _rounded_box(center, R, half, radius: float, n: int) -> tuple[np.ndarray, np.ndarray]:
  half = np.asarray(half, np.float64)
  radius = float(min(radius, 0.95 * half.min()))
  v, f = _grid_cube(n)
  s = v * half
  inner = np.clip(s, -(half - radius), half - radius)
  d = s - inner
  dn = np.linalg.norm(d, axis=1, keepdims=True)
  s = inner + radius * d / np.maximum(dn, 1e-12)
  return s @ np.asarray(R).T + center, f


def _uv_sphere(center, radius, n: int = 12, radii=None, R=None) -> tuple[np.ndarray, np.ndarray]:
  lat = np.linspace(0, np.pi, n + 1)[1:-1]
  lon = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
  la, lo = np.meshgrid(lat, lon, indexing="ij")
  ring = np.stack([np.sin(la) * np.cos(lo), np.cos(la), np.sin(la) * np.sin(lo)], -1).reshape(-1, 3)
  v = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]])
  m = 2 * n
  faces = []
  for j in range(m):
    faces.append([0, 1 + (j + 1) % m, 1 + j])
  for i in range(n - 2):
    for j in range(m):
      a, b = 1 + i * m + j, 1 + i * m + (j + 1) % m
      c, d = a + m, b + m
      faces += [[a, b, d], [a, d, c]]
  last = len(v) - 1
  for j in range(m):
    a = 1 + (n - 2) * m + j
    faces.append([a, 1 + (n - 2) * m + (j + 1) % m, last])
  f = np.asarray(faces, np.int64)
  scale = np.asarray(radii if radii is not None else [radius] * 3, np.float64)
  v = v * scale
  if R is not None:
    v = v @ np.asarray(R).T
  if _signed_volume(v, f) < 0:
    f = f[:, ::-1]
  return v + center, f


def _tube(points, radii, sections: int = 12, caps: str = "round") -> tuple[np.ndarray, np.ndarray,
                                                                           np.ndarray]:
  """A closed tube along a polyline; returns vertices, faces and each vertex's arc parameter
  in [0, 1] (for weighting)."""
  P = np.asarray(points, np.float64)
  r = np.asarray(radii, np.float64)
  n = len(P)
  tang = np.gradient(P, axis=0)
  tang /= np.linalg.norm(tang, axis=1, keepdims=True)
  # parallel-transported frame
  u = _frame(tang[0])[:, 0]
  us = []
  for t in tang:
    u = u - np.dot(u, t) * t
    u = _unit(u) if np.linalg.norm(u) > 1e-9 else _frame(t)[:, 0]
    us.append(u)
  us = np.asarray(us)
  ws = np.cross(tang, us)
  ang = np.linspace(0, 2 * np.pi, sections, endpoint=False)
  ring = (np.cos(ang)[None, :, None] * us[:, None] + np.sin(ang)[None, :, None] * ws[:, None])
  v = (P[:, None] + r[:, None, None] * ring).reshape(-1, 3)
  seg = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
  arc = np.repeat(seg / max(seg[-1], 1e-12), sections)
  faces = []
  for i in range(n - 1):
    for j in range(sections):
      a, b = i * sections + j, i * sections + (j + 1) % sections
      c, d = a + sections, b + sections
      faces += [[a, c, d], [a, d, b]]
  start = len(v)
  tip0 = P[0] - tang[0] * (r[0] * 0.6 if caps == "round" else 0.0)
  tip1 = P[-1] + tang[-1] * (r[-1] * 0.6 if caps == "round" else 0.0)
  v = np.concatenate([v, [tip0, tip1]])
  arc = np.concatenate([arc, [0.0, 1.0]])
  for j in range(sections):
    faces.append([start, j, (j + 1) % sections])
    a, b = (n - 1) * sections + j, (n - 1) * sections + (j + 1) % sections
    faces.append([start + 1, b, a])
  f = np.asarray(faces, np.int64)
  if _signed_volume(v, f) < 0:
    f = f[:, ::-1]
  return v, f, arc
