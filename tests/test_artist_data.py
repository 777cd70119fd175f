"""Issue 14's data and training pieces: coarsened rigs (the granularity signal), the control
encoding, template splits and balanced sampling, joints outside the shape, unweighted
vertices, warm starts and runs carried across machines."""

from __future__ import annotations

import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxskel import augment, config, model, targets, train
from jaxskel.checkpoint import Checkpointer
from jaxskel.data import dataset
from jaxskel.errors import JaxskelError
from jaxskel.io import rig as rig_lib
from jaxskel.io.rig import Skeleton
from tests.test_train import overrides
from tests.train_fixtures import build_tiny

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CPU = os.path.join(ROOT, "experiments", "configs", "cpu.py")


# --------------------------------------------------------------------------- coarsened rigs


def hand_skeleton():
  """root → chest → (arm.L → hand.L → finger.L, arm.R → hand.R → finger.R), chest → neck →
  head.  Bone diameters: body thick, arms medium, hands/fingers thin; the neck bone is thin
  but the head below it is thick (a thin bone with a thick part below it)."""
  names = ("root", "chest", "arm.L", "hand.L", "finger.L", "arm.R", "hand.R", "finger.R",
           "neck", "head")
  parents = [-1, 0, 1, 2, 3, 1, 5, 6, 1, 8]
  joints = np.array([[0, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0], [2.5, 1, 0], [-1, 1, 0],
                     [-2, 1, 0], [-2.5, 1, 0], [0, 1.5, 0], [0, 2, 0.]])
  sk = Skeleton(joints, parents, names)
  per_child = {"chest": 0.5, "arm.L": 0.2, "hand.L": 0.08, "finger.L": 0.03, "arm.R": 0.21,
               "hand.R": 0.07, "finger.R": 0.031, "neck": 0.05, "head": 0.4}
  diam = np.array([[per_child[names[c]]] * 4 for _, c in sk.bones])
  return sk, diam


def test_coarsen_removes_thin_subtrees_only_and_pairs_together():
  sk, diam = hand_skeleton()
  mirror = augment.mirror_pairs(sk)
  seen = {}
  for seed in range(40):
    got = augment.coarsen(sk, diam, np.random.default_rng(seed), mirror=mirror,
                          keep_range=(0.2, 0.9))
    assert got is not None
    keep, tau = got
    kept = {sk.names[k] for k in keep}
    seen[round(tau, 4)] = kept
    assert "root" in kept and "chest" in kept
    assert ("neck" in kept) and ("head" in kept)  # thin neck, thick head below: kept
    for side in ("L", "R"):  # partners go together (their diameters differ slightly)
      assert (f"hand.{side}" in kept) == (f"hand.{'R' if side == 'L' else 'L'}" in kept)
    # removed exactly the subtrees whose every bone is no thicker than tau, a bone being as
    # thin as the thinner of it and its partner's
    def bone(c):
      d = float(np.median(diam[list(sk.bones[:, 1]).index(c)]))
      p = mirror[c]
      return min(d, float(np.median(diam[list(sk.bones[:, 1]).index(p)]))) if p >= 0 else d

    for j, name in enumerate(sk.names[1:], start=1):
      thin = max(bone(c) for c in range(sk.num_joints) if _is_below(sk, c, j))
      ancestors_removed = any(sk.names[a] not in kept for a in _ancestors(sk, j))
      assert (name not in kept) == (ancestors_removed or thin <= tau + 1e-12), (name, tau)
  # several granularities are reachable: fingers only, then hands, then arms
  assert len(seen) >= 3
  sizes = sorted(len(v) for v in seen.values())
  assert sizes[0] < sizes[-1]


def _ancestors(sk, j):
  out, p = [], sk.parents[j]
  while p >= 0:
    out.append(p)
    p = sk.parents[p]
  return out


def _is_below(sk, c, j):
  return c == j or j in _ancestors(sk, c)


def test_coarsen_gives_up_on_tiny_or_uniform_rigs():
  sk = Skeleton(np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0.]]), [-1, 0, 1], ("a", "b", "c"))
  assert augment.coarsen(sk, np.full((2, 4), 0.1), np.random.default_rng(0)) is None


# ------------------------------------------------------------------------ control encoding


def test_control_encoding_is_standardised_log_clipped_and_monotone():
  raw = model.ModelConfig(grid=16)
  assert float(model.encode_control(0.02, cfg=raw)) == pytest.approx(0.02)
  cfg = model.ModelConfig(grid=16, control_encoding="log", control_log_mean=-4.0,
                          control_log_std=0.5, control_clip=3.0)
  g = jnp.asarray([0.0, 1e-3, np.exp(-4.0), np.exp(-3.5), 0.5, 1.0])
  z = np.asarray(model.encode_control(g, cfg=cfg))
  np.testing.assert_allclose(z[2:4], [0.0, 1.0], atol=1e-6)
  assert z[0] == -3.0 and z[-1] == 3.0 and np.all(np.diff(z) >= 0)
  with pytest.raises(ValueError):
    model.ModelConfig(control_encoding="sqrt")


def test_network_output_depends_on_the_encoded_control():
  cfg = model.ModelConfig(grid=16, num_modules=1, stem_features=4, encoder_features=(4, 6, 8),
                          control_encoding="log", control_log_mean=-4.0, control_log_std=1.0)
  params, stats = model.init(jax.random.key(0), cfg=cfg)
  vol = jax.random.normal(jax.random.key(1), (1, 16, 16, 16, 5))
  out = [model.apply(params, stats, vol, jnp.asarray([g]), train=False, rng=None, cfg=cfg)[0]
         for g in (0.005, 0.02, 0.02, 0.2)]
  j = [np.asarray(o[-1][0]) for o in out]
  assert np.array_equal(j[1], j[2])
  assert np.abs(j[0] - j[1]).max() > 1e-4 and np.abs(j[3] - j[1]).max() > 1e-4


# ------------------------------------------------------------- joints outside the mask


def test_snap_to_mask_moves_outside_joints_to_the_nearest_mask_voxel():
  g = 12
  idx = np.stack(np.meshgrid(*[np.arange(g)] * 3, indexing="ij"), -1)
  mask = np.linalg.norm(idx - 5.5, axis=-1) < 3.5
  joints = np.array([[5.6, 5.4, 5.5], [0.2, 5.0, 5.0], [11.4, 11.0, 0.3], [-3.0, 5.0, 5.0]])
  out = targets.outside_mask(joints, mask)
  assert out.tolist() == [False, True, True, True]
  snapped = targets.snap_to_mask(joints, mask)
  np.testing.assert_array_equal(snapped[0], joints[0])
  cells = np.argwhere(mask)
  for j in (1, 2, 3):
    clipped = np.clip(np.rint(joints[j]), 0, g - 1)
    best = np.min(np.linalg.norm(cells - clipped, axis=1))
    assert mask[tuple(snapped[j].astype(int))]
    assert np.linalg.norm(snapped[j] - clipped) == pytest.approx(best)
  with pytest.raises(ValueError):
    targets.TargetConfig(outside="drop")


def test_host_targets_snap_when_asked():
  g = 16
  mask = np.zeros((g,) * 3, bool)
  mask[4:12, 4:12, 4:12] = True
  ex = {"joints": np.array([[8, 8, 8], [8, 8, 1.0]], np.float32), "joint_valid":
        np.array([True, True]), "parents": np.array([-1, 0], np.int32), "mask": mask}
  keep = train._AddTargets(g, targets.TargetConfig(outside="keep"))(ex)
  snap = train._AddTargets(g, targets.TargetConfig(outside="snap"))(ex)
  assert keep["joint_target"][8, 8, 1] == pytest.approx(1.0)
  assert snap["joint_target"][8, 8, 4] == pytest.approx(1.0)
  assert snap["joint_target"][8, 8, 1] == pytest.approx(np.exp(-4.5), rel=1e-4)  # 3 voxels
  np.testing.assert_array_equal(ex["joints"][1], [8, 8, 1])  # the example is not modified


# ------------------------------------------------------------------- unweighted vertices


def test_lbs_keeps_unweighted_vertices_and_normalises_weights():
  v = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
  w = np.array([[0.0, 0.0], [2.0, 0.0], [0.5, 0.5]])
  t = np.stack([np.eye(4), np.eye(4)])
  t[1, :3, 3] = [0, 0, 2.0]
  out = augment.linear_blend_skinning(v, w, t)
  np.testing.assert_allclose(out, [[1, 0, 0], [0, 1, 0], [0, 0, 2.0]])


# --------------------------------------------------------------- templates and sampling


def test_weighted_epoch_follows_the_weights_and_is_seeded():
  w = np.array([0.5, 0.25, 0.125, 0.125])
  e = train.weighted_epoch(np.repeat(w, 25) / 25, seed=3)
  assert len(e) == 100
  counts = np.bincount(e // 25, minlength=4)
  np.testing.assert_array_equal(counts, [50, 25, 12, 13]) if counts[2] == 12 else \
      np.testing.assert_array_equal(counts, [50, 25, 13, 12])
  np.testing.assert_array_equal(e, train.weighted_epoch(np.repeat(w, 25) / 25, seed=3))


class _FakeSource:
  def __init__(self, rows):
    self.index = rows

  def __len__(self):
    return len(self.index)


def test_sampling_weights_balance_templates_and_datasets():
  a = _FakeSource([{"template": "fish"}] * 9 + [{"template": "human"}])
  b = _FakeSource([{"identity": f"p{i}"} for i in range(5)])

  class Both:
    sources = [a, b]

  cfg = train.DataConfig(balance_power=1.0, dir_weights=(3.0, 1.0))
  w = train.sampling_weights(Both, cfg)
  assert w.sum() == pytest.approx(1.0)
  assert w[:10].sum() == pytest.approx(0.75) and w[10:].sum() == pytest.approx(0.25)
  assert w[:9].sum() == pytest.approx(w[9])  # power 1: each template the same share
  half = train.sampling_weights(a, train.DataConfig(balance_power=0.5))
  assert half[9] / half[0] == pytest.approx(3.0)
  assert train.sampling_weights(a, train.DataConfig()) is None
  with pytest.raises(JaxskelError):
    train.sampling_weights(Both, train.DataConfig(dir_weights=(1.0,)))


def test_rig_size_power_draws_coarse_rigs_more_often():
  rows = ([{"template": "blob", "num_joints": 4}] * 2 + [{"template": "human", "num_joints": 50}]
          + [{"template": "robot", "num_joints": 25}])
  w = train.sampling_weights(_FakeSource(rows), train.DataConfig(rig_size_power=1.0))
  assert w.sum() == pytest.approx(1.0)
  assert w[0] == pytest.approx(w[1]) and w[0] / w[2] == pytest.approx(12.5)
  assert w[3] / w[2] == pytest.approx(2.0)
  both = train.sampling_weights(_FakeSource(rows), train.DataConfig(balance_power=1.0,
                                                                   rig_size_power=1.0))
  assert both[0] / both[2] == pytest.approx(12.5 / 2)  # the blob template's two records share
  with pytest.raises(ValueError):
    train.DataConfig(rig_size_power=-1.0)


def test_folder_split_by_template_and_coarse_records(real_dev, tmp_path):
  """Demon and Squidle share one skeleton template (real-dev README): one identity, one
  split.  Built with coarse=1, training characters get coarsened records with fewer joints
  and a granularity of at least their threshold, and the index carries the template."""
  src = tmp_path / "src"
  src.mkdir()
  for name in ("Demon", "Squidle", "Stag"):
    for suffix in (".obj", "_rig.txt"):
      shutil.copy(real_dev / "converted" / f"quaternius_{name}{suffix}", src / f"{name}{suffix}")
  items = dataset.folder_items(src, split_by="template")
  ids = {it.name: it.identity for it in items}
  assert ids["Demon"] == ids["Squidle"] != ids["Stag"]
  items = [dataclasses_replace(it, meta={**it.meta, "split": "train"}) for it in items]
  cfg = dataset.BuildConfig(resolution=24, augment=0, coarse=1)
  dataset.build(items[:1] + items[2:], tmp_path / "ds", cfg=cfg, log=lambda m: None)
  rows = [__import__("json").loads(l) for l in open(tmp_path / "ds" / "index" / "train.jsonl")]
  by = {}
  for r in rows:
    by.setdefault(r["name"], []).append(r)
  for name, rs in by.items():
    orig = [r for r in rs if r["kind"] == "original"][0]
    coarse = [r for r in rs if r["kind"] == "coarse"]
    assert coarse, name
    assert coarse[0]["num_joints"] < orig["num_joints"]
    assert coarse[0]["granularity"] >= orig["granularity"]
    assert all(r["template"] == dataset.template_of(
        rig_lib.read_rig_info(src / f"{name}_rig.txt").skeleton.names) for r in rs)
  from jaxskel.data.reader import SkeletonSource

  source = SkeletonSource(tmp_path / "ds", "train")  # each example says whether it is coarse
  assert [bool(source[i]["coarse"]) for i in range(len(source))] == [
      r["kind"] == "coarse" for r in rows]
  marker = __import__("json").load(open(tmp_path / "ds" / "items" / "Demon.json"))
  rec = marker["records"][1]
  assert rec["granularity"] >= rec["params"]["tau"]


def dataclasses_replace(obj, **kw):
  import dataclasses

  return dataclasses.replace(obj, **kw)


def test_gltf_items_are_recursive_and_split_by_template(real_dev, tmp_path):
  for sub, name in (("a", "Demon"), ("b", "Squidle"), ("b", "Cat")):
    (tmp_path / sub).mkdir(exist_ok=True)
    os.symlink(real_dev / "originals" / f"{name}.glb", tmp_path / sub / f"{name}.glb")
  items = {it.name: it for it in dataset.gltf_items(tmp_path)}
  assert sorted(items) == ["a_Demon", "b_Cat", "b_Squidle"]
  assert items["a_Demon"].identity == items["b_Squidle"].identity != items["b_Cat"].identity
  assert items["a_Demon"].meta["path"] == os.path.join("a", "Demon.glb")


# ------------------------------------------------ warm start, carried runs, time budget


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  return build_tiny(tmp_path_factory.mktemp("data") / "tiny")


def _overrides(data_dir, **extra):
  return overrides(data_dir, **{"train.val_skeletons": 0, **extra})


def _state(workdir, cfg):
  with Checkpointer(os.path.join(workdir, "checkpoints")) as c:
    state, _, step = c.restore(train.abstract_state(cfg=cfg))
  return state, step


def test_stop_resume_from_a_carried_folder_and_warm_start(tiny, tmp_path):
  """(Bit-identical resumption within one workdir is tested in test_train.py.)"""
  quiet = dict(progress=False, log=lambda m: None)
  common = {"train.steps": 3, "train.eval_every": 100, "train.checkpoint_every": 100}
  # A time budget ends the run after its first step, with a checkpoint.
  cut = config.load_config(f"{CPU}:runlocal", _overrides(
      tiny, **common, **{"train.stop_after_minutes": 1e-9}))
  summary = train.fit(cut, str(tmp_path / "a"), **quiet)
  assert summary["final_step"] == 1
  first, step = _state(tmp_path / "a", cut)
  assert step == 1
  # The checkpoints travel (as a folder committed to a repository) and the run goes on on
  # "another machine": a fresh workdir that resumes from them.
  from jaxskel import cli

  assert cli.main(["export-model", str(tmp_path / "a"), "-o", str(tmp_path / "carried"),
                   "--state"]) == 0
  assert sorted(os.listdir(tmp_path / "carried")) == ["1", "metrics.jsonl"]
  # the run's metrics log travels with it, up to the carried step (the report's curve)
  carried_log = train.read_metrics(str(tmp_path / "carried"))
  assert carried_log and carried_log == [r for r in train.read_metrics(str(tmp_path / "a"))
                                         if r["step"] <= 1]
  on = config.load_config(f"{CPU}:runlocal", _overrides(
      tiny, **common, **{"train.resume_from": str(tmp_path / "carried")}))
  summary = train.fit(on, str(tmp_path / "b"), **quiet)
  assert summary["start_step"] == 1 and summary["final_step"] == 3
  got, step = _state(tmp_path / "b", on)
  assert step == 3 and int(got.step) == 3
  assert any(not np.allclose(np.asarray(x), np.asarray(y)) for x, y in zip(
      jax.tree_util.tree_leaves(got.params), jax.tree_util.tree_leaves(first.params)))
  # the carried folder is read, not changed
  assert sorted(os.listdir(tmp_path / "carried")) == ["1", "metrics.jsonl"]
  # A training workdir is taken too (its checkpoints folder), as --checkpoint takes one.
  from_workdir = config.load_config(f"{CPU}:runlocal", _overrides(
      tiny, **common, **{"train.resume_from": str(tmp_path / "a")}))
  summary = train.fit(from_workdir, str(tmp_path / "c"), **quiet)
  assert summary["start_step"] == 1 and summary["final_step"] == 3
  again, _ = _state(tmp_path / "c", from_workdir)
  for x, y in zip(jax.tree_util.tree_leaves(again.params), jax.tree_util.tree_leaves(got.params)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # Warm start: a new run from an exported model starts at its parameters.
  from jaxskel import inference

  exported = tmp_path / "model"
  inference.export_model(inference.load_model(str(tmp_path / "b")), exported, card={})
  warm = config.load_config(f"{CPU}:runlocal", _overrides(
      tiny, **{"train.steps": 1, "optim.lr": 1e-12, "train.eval_every": 100,
               "train.init_from": str(exported)}))
  train.fit(warm, str(tmp_path / "w"), **quiet)
  w, _ = _state(tmp_path / "w", warm)
  for x, y in zip(jax.tree_util.tree_leaves(w.params), jax.tree_util.tree_leaves(got.params)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
  wrong = config.load_config(f"{CPU}:runlocal", _overrides(
      tiny, **{"train.steps": 1, "model.stem_features": 6, "train.init_from": str(exported)}))
  with pytest.raises(JaxskelError, match="do not match"):
    train.fit(wrong, str(tmp_path / "x"), **quiet)
  # init_partial: the arrays that fit are loaded, the others (the stem's) start fresh.
  partial = config.load_config(f"{CPU}:runlocal", _overrides(
      tiny, **{"train.steps": 1, "optim.lr": 1e-12, "train.eval_every": 100,
               "model.stem_features": 6, "train.init_from": str(exported),
               "train.init_partial": True}))
  train.fit(partial, str(tmp_path / "p"), **quiet)
  p, _ = _state(tmp_path / "p", partial)
  from flax import traverse_util

  flat_p, flat_got = (traverse_util.flatten_dict(jax.device_get(x.params)) for x in (p, got))
  same = [k for k in flat_p if k in flat_got and np.shape(flat_p[k]) == np.shape(flat_got[k])]
  other = [k for k in flat_p if k not in same]
  assert same and other
  for k in same:
    np.testing.assert_allclose(np.asarray(flat_p[k]), np.asarray(flat_got[k]), atol=1e-6)


def test_film_conditioning_starts_as_identity_and_learns():
  base = model.ModelConfig(grid=16, num_modules=1, stem_features=4, encoder_features=(4, 6, 8),
                           control_encoding="log", control_log_mean=-4.0)
  film = model.ModelConfig(**{**base.__dict__, "control_film": True})
  p0, s0 = model.init(jax.random.key(0), cfg=base)
  p1, s1 = model.init(jax.random.key(0), cfg=film)
  extra = set(p1["module_0"]) - set(p0["module_0"])
  assert extra == {"film_0", "film_1", "film_2"}
  for k in extra:  # zero-initialised: the FiLM network computes what the plain one does
    p1["module_0"][k] = jax.tree_util.tree_map(jnp.zeros_like, p1["module_0"][k])
  merged = {**p1, "module_0": {**p1["module_0"], **p0["module_0"]}}
  merged = {**p0, **{k: v for k, v in merged.items()}}
  vol = jax.random.normal(jax.random.key(1), (1, 16, 16, 16, 5))
  c = jnp.asarray([0.02])
  a = model.apply(p0, s0, vol, c, train=False, rng=None, cfg=base)[0][-1][0]
  b = model.apply(merged, s1, vol, c, train=False, rng=None, cfg=film)[0][-1][0]
  np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)

  def loss(p):
    out = model.apply(p, s1, vol, c, train=False, rng=None, cfg=film)[0][-1][0]
    return jnp.mean(out ** 2)

  g = jax.grad(loss)(merged)
  assert float(jnp.abs(g["module_0"]["film_2"]["kernel"]).max()) > 0


def test_position_channels_are_the_grid_place_and_mirror_invariant():
  pc = np.asarray(model.position_channels((4, 5, 6)))
  assert pc.shape == (4, 5, 6, 3)
  np.testing.assert_allclose(pc[:, 0, 0, 0], [1, 1 / 3, 1 / 3, 1], atol=1e-6)  # |x|
  np.testing.assert_allclose(pc[0, :, 0, 1], np.linspace(-1, 1, 5), atol=1e-6)  # y
  np.testing.assert_allclose(pc[0, 0, :, 2], np.linspace(-1, 1, 6), atol=1e-6)  # z
  np.testing.assert_array_equal(pc, pc[::-1])  # the x-mirror augmentation leaves them alone


def test_position_input_reaches_the_maps_and_warm_starts_exactly(monkeypatch):
  base = model.ModelConfig(grid=16, num_modules=1, stem_features=4, encoder_features=(4, 6, 8))
  pos = model.ModelConfig(**{**base.__dict__, "position_input": True})
  p0, s0 = model.init(jax.random.key(0), cfg=base)
  p1, s1 = model.init(jax.random.key(1), cfg=pos)
  assert p1["stem_conv"]["Conv_0"]["kernel"].shape == (5, 5, 5, 8, 4)
  # The position channels reach the output: zeroing their weights changes the maps.
  x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 16, 16, 16, 5)), jnp.float32)
  c = jnp.full((1,), 0.02)
  k1 = p1["stem_conv"]["Conv_0"]["kernel"]
  off = {**p1, "stem_conv": {**p1["stem_conv"], "Conv_0": {"kernel": k1.at[..., 5:, :].set(0)}}}
  (j1, _), = model.apply(p1, s1, x, c, train=False, rng=None, cfg=pos)[0]
  (j1off, _), = model.apply(off, s1, x, c, train=False, rng=None, cfg=pos)[0]
  assert float(jnp.max(jnp.abs(j1 - j1off))) > 1e-3
  # The warm start zero-extends the stem: the position model then computes the plain one's
  # function exactly.
  from types import SimpleNamespace

  import jaxskel.inference as inference
  from jaxskel.train import loop

  st = SimpleNamespace(params=p1, batch_stats=s1,
                       replace=lambda **kw: SimpleNamespace(**{"params": p1, "batch_stats": s1,
                                                               **kw}))
  loaded = SimpleNamespace(params=p0, batch_stats=s0, cfg=base, source="plain")
  monkeypatch.setattr(inference, "load_model", lambda path: loaded)
  logs = []
  warm = loop.warm_start(st, "plain", log=logs.append)
  k = np.asarray(warm.params["stem_conv"]["Conv_0"]["kernel"])
  np.testing.assert_array_equal(k[..., :5, :], np.asarray(p0["stem_conv"]["Conv_0"]["kernel"]))
  assert not k[..., 5:, :].any()
  assert "zero-extended" in logs[0] and "stem_conv" in logs[0]
  (a, ab), = model.apply(p0, s0, x, c, train=False, rng=None, cfg=base)[0]
  (b, bb), = model.apply(warm.params, warm.batch_stats, x, c, train=False, rng=None, cfg=pos)[0]
  np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-5)
  np.testing.assert_allclose(np.asarray(bb), np.asarray(ab), atol=1e-5)


def test_grown_modules_start_as_the_loaded_function(monkeypatch):
  """`train.init_grow`: a one-module model (random parameters and batch statistics, so that
  nothing is trivially zero) warm-starts a three-module stack whose last maps equal its own in
  inference mode (the new modules are widened copies with identity projection skips); a
  two-module source is refused in one line, and without `grow` the new modules stay fresh."""
  from types import SimpleNamespace

  import jaxskel.inference as inference
  from jaxskel.errors import JaxskelError
  from jaxskel.train import loop

  one = model.ModelConfig(grid=16, num_modules=1, stem_features=4, encoder_features=(4, 6, 8),
                          position_input=True)
  three = model.ModelConfig(**{**one.__dict__, "num_modules": 3})
  p0, s0 = model.init(jax.random.key(0), cfg=one)
  rng = np.random.default_rng(3)
  jitter = lambda t, lo: jax.tree.map(
      lambda a: np.asarray(a) + rng.uniform(lo, 0.3, size=np.shape(a)).astype(np.float32), t)
  p0, s0 = jitter(p0, -0.3), jitter(s0, 0.05)  # variances stay positive
  p3, s3 = model.init(jax.random.key(1), cfg=three)
  st = SimpleNamespace(params=p3, batch_stats=s3,
                       replace=lambda **kw: SimpleNamespace(**{"params": p3, "batch_stats": s3,
                                                               **kw}))
  loaded = SimpleNamespace(params=p0, batch_stats=s0, cfg=one, source="one")
  monkeypatch.setattr(inference, "load_model", lambda path: loaded)
  logs = []
  warm = loop.warm_start(st, "one", log=logs.append, grow=True)
  assert "copied from module_0" in logs[0]
  x = jnp.asarray(rng.normal(size=(1, 16, 16, 16, 5)), jnp.float32)
  c = jnp.full((1,), 0.02)
  a = model.apply(p0, s0, x, c, train=False, rng=None, cfg=one)[0][-1]
  b = model.apply(warm.params, warm.batch_stats, x, c, train=False, rng=None, cfg=three)[0]
  assert len(b) == 3
  for got, want in zip(b[-1], a):
    # float32 rounding, and the identity skips' norm x / sqrt(1 + eps): relative 1e-4 of logits
    # that the jittered weights make as large as ~40
    scale = float(jnp.max(jnp.abs(want)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-4 * scale)
  fresh = model.apply(p3, s3, x, c, train=False, rng=None, cfg=three)[0][-1]
  assert float(jnp.max(jnp.abs(fresh[0] - a[0]))) > 1e-2  # not equal by construction
  plain = loop.warm_start(st, "one", log=logs.append)  # without grow: new modules stay fresh
  assert "new arrays keep their initial values" in logs[-1] and "copied" not in logs[-1]
  np.testing.assert_array_equal(
      np.asarray(plain.params["module_1"]["ResBlock_0"]["Conv_0"]["kernel"]),
      np.asarray(p3["module_1"]["ResBlock_0"]["Conv_0"]["kernel"]))
  two = model.ModelConfig(**{**one.__dict__, "num_modules": 2})
  loaded2 = SimpleNamespace(params=model.init(jax.random.key(2), cfg=two)[0],
                            batch_stats=model.init(jax.random.key(2), cfg=two)[1], cfg=two,
                            source="two")
  monkeypatch.setattr(inference, "load_model", lambda path: loaded2)
  with pytest.raises(JaxskelError, match="growing starts from a one-module model"):
    loop.warm_start(st, "two", log=logs.append, grow=True)
