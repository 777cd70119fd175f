"""Inference: exported-model round trip, the encoder cache for new granularities, the empty-map
fallback, and `jaxskel predict` writing every output format."""

from __future__ import annotations

import json
import os
import warnings

import jax
import numpy as np
import pytest

import jaxskel as jsk
from jaxskel import cli, features, inference as predict, model as model_lib, nms
from jaxskel.errors import JaxskelError
from jaxskel.examples import capsule_humanoid

GRID = 24
CFG = model_lib.ModelConfig(grid=GRID, num_modules=2, encoder_features=(4, 6, 8), stem_features=4)
FAST = predict.PredictConfig(nms=nms.NMSConfig(max_joints=12))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
  params, stats = model_lib.init(jax.random.key(3), cfg=CFG)
  # Batch statistics away from (0, 1) so that a wrong load would show.
  stats = jax.tree_util.tree_map(lambda x: x + 0.1, stats)
  m = predict.LoadedModel(params, stats, CFG, (0, 1, 2, 3, 4), "test")
  out = tmp_path_factory.mktemp("model") / "m"
  predict.export_model(m, out, card={"trained_on": "nothing (random weights)"})
  return m, str(out)


@pytest.fixture(scope="module")
def humanoid():
  mesh, _ = capsule_humanoid(sections=8)
  volume = features.extract(mesh.vertices, mesh.faces, cfg=features.FeatureConfig(resolution=GRID))
  return mesh, volume


def test_export_round_trip(exported):
  m, path = exported
  loaded = predict.load_model(path)
  assert loaded.cfg == CFG and loaded.channels == (0, 1, 2, 3, 4)
  for a, b in zip(jax.tree_util.tree_leaves((m.params, m.batch_stats)),
                  jax.tree_util.tree_leaves((loaded.params, loaded.batch_stats))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  card = json.load(open(os.path.join(path, "model.json")))["card"]
  assert card["trained_on"].startswith("nothing")


def _same_tree(a, b) -> None:
  assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
  for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
    assert type(x) is type(y) and x.dtype == y.dtype and x.shape == y.shape
    assert x.tobytes() == y.tobytes()


@pytest.mark.parametrize("which", ["exported", "shipped"])
def test_parameters_read_without_orbax_are_orbax_s_bit_for_bit(exported, which, tmp_path):
  import orbax.checkpoint as ocp

  from jaxskel import checkpoint

  path = exported[1] if which == "exported" else predict.default_model_path()
  assert path is not None, "the repository ships jaxskel/assets/default_model"
  params = os.path.abspath(os.path.join(path, "params"))
  fast = checkpoint._read_saved_arrays(params)
  assert fast is not None
  with ocp.StandardCheckpointer() as c:
    _same_tree(fast, c.restore(params))
  _same_tree(fast, checkpoint.load_params(params))
  # A key orbax's dotted paths cannot tell apart is left to orbax.
  odd = tmp_path / "odd"
  checkpoint.save_params(odd, {"a.b": np.arange(3.0, dtype=np.float32)})
  assert checkpoint._read_saved_arrays(str(odd)) is None
  np.testing.assert_array_equal(checkpoint.load_params(odd)["a.b"], np.arange(3.0))


def test_encoder_cache_matches_the_full_forward(exported, humanoid):
  """encode + apply(encoded=) equals apply on the volume, for two granularities."""
  m, _ = exported
  _, volume = humanoid
  x = np.moveaxis(volume.channels, 0, -1)[None].astype(np.float32)
  enc = predict.encode(m, volume)
  for c in (0.02, 0.6):
    full, _ = model_lib.apply(m.params, m.batch_stats, x, np.float32([c]), train=False, rng=None,
                              cfg=CFG)
    jp, bp = predict.probability_maps(m, volume, c, encoded=enc)
    np.testing.assert_allclose(jp, jax.nn.sigmoid(full[-1][0][0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(bp, jax.nn.sigmoid(full[-1][1][0]), rtol=1e-5, atol=1e-6)
  # the granularity changes the maps (the control map joins at the bottleneck)
  a = predict.probability_maps(m, volume, 0.0, encoded=enc)[0]
  b = predict.probability_maps(m, volume, 1.0, encoded=enc)[0]
  assert np.abs(a - b).max() > 1e-4


def test_reuse_gives_the_fresh_result_without_recomputing(exported, humanoid, monkeypatch):
  m, _ = exported
  mesh, volume = humanoid
  first = jsk.predict(mesh, model=m, control=0.02, cfg=FAST, volume=volume)
  fresh = jsk.predict(mesh, model=m, control=0.5, cfg=FAST, volume=volume)
  calls = []
  monkeypatch.setattr(predict, "encode", lambda *a, **k: calls.append(1))
  monkeypatch.setattr(features, "extract", lambda *a, **k: calls.append(2))
  monkeypatch.setattr(predict.symmetry, "detect", lambda *a, **k: calls.append(3))
  again = jsk.predict(mesh, model=m, control=0.5, cfg=FAST, reuse=first)
  assert calls == []  # no features, no encoder, no symmetry search
  assert again.volume is first.volume and again.encoded is first.encoded
  np.testing.assert_allclose(again.joint_prob, fresh.joint_prob, rtol=1e-6, atol=1e-7)
  np.testing.assert_array_equal(again.skeleton.parents, fresh.skeleton.parents)
  np.testing.assert_allclose(again.skeleton.joints, fresh.skeleton.joints, atol=1e-9)


def test_prediction_is_a_tree_in_input_coordinates(exported, humanoid):
  m, _ = exported
  mesh, _ = humanoid
  moved = jsk.Mesh(mesh.vertices * 3.0 + np.array([5.0, -2.0, 1.0]), mesh.faces)
  pred = jsk.predict(moved, model=m, cfg=FAST)
  sk = pred.skeleton
  assert 1 <= len(sk.joints) <= 12 and (sk.parents == -1).sum() == 1
  lo, hi = moved.vertices.min(0), moved.vertices.max(0)
  pad = 0.05 * (hi - lo).max()
  assert np.all(sk.joints >= lo - pad) and np.all(sk.joints <= hi + pad)


def test_empty_joint_map_gives_one_joint_and_a_warning(humanoid):
  _, volume = humanoid
  zeros = np.zeros((GRID,) * 3, np.float32)
  with pytest.warns(UserWarning, match="NMS threshold"):
    sk = predict.skeleton_from_maps(zeros, zeros, volume, centroid_input=np.zeros(3), plane=None)
  assert len(sk.joints) == 1 and sk.parents.tolist() == [-1]


@pytest.mark.parametrize("ext", [".glb", ".json", ".bvh", ".txt"])
def test_cli_predict_writes_every_format(exported, tmp_path, ext, capsys):
  _, path = exported
  mesh, _ = capsule_humanoid(sections=8)
  obj = tmp_path / "h.obj"
  jsk.save_mesh(obj, mesh)
  out = tmp_path / f"h{ext}"
  assert cli.main(["predict", str(obj), "-o", str(out), "--checkpoint", path]) == 0
  assert out.exists() and out.stat().st_size > 0
  sk = jsk.read_skeleton(out) if ext in (".json", ".glb") else None
  if sk is not None:
    assert (sk.parents == -1).sum() == 1
  assert "joints" in capsys.readouterr().out


def test_cli_predict_refuses_an_unknown_format(exported, tmp_path, capsys):
  _, path = exported
  mesh, _ = capsule_humanoid(sections=8)
  obj = tmp_path / "h.obj"
  jsk.save_mesh(obj, mesh)
  assert cli.main(["predict", str(obj), "-o", str(tmp_path / "h.xyz"), "--checkpoint", path]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "unsupported output format" in err[0]
  assert not (tmp_path / "h.xyz").exists()


def test_the_model_card_sets_the_tuned_post_processing(exported, humanoid, tmp_path):
  m, _ = exported
  mesh, volume = humanoid
  out = tmp_path / "tuned"
  predict.export_model(m, out, card={"default_control": 0.3,
                                     "nms": {"sigma": 3.0, "threshold": 0.05}})
  tuned = predict.load_model(out)
  cfg = predict.model_config(tuned)
  assert cfg.control == 0.3 and cfg.nms.sigma == 3.0 and cfg.nms.threshold == 0.05
  assert cfg.nms.max_joints == predict.PredictConfig().nms.max_joints
  assert cfg.nms.depth_scale == 0.0  # a card without one: constant σ
  assert predict.model_config(m) == predict.PredictConfig()  # no card: the paper's values
  predict.export_model(m, tmp_path / "deep", card={"nms": {"sigma": 1.5, "threshold": 0.15,
                                                            "depth_scale": 0.3}})
  assert predict.model_config(predict.load_model(tmp_path / "deep")).nms == nms.NMSConfig(
      sigma=1.5, threshold=0.15, depth_scale=0.3)
  assert not predict.model_config(predict.load_model(tmp_path / "deep")).nms.refine
  # A card's refine is a JSON true (anything else, a string "false" too, keeps voxel centres).
  for value, want in ((True, True), (False, False), ("false", False), (1, False)):
    predict.export_model(m, tmp_path / f"refine-{value}", card={"nms": {"refine": value}})
    assert predict.model_config(predict.load_model(tmp_path / f"refine-{value}")
                                ).nms.refine is want
  pred = jsk.predict(mesh, model=tuned, volume=volume)
  assert pred.control == 0.3
  assert jsk.predict(mesh, model=tuned, control=0.1, reuse=pred).control == 0.1


def test_average_models_is_the_mean_of_every_array(exported, tmp_path, capsys):
  """Checkpoint averaging: every parameter and batch statistic of the mean of three models is
  the NumPy mean of theirs (float32), the mean of one model repeated is that model, and the
  CLI's `export-model --average` writes the same arrays; another config is refused."""
  m, path = exported
  others = []
  for seed in (5, 6):
    p, s = model_lib.init(jax.random.key(seed), cfg=CFG)
    others.append(predict.LoadedModel(p, jax.tree_util.tree_map(lambda x: x * 0.5 + seed, s),
                                      CFG, (0, 1, 2, 3, 4), f"seed {seed}"))
  avg = predict.average_models([m, *others])
  for part in ("params", "batch_stats"):
    trees = [getattr(x, part) for x in (m, *others)]
    for got, *xs in zip(*(jax.tree_util.tree_leaves(t) for t in (getattr(avg, part), *trees))):
      want = (np.asarray(xs[0], np.float64) + np.asarray(xs[1]) + np.asarray(xs[2])) / 3
      np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=1e-7)
      assert np.asarray(got).dtype == np.asarray(xs[0]).dtype
  _same_tree(jax.device_get(predict.average_models([m, m]).params), jax.device_get(m.params))
  assert avg.source == "mean of test, seed 5, seed 6"
  dirs = []
  for i, x in enumerate(others):
    predict.export_model(x, tmp_path / f"o{i}", card={})
    dirs.append(str(tmp_path / f"o{i}"))
  out = tmp_path / "avg"
  assert cli.main(["export-model", path, "--average", ",".join([path, *dirs]), "-o",
                   str(out)]) == 0
  written = predict.load_model(out)
  _same_tree(jax.device_get((written.params, written.batch_stats)),
             jax.device_get((avg.params, avg.batch_stats)))
  capsys.readouterr()
  assert cli.main(["export-model", path, "--average", "12", "-o", str(tmp_path / "x")]) == 2
  assert "at least two" in capsys.readouterr().err
  assert cli.main(["export-model", path, "--average", "1,2", "--step", "2", "-o",
                   str(tmp_path / "x")]) == 2
  assert "--average and --step" in capsys.readouterr().err
  assert not (tmp_path / "x").exists()
  other = model_lib.ModelConfig(grid=GRID, num_modules=1, encoder_features=(4, 6, 8),
                                stem_features=4)
  p1, s1 = model_lib.init(jax.random.key(1), cfg=other)
  with pytest.raises(JaxskelError, match="another config"):
    predict.average_models([m, predict.LoadedModel(p1, s1, other, (0, 1, 2, 3, 4), "one")])
  with pytest.raises(JaxskelError, match="no models"):
    predict.average_models([])
