"""Tests of `jaxskel.features` (and the pictures in `jaxskel.plotting`) against references that
cannot be tuned: analytic shapes (sphere, cylinder, box), brute-force sums (kernel density,
generalised winding numbers), exact symmetries (translation, scale, 90° rotation), and the
artist joints of the real-dev meshes.

Resolutions are 32-48 except one 88³ case; every extraction is shared through module fixtures.
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

from jaxskel.errors import InputError
from jaxskel.features import (CHANNELS, FeatureConfig, FeatureVolume, FeatureWarning,
                              embree_available, extract, extract_timed, grid_for, load_volume,
                              prepare_mesh, save_volume, signed_distance, vertex_density)
from jaxskel.features import geometry
from jaxskel.io.meshes import normalize
from jaxskel.plotting import plot_cross_sections, summary

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL_DEV = SHARED / "data" / "real-dev" / "converted"


def _centres(vol: FeatureVolume) -> np.ndarray:
  n = vol.resolution
  return vol.index_to_normalised(np.indices((n, n, n)).reshape(3, -1).T)


def _gwn(v: np.ndarray, f: np.ndarray, pts: np.ndarray) -> np.ndarray:
  """Exact generalised winding numbers (Van Oosterom-Strackee solid angles, brute force)."""
  out = []
  for s in range(0, len(pts), 128):
    p = pts[s:s + 128]
    a, b, c = (v[f[:, i]][None] - p[:, None] for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
           + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
    out.append((2 * np.arctan2(det, den)).sum(1) / (4 * np.pi))
  return np.concatenate(out)


def _sphere(subdivisions: int):
  m = trimesh.creation.icosphere(subdivisions)
  return np.asarray(m.vertices), np.asarray(m.faces)


# normalised sphere: longest side 1 -> radius 0.5, lowest point at y = 0, centroid at x = z = 0
SPHERE_C, SPHERE_R = np.array([0.0, 0.5, 0.0]), 0.5


@functools.lru_cache(maxsize=None)
def _sphere_volume(resolution: int) -> FeatureVolume:
  v, f = _sphere(5)
  return extract(v, f, cfg=FeatureConfig(resolution=resolution))


@pytest.fixture(scope="module", params=[32, 48])
def sphere_volume(request):
  return _sphere_volume(request.param)


@pytest.fixture(scope="module")
def sphere_32():
  return _sphere_volume(32)


@pytest.fixture(scope="module")
def sphere_88():
  v, f = _sphere(6)  # facets below a voxel at 88³ (curvature is measured at ~2 voxels)
  return extract(v, f, cfg=FeatureConfig())


@pytest.fixture(scope="module")
def cylinder_volume():
  m = trimesh.creation.cylinder(radius=0.25, height=1.0, sections=256)
  return extract(m.vertices, m.faces, cfg=FeatureConfig(resolution=40))


# ------------------------------------------------------------------------------------ grid layout

def test_grid_layout_is_documented_one():
  v, f = _sphere(3)
  cfg = FeatureConfig(resolution=40, pad_voxels=3)
  vol = extract(v, f, cfg=cfg)
  vn, _ = normalize(v)
  assert vol.voxel_size == pytest.approx(1 / (40 - 2 * 3))
  centre = vol.origin + vol.voxel_size * (40 - 1) / 2
  np.testing.assert_allclose(centre, (vn.min(0) + vn.max(0)) / 2, atol=1e-12)
  idx = vol.normalised_to_index(vn)
  assert idx.min() >= 3 - 0.5 - 1e-9 and idx.max() <= 40 - 3 - 0.5 + 1e-9
  assert vol.channels.shape == (5, 40, 40, 40) and vol.channels.dtype == np.float32
  assert CHANNELS == ("sdf", "k1", "k2", "lsd", "density")
  # nothing of the shape touches the border
  for a in range(3):
    assert not vol.mask.take([0, 1, 38, 39], axis=a).any()


def test_coordinate_helpers_round_trip():
  v, f = _sphere(2)
  v = v * 3.0 + [10.0, -4.0, 2.0]
  vol = extract(v, f, cfg=FeatureConfig(resolution=32))
  p = np.random.default_rng(0).normal(size=(20, 3))
  np.testing.assert_allclose(vol.index_to_input(vol.input_to_index(p)), p, atol=1e-12)
  np.testing.assert_allclose(vol.transform.apply(v), normalize(v)[0], atol=1e-12)
  assert vol.scale == pytest.approx(1 / 6.0)


# ------------------------------------------------------------------------------------------ sphere

def _check_sphere(vol: FeatureVolume):
  h = vol.voxel_size
  ref = np.linalg.norm(_centres(vol) - SPHERE_C, axis=1) - SPHERE_R
  sdf = vol.sdf.reshape(-1).astype(np.float64)
  assert np.abs(sdf - ref).max() < 0.5 * h  # the bound; measured < 0.09 h
  away = np.abs(ref) > 0.05 * h  # the facets lie within 0.005 h of the true sphere
  assert np.array_equal(sdf[away] < 0, ref[away] < 0)
  s = vol.surface
  assert s.sum() > 1000
  k1, k2, lsd = vol.k1[s], vol.k2[s], vol.lsd[s]
  assert np.all(np.abs(k1 - 1 / SPHERE_R) <= 0.1 / SPHERE_R)
  assert np.all(np.abs(k2 - 1 / SPHERE_R) <= 0.1 / SPHERE_R)
  assert np.all(k1 >= k2)
  assert np.all(np.abs(lsd - 2 * SPHERE_R) <= 0.05 * 2 * SPHERE_R)
  for name in ("k1", "k2", "lsd"):
    assert not np.any(vol.channel(name)[~s]), f"{name} must be 0 off the surface voxels"


def test_sphere(sphere_volume):
  _check_sphere(sphere_volume)


def test_sphere_88(sphere_88):
  assert sphere_88.resolution == 88
  _check_sphere(sphere_88)


def test_mask_is_surface_or_interior(sphere_volume):
  vol = sphere_volume
  assert np.array_equal(vol.mask, vol.surface | (vol.sdf < 0))
  ref = np.linalg.norm(_centres(vol) - SPHERE_C, axis=1).reshape(vol.mask.shape) - SPHERE_R
  # every voxel whose centre is within half a voxel of the surface intersects it
  assert vol.surface[np.abs(ref) < 0.499 * vol.voxel_size].all()
  assert not vol.surface[np.abs(ref) > 0.87 * vol.voxel_size].any()


# ------------------------------------------------------------------------------- cylinder and box

def test_cylinder(cylinder_volume):
  vol = cylinder_volume
  r, h = 0.25, vol.voxel_size  # axis along z through (0, 0.25), z in [-0.5, 0.5]
  ijk = np.argwhere(vol.surface)
  c = vol.index_to_normalised(ijk)
  side = ((np.abs(c[:, 2]) < 0.5 - 3 * h)
          & (np.abs(np.hypot(c[:, 0], c[:, 1] - 0.25) - r) < h))
  assert side.sum() > 500
  sel = tuple(ijk[side].T)
  assert np.all(np.abs(vol.k1[sel] - 1 / r) <= 0.1 / r)
  assert np.all(np.abs(vol.k2[sel]) <= 0.1 / r)
  assert np.all(np.abs(vol.lsd[sel] - 2 * r) <= 0.05 * 2 * r)


def _box_sdf(points, half):
  d = np.abs(points) - half
  return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)


@pytest.mark.parametrize("resolution", [40, 48])
def test_box_sdf_is_exact(resolution):
  m = trimesh.creation.box([1.0, 0.6, 0.3])
  vol = extract(m.vertices, m.faces, cfg=FeatureConfig(resolution=resolution))
  pts = vol.index_to_input(np.indices((resolution,) * 3).reshape(3, -1).T)
  ref = _box_sdf(pts, np.array([0.5, 0.3, 0.15])) * vol.scale
  err = np.abs(vol.sdf.reshape(-1) - ref)
  assert err.max() < 1e-4 * vol.voxel_size  # float32 storage; exact otherwise


def test_rotated_box_sdf_and_shape_diameter_builtin():
  """A box in general position: distances within a tenth of a voxel; the built-in ray caster's
  diameters across the slab equal its thickness (a cone of rays reads at most 1/cos 15° long)."""
  rot = trimesh.transformations.rotation_matrix(0.7, [0.3, 1.0, 0.2])
  m = trimesh.creation.box([1.0, 0.6, 0.3])
  m.apply_transform(rot)
  vol = extract(m.vertices, m.faces, cfg=FeatureConfig(resolution=40, lsd_engine="builtin"))
  pts = vol.index_to_input(np.indices((40,) * 3).reshape(3, -1).T)
  local = trimesh.transform_points(pts, np.linalg.inv(rot))
  ref = _box_sdf(local, np.array([0.5, 0.3, 0.15])) * vol.scale
  assert np.abs(vol.sdf.reshape(-1) - ref).max() < 0.1 * vol.voxel_size
  ijk = np.argwhere(vol.surface)
  q = trimesh.transform_points(vol.index_to_input(ijk), np.linalg.inv(rot))
  big_face = (np.abs(np.abs(q[:, 2]) - 0.15) < 0.01) & (np.abs(q[:, 0]) < 0.3) & (
      np.abs(q[:, 1]) < 0.15)
  assert big_face.sum() > 50
  lsd = vol.lsd[tuple(ijk[big_face].T)] / vol.scale
  assert np.all(np.abs(lsd - 0.3) <= 0.05 * 0.3)


@pytest.mark.skipif(not embree_available(), reason="embreex is not installed")
def test_ray_engines_agree():
  v, f = _sphere(4)
  a = extract(v, f, cfg=FeatureConfig(resolution=32, lsd_engine="builtin"))
  b = extract(v, f, cfg=FeatureConfig(resolution=32, lsd_engine="embree"))
  np.testing.assert_allclose(a.lsd, b.lsd, atol=1e-4)


@pytest.mark.skipif(not embree_available(), reason="embreex is not installed")
@pytest.mark.parametrize("shift, size", [(0.0, 1.0), (250.0, 1e-3), (-3.0, 40.0)])
def test_first_hits_are_trimeshs_embree_answers(shift, size):
  """`ops.rays.RayScene` calls embreex itself (no trimesh import); trimesh's Embree intersector is
  the reference: the same triangle for every ray, misses included, at any offset and scale,
  with an unreferenced vertex far away and directions of any length."""
  trimesh = pytest.importorskip("trimesh")
  from trimesh.ray import ray_pyembree

  from jaxskel.ops.rays import RayScene

  v, f = _sphere(3)
  v = np.concatenate([v * size + shift, [[shift + 50 * size, shift, shift]]])  # one unused
  rng = np.random.default_rng(7)
  o = rng.uniform(-1.5, 1.5, (4000, 3)) * size + shift
  d = rng.normal(size=(4000, 3)) * rng.uniform(0.01, 5, (4000, 1))
  want = ray_pyembree.RayMeshIntersector(trimesh.Trimesh(v, f, process=False)).intersects_first(
      o, d)
  got = RayScene(v, f).first_hits(o, d)
  assert 500 < (want >= 0).sum() < 3900
  np.testing.assert_array_equal(got, want)


# ------------------------------------------------------------------------------------- density

def test_density_matches_brute_force_kernel_sum():
  v, f = _sphere(2)
  vol = extract(v, f, cfg=FeatureConfig(resolution=32))
  vn, _ = normalize(v)
  e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0)
  sigma = 10 * np.linalg.norm(vn[e[:, 0]] - vn[e[:, 1]], axis=1).mean()
  pts = _centres(vol)[np.random.default_rng(0).choice(32 ** 3, 300, replace=False)]
  d2 = ((pts[:, None] - vn[None]) ** 2).sum(-1)
  ref = np.exp(-d2 / (2 * sigma ** 2)).sum(1) / (len(vn) * (2 * np.pi * sigma ** 2) ** 1.5)
  idx = np.rint(vol.normalised_to_index(pts)).astype(int)
  np.testing.assert_allclose(vol.density[tuple(idx.T)], ref, rtol=1e-4)
  # narrow absolute bandwidths (2 and 1 voxels): a refined lattice
  g = vol.grid
  for voxels, rtol in ((2.0, 5e-3), (1.0, 2e-2)):
    s2 = (voxels * g.voxel_size) ** 2
    narrow = vertex_density(vn, grid=g, bandwidth=voxels * g.voxel_size)
    ref2 = np.exp(-d2 / (2 * s2)).sum(1) / (len(vn) * (2 * np.pi * s2) ** 1.5)
    big = ref2 > 1e-3 * ref2.max()
    np.testing.assert_allclose(narrow[tuple(idx.T)][big], ref2[big], rtol=rtol)


def test_density_higher_on_subdivided_hemisphere():
  v, f = _sphere(2)
  for _ in range(4):
    top = np.flatnonzero(v[f].mean(axis=1)[:, 0] > 0)
    v, f = trimesh.remesh.subdivide(v, f, face_index=top)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
  vol = extract(v, f, cfg=FeatureConfig(resolution=32))
  d = vol.density
  x = vol.grid.axis_centres()[0]
  pos = x - x.mean() > vol.voxel_size  # the grid's centre plane is the sphere's (bbox centre)
  plus = d[pos]
  minus = d[::-1][pos]
  inside = vol.mask[pos] | vol.mask[::-1][pos]
  assert plus[inside].mean() > 1.5 * minus[inside].mean()
  assert np.mean(plus[inside] > minus[inside]) > 0.95


# --------------------------------------------------------------------------------- invariance

def test_translation_scale_and_rotation_give_the_same_volume():
  if (REAL_DEV / "quaternius_Cat.obj").is_file():
    from jaxskel.io.meshes import load_mesh

    v, f = load_mesh(REAL_DEV / "quaternius_Cat.obj")
  else:  # an ellipsoid instead of the real mesh
    v, f = _sphere(3)
    v = v * [1.0, 0.7, 0.5]
  cfg = FeatureConfig(resolution=40)
  base = extract(v, f, cfg=cfg)
  moved = extract(v * 7.3 + [3.0, -2.0, 5.0], f, cfg=cfg)
  # 90° about y: (x, y, z) -> (z, y, -x)
  rot = extract(np.stack([v[:, 2], v[:, 1], -v[:, 0]], 1), f, cfg=cfg)
  # voxel [i, j, k] of `rot` sits at (z, y, -x) of voxel [i', j, k'] of base: i = k', k = N-1-i'
  rot_back = np.transpose(rot.channels[:, :, :, ::-1], (0, 3, 2, 1))
  mask_back = np.transpose(rot.mask[:, :, ::-1], (2, 1, 0))
  for other, ch, mask in ((moved, moved.channels, moved.mask), (rot, rot_back, mask_back)):
    assert other.voxel_size == pytest.approx(base.voxel_size)
    # the closest-point propagation may settle a near-tie differently: within its 0.1-voxel bound
    np.testing.assert_allclose(ch[0], base.sdf, atol=0.1 * base.voxel_size)
    assert np.mean(np.abs(ch[0] - base.sdf) < 1e-5) > 0.95
    assert np.mean(mask == base.mask) > 0.9999
    np.testing.assert_allclose(ch[4], base.density, rtol=1e-4, atol=1e-6)
    both = mask & base.mask & (ch[1] != 0) & (base.k1 != 0)
    for c in (1, 2):
      diff = np.abs(ch[c] - base.channels[c])[both]
      assert np.median(diff) < 1e-3 and np.mean(diff < 1e-2) > 0.99
    rel = np.abs(ch[3] - base.lsd)[both] / np.maximum(base.lsd[both], 1e-6)
    assert np.median(rel) < 0.02


def test_same_key_same_volume_and_keys_matter():
  v, f = _sphere(3)
  cfg = FeatureConfig(resolution=32)
  a = extract(v, f, cfg=cfg, key=jax.random.PRNGKey(1))
  b = extract(v, f, cfg=cfg, key=jax.random.PRNGKey(1))
  c = extract(v, f, cfg=cfg, key=jax.random.key(2))
  assert np.array_equal(a.channels, b.channels) and np.array_equal(a.mask, b.mask)
  assert not np.array_equal(a.k1, c.k1)
  np.testing.assert_array_equal(a.sdf, c.sdf)


# ------------------------------------------------------------------------------- robust sign

def _solid_sphere_agreement(vol, centre, radius):
  c = vol.index_to_input(np.indices((vol.resolution,) * 3).reshape(3, -1).T)
  d = np.linalg.norm(c - centre, axis=1) - radius
  far = np.abs(d) * vol.scale > vol.voxel_size
  return np.mean((vol.interior.reshape(-1) == (d < 0))[far])


def test_sign_survives_flipped_duplicated_and_inside_out_faces():
  v, f = _sphere(4)
  rng = np.random.default_rng(0)
  flipped = f.copy()
  idx = rng.choice(len(f), len(f) // 10, replace=False)
  flipped[idx] = flipped[idx][:, ::-1]
  dup = np.concatenate([f, f[:500], f[500:900, ::-1]])
  cfg = FeatureConfig(resolution=32)
  for faces in (flipped, dup, f[:, ::-1]):
    vol = extract(v, faces, cfg=cfg)
    assert _solid_sphere_agreement(vol, [0, 0, 0], 1.0) == 1.0
  # two overlapping spheres: their union
  v2, f2 = np.concatenate([v, v + [0.8, 0, 0]]), np.concatenate([f, f + len(v)])
  vol = extract(v2, f2, cfg=cfg)
  c = vol.index_to_input(np.indices((32,) * 3).reshape(3, -1).T)
  d = np.minimum(np.linalg.norm(c, axis=1), np.linalg.norm(c - [0.8, 0, 0], axis=1)) - 1
  far = np.abs(d) * vol.scale > vol.voxel_size
  assert np.array_equal(vol.interior.reshape(-1)[far], d[far] < 0)


def test_sign_with_holes_matches_the_exact_winding_number():
  v, f = _sphere(4)
  cen = v[f].mean(axis=1)
  for faces in (f[cen[:, 1] < 0.9], f[cen[:, 1] < 0.0]):  # a cap cut off; a hemisphere
    vol = extract(v, faces, cfg=FeatureConfig(resolution=32))
    ijk = np.argwhere(np.abs(vol.sdf) > vol.voxel_size)
    ijk = ijk[np.random.default_rng(0).choice(len(ijk), 1500, replace=False)]
    w = _gwn(v, faces, vol.index_to_input(ijk))
    assert np.mean(vol.interior[tuple(ijk.T)] == (w > 0.5)) > 0.995


# ------------------------------------------------------------------------------------ real-dev

def _real_dev_meshes():
  if not REAL_DEV.is_dir():
    pytest.skip(f"real-dev meshes not found at {REAL_DEV} (shared data absent)")
  paths = sorted(REAL_DEV.glob("quaternius_*.obj"))
  if not paths:
    pytest.skip(f"no quaternius_*.obj in {REAL_DEV}")
  return paths


# Artist joints that the exact generalised winding number puts more than 1.5 voxels (at 48³)
# outside the mesh: the root joints of the humanoid rigs sit on the floor between the feet, the
# Dragon's and Goleling's below the floating body (see the real-dev README, with the Dragon's two
# lowest spine joints), and the Stag's "Body" root under its belly.  Most other joints lie within
# a voxel or two of the surface of these thin low-poly parts; they are compared with the exact
# winding number too when they are deeper than 1.5 voxels.
KNOWN_OUTSIDE = {"Bunny": {"Root"}, "Demon": {"Root"}, "Dragon": {"Root", "Torso", "Body1"},
                 "Fish": {"Root"}, "Frog": {"Root"}, "Ghost": {"Root"}, "Goleling": {"Root"},
                 "Squidle": {"Root"}, "Stag": {"Body"}}


def test_real_dev_sign_against_joints_and_exact_winding_numbers():
  from jaxskel.io.meshes import load_mesh
  from jaxskel.io.rig import read_rig_info

  cfg = FeatureConfig(resolution=48)
  outside_deep, inside_deep = {}, 0
  for path in _real_dev_meshes():
    name = path.stem.split("quaternius_", 1)[1]
    mesh = load_mesh(path)
    skeleton = read_rig_info(path.with_name(path.stem + "_rig.txt")).skeleton
    v, f, _ = prepare_mesh(mesh.vertices, mesh.faces, cfg=cfg)
    vn, t = normalize(v)
    grid = grid_for(vn, cfg=cfg)
    dist = signed_distance(vn, f, grid=grid, cfg=cfg)
    h = grid.voxel_size
    # joints more than 1.5 voxels from the surface: our sign equals the exact winding number's
    jn = t.apply(skeleton.joints)
    w = _gwn(vn, f, jn)
    _, depth, _ = trimesh.proximity.closest_point(trimesh.Trimesh(vn, f, process=False), jn)
    deep = depth > 1.5 * h
    ours = geometry_sdf_at(dist.sdf, grid, jn) < 0
    assert np.array_equal(ours[deep], (w > 0.5)[deep]), name
    vox = np.rint(grid.point_to_index(jn[deep & (w > 0.5)])).astype(int)
    assert dist.inside[tuple(vox.T)].all()
    inside_deep += int(np.sum(deep & (w > 0.5)))
    out = {skeleton.names[i] for i in np.flatnonzero(deep & (w <= 0.5))}
    if out:
      outside_deep[name] = out
    # random voxels away from the surface
    far = np.argwhere(np.abs(dist.sdf) > 0.5 * h)
    pick = far[np.random.default_rng(0).choice(len(far), 200, replace=False)]
    wv = _gwn(vn, f, grid.index_to_point(pick))
    assert np.array_equal(dist.inside[tuple(pick.T)], wv > 0.5), name
  assert outside_deep == KNOWN_OUTSIDE
  assert inside_deep > 100


def geometry_sdf_at(sdf, grid, points):
  import scipy.ndimage

  return scipy.ndimage.map_coordinates(sdf.astype(np.float64), grid.point_to_index(points).T,
                                       order=1)


def test_real_dev_full_extraction_is_sane():
  from jaxskel.io.meshes import load_mesh

  cfg = FeatureConfig(resolution=32)
  for path in _real_dev_meshes():
    mesh = load_mesh(path)
    with warnings.catch_warnings():
      warnings.simplefilter("error", FeatureWarning)
      vol, _ = extract_timed(mesh.vertices, mesh.faces, cfg=cfg, path=str(path))
    assert np.all(np.isfinite(vol.channels))
    assert vol.interior.sum() > 50 and vol.surface.sum() > 200, path.name
    for name in ("k1", "k2", "lsd"):
      assert not np.any(vol.channel(name)[~vol.surface])
    assert np.mean(vol.lsd[vol.surface] > 0) > 0.9, path.name
    assert vol.density.min() >= 0 and vol.density.max() > 0


# ------------------------------------------------------------------------------- one weld


def test_a_loaded_mesh_is_welded_once_and_its_features_are_unchanged(tmp_path, monkeypatch):
  """`load_mesh` welds; `extract(..., welded=True)` (the CLI's predict and features path) does
  not weld again, and gives bit-identical features to a second weld."""
  from jaxskel.io import meshes

  m = trimesh.creation.capsule(height=1.0, radius=0.3, count=[12, 12])
  v, f = np.asarray(m.vertices), np.asarray(m.faces)
  v = np.concatenate([v, v[:30]])  # split seams: duplicated vertices for the loader to weld
  f = np.where(f < 30, f + len(m.vertices), f)
  path = tmp_path / "seams.obj"
  meshes.save_mesh(path, meshes.Mesh(v, f))
  calls = []
  real_weld = meshes.weld

  def counting_weld(*a, **k):
    calls.append(1)
    return real_weld(*a, **k)

  monkeypatch.setattr(meshes, "weld", counting_weld)
  cfg = FeatureConfig(resolution=32)
  mesh = meshes.load_mesh(path)
  assert len(calls) == 1 and len(mesh.vertices) < len(v)
  once = extract(mesh.vertices, mesh.faces, cfg=cfg, path=str(path), welded=True)
  assert len(calls) == 1
  twice = extract(mesh.vertices, mesh.faces, cfg=cfg, path=str(path))
  assert len(calls) == 2
  for name in ("channels", "mask", "surface", "origin"):
    a, b = getattr(once, name), getattr(twice, name)
    assert a.dtype == b.dtype and np.array_equal(a, b) and a.tobytes() == b.tobytes(), name
  assert (once.voxel_size, once.scale) == (twice.voxel_size, twice.scale)
  assert np.array_equal(once.translation, twice.translation)
  # the cheap checks still run on a welded mesh (here the feature size limit)
  with pytest.raises(InputError, match="over the limit"):
    extract(mesh.vertices, mesh.faces, cfg=FeatureConfig(resolution=32, max_faces=10),
            welded=True)


# ----------------------------------------------------------------------------------- bad input

def _one_line(err: pytest.ExceptionInfo) -> str:
  msg = str(err.value)
  assert "\n" not in msg and msg
  return msg


def test_bad_meshes_get_one_line_errors():
  cfg = FeatureConfig(resolution=32)
  tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
  with pytest.raises(InputError) as e:
    extract(tri, np.array([[0, 1, 2]]), cfg=cfg)
  assert "single triangle" in _one_line(e)
  with pytest.raises(InputError) as e:  # empty after cleaning: every face degenerate
    extract(tri, np.array([[0, 0, 1], [1, 2, 2]]), cfg=cfg)
  assert "degenerate" in _one_line(e)
  with pytest.raises(InputError) as e:
    extract(tri, np.zeros((0, 3), np.int64), cfg=cfg)
  _one_line(e)
  x, y = np.meshgrid(np.arange(5.0), np.arange(5.0))
  rot = trimesh.transformations.rotation_matrix(0.4, [1, 2, 3])[:3, :3]
  plane = np.stack([x.ravel(), y.ravel(), np.zeros(25)], 1) @ rot.T
  quads = [(i * 5 + j, i * 5 + j + 1, (i + 1) * 5 + j) for i in range(4) for j in range(4)]
  with pytest.raises(InputError) as e:
    extract(plane, np.array(quads), cfg=cfg)
  assert "flat" in _one_line(e)
  v, f = _sphere(2)
  with pytest.raises(InputError) as e:
    extract(v, f, cfg=FeatureConfig(resolution=32, max_faces=100))
  assert "limit" in _one_line(e)
  with pytest.raises(InputError) as e:  # far beyond the default limit (never read in full)
    extract(v, np.zeros((3_000_000, 3), np.int64), cfg=cfg)
  assert "limit" in _one_line(e)
  bad = v.copy()
  bad[3] = np.nan
  with pytest.raises(InputError) as e:
    extract(bad, f, cfg=cfg)
  assert "NaN" in _one_line(e)
  with pytest.raises(InputError) as e:  # finite coordinates whose span overflows
    extract(v * 1e308, f, cfg=cfg)
  assert "range" in _one_line(e)
  with pytest.raises(InputError) as e:
    extract(v[:, :2], f, cfg=cfg)
  _one_line(e)


@pytest.mark.parametrize("kwargs", [{"resolution": 8}, {"resolution": 1000},
                                    {"resolution": 40.5}, {"band_voxels": 0.2},
                                    {"lsd_engine": "gpu"}, {"lsd_rays": 0},
                                    {"density_bandwidth": -1.0}])
def test_bad_config_is_refused(kwargs):
  with pytest.raises(InputError) as e:
    FeatureConfig(**kwargs)
  _one_line(e)


def test_open_sheet_warns_and_has_no_interior():
  x, z = np.meshgrid(np.linspace(-1, 1, 25), np.linspace(-1, 1, 25))
  y = 0.01 * (x ** 2 + z ** 2)  # gently curved: not flat, no enclosed volume
  v = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
  cells = [(i, j) for i in range(24) for j in range(24)]
  f = [(i * 25 + j, i * 25 + j + 1, (i + 1) * 25 + j) for i, j in cells]
  f += [(i * 25 + j + 1, (i + 1) * 25 + j + 1, (i + 1) * 25 + j) for i, j in cells]
  with pytest.warns(FeatureWarning, match="no interior"):
    vol = extract(v, np.array(f), cfg=FeatureConfig(resolution=32))
  assert not vol.interior.any()
  assert np.array_equal(vol.mask, vol.surface) and vol.surface.sum() > 500
  assert np.all(np.isfinite(vol.channels))


# ----------------------------------------------------------------------------------- file format

def test_save_and_load_round_trip(tmp_path, sphere_32):
  sphere_volume = sphere_32
  path = tmp_path / "sub" / "x.npz"
  save_volume(path, sphere_volume)
  back = load_volume(path)
  assert np.array_equal(back.channels, sphere_volume.channels)
  assert np.array_equal(back.mask, sphere_volume.mask)
  assert np.array_equal(back.surface, sphere_volume.surface)
  np.testing.assert_array_equal(back.origin, sphere_volume.origin)
  assert back.voxel_size == sphere_volume.voxel_size and back.scale == sphere_volume.scale
  with np.load(path) as z:
    n = sphere_volume.resolution
    for k in ("sdf", "k1", "k2", "lsd", "density", "mask"):
      assert z[k].shape == (n, n, n)
    for k in ("origin", "voxel_size", "scale", "translation"):
      assert k in z.files
  assert [p.name for p in path.parent.iterdir()] == ["x.npz"]  # no temporary left behind


def test_load_volume_rejects_bad_files(tmp_path, sphere_32):
  sphere_volume = sphere_32
  junk = tmp_path / "junk.npz"
  junk.write_bytes(b"not a zip file")
  with pytest.raises(InputError) as e:
    load_volume(junk)
  _one_line(e)
  with pytest.raises(InputError):
    load_volume(tmp_path / "missing.npz")
  other = tmp_path / "other.npz"
  np.savez(other, sdf=np.zeros((4, 4, 4)))
  with pytest.raises(InputError) as e:
    load_volume(other)
  assert "jaxskel" in _one_line(e)
  good = tmp_path / "good.npz"
  save_volume(good, sphere_volume, compress=False)
  with np.load(good) as z:
    data = {k: z[k] for k in z.files}
  bad = dict(data, k1=data["k1"][:-1])
  np.savez(tmp_path / "bad.npz", **bad)
  with pytest.raises(InputError) as e:
    load_volume(tmp_path / "bad.npz")
  assert "k1" in _one_line(e)
  nan = dict(data, sdf=np.full_like(data["sdf"], np.nan))
  np.savez(tmp_path / "nan.npz", **nan)
  with pytest.raises(InputError):
    load_volume(tmp_path / "nan.npz")


# -------------------------------------------------------------------------------------- pictures

def test_cross_section_pictures_and_summary(tmp_path, sphere_32):
  sphere_volume = sphere_32
  n = sphere_volume.resolution
  for axis in "xyz":
    out = tmp_path / f"s_{axis}.png"
    index = plot_cross_sections(sphere_volume, axis=axis, out_path=out)
    assert abs(index - (n - 1) / 2) <= 1  # the middle of the mask
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
  plot_cross_sections(sphere_volume, axis="x", index=3, out_path=tmp_path / "edge.png")
  with pytest.raises(InputError):
    plot_cross_sections(sphere_volume, axis="w", out_path=tmp_path / "bad.png")
  with pytest.raises(InputError):
    plot_cross_sections(sphere_volume, axis="z", index=n, out_path=tmp_path / "bad.png")
  assert not (tmp_path / "bad.png").exists()
  text = summary(sphere_volume)
  assert f"{n}³" in text and "interior" in text and "surface" in text
  for name in CHANNELS:
    assert f"\n{name}: " in text
  assert len(text.splitlines()) <= 10


def test_channel_functions_are_usable_alone():
  v, f = _sphere(3)
  cfg = FeatureConfig(resolution=32)
  vc, fc, notes = prepare_mesh(v, f, cfg=cfg)
  vn, _ = normalize(vc)
  grid = grid_for(vn, cfg=cfg)
  dist = signed_distance(vn, fc, grid=grid, cfg=cfg)
  assert dist.sdf.shape == (32, 32, 32) and dist.inside.any() and notes["flipped_faces"] == 0
  assert dist.band.sum() > 0 and np.all(dist.nearest_face[dist.band] >= 0)
  # the distance lower bound used by the ray caster is a lower bound
  assert np.all(dist.lower_bound * grid.voxel_size <= np.abs(dist.sdf) + 1e-6)
  assert geometry.make_winding_consistent(fc)[1] == 0
