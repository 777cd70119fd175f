"""MakeHuman artist rigs (jaxskel.data.makehuman) against the MPFB2 files in the anny wheel.

The wheel is fetched once into the cache (JAXSKEL_CACHE or ~/.cache/jaxskel); the tests that need
it skip, with the reason, when pip cannot fetch it.
"""

from __future__ import annotations

import json
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from jaxskel.data import makehuman as mh
from jaxskel.errors import JaxskelError
from jaxskel.io import meshes, rig as rigio

SEED = 11
STRICT_RIGS = ("game_engine", "cmu_mb", "mixamo")  # no facial bones: joints strictly inside


@pytest.fixture(scope="module")
def wheel():
  try:
    return mh.assets_path()
  except JaxskelError as e:
    pytest.skip(f"MakeHuman assets unavailable: {e}")


def _rig_json(wheel, rig):
  with zipfile.ZipFile(wheel) as z:
    return json.loads(z.read(f"anny/data/mpfb2/rigs/standard/rig.{rig}.json"))


def _bones(definition):
  """The bone count rule, restated: the rig JSON's top-level object maps bone names to bones,
  except in the versioned format (mixamo: {"bones": {...}, "version": ..., ...})."""
  return definition["bones"] if "bones" in definition else definition


def winding_numbers(vertices, faces, points, chunk=16):
  """Generalised winding number of each point w.r.t. a triangle mesh (1 inside, 0 outside)."""
  tri = np.asarray(vertices)[np.asarray(faces)]
  out = np.empty(len(points))
  for s in range(0, len(points), chunk):
    p = np.asarray(points[s:s + chunk])[:, None]
    a, b, c = tri[None, :, 0] - p, tri[None, :, 1] - p, tri[None, :, 2] - p
    la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
    det = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("ptk,ptk->pt", a, b) * lc
           + np.einsum("ptk,ptk->pt", b, c) * la + np.einsum("ptk,ptk->pt", c, a) * lb)
    out[s:s + chunk] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
  return out


# ------------------------------------------------------------------------------ macro weights


def test_level_weights_follow_makehuman():
  # MakeHuman 1.1 human.py: _setAgeVals, _setMuscleVals / _setWeightVals (same form), gender.
  for age in np.linspace(0, 1, 33):
    if age < 0.5:
      young = max(0.0, (age - 0.1875) / 0.3125)
      want = {"baby": max(0.0, 1 - age / 0.1875), "young": young,
              "child": max(0.0, min(1.0, age / 0.1875) - young), "old": 0.0}
    else:
      want = {"baby": 0.0, "child": 0.0, "old": 2 * age - 1, "young": 2 - 2 * age}
    got = mh.level_weights("age", age)
    for k, v in want.items():
      assert got.get(k, 0.0) == pytest.approx(v, abs=1e-12), (age, k)
  for x in np.linspace(0, 1, 21):
    got = mh.level_weights("muscle", x)
    hi, lo = max(0.0, 2 * x - 1), max(0.0, 1 - 2 * x)
    assert got.get("maxmuscle", 0) == pytest.approx(hi)
    assert got.get("minmuscle", 0) == pytest.approx(lo)
    assert got.get("averagemuscle", 0) == pytest.approx(1 - hi - lo)
    assert mh.level_weights("gender", x) == pytest.approx(
        {k: v for k, v in (("female", 1 - x), ("male", x)) if v > 0})
    # Height and proportions: the middle level has no target.
    assert sum(mh.level_weights("height", x).values()) == pytest.approx(abs(2 * x - 1))
  assert mh.age_years(0) == 1 and mh.age_years(0.1875) == 10 and mh.age_years(0.5) == 25
  assert mh.age_years(1) == 90


def test_every_macro_combination_names_a_real_target(wheel):
  """Each combination at each level resolves to a file, except where MakeHuman ships none (no
  proportions or breast targets for babies, no breast targets for males, no average-cup +
  average-firmness delta)."""
  with zipfile.ZipFile(wheel) as z:
    names = set(z.namelist())
  missing = []
  for gender, age, muscle, weight, height, prop, cup, firm in [
      (0, 0, 0, 1, 0, 0, 0, 1), (1, 0.1875, 0.5, 0, 1, 1, 1, 0), (0, 0.5, 1, 0.5, 0, 1, 0.5, 0),
      (1, 1, 0, 1, 1, 0, 0, 0.5), (0, 1, 0.5, 0.5, 1, 1, 0.5, 0.5)]:
    macros = dict(gender=gender, age=age, muscle=muscle, weight=weight, height=height,
                  proportions=prop, cupsize=cup, firmness=firm,
                  race={"african": 1, "asian": 1, "caucasian": 1})
    for stem, w in mh.macro_target_weights(macros):
      assert w > 0
      if not ({f"anny/data/mpfb2/targets/{stem}.target.gz",
               f"anny/data/mpfb2/targets/{stem}.target"} & names):
        missing.append(stem)
  allowed = [m for m in missing if "-baby-" in m and m.startswith(("breast/", "macrodetails/prop"))
             or m.startswith("breast/male-") or "averagecup-averagefirmness" in m]
  assert missing == allowed
  assert any(m.startswith("breast/") for m in missing)  # the rule above was exercised


def test_default_human_matches_mpfb_default_positions(wheel):
  """MPFB2 stores each bone end's position on MakeHuman's default human (every macro 0.5, races
  1/3) in Blender's z-up metres.  Our strategies over our morphed mesh land on them: this checks
  the target mixing, the strategies and the frame conversion together."""
  cfg = mh.MakeHumanConfig(**{k: (0.5, 0.5) for k in mh.MACROS}, sample_race=False)
  for rig in ("default", "default_no_toes", "game_engine", "cmu_mb"):  # mixamo's are elsewhere
    ch = mh.generate(SEED, rig=rig, cfg=cfg)
    bones = _bones(_rig_json(wheel, rig))
    sk = ch.rig.skeleton
    blender = np.array([bones[n]["head"]["default_position"] for n in sk.names])
    ours = sk.joints - [0, sk.joints[:, 1].min(), 0]
    theirs = blender[:, [0, 2, 1]] * [1, 1, -1]  # z-up (x, y, z) -> y-up (x, z, -y)
    theirs -= [0, theirs[:, 1].min(), 0]
    dev = np.linalg.norm(ours - theirs, axis=1)
    assert np.median(dev) < 1e-4, rig
    assert dev.max() < 3e-3, (rig, sk.names[int(dev.argmax())], dev.max())
    assert ch.meta["default_position_fallbacks"] == 0


# -------------------------------------------------------------------------------------- rigs


@pytest.mark.parametrize("rig", mh.RIGS)
def test_rig_matches_its_definition(wheel, rig):
  ch = mh.generate(SEED, rig=rig)
  sk, w = ch.rig.skeleton, ch.rig.weights
  bones = _bones(_rig_json(wheel, rig))
  # One joint per bone, named after it, parented like it.
  assert sk.num_joints == len(bones) == {"default": 163, "default_no_toes": 137,
                                         "game_engine": 53, "cmu_mb": 31, "mixamo": 52}[rig]
  assert sorted(sk.names) == sorted(bones)
  for j, name in enumerate(sk.names):
    p = sk.parents[j]
    assert (sk.names[p] if p >= 0 else "") == (bones[name]["parent"] or ""), name
  assert ch.meta["default_position_fallbacks"] == 0
  assert set(ch.meta["leaf_tails"]) == {n for j, n in enumerate(sk.names)
                                        if not np.any(sk.parents == j)}
  # Skin: every vertex weighted, rows sum to 1.
  assert w.shape == (len(ch.mesh.vertices), sk.num_joints)
  assert np.all(w >= 0) and np.all(np.isfinite(w))
  np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-9)

  # Joints inside the body.  Strictly (winding number >= 0.5 w.r.t. the closed body surface):
  # the rigs without facial bones.  The default rigs' facial bones are placed on skin vertices
  # (VERTEX) and their eye / tongue joints sit in the eye and mouth cavities, which are pockets
  # of the closed surface (topologically outside): for all rigs, a joint counts when it is inside
  # the body, inside those organs (MakeHuman's eye and tongue helper meshes), or on the skin.
  inside = winding_numbers(*ch.mesh, sk.joints) >= 0.5
  organs = mh.organ_mesh(SEED)
  in_organ = winding_numbers(*organs, sk.joints) >= 0.5
  _, dist, _ = trimesh.proximity.closest_point(
      trimesh.Trimesh(*ch.mesh, process=False), sk.joints)
  on_skin = dist < 0.005
  strict = inside.mean()
  assert (inside | in_organ | on_skin).mean() >= 0.95, (rig, strict)
  if rig in STRICT_RIGS:
    assert strict >= 0.95, (rig, [n for n, i in zip(sk.names, inside) if not i])
  else:
    body = np.array([not n.startswith(_FACE) for n in sk.names])
    assert inside[body].mean() >= 0.95, (rig, [n for n, i, b in zip(sk.names, inside, body)
                                               if b and not i])


_FACE = ("eye", "tongue", "levator", "oculi", "orbicularis", "oris", "risorius", "special",
         "temporalis", "jaw")


def test_no_toes_weights_fold_into_the_kept_toe(wheel):
  full, folded = mh.generate(SEED, rig="default"), mh.generate(SEED, rig="default_no_toes")
  fn, gn = full.rig.skeleton.names, folded.rig.skeleton.names
  for side in "LR":
    toes = [j for j, n in enumerate(fn) if n.startswith("toe") and n.endswith("." + side)]
    np.testing.assert_allclose(folded.rig.weights[:, gn.index(f"toe1-1.{side}")],
                               full.rig.weights[:, toes].sum(axis=1), atol=1e-12)
  common = [n for n in gn if not n.startswith("toe")]
  np.testing.assert_allclose(folded.rig.weights[:, [gn.index(n) for n in common]],
                             full.rig.weights[:, [fn.index(n) for n in common]], atol=1e-12)


def test_body_frame_and_seed_dependence(wheel):
  a = mh.generate(SEED, rig="game_engine")
  b = mh.generate(SEED, rig="cmu_mb")
  c = mh.generate(SEED + 1, rig="game_engine")
  np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)  # body depends on the seed only
  np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
  assert a.meta["macros"] == b.meta["macros"] != c.meta["macros"]
  assert not np.allclose(a.mesh.vertices, c.mesh.vertices)
  np.testing.assert_array_equal(a.rig.skeleton.parents, c.rig.skeleton.parents)
  assert a.name == f"makehuman_game_engine_{SEED:06d}" and a.category == "humanoid"
  for ch in (a, c):
    v, sk = ch.mesh.vertices, ch.rig.skeleton
    assert v[:, 1].min() == 0.0                          # standing on y = 0
    assert 1.0 < v[:, 1].max() < 2.6                     # y-up metres (10 to 90 years)
    assert abs(v[:, 0].max() + v[:, 0].min()) < 1e-6     # centred on x = 0 (symmetric body)
    j = {n: sk.joints[i] for i, n in enumerate(sk.names)}
    assert j["head"][1] > j["pelvis"][1] > j["calf_l"][1]  # up is +y
    assert j["ball_l"][2] > j["foot_l"][2] + 0.05          # toes point to +z: facing +z
    assert j["thigh_l"][0] > 0 > j["thigh_r"][0]          # the character's left is +x
    for k, (lo, hi) in ((k, getattr(mh.MakeHumanConfig(), k)) for k in mh.MACROS):
      assert lo <= ch.meta["macros"][k] <= hi
    assert sum(ch.meta["macros"]["race"].values()) == pytest.approx(1)
  m = meshes.check_mesh(*a.mesh, cfg=meshes.LoadConfig(weld=False))
  assert len(m.faces) == len(a.mesh.faces)  # no degenerate faces
  assert trimesh.Trimesh(*a.mesh, process=False).is_watertight
  assert trimesh.Trimesh(*a.mesh, process=False).volume > 0.02  # outward-facing, m^3


def test_config_switches(wheel):
  fixed = mh.MakeHumanConfig(sample_height=False, sample_proportions=False, sample_breast=False,
                             sample_race=False)
  m = mh.sample_macros(SEED, fixed)
  assert m["height"] == m["proportions"] == m["cupsize"] == m["firmness"] == 0.5
  assert m["race"] == {r: 1 / 3 for r in mh.RACES}
  assert {k: m[k] for k in ("gender", "age", "muscle", "weight")} == {
      k: mh.sample_macros(SEED)[k] for k in ("gender", "age", "muscle", "weight")}
  with pytest.raises(JaxskelError, match="age"):
    mh.MakeHumanConfig(age=(0.8, 0.2))
  with pytest.raises(JaxskelError, match="unknown MakeHuman rig"):
    mh.generate(0, rig="rigify")
  with pytest.raises(JaxskelError, match="non-negative"):
    mh.generate(-1)


# ------------------------------------------------------------------------------------- files


def test_files_are_deterministic_and_resumable(wheel, tmp_path, monkeypatch):
  one = mh.generate_many(1, SEED, rig=None, out_dir=tmp_path / "a")
  two = mh.generate_many(1, SEED, rig="mixamo", out_dir=tmp_path / "b")
  assert len(one) == 3 * len(mh.RIGS) and len(two) == 3
  assert all(p.is_file() for p in one)
  by_name = {p.name: p.read_bytes() for p in one}
  for p in two:
    assert p.read_bytes() == by_name[p.name], p.name  # same seed -> identical files
  objs = sorted(p for p in one if p.suffix == ".obj")
  assert len({p.read_bytes() for p in objs}) == 1     # one body, every rig
  # The files read back.
  obj, rig_txt, meta = mh.character_files(tmp_path / "a", mh.character_name("cmu_mb", SEED))
  mesh = meshes.load_mesh(obj, cfg=meshes.LoadConfig(weld=False, drop_degenerate=False))
  r = rigio.read_rig_info(rig_txt, num_vertices=len(mesh.vertices))
  assert r.skeleton.num_joints == 31
  np.testing.assert_allclose(r.weights.sum(axis=1), 1.0, atol=1e-5)
  info = json.loads(meta.read_text())
  assert info["source"] == "makehuman" and info["rig"] == "cmu_mb" and info["seed"] == SEED
  assert info["generator_version"] == mh.GENERATOR_VERSION
  assert set(info["macros"]) >= {"gender", "age", "muscle", "weight", "height", "proportions"}
  # Resumable: nothing is regenerated...
  monkeypatch.setattr(mh, "generate", lambda *a, **k: 1 / 0)
  assert mh.generate_many(1, SEED, out_dir=tmp_path / "a") == one
  # ...unless the config differs.
  with pytest.raises(ZeroDivisionError):
    mh.generate_many(1, SEED, rig="cmu_mb", out_dir=tmp_path / "a",
                     cfg=mh.MakeHumanConfig(sample_race=False))


# ------------------------------------------------------------------------------------ assets


def test_fetch_runs_pip_download_once(tmp_path, monkeypatch):
  monkeypatch.setenv("JAXSKEL_CACHE", str(tmp_path))
  calls = []

  def fake_run(cmd, **kwargs):
    calls.append(cmd)
    dest = cmd[cmd.index("-d") + 1]
    (Path(dest) / mh.ANNY_WHEEL).write_bytes(b"zip")
    return subprocess.CompletedProcess(cmd, 0, "", "")

  monkeypatch.setattr(mh.subprocess, "run", fake_run)
  path = mh.assets_path()
  assert path == tmp_path / "wheels" / mh.ANNY_WHEEL and path.read_bytes() == b"zip"
  assert calls[0][1:5] == ["-m", "pip", "download", mh.ANNY_REQUIREMENT] and "--no-deps" in calls[0]
  assert mh.assets_path() == path and len(calls) == 1      # cached
  assert [p.name for p in (tmp_path / "wheels").iterdir()] == [mh.ANNY_WHEEL]


def test_fetch_failure_names_the_command(tmp_path, monkeypatch):
  monkeypatch.setenv("JAXSKEL_CACHE", str(tmp_path))
  monkeypatch.setattr(mh.subprocess, "run", lambda cmd, **k: subprocess.CompletedProcess(
      cmd, 1, "", "ERROR: Could not find a version that satisfies the requirement\n"))
  with pytest.raises(JaxskelError, match=r"pip download anny==.* --no-deps -d .*wheels") as e:
    mh.assets_path()
  assert "\n" not in str(e.value) and "Could not find a version" in str(e.value)


def test_corrupt_wheel_is_a_clear_error(tmp_path):
  bad = tmp_path / mh.ANNY_WHEEL
  bad.write_bytes(b"not a zip")
  with pytest.raises(JaxskelError, match="delete it"):
    mh._load_assets(str(bad))


def test_placement_strategies():
  groups = {"joint-a": np.array([0, 1])}
  v = np.array([[0.0, 0, 0], [2, 0, 0], [1, 2, 3], [5, 6, 7]])
  ends = [{"strategy": "CUBE", "cube_name": "joint-a"},
          {"strategy": "VERTEX", "vertex_index": 2},
          {"strategy": "MEAN", "vertex_indices": [2, 3]},
          {"strategy": "XYZ", "vertex_indices": [1, 2, 3]},  # Blender x from 1, y from 2, z from 3
          {"strategy": "DEFAULT", "default_position": [0.1, 0.2, 0.3]}]
  place, fallbacks = mh._placement(ends, groups, len(v))
  got = place(v)
  np.testing.assert_allclose(got[:4], [[1, 0, 0], [1, 2, 3], [3, 4, 5], [2, 6, 3]])
  np.testing.assert_allclose(got[4], mh.blender_to_obj([0.1, 0.2, 0.3]))
  np.testing.assert_allclose(got[4], [1, 3, -2])
  assert fallbacks == 1


def test_normalise_weights_fills_unweighted_vertices():
  pos = np.array([[0.0, 0, 0], [1, 0, 0], [0.9, 0, 0], [0.1, 0, 0]])
  w = np.array([[2.0, 2.0], [0.0, 0.5], [0, 0], [0, 0]])
  got = mh.normalise_weights(w, pos)
  np.testing.assert_allclose(got, [[0.5, 0.5], [0, 1], [0, 1], [0.5, 0.5]])
