"""Procedural rigged creatures (`jaxskel.data.procedural`) and the rig pictures (`jaxskel.render`).

The spec checks run on every character of a sample over all categories and two seeds: a tree
skeleton, joints inside the mesh, proper skin weights, closed components, y-up on the ground,
facing +z, bilateral symmetry with .L/.R pairs.  Determinism is checked down to the bytes.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxskel.data import procedural as P
from jaxskel.errors import InputError
from jaxskel.io.meshes import load_mesh
from jaxskel.io.rig import read_rig_info, tree_problem

SEEDS = (0, 1)


@pytest.fixture(scope="module")
def sample():
  return {(c, s): P.generate(s, category=c) for c in P.CATEGORIES for s in SEEDS}


def _all(sample):
  return list(sample.values())


def test_categories_and_version():
  assert len(P.CATEGORIES) == len(set(P.CATEGORIES)) == 10
  assert {"humanoid", "quadruped", "bird", "fish", "snake", "insect", "robot", "blob"} <= set(
      P.CATEGORIES)
  assert isinstance(P.GENERATOR_VERSION, str) and P.GENERATOR_VERSION


def test_names_and_metadata(sample):
  for (c, s), ch in sample.items():
    assert ch.category == c and ch.seed == s
    assert ch.name == f"{c}_{s:06d}"
    m = ch.meta
    assert m["category"] == c and m["seed"] == s
    assert m["generator_version"] == P.GENERATOR_VERSION
    assert m["num_joints"] == ch.skeleton.num_joints
    assert m["num_faces"] == len(ch.mesh.faces) and m["num_vertices"] == len(ch.mesh.vertices)
    json.dumps(m)  # serialisable as is


def test_skeleton_is_a_tree(sample):
  for ch in _all(sample):
    sk = ch.skeleton
    assert tree_problem(sk.parents, sk.num_joints, sk.names) == "", ch.name
    assert (sk.parents < 0).sum() == 1
    assert len(set(sk.names)) == sk.num_joints
    assert all(" " not in n for n in sk.names)


def test_joints_inside_mesh(sample):
  for ch in _all(sample):
    w = P.winding_numbers(P.closed_mesh(ch), ch.skeleton.joints)  # open shells left out
    inside = w > 0.5
    outside = [n for n, ok in zip(ch.skeleton.names, inside) if not ok]
    assert inside.mean() >= 0.95, f"{ch.name}: joints outside the mesh: {outside}"


def test_skin_weights(sample):
  for ch in _all(sample):
    W = ch.rig.weights
    assert W.shape == (len(ch.mesh.vertices), ch.skeleton.num_joints)
    assert np.all(np.isfinite(W)) and W.min() >= 0.0
    np.testing.assert_allclose(W.sum(1), 1.0, atol=1e-9, err_msg=ch.name)
    assert (W > 0).sum(1).max() <= P.ProceduralConfig().max_influences
    # weights blend near joints: some vertices have two or more influences
    if ch.category != "robot":
      assert ((W > 0.05).sum(1) >= 2).mean() > 0.05, ch.name


def test_mesh_closed_and_oriented(sample):
  """The closed shells are closed; the open ones (clothes) are flagged in meta["shells"]."""
  for ch in _all(sample):
    f = P.closed_mesh(ch).faces
    assert P._open_edges(f) == 0, f"{ch.name}: edges not shared by exactly two faces"
    assert P._signed_volume(ch.mesh.vertices, f) > 0, ch.name
    assert 2000 <= len(ch.mesh.faces) <= 20000, (ch.name, len(ch.mesh.faces))
    assert ch.meta["open_shells"] == sum(not sh["closed"] for sh in ch.meta["shells"])
    for sh in ch.meta["shells"]:
      s0, n = sh["faces"]
      assert (P._open_edges(ch.mesh.faces[s0:s0 + n]) > 0) == (not sh["closed"]), (ch.name, sh)
  robots = [ch for ch in _all(sample) if ch.category == "robot"]
  assert all(ch.meta["num_components"] > 5 for ch in robots)  # rigid parts, separate pieces


def test_upright_on_the_ground_facing_z(sample):
  for ch in _all(sample):
    v, sk = ch.mesh.vertices, ch.skeleton
    ext = float(np.ptp(v, axis=0).max())
    assert abs(v[:, 1].min()) < 1e-9, ch.name                 # standing on y = 0
    assert abs(v[:, 2].min() + v[:, 2].max()) < 1e-6 * ext     # z extent centred
    assert sk.joints[:, 1].min() > -0.01 * ext, ch.name
    assert sk.joints[sk.root, 1] > 0.0
    fw = ch.meta["forward"]
    if fw is not None:                                          # the front is at +z
      back, front = sk.joints[sk.index(fw[0])], sk.joints[sk.index(fw[1])]
      assert front[2] > back[2] + 0.01 * ext, (ch.name, fw)
    if ch.category in ("humanoid", "biped", "blob"):            # upright: taller than deep
      assert np.ptp(v[:, 1]) > np.ptp(v[:, 2])


def test_bilateral_symmetry(sample):
  import trimesh

  for ch in _all(sample):
    sk, v = ch.skeleton, ch.mesh.vertices
    ext = float(np.ptp(v, axis=0).max())
    idx = {n: i for i, n in enumerate(sk.names)}
    pairs = 0
    for n, i in idx.items():
      if n in ch.meta["asymmetric_joints"]:  # a prop's joint has no mirror
        continue
      if n.endswith((".L", ".R")):
        other = n[:-2] + (".R" if n.endswith(".L") else ".L")
        assert other in idx, f"{ch.name}: {n} has no mirror joint"
        mirrored = sk.joints[idx[other]] * (-1.0, 1.0, 1.0)
        assert np.linalg.norm(sk.joints[i] - mirrored) < 0.03 * ext, (ch.name, n)
        if n.endswith(".L"):
          pairs += 1
          assert sk.joints[i, 0] > -0.01 * ext, (ch.name, n)    # the left side is +x
      else:
        assert abs(sk.joints[i, 0]) < 1e-9 * ext, (ch.name, n)  # centre joints on x = 0
    if ch.category not in ("blob", "snake", "fish"):  # these may have no paired joints
      assert pairs >= 2, ch.name
    # the mirrored surface lies on the surface, up to the asymmetries
    mesh = trimesh.Trimesh(v, ch.mesh.faces, process=False)
    sym = np.ones(len(v), bool)  # props are held in one hand: the rest is symmetric
    for sh in ch.meta["shells"]:
      if sh["kind"] == "prop":
        sym[sh["vertices"][0]:sum(sh["vertices"])] = False
    vs = v[sym]
    probe = vs[:: max(1, len(vs) // 1500)] * (-1.0, 1.0, 1.0)
    _, d, _ = trimesh.proximity.closest_point(mesh, probe)
    assert d.mean() < 0.008 * ext, f"{ch.name}: mesh not mirror-symmetric ({d.mean() / ext:.4f})"
    assert np.percentile(d, 99) < 0.04 * ext, ch.name
    assert d.max() > 1e-6 * ext  # ... but not exactly (small asymmetries)


def test_lbs_deformation_is_smooth(sample):
  """Rotating a joint by linear blend skinning moves its part and stretches no edge wildly."""
  for c in ("humanoid", "quadruped", "fish"):
    ch = sample[(c, 0)]
    sk, v, f, W = ch.skeleton, ch.mesh.vertices, ch.mesh.faces, ch.rig.weights
    kids = np.bincount(sk.parents[sk.parents >= 0], minlength=sk.num_joints)
    # the joint with the most weighted vertices below the root that has children
    cand = [j for j in range(sk.num_joints) if kids[j] and j != sk.root]
    j = max(cand, key=lambda j: W[:, j].sum())
    desc = {j}
    for k in sk.depth_first_order():
      if sk.parents[k] in desc:
        desc.add(int(k))
    a = np.radians(40.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    w = W[:, sorted(desc)].sum(1, keepdims=True)
    moved = (v - sk.joints[j]) @ R.T + sk.joints[j]
    out = w * moved + (1 - w) * v
    e0 = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
    e1 = np.linalg.norm(out[f[:, 0]] - out[f[:, 1]], axis=1)
    assert np.max(np.linalg.norm(out - v, axis=1)) > 0.01 * ch.meta["extent"]
    assert np.percentile(e1 / e0, 99.9) < 3.0, ch.name


def test_deterministic_and_byte_identical(tmp_path):
  for c in ("humanoid", "robot"):
    a = P.generate(7, category=c)
    b = P.generate(7, category=c)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    np.testing.assert_array_equal(a.rig.weights, b.rig.weights)
    pa = P.write_character(a, tmp_path / "a")
    pb = P.write_character(b, tmp_path / "b")
    assert [p.name for p in pa] == [f"{a.name}.obj", f"{a.name}_rig.txt", f"{a.name}.json"]
    for x, y in zip(pa, pb):
      assert x.read_bytes() == y.read_bytes(), x.name


def test_unique_rows_is_numpys_row_unique():
  from jaxskel.data.procedural.remesh import _unique_rows

  rng = np.random.default_rng(0)
  for dtype in (np.int64, np.int32, np.uint32):
    for cols in (2, 3):
      a = rng.integers(0, 40, size=(3000, cols)).astype(dtype)
      for inverse in (False, True):
        for counts in (False, True):
          got = _unique_rows(a, return_inverse=inverse, return_counts=counts)
          want = np.unique(a, axis=0, return_inverse=inverse, return_counts=counts)
          got, want = (x if isinstance(x, tuple) else (x,) for x in (got, want))
          assert len(got) == len(want)
          for g, w in zip(got, want):
            assert g.dtype == w.dtype and np.array_equal(g.reshape(-1), w.reshape(-1))
  big = np.array([[2 ** 40, 1], [0, 2 ** 40], [2 ** 40, 1]], np.int64)  # keys would overflow
  assert np.array_equal(_unique_rows(big), np.unique(big, axis=0))


def test_different_seeds_differ(sample):
  for c in P.CATEGORIES:
    a, b = sample[(c, 0)], sample[(c, 1)]
    same = (a.skeleton.num_joints == b.skeleton.num_joints and
            np.allclose(a.skeleton.joints, b.skeleton.joints))
    assert not same, c
    assert len(a.mesh.vertices) != len(b.mesh.vertices) or not np.allclose(
        a.mesh.vertices, b.mesh.vertices)


def test_joint_counts_and_fine_parts_vary():
  for c in P.CATEGORIES:
    counts = {P.sample_skeleton(s, category=c).num_joints for s in range(10)}
    assert len(counts) >= (2 if c == "blob" else 3), (c, counts)
  names = [set(P.sample_skeleton(s, category="humanoid").names) for s in range(12)]
  with_fingers = sum("index1.L" in n for n in names)
  assert 0 < with_fingers < len(names)                    # fingers rigged in some only
  blob = [P.sample_skeleton(s, category="blob").num_joints for s in range(12)]
  assert min(blob) >= 2 and max(blob) <= 5


def test_skeleton_sample_matches_generate(sample):
  ch = sample[("bird", 1)]
  sk = P.sample_skeleton(1, category="bird")
  assert sk.names == ch.skeleton.names
  np.testing.assert_array_equal(sk.parents, ch.skeleton.parents)


def test_files_round_trip(tmp_path, sample):
  ch = sample[("quadruped", 0)]
  obj, rig, meta = P.write_character(ch, tmp_path)
  mesh = load_mesh(obj)
  assert len(mesh.vertices) == len(ch.mesh.vertices) and len(mesh.faces) == len(ch.mesh.faces)
  r = read_rig_info(rig, num_vertices=len(mesh.vertices))
  order = [r.skeleton.index(n) for n in ch.skeleton.names]  # rig_info lists depth-first
  assert sorted(r.skeleton.names) == sorted(ch.skeleton.names)
  np.testing.assert_allclose(r.skeleton.joints[order], ch.skeleton.joints, atol=1e-6)
  parents = [r.skeleton.names[p] if p >= 0 else None for p in r.skeleton.parents[order]]
  assert parents == [ch.skeleton.names[p] if p >= 0 else None for p in ch.skeleton.parents]
  np.testing.assert_allclose(r.weights[:, order], ch.rig.weights, atol=1e-5)
  m = json.loads(meta.read_text())
  assert m["category"] == "quadruped" and m["seed"] == 0
  assert m["generator_version"] == P.GENERATOR_VERSION


def test_generate_many_resumes(tmp_path, monkeypatch):
  cfg = P.ProceduralConfig(faces=(1500, 2000))
  paths = P.generate_many(3, 5, category="robot", out_dir=tmp_path, cfg=cfg)
  assert len(paths) == 9 and all(p.is_file() for p in paths)
  assert [p.name for p in paths[::3]] == [f"robot_{P.derive_seed(5, i):06d}.obj"
                                          for i in range(3)]
  first = {p: p.read_bytes() for p in paths}
  paths[4].unlink()  # interrupt: character 1 lost its rig file
  from jaxskel.data.procedural import generator  # where generate_many looks generate up

  made = []
  real = P.generate
  monkeypatch.setattr(generator, "generate", lambda *a, **k: made.append(a) or real(*a, **k))
  again = P.generate_many(3, 5, category="robot", out_dir=tmp_path, cfg=cfg)
  assert again == paths and len(made) == 1
  assert all(p.read_bytes() == first[p] for p in paths)
  assert not list(tmp_path.glob(".*partial*"))


def test_category_from_seed():
  cats = [P.pick_category(s) for s in range(60)]
  assert len(set(cats)) >= 7
  assert P.character_name(3) == f"{P.pick_category(3)}_000003"
  assert P.sample_skeleton(3).names == P.sample_skeleton(3, category=P.pick_category(3)).names


def test_uniform_remeshing_has_no_joint_density_cue():
  from scipy.spatial import cKDTree

  ratios = {}
  for mode in ("adaptive", "uniform"):
    ch = P.generate(2, category="humanoid", cfg=P.ProceduralConfig(remesh=mode))
    v, f, sk = ch.mesh.vertices, ch.mesh.faces, ch.skeleton
    f = f[:min([s["faces"][0] for s in ch.meta["shells"]] + [len(f)])]  # the remeshed body
    kids = np.zeros(sk.num_joints, bool)
    kids[sk.parents[sk.parents >= 0]] = True
    e = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
    d, _ = cKDTree(sk.joints[kids]).query((v[f[:, 0]] + v[f[:, 1]]) / 2)
    ext = ch.meta["extent"]
    ratios[mode] = np.median(e[d < 0.03 * ext]) / np.median(e[d > 0.08 * ext])
    assert ch.meta["remesh"] == mode
  assert ratios["adaptive"] < 0.85 * ratios["uniform"], ratios


def test_bad_arguments():
  with pytest.raises(InputError, match="unknown category"):
    P.generate(0, category="dragon")
  with pytest.raises(InputError, match="non-negative"):
    P.generate(-1)
  with pytest.raises(InputError, match="remesh"):
    P.ProceduralConfig(remesh="quads")
  with pytest.raises(InputError):
    P.ProceduralConfig(faces=(5000, 100))


def test_render_gallery(tmp_path, sample):
  from matplotlib.figure import Figure

  from jaxskel import render

  out = tmp_path / "g.png"
  render.gallery([sample[("humanoid", 0)], sample[("fish", 0)]], out, columns=2, dpi=40,
                 title="test")
  data = out.read_bytes()
  assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
  fig = Figure()
  ax = fig.add_subplot()
  ch = sample[("robot", 0)]
  render.draw_rig(ax, ch.mesh, ch.skeleton, view="side", weights=ch.rig.weights)
  render.draw_rig(ax, ch.mesh, None, view=(20.0, 10.0))
  # the front view looks along -z: +x (the character's left) is on the picture's right
  R = render.view_matrix("front")
  np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(R @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-12)


# ================================================================ game-character traits


TRAIT_CFG = P.ProceduralConfig(faces=(2000, 3000), resolution=96)


def _first(category: str, want, start: int = 0) -> int:
  """The first seed whose traits satisfy `want`."""
  for s in range(start, start + 400):
    if want(P.sample_traits(s, category=category)):
      return s
  raise AssertionError(f"no {category} seed with the trait")


@pytest.fixture(scope="module")
def traited():
  from jaxskel.data.procedural import traits as T

  specs = {
      "chibi": ("humanoid", lambda t: t.get("chibi") and len(t) == 1),
      "floating": ("biped", lambda t: t.get("floating_hands") and t.get("floating_feet")),
      "eyes": ("blob", lambda t: t.get("floating_eyes")),
      "sword_shield": ("humanoid", lambda t: t.get("prop") == "sword_shield"),
      "staff": ("fantasy", lambda t: t.get("prop") == "staff"),
      "robe": ("humanoid", lambda t: t.get("clothes") == "robe"),
      "cape_hood": ("humanoid", lambda t: t.get("clothes") == "cape_hood"),
      "antlers_wings": ("quadruped", lambda t: t.get("antlers") and t.get("wings")),
      "robot_gun": ("robot", lambda t: t.get("prop") == "gun"),
  }
  assert set(T.TRAITS) >= {"chibi", "floating_hands", "prop", "clothes"}
  out = {}
  for key, (cat, want) in specs.items():
    s = _first(cat, want)
    out[key] = P.generate(s, category=cat, cfg=TRAIT_CFG)
  return out


def _labels(ch):
  import scipy.sparse as sp
  from scipy.sparse.csgraph import connected_components

  f, n = ch.mesh.faces, len(ch.mesh.vertices)
  e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
  A = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
  return connected_components(A, directed=False)[1]


def _components_around(ch, point) -> set[int]:
  """The closed components containing `point` (winding number)."""
  from jaxskel.io.meshes import Mesh

  lab = _labels(ch)
  closed = P.closed_mesh(ch)
  flab = lab[closed.faces[:, 0]]
  out = set()
  for c in np.unique(flab):
    w = P.winding_numbers(Mesh(ch.mesh.vertices, closed.faces[flab == c]), point[None])[0]
    if w > 0.5:
      out.add(int(c))
  return out


def test_trait_rates():
  """Each trait at about its rate (binomial, 3 sigma) over 40 seeds; ordinary characters stay
  common."""
  from jaxskel.data.procedural import traits as T

  for cat in ("humanoid", "biped", "quadruped", "blob"):
    traits = [P.sample_traits(s, category=cat) for s in range(40)]
    rates = T.RATES[cat]
    for name in ("chibi", "wings", "antlers", "floating_hands", "floating_eyes", "prop",
                 "clothes"):
      p = rates.get(name, 0.0)
      n = sum(name in t for t in traits)
      if name == "floating_hands":
        p = p * (1 + 0.5 * rates.get("chibi", 0.0))
      assert abs(n - 40 * p) <= 3 * math.sqrt(40 * p * (1 - p)) + 1, (cat, name, n, p)
    assert sum(not t for t in traits) >= 10, cat          # a quarter at least: no trait at all
  for cat in ("bird", "fish", "snake", "insect"):
    assert not any(P.sample_traits(s, category=cat) for s in range(10))


def test_traits_in_metadata_and_skeleton(traited):
  for key, ch in traited.items():
    assert ch.meta["traits"] == P.sample_traits(ch.seed, category=ch.category), key
    assert ch.skeleton.names == P.sample_skeleton(ch.seed, category=ch.category,
                                                  cfg=TRAIT_CFG).names
  names = set(traited["floating"].skeleton.names)
  assert {"hand.L", "hand.R", "foot.L", "foot.R"} <= names
  assert not names & {"elbow.L", "shoulder.L", "knee.L", "hip.L"}  # no arm, no leg


def test_trait_characters_every_joint_inside(traited):
  for key, ch in traited.items():
    w = P.winding_numbers(P.closed_mesh(ch), ch.skeleton.joints)
    bad = [n for n, x in zip(ch.skeleton.names, w) if x <= 0.5]
    assert not bad, (key, bad)


def test_trait_skin_weights_cover_every_shell(traited):
  for key, ch in traited.items():
    W = ch.rig.weights
    assert W.shape == (len(ch.mesh.vertices), ch.skeleton.num_joints)
    assert np.all(np.isfinite(W)) and W.min() >= 0.0
    np.testing.assert_allclose(W.sum(1), 1.0, atol=1e-9, err_msg=key)
    assert (W > 0).sum(1).max() <= TRAIT_CFG.max_influences


def test_chibi_proportions(traited):
  ch = traited["chibi"]
  sk, h = ch.skeleton, ch.meta["height"]
  head = sk.joints[sk.index("head"), 1]
  assert 0.3 <= (h - head) / h <= 0.58, (h - head) / h        # the head: 1/3 to 1/2
  legs = sk.joints[sk.index("hips"), 1] / h
  assert legs < 0.3, legs                                     # stubby legs
  normal = P.generate(_first("humanoid", lambda t: not t), category="humanoid", cfg=TRAIT_CFG)
  nsk, nh = normal.skeleton, normal.meta["height"]
  assert (nh - nsk.joints[nsk.index("head"), 1]) / nh < 0.2


def test_floating_parts_are_separate_components(traited):
  ch = traited["floating"]
  sk = ch.skeleton
  body = _components_around(ch, sk.joints[sk.index("hips")])
  assert body
  for j in ("hand.L", "hand.R", "foot.L", "foot.R"):
    comps = _components_around(ch, sk.joints[sk.index(j)])
    assert comps and not comps & body, j                      # inside its own shell
  eyes = traited["eyes"]
  sh = [s for s in eyes.meta["shells"] if s["kind"] == "eye"]
  assert len(sh) == 1 and sh[0]["pieces"] == 2 and sh[0]["closed"]
  s0, n = sh[0]["vertices"]
  lab = _labels(eyes)
  assert len(set(lab[s0:s0 + n])) == 2                        # two separate shells
  body_faces = eyes.mesh.faces[:sh[0]["faces"][0]]
  from jaxskel.io.meshes import Mesh

  w = P.winding_numbers(Mesh(eyes.mesh.vertices, body_faces), eyes.mesh.vertices[s0:s0 + n])
  assert w.max() < 0.5                                        # in front of the body, not in it


def test_props_overlap_the_hand(traited):
  from jaxskel.io.meshes import Mesh

  for key in ("sword_shield", "staff", "robot_gun"):
    ch = traited[key]
    sk = ch.skeleton
    props = [s for s in ch.meta["shells"] if s["kind"] == "prop"]
    assert props and all(s["closed"] for s in props), key
    body_faces = ch.mesh.faces[:min(s["faces"][0] for s in ch.meta["shells"])]
    hands = {j for j, n in enumerate(sk.names) if n.startswith(("wrist", "hand"))}
    for s in props:
      s0, n = s["vertices"]
      v = ch.mesh.vertices[s0:s0 + n]
      w = P.winding_numbers(Mesh(ch.mesh.vertices, body_faces), v)
      assert (w > 0.5).any(), key                             # part of it inside the hand
      owners = set(np.flatnonzero(ch.rig.weights[s0:s0 + n].sum(0) > 0))
      lineage = hands | {j for j in owners if sk.parents[j] in hands}
      assert owners <= lineage and owners, (key, [sk.names[j] for j in owners])
    assert len(props) == (2 if key == "sword_shield" else 1)


def test_clothes_are_open_shells(traited):
  for key, kinds in (("robe", {"robe"}), ("cape_hood", {"cape", "hood"})):
    ch = traited[key]
    cloth = [s for s in ch.meta["shells"] if not s["closed"]]
    assert {s["kind"] for s in cloth} == kinds, key
    assert ch.meta["open_shells"] == len(kinds)
    assert P._open_edges(ch.mesh.faces) > 0                   # not watertight ...
    assert P._open_edges(P.closed_mesh(ch).faces) == 0        # ... but the body is closed
    sk = ch.skeleton
    for s in cloth:  # skinned to the nearby joints, copied from the body
      s0, n = s["vertices"]
      top = np.argmax(ch.rig.weights[s0:s0 + n], 1)
      names = {sk.names[j] for j in top}
      if s["kind"] == "hood":
        assert any(nm.startswith(("head", "neck", "jaw", "ear", "eye")) for nm in names)
      else:
        assert len(names) >= 2, (key, names)


def test_robot_joints_inside_parts_not_gaps():
  """Robots are separate rigid parts: every joint lies inside one of them."""
  for s in range(12):
    ch = P.generate(s, category="robot", cfg=P.ProceduralConfig(faces=(1500, 2500)))
    w = P.winding_numbers(ch.mesh, ch.skeleton.joints)
    bad = [n for n, x in zip(ch.skeleton.names, w) if x <= 0.5]
    assert not bad, (s, ch.meta["variant"], bad)


def test_blob_extras_are_unrigged_and_every_joint_stays_inside(monkeypatch):
  """Generator 1.2's blob extras (a hat, spikes, cactus arms; `builders.BLOB_EXTRAS`) come at
  about their rates, add no joint (the chain ignores them, as the artists' chains do), reach
  above the top joint (hats, spikes) or out to the sides (cactus arms), and every joint stays
  inside the closed shells; the floor joint `body` sits near the floor."""
  from jaxskel.data.procedural import builders

  traits = [P.sample_traits(s, category="blob") for s in range(60)]
  for name, p in builders.BLOB_EXTRAS.items():
    n = sum(name in t for t in traits)
    assert abs(n - 60 * p) <= 3 * math.sqrt(60 * p * (1 - p)) + 1, (name, n, p)
  chain = {"body", "head", "head2", "head3", "top", "mouth"}
  want = {"hat": lambda t: t.get("hat") == "sombrero" and "spikes" not in t,
          "spikes": lambda t: "spikes" in t and "hat" not in t,
          "cactus_arms": lambda t: t.get("cactus_arms") and len(t) == 1,
          "plain": lambda t: not t}
  chars = {k: P.generate(_first("blob", w), category="blob", cfg=TRAIT_CFG)
           for k, w in want.items()}
  for key, ch in chars.items():
    sk, V = ch.skeleton, ch.mesh.vertices
    assert set(sk.names) <= chain, (key, sk.names)
    w = P.winding_numbers(P.closed_mesh(ch), sk.joints)
    assert np.all(w > 0.5), (key, w)
    h = V[:, 1].max() - V[:, 1].min()
    assert sk.joints[sk.index("body"), 1] - V[:, 1].min() < 0.08 * h, key   # body at the floor
  # the extra stands above the body: the same seed without extras (they draw from their own
  # stream, so nothing else moves) has the same skeleton (in x and y, to the meshing's
  # rounding of the floor: the placement centres the mesh's depth, which a brim moves) and a
  # lower top or narrower sides
  for k, axis in (("hat", 1), ("spikes", 1), ("cactus_arms", 0)):
    monkeypatch.setitem(builders.BLOB_EXTRAS, k, 0.0)
    bare = P.generate(chars[k].meta["seed"], category="blob", cfg=TRAIT_CFG)
    monkeypatch.undo()
    np.testing.assert_allclose(bare.skeleton.joints[:, :2], chars[k].skeleton.joints[:, :2],
                               atol=5e-3)
    if axis == 1:   # hats and spikes raise the top
      gain = chars[k].mesh.vertices[:, 1].max() - bare.mesh.vertices[:, 1].max()
    else:           # cactus arms widen it
      gain = np.ptp(chars[k].mesh.vertices[:, 0]) - np.ptp(bare.mesh.vertices[:, 0])
    assert gain > 0.05 * np.ptp(bare.mesh.vertices[:, 1]), (k, gain)
  # a hat is its own closed shell: components that hold no joint
  hat = chars["hat"]
  lab = _labels(hat)
  holding = set().union(*(_components_around(hat, j) for j in hat.skeleton.joints))
  assert len(set(lab) - holding) >= 2, "brim and crown: separate shells without joints"


ARTIST_CHAINS = ("AnimMonster_Alien", "AnimMonster_Alien_Tall", "AnimMonster_Cyclops",
                 "AnimMonster_Demon", "AnimMonster_Ghost", "AnimMonster_GreenDemon",
                 "AnimMonster_Skull", "AnimMonster_Yeti", "Platformer_Enemy", "Platformer_Skull")


def _height_fractions(joints, names, vertices) -> dict[str, float]:
  lo, h = vertices[:, 1].min(), np.ptp(vertices[:, 1])
  return {n.lower(): float((j[1] - lo) / h) for n, j in zip(names, joints)}


def test_blob_rig_follows_the_artists_chain(train_artist_or_none):
  """Generator 1.3 rigs blobs as train-artist's AnimMonster and Platformer chains are rigged:
  the root `head` with `body` below it at the floor, `head2` → `head3` above, all on the
  axis, and (about half the time) a `mouth` off `body` at the low front.  On plain blobs (no hat
  or spikes, which add height) each joint's height, as a fraction of the mesh's, lies in the
  range the artists' ten characters span (read from ../shared where it is there, else the
  ranges measured from them on 2026-12-24), widened by 0.04, and (1.4) the chain is one
  template scaled to the body, as the artists' is: head2 and head3 stand at the artists'
  multiples of the head's height (within 0.1 of their range), with little spread; every
  joint is inside the mesh and carries skin weights.  `blob_rig="floor"` is generator 1.2's
  chain rooted at the floor."""
  if train_artist_or_none is not None:
    spans: dict[str, list[float]] = {}
    for name in ARTIST_CHAINS:
      stem = train_artist_or_none / "converted" / f"quaternius_{name}"
      sk = read_rig_info(f"{stem}_rig.txt").skeleton
      frac = _height_fractions(sk.joints, sk.names, load_mesh(f"{stem}.obj").vertices)
      for k in ("body", "head", "head2", "head3", "mouth"):
        spans.setdefault(k, []).append(frac[k])
      for k in ("head2", "head3"):
        spans.setdefault(k + "/head", []).append(frac[k] / frac["head"])
      assert sk.names[sk.root].lower() == "head"
      assert sk.names[sk.parents[sk.index("Body")]] == "Head"
    ranges = {k: (min(v), max(v)) for k, v in spans.items()}
  else:
    ranges = {"body": (0.003, 0.055), "head": (0.242, 0.362), "head2": (0.489, 0.708),
              "head3": (0.674, 0.969), "mouth": (0.056, 0.15), "head2/head": (1.92, 2.07),
              "head3/head": (2.61, 3.04)}
  parent_of = {"body": "head", "head2": "head", "head3": "head2", "mouth": "body"}
  mouths = 0
  for s in range(40):
    sk = P.sample_skeleton(s, category="blob")
    assert sk.names[sk.root] == "head", sk.names
    assert set(sk.names) in ({"head", "body", "head2", "head3"},
                             {"head", "body", "head2", "head3", "mouth"}), sk.names
    for child, parent in parent_of.items():
      if child in sk.names:
        assert sk.names[sk.parents[sk.index(child)]] == parent
    axis = [sk.index(k) for k in ("head", "body", "head2", "head3")]
    np.testing.assert_allclose(sk.joints[axis][:, [0, 2]], 0.0, atol=1e-12)
    if "mouth" in sk.names:
      mouths += 1
      assert sk.joints[sk.index("mouth"), 2] > 0.05          # towards the front (+z)
  assert 10 <= mouths <= 30, mouths
  checked, ratios = 0, {"head2/head": [], "head3/head": []}
  for s in range(24):
    if set(P.sample_traits(s, category="blob")) & {"hat", "spikes"}:
      continue
    ch = P.generate(s, category="blob", cfg=TRAIT_CFG)
    sk, V = ch.skeleton, ch.mesh.vertices
    frac = _height_fractions(sk.joints, sk.names, V)
    for k, f in frac.items():
      lo, hi = ranges[k]
      assert lo - 0.04 <= f <= hi + 0.04, (s, k, f, ranges[k])
    for k in ratios:
      ratios[k].append(frac[k.split("/")[0]] / frac["head"])
    assert np.all(P.winding_numbers(P.closed_mesh(ch), sk.joints) > 0.5), s
    assert np.all(np.asarray(ch.rig.weights).sum(0) > 0), (s, sk.names)
    checked += 1
    if checked == 6:
      break
  assert checked == 6
  for k, v in ratios.items():
    lo, hi = ranges[k]
    assert lo - 0.1 <= min(v) and max(v) <= hi + 0.1 and np.std(v) < 0.05, (k, v, ranges[k])
  floor = P.sample_skeleton(0, category="blob", cfg=P.ProceduralConfig(blob_rig="floor"))
  assert floor.names[floor.root] == "body" and set(floor.names) <= {"body", "head", "head2",
                                                                     "head3", "top"}
  with pytest.raises(InputError, match="blob_rig"):
    P.ProceduralConfig(blob_rig="random")
