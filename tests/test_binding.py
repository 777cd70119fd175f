"""Bone-heat skin binding (`jaxskel.binding`).

References are independent of the code under test: the analytic solution of the screened
Poisson equation on a long cylinder, hand-built geometry where the visible bone is known, and
invariances (welding, duplicate faces) that must hold exactly.
"""

from __future__ import annotations


import numpy as np
import pytest
import trimesh

from jaxskel import binding
from jaxskel.binding import (BindConfig, _cotan_system, _diffuse, _SegmentTester, bind_skin,
                             nearest_bone_weights)
from jaxskel.errors import InputError
from jaxskel.io import rigged
from jaxskel.io.rig import Skeleton
from jaxskel.ops.rays import embree_available


# ------------------------------------------------------------------------------------ geometry


def tube(a, b, radius, rings, sections, caps=True):
  """A closed tube (rings × sections vertices plus two cap centres) around the segment a -> b."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  axis = b - a
  length = np.linalg.norm(axis)
  axis = axis / length
  helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 0, 1.0])
  u = np.cross(axis, helper)
  u /= np.linalg.norm(u)
  w = np.cross(axis, u)
  s = np.linspace(0.0, length, rings)
  th = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
  ring = radius * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * w)        # sections × 3
  v = (a + s[:, None, None] * axis + ring[None]).reshape(-1, 3)
  i = np.arange(rings - 1)[:, None] * sections
  j = np.arange(sections)[None]
  jn = (j + 1) % sections
  p, q = i + j, i + jn
  f = [np.stack([p, q, p + sections], -1).reshape(-1, 3),
       np.stack([q, q + sections, p + sections], -1).reshape(-1, 3)]
  if caps:
    n = len(v)
    v = np.concatenate([v, [a, b]])
    jj = np.arange(sections)
    top = (rings - 1) * sections
    f += [np.stack([np.full(sections, n), (jj + 1) % sections, jj], -1),
          np.stack([np.full(sections, n + 1), top + jj, top + (jj + 1) % sections], -1)]
  return v, np.concatenate(f).astype(np.int64)


def concat(*parts):
  vs, fs, n = [], [], 0
  for v, f in parts:
    vs.append(v)
    fs.append(f + n)
    n += len(v)
  return np.concatenate(vs), np.concatenate(fs)


def chain(points):
  points = np.asarray(points, np.float64)
  return Skeleton(points, np.arange(len(points)) - 1, None)


def humanoid(faces: int = 20_000):
  """A T-posed character of overlapping tubes (one per bone, like a kit-bashed model) with a
  52-joint skeleton (spine, head, arms with five three-joint fingers, legs); about `faces`
  triangles.  Also used by the timing command in BUILD_NOTES.md."""
  joints, parents, radii = [], [], []

  def add(pos, parent, radius):
    joints.append(pos)
    parents.append(parent)
    radii.append(radius)
    return len(joints) - 1

  hips = add((0, 1.0, 0), -1, 0.16)
  spine = hips
  for y in (1.15, 1.3, 1.45):
    spine = add((0, y, 0), spine, 0.15)
  neck = add((0, 1.55, 0), spine, 0.06)
  add((0, 1.75, 0), neck, 0.1)
  for side in (-1, 1):
    clav = add((side * 0.18, 1.45, 0), spine, 0.06)
    upper = add((side * 0.3, 1.45, 0), clav, 0.055)
    fore = add((side * 0.58, 1.45, 0), upper, 0.045)
    hand = add((side * 0.84, 1.45, 0), fore, 0.035)
    for k in range(5):
      z = -0.04 + 0.02 * k
      prev = hand
      for step in range(3):
        prev = add((side * (0.9 + 0.03 * step), 1.45, z), prev, 0.008)
    thigh = add((side * 0.1, 0.95, 0), hips, 0.08)
    shin = add((side * 0.1, 0.5, 0), thigh, 0.06)
    foot = add((side * 0.1, 0.08, 0), shin, 0.05)
    add((side * 0.1, 0.03, 0.15), foot, 0.04)
  joints = np.asarray(joints, np.float64)
  parents = np.asarray(parents)
  bones = [(p, c) for c, p in enumerate(parents) if p >= 0]
  lengths = np.array([np.linalg.norm(joints[c] - joints[p]) for p, c in bones])
  # Spread the triangle budget over the bones by surface area, at least a coarse tube each.
  areas = np.array([2 * np.pi * radii[c] * max(lengths[i], 1e-3) for i, (p, c) in
                    enumerate(bones)])
  parts = []
  for i, (p, c) in enumerate(bones):
    budget = max(64, faces * areas[i] / areas.sum())
    sections = int(np.clip(np.sqrt(budget * 2 * np.pi * radii[c] / (2 * lengths[i])), 6, 64))
    rings = max(2, int(budget / (2 * sections)) + 1)
    a, b = joints[p], joints[c]
    ext = 0.5 * radii[c] * (b - a) / lengths[i]  # overlap the neighbouring tubes a little
    parts.append(tube(a - ext, b + ext, radii[c], rings, sections))
  v, f = concat(*parts)
  return v, f, Skeleton(joints, parents, None)


def assert_valid(w, n, j, k=4):
  assert w.shape == (n, j)
  assert w.dtype == np.float64
  assert np.all(np.isfinite(w))
  assert w.min() >= 0
  np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
  assert (w > 0).sum(1).max() <= k


# -------------------------------------------------------------------------------------- tests


def test_capsule_chain_rows_are_valid_influences():
  m = trimesh.creation.capsule(height=3.0, radius=0.3, count=[48, 48])
  v = m.vertices[:, [0, 2, 1]] + [0, 1.5, 0]  # along y, from y = -0.3 to 3.3
  sk = chain([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]])
  w = bind_skin(v, m.faces, sk)
  assert_valid(w, len(v), 4)
  # The bottom cap belongs to joint 0 and the top cap, beyond the chain's end, to leaf joint 3.
  assert w[v[:, 1] < -0.1, 0].min() > 0.9
  top = v[:, 1] > 3.2
  assert w[top, 3].min() > 0.95
  # Baran's plain rule splits the tip: it is as near to joint 2's bone (at its end) as to the
  # leaf's point bone.
  split = bind_skin(v, m.faces, sk, cfg=BindConfig(leaf_tips=False))
  np.testing.assert_allclose(split[top][:, 2:], 0.5, atol=0.02)
  w2 = bind_skin(v, m.faces, sk, cfg=BindConfig(max_influences=2))
  assert_valid(w2, len(v), 4, k=2)


def test_straight_tube_matches_the_analytic_heat_profile():
  r = 0.1
  v, f = tube([0, 0, 0], [0, 2, 0], r, 101, 32)
  sk = chain([[0, 0, 0], [0, 1, 0], [0, 2, 0]])
  w = bind_skin(v, f, sk)
  assert_valid(w, len(v), 3)
  y = v[:, 1]
  side = np.abs(np.linalg.norm(v[:, [0, 2]], axis=1) - r) < 1e-9
  assert w[side & (np.abs(y - 0.2) < 0.011), 0].min() > 0.9
  assert w[side & (np.abs(y - 1.8) < 0.011), 1].min() > 0.9
  # Joint 0's weight never increases along the tube.
  ys = np.unique(np.round(y[side], 6))
  w0 = np.array([w[side & (np.abs(y - yy) < 1e-6), 0].mean() for yy in ys])
  assert np.all(np.diff(w0) <= 1e-6)
  # A smooth transition around the middle joint.
  mid = side & (np.abs(y - 1.0) < 0.051)
  assert 0.2 < w[mid, 0].min() and w[mid, 0].max() < 0.8
  assert 0.2 < w[mid, 1].min() and w[mid, 1].max() < 0.8
  # On a cylinder of radius r every side vertex is at distance r from its bone, so weights that
  # vary only along y solve -w'' + (c / r²)(w - p) = 0 with p a step at y = 1: the exact profile
  # is 1 - e^{-k(1-y)}/2 below the joint and e^{-k(y-1)}/2 above it, k = sqrt(c) / r.
  raw = bind_skin(v, f, sk, cfg=BindConfig(min_weight=0.0))
  k = 1.0 / r
  near = side & (np.abs(y - 1.0) < 0.6)
  ref = np.where(y < 1, 1 - 0.5 * np.exp(-k * (1 - y)), 0.5 * np.exp(-k * (y - 1)))
  np.testing.assert_allclose(raw[near, 0], ref[near], atol=3e-3)
  # Nearest-bone binding is a hard step at the joint.
  hard = nearest_bone_weights(v, sk)
  assert set(np.unique(hard)) == {0.0, 1.0}
  below = side & (y > 0.9) & (y < 0.999)
  above = side & (y > 1.001) & (y < 1.1)
  assert np.all(hard[below, 0] == 1) and np.all(hard[above, 1] == 1)


def test_segment_visibility_matches_trimesh_ray_casting():
  # Two interpenetrating tubes and a ball: segments from random vertices to random points, blocked
  # iff trimesh's (independent, brute-force) ray caster finds a hit strictly inside the segment
  # on a triangle that does not contain the start vertex.
  ball = trimesh.creation.icosphere(2, 0.4)
  v, f = concat(tube([0, 0, 0], [0, 2, 0], 0.3, 15, 20),
                tube([-0.5, 1, 0], [0.8, 1.3, 0.2], 0.2, 12, 16),
                (ball.vertices + [0.9, 0.3, 0.4], ball.faces))
  rng = np.random.default_rng(3)
  vid = rng.integers(0, len(v), 600)
  lo, hi = v.min(0), v.max(0)
  target = rng.uniform(lo, hi, (600, 3))
  target[::3] = rng.uniform(2 * lo - hi, 2 * hi - lo, (200, 3))  # some end outside the mesh's box
  tol = 1e-3
  got = _SegmentTester(v, f, 1.0).blocked(vid, target, tol)
  origin = v[vid]
  length = np.linalg.norm(target - origin, axis=1)
  direction = (target - origin) / length[:, None]
  mesh = trimesh.Trimesh(v, f, process=False)
  tri, ray, loc = trimesh.ray.ray_triangle.RayMeshIntersector(mesh).intersects_id(
      origin, direction, multiple_hits=True, return_locations=True)
  along = np.einsum("ij,ij->i", loc - origin[ray], direction[ray])
  real = (along > tol) & (along < length[ray] - tol) & ~np.any(f[tri] == vid[ray, None], axis=1)
  want = np.bincount(ray[real], minlength=len(vid)) > 0
  assert 50 < want.sum() < 550
  np.testing.assert_array_equal(got, want)
  # A grid too large for the cell lookup table finds the cells by binary search: same answers.
  search = _SegmentTester(v, f, 1.0)
  assert search.slot is not None
  search.slot = None
  np.testing.assert_array_equal(search.blocked(vid, target, tol), want)
  # Embree's occlusion query on the shortened segments: the same answers.
  if embree_available():
    np.testing.assert_array_equal(binding._EmbreeTester(v, f, 1.0).blocked(vid, target, tol), want)
  # Batches on worker threads (as many as the CPUs) or on this one: the same answers.
  small = _SegmentTester(v, f, 1.0)
  small._CHUNK = 64  # many batches
  for threads in (1, 2, 3):
    with pytest.MonkeyPatch.context() as mp:
      mp.setattr(binding, "_worker_threads", lambda: threads)
      np.testing.assert_array_equal(small.blocked(vid, target, tol), want)


def test_heat_is_a_partition_of_unity_before_pruning():
  v, f = tube([0, 0, 0], [0, 2, 0], 0.2, 21, 12)
  w, area = _cotan_system(v, f, 2.0)
  rng = np.random.default_rng(1)
  p = rng.dirichlet(np.ones(5), size=len(v))
  heat = rng.uniform(0, 3, len(v)) * area
  x = _diffuse(w, heat, heat[:, None] * p)
  np.testing.assert_allclose(x.sum(1), 1.0, atol=1e-10)
  assert x.min() > -1e-12 and x.max() < 1 + 1e-12
  # Symmetric stiffness with zero row sums, non-positive off-diagonal: an M-matrix.
  assert abs(w - w.T).max() < 1e-12 and w.min() >= 0


def _legs():
  """A thick leg A and, 0.05 beside it, a thin leg B, each with its own chain hanging from a
  common root above.  B's bone is nearer (0.15) than A's own (0.4) to A's inner side."""
  va, fa = tube([0, 0, 0], [0, 2, 0], 0.4, 41, 48)
  vb, fb = tube([0.55, 0, 0], [0.55, 2, 0], 0.1, 41, 16)
  v, f = concat((va, fa), (vb, fb))
  joints = [[0.27, 2.3, 0], [0, 1.9, 0], [0, 1.0, 0], [0, 0.1, 0],
            [0.55, 1.9, 0], [0.55, 1.0, 0], [0.55, 0.1, 0]]
  sk = Skeleton(np.array(joints), [-1, 0, 1, 2, 0, 4, 5], None)
  return v, f, sk, np.arange(len(va))


def test_visibility_keeps_a_leg_off_its_neighbours_bones():
  v, f, sk, leg_a = _legs()
  b_joints = [4, 5, 6]
  inner = leg_a[(v[leg_a, 0] > 0.3) & (v[leg_a, 1] > 0.3) & (v[leg_a, 1] < 1.7)]
  assert len(inner) > 20
  # The test means something: nearest-bone binding and heat without visibility both put A's
  # inner side on B's bones.
  assert nearest_bone_weights(v, sk)[inner][:, b_joints].sum(1).min() == 1.0
  blind = bind_skin(v, f, sk, cfg=BindConfig(visibility=False))
  assert blind[inner][:, b_joints].sum(1).mean() > 0.5
  w = bind_skin(v, f, sk)
  assert_valid(w, len(v), sk.num_joints)
  leak = w[leg_a][:, b_joints].sum(1)
  assert leak.max() < 0.02
  # Away from the shared root, A's inner side is dominated by A's own joints.
  assert np.isin(w[inner[v[inner, 1] < 1.5]].argmax(1), [1, 2]).all()


def test_bent_limb_does_not_bind_across_the_gap():
  # A hairpin: a thick arm (r = 0.3) and a thin one (r = 0.08), axes 0.4 apart, joined by a
  # bridge at the bottom, one chain running down, across and up.  The inner side of the thick arm
  # is 0.3 from its own bone and 0.1 from the thin arm's, straight across a 0.02 gap.
  a1 = tube([0, 2, 0], [0, 0, 0], 0.3, 41, 40, caps=False)
  bridge = tube([-0.2, 0, 0], [0.6, 0, 0], 0.12, 17, 16)
  a2 = tube([0.4, 0, 0], [0.4, 2, 0], 0.08, 41, 12, caps=False)
  v, f = concat(a1, bridge, a2)
  sk = chain([[0, 2, 0], [0, 0, 0], [0.4, 0, 0], [0.4, 2, 0]])
  w = bind_skin(v, f, sk)
  assert_valid(w, len(v), 4)
  arm1 = np.arange(len(a1[0]))
  inner = arm1[(v[arm1, 0] > 0.25) & (v[arm1, 1] > 0.6)]
  # Joints 2 and 3 (the thin arm's bone and its tip) are nearest, across the gap.
  assert nearest_bone_weights(v, sk)[inner][:, 2:].sum(1).min() == 1.0
  assert w[inner][:, 2:].sum(1).max() < 0.05
  assert w[inner, 0].min() > 0.9


def test_unwelded_soup_gives_the_welded_weights():
  v, f = tube([0, 0, 0], [0, 3, 0], 0.25, 31, 24)
  sk = chain([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]])
  w = bind_skin(v, f, sk)
  soup_v = v[f].reshape(-1, 3)
  soup_f = np.arange(len(soup_v)).reshape(-1, 3)[::-1]  # also another face order
  soup = bind_skin(soup_v, soup_f, sk)
  assert_valid(soup, len(soup_v), 4)
  np.testing.assert_allclose(soup, w[f.reshape(-1)], atol=1e-8)


def test_duplicate_degenerate_and_isolated_elements_change_nothing_else():
  v, f = tube([0, 0, 0], [0, 2, 0], 0.2, 21, 16)
  sk = chain([[0, 0, 0], [0, 1, 0], [0, 2, 0]])
  w = bind_skin(v, f, sk)
  n = len(v)
  extra_v = np.array([[0.3, 0.7, 0.0], [0.0, 1.5, 5.0], [0.0, 0.5, 0.0]])  # in no usable face
  v2 = np.concatenate([v, extra_v])
  f2 = np.concatenate([f, f[:40], f[:10, ::-1],           # duplicate faces, either orientation
                       [[0, 1, 1]],                        # a repeated index
                       [[n, n + 2, n + 2]]]).astype(np.int64)
  # A zero-area triangle: three collinear points on the axis.
  v2 = np.concatenate([v2, [[0, 0.2, 0], [0, 0.4, 0], [0, 0.6, 0]]])
  f2 = np.concatenate([f2, [[n + 3, n + 4, n + 5]]])
  w2 = bind_skin(v2, f2, sk)
  assert_valid(w2, len(v2), 3)
  np.testing.assert_allclose(w2[:n], w, atol=1e-10)
  # Vertices in no usable triangle are bound to their nearest bone alone.
  np.testing.assert_array_equal(w2[n:], nearest_bone_weights(v2[n:], sk))


def test_far_component_that_sees_no_bone_falls_back_to_the_nearest_bone():
  body = tube([0, 0, 0], [0, 3, 0], 0.25, 31, 24)
  s = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
  far = (s.vertices + [5, 1.5, 0], s.faces)
  v, f = concat(body, far)
  sk = chain([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]])
  w = bind_skin(v, f, sk)
  assert_valid(w, len(v), 4)
  ball = slice(len(body[0]), None)
  assert w[ball, 1].min() > 0.99  # the segment y = 1..2 is nearest to every ball vertex
  # The body is unaffected by the ball.
  np.testing.assert_allclose(w[: len(body[0])], bind_skin(*body, sk), atol=1e-10)


def test_single_joint_binds_everything_to_it():
  v, f = tube([0, 0, 0], [0, 1, 0], 0.2, 5, 8)
  w = bind_skin(v, f, Skeleton(np.zeros((1, 3)), [-1], None))
  assert w.shape == (len(v), 1)
  np.testing.assert_array_equal(w, 1.0)


def test_no_faces_gives_nearest_bone_weights():
  v = np.random.default_rng(0).normal(size=(50, 3))
  sk = chain([[0, -1, 0], [0, 0, 0], [0, 1, 0]])
  w = bind_skin(v, np.zeros((0, 3), np.int64), sk)
  assert_valid(w, 50, 3)
  np.testing.assert_array_equal(w.argmax(1), nearest_bone_weights(v, sk).argmax(1))


def test_bad_input_is_refused_with_one_line():
  v, f = tube([0, 0, 0], [0, 1, 0], 0.2, 5, 8)
  sk = chain([[0, 0, 0], [0, 1, 0]])
  for args in [(v[:, :2], f, sk), (np.where(v > 0.1, np.nan, v), f, sk), (v, f + len(v), sk),
               (v, f[:, :2], sk), (v, f, "skeleton")]:
    with pytest.raises(InputError) as e:
      bind_skin(*args)
    assert "\n" not in str(e.value)
  for bad in [dict(max_influences=0), dict(heat=0.0), dict(min_weight=1.0),
              dict(visibility_candidates=0)]:
    with pytest.raises(InputError):
      BindConfig(**bad)


def test_small_humanoid_keeps_every_vertex_on_its_own_limb():
  v, f, sk = humanoid(faces=6000)  # about 8k faces (every tube gets at least 64), 52 joints
  w = bind_skin(v, f, sk)
  assert_valid(w, len(v), sk.num_joints)
  # A vertex's dominant joint is its nearest bone's joint, or that joint's parent, grandparent or
  # child: never a joint on another limb or finger (measured: all vertices).
  dominant = w.argmax(1)
  near = nearest_bone_weights(v, sk).argmax(1)
  parent = np.maximum(sk.parents, 0)
  related = ((dominant == near) | (parent[near] == dominant) | (parent[parent[near]] == dominant)
             | (parent[dominant] == near))
  assert related.mean() > 0.995


def test_real_characters_agree_with_their_artists_better_than_nearest_bone(real_dev):
  # The real-dev characters come with artist-painted weights: an independent reference.  Heat
  # weights are closer to them than nearest-bone binding (measured: mean half-L1 distance 0.305
  # against 0.346, nearer on 15 of the 16; Orc is the exception), with dominant joints as good
  # (both agree with the artist's on 71 % of the vertices).
  paths = sorted((real_dev / "originals").glob("*.glb"))
  heat, near = [], []
  for path in paths:
    mesh, rig, _ = rigged.import_rig(path, clean=True)
    sk, ref = rig.skeleton, rig.weights
    painted = ref.sum(1) > 0
    w = bind_skin(mesh.vertices, mesh.faces, sk)
    assert_valid(w, len(mesh.vertices), sk.num_joints)
    hard = nearest_bone_weights(mesh.vertices, sk)
    for x, out in ((w, heat), (hard, near)):
      out.append((0.5 * np.abs(x - ref)[painted].sum(1).mean(),
                  (x.argmax(1) == ref.argmax(1))[painted].mean()))
  heat, near = np.array(heat), np.array(near)
  assert heat[:, 0].mean() < near[:, 0].mean() - 0.03
  assert np.mean(heat[:, 0] < near[:, 0]) >= 0.75
  assert heat[:, 1].mean() > near[:, 1].mean() - 0.02


@pytest.mark.skipif(not embree_available(), reason="embreex is not installed")
def test_embree_visibility_gives_the_exact_tests_weights_on_real_characters(real_dev):
  """The Embree engine (with the exact test on boundary triangles) against the exact engine,
  on the 16 artist rigs of real-dev (open, low-poly meshes, many boundaries): the same weights,
  bit for bit."""
  for path in sorted((real_dev / "originals").glob("*.glb")):
    mesh, rig, _ = rigged.import_rig(path, clean=True)
    got, want = (bind_skin(mesh.vertices, mesh.faces, rig.skeleton,
                           cfg=BindConfig(visibility_engine=engine))
                 for engine in ("embree", "exact"))
    np.testing.assert_array_equal(got, want, err_msg=path.name)


def test_visibility_engine_is_checked():
  with pytest.raises(InputError, match="visibility_engine must be"):
    BindConfig(visibility_engine="optix")
