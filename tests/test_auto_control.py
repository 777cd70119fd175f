"""The ``auto`` granularity (issue 14): a learned control map that asks the network for the rig
its training data gives a shape, taught by showing training examples without their
granularity (``train.auto_control_prob``); the API, the CLI and `tune` take ``"auto"``."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxskel import cli, config, model, postprocess, train, tune
from jaxskel import inference as predict
from jaxskel.errors import JaxskelError
from jaxskel.train import step as step_lib
from tests.test_artist_data import _overrides, _state
from tests.train_fixtures import build_tiny

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CPU = os.path.join(ROOT, "experiments", "configs", "cpu.py")
CFG = model.ModelConfig(grid=16, num_modules=1, stem_features=4, encoder_features=(4, 6, 8),
                        control_encoding="log", control_log_mean=-3.45, control_log_std=1.25,
                        control_auto=True)


def _joint_maps(params, stats, vol, controls, cfg=CFG):
  out, _ = model.apply(params, stats, jnp.repeat(vol, len(controls), 0),
                       jnp.asarray(controls, jnp.float32), train=False, rng=None, cfg=cfg)
  return np.asarray(out[-1][0])


@pytest.mark.parametrize("control", ["dense", "tile"])
def test_auto_starts_as_the_reference_granularity_and_is_per_example(control):
  cfg = model.ModelConfig(**{**CFG.__dict__, "control": control})
  params, stats = model.init(jax.random.key(0), cfg=cfg)
  assert np.all(np.asarray(params["module_0"]["control_auto"]) == 0)
  vol = jax.random.normal(jax.random.key(1), (1, 16, 16, 16, 5))
  j = _joint_maps(params, stats, vol, [-1.0, cfg.control_auto_ref, 0.2], cfg)
  np.testing.assert_array_equal(j[0], j[1])  # zero offset: auto is the reference value
  assert np.abs(j[2] - j[1]).max() > 1e-4
  # a learned offset moves auto, and only the examples that ask for it
  params["module_0"]["control_auto"] = params["module_0"]["control_auto"] + 0.5
  k = _joint_maps(params, stats, vol, [-1.0, cfg.control_auto_ref, 0.2], cfg)
  assert np.abs(k[0] - j[0]).max() > 1e-4
  np.testing.assert_array_equal(k[1], j[1])
  np.testing.assert_array_equal(k[2], j[2])


def test_the_plain_model_has_no_auto_parameters():
  plain = model.ModelConfig(**{**CFG.__dict__, "control_auto": False})
  params, _ = model.init(jax.random.key(0), cfg=plain)
  assert "control_auto" not in params["module_0"]
  with pytest.raises(ValueError, match="control_auto"):
    model.ModelConfig(**{**CFG.__dict__, "control_film": True})


def test_auto_controls_never_hide_a_coarsened_copys_granularity():
  g = jnp.linspace(0.01, 0.2, 4000)
  coarse = jnp.arange(4000) % 3 == 0
  key = jax.random.key(5)
  np.testing.assert_array_equal(step_lib.auto_controls(g, coarse, key, p=0.0), g)
  allof = np.asarray(step_lib.auto_controls(g, coarse, key, p=1.0))
  np.testing.assert_array_equal(allof[np.asarray(coarse)], np.asarray(g)[np.asarray(coarse)])
  assert np.all(allof[~np.asarray(coarse)] == -1.0)
  half = np.asarray(step_lib.auto_controls(g, coarse, key, p=0.5))
  hidden = half[~np.asarray(coarse)] == -1.0
  assert 0.45 < hidden.mean() < 0.55  # ~2,667 draws: 5 standard deviations is ±0.05
  assert np.all(half[coarse] == np.asarray(g)[np.asarray(coarse)])
  again = np.asarray(step_lib.auto_controls(g, coarse, key, p=0.5))
  np.testing.assert_array_equal(half, again)  # a pure function of the key


def test_check_control_takes_numbers_and_auto_only():
  assert postprocess.check_control("auto") == "auto" == postprocess.check_control(" AUTO ")
  assert postprocess.check_control("0.05") == 0.05 == postprocess.check_control(0.05)
  assert postprocess.control_input("auto") == -1.0 and postprocess.control_input(0.3) == 0.3
  assert postprocess.format_control(0.02) == "0.02" and postprocess.format_control("auto") == "auto"
  for bad in (-0.1, 1.5, "fine", None, float("nan")):
    with pytest.raises(JaxskelError):
      postprocess.check_control(bad)
  assert tune.TuneGrid(controls=("auto", 0.02)).controls == ("auto", 0.02)
  with pytest.raises(JaxskelError, match="auto"):
    tune.TuneGrid(controls=("often",))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  return build_tiny(tmp_path_factory.mktemp("data") / "tiny")


def test_training_teaches_auto_and_the_model_predicts_with_it(tiny, tmp_path, capsys):
  """Examples shown without their granularity train the offset (it leaves zero); the trained
  model predicts with ``"auto"``, by the API and the CLI, and a model without it refuses."""
  quiet = dict(progress=False, log=lambda m: None)
  common = {"train.steps": 2, "train.eval_every": 100, "train.checkpoint_every": 100,
            "model.control_auto": True, "train.auto_control_prob": 1.0}
  cfg = config.load_config(f"{CPU}:runlocal", _overrides(tiny, **common))
  train.fit(cfg, str(tmp_path / "a"), **quiet)
  state, _ = _state(tmp_path / "a", cfg)
  assert float(jnp.abs(state.params["module_0"]["control_auto"]).max()) > 0
  with pytest.raises(config.ConfigError, match="needs model.control_auto"):
    config.load_config(f"{CPU}:runlocal", _overrides(tiny, **{"train.auto_control_prob": 0.5,
                                                             "model.control_auto": False}))

  from jaxskel.examples import capsule_humanoid

  mesh, _ = capsule_humanoid(sections=8)
  loaded = predict.load_model(str(tmp_path / "a"))
  assert loaded.cfg.control_auto
  pred = predict.predict(mesh, model=loaded, control="auto")
  assert pred.control == "auto" and pred.skeleton.num_joints >= 1
  again = predict.predict(mesh, model=loaded, control=0.05, reuse=pred)
  assert again.control == 0.05
  obj = tmp_path / "h.obj"
  from jaxskel.io.meshes import format_obj

  obj.write_text(format_obj(mesh.vertices, mesh.faces))
  out = tmp_path / "h.json"
  assert cli.main(["predict", str(obj), "-o", str(out), "--checkpoint", str(tmp_path / "a"),
                   "--control", "auto"]) == 0
  assert "(granularity auto" in capsys.readouterr().out and out.exists()
  # a card may make auto the default
  predict.export_model(loaded, tmp_path / "m", card={"default_control": "auto"})
  carded = predict.load_model(tmp_path / "m")
  assert predict.model_config(carded).control == "auto"
  assert predict.predict(mesh, model=carded).control == "auto"

  plain = predict.LoadedModel(loaded.params, loaded.batch_stats,
                              model.ModelConfig(**{**loaded.cfg.__dict__, "control_auto": False}),
                              loaded.channels, "plain")
  with pytest.raises(JaxskelError, match="trained without it"):
    predict.predict(mesh, model=plain, control="auto")
  assert cli.main(["predict", str(obj), "-o", str(tmp_path / "x.json"), "--checkpoint",
                   str(tmp_path / "a"), "--control", "coarse"]) == 2
  assert "auto" in capsys.readouterr().err
  assert not (tmp_path / "x.json").exists()
