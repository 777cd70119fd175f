"""Config loading and dotted overrides: types enforced, unknown keys refused with the valid list."""

from __future__ import annotations

import dataclasses

import pytest

from jaxskel import config
from jaxskel.config import ConfigError


@dataclasses.dataclass(frozen=True)
class Optim:
  lr: float = 1e-4
  weight_decay: float = 0.0
  name: str = "adam"


@dataclasses.dataclass(frozen=True)
class Model:
  widths: tuple[int, int, int] = (16, 24, 36)
  modules: int = 4
  bf16: bool = False
  dims: tuple[int, ...] = (1,)
  tag: str | None = None


@dataclasses.dataclass(frozen=True)
class Exp:
  optim: Optim = Optim()
  model: Model = Model()
  steps: int = 10


def test_overrides_parse_and_type_check():
  cfg = config.apply_overrides(Exp(), ["--cfg.optim.lr=3e-4", "model.widths=(8, 8, 8)",
                                       "--cfg.model.bf16=True", "steps=20", "model.dims=5",
                                       "optim.name=sgd", "model.tag=None", "optim.weight_decay=1"])
  assert cfg.optim.lr == 3e-4 and cfg.model.widths == (8, 8, 8) and cfg.model.bf16 is True
  assert cfg.steps == 20 and cfg.model.dims == (5,) and cfg.optim.name == "sgd"
  assert cfg.model.tag is None and cfg.optim.weight_decay == 1.0
  assert isinstance(cfg.optim.weight_decay, float)
  assert Exp().optim.lr == 1e-4  # frozen: the original is untouched


@pytest.mark.parametrize("override,message", [
    ("optim.lrr=1", "unknown config key 'optim.lrr'; valid keys: model.bf16, model.dims"),
    ("nope=1", "valid keys: "),
    ("steps=ten", "expected an integer"),
    ("steps=1.5", "expected an integer"),
    ("model.bf16=1", "expected True or False"),
    ("model.widths=(1, 2)", "expected 3 values"),
    ("optim=3", "is a section"),
    ("steps.x=3", "is a value, not a section"),
    ("steps", "expected --cfg.KEY=VALUE"),
])
def test_bad_overrides(override, message):
  with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
    config.apply_overrides(Exp(), [override])


def test_flatten_and_round_trip():
  flat = config.flatten(Exp())
  assert flat["model.widths"] == (16, 24, 36) and flat["steps"] == 10
  back = config.from_dict(Exp, config.to_dict(Exp(model=Model(widths=(1, 2, 3)))))
  assert back == Exp(model=Model(widths=(1, 2, 3)))


def test_load_config_and_sweep_from_file(tmp_path):
  path = tmp_path / "exp.py"
  path.write_text(
      "import dataclasses\n"
      "from tests.test_config import Exp, Optim\n"
      "def get_config(arg=None):\n"
      "  cfg = Exp()\n"
      "  if arg == 'runlocal':\n"
      "    cfg = dataclasses.replace(cfg, steps=2)\n"
      "  return cfg\n"
      "def sweep_lr(arg=None):\n"
      "  for lr in (1e-3, 1e-4):\n"
      "    yield {'optim.lr': lr}\n")
  assert config.load_config(f"{path}:runlocal").steps == 2
  assert config.load_config(str(path), ["steps=7"]).steps == 7
  p, arg, points = config.load_sweep(f"{path}:lr@runlocal")
  assert p == str(path) and arg == "runlocal" and points == [{"optim.lr": 1e-3},
                                                             {"optim.lr": 1e-4}]
  with pytest.raises(ConfigError, match="no sweep 'zz'; sweeps defined: lr"):
    config.load_sweep(f"{path}:zz")
  with pytest.raises(ConfigError, match="not found"):
    config.load_config(str(tmp_path / "missing.py"))


@dataclasses.dataclass(frozen=True)
class Paired:
  """Two fields checked against each other, as ExperimentConfig's model.in_channels and
  data.channels."""
  optim: Optim = Optim()
  model: Model = Model()

  def __post_init__(self):
    if self.model.modules != len(self.model.dims) + 3 or self.optim.lr > self.model.modules:
      raise ValueError("modules must be len(dims) + 3 and at least lr")


def test_overrides_are_applied_together():
  """Each dataclass is rebuilt once with all its changes: its cross-field checks see the new
  values together, in whatever order they are given; a later override of one key wins."""
  cfg = config.apply_overrides(Paired(), ["model.dims=(1, 2)", "optim.lr=5", "model.modules=5"])
  assert cfg.model.modules == 5 and cfg.model.dims == (1, 2) and cfg.optim.lr == 5.0
  cfg = config.apply_overrides(Paired(), ["model.modules=9", "model.dims=(1, 2)",
                                          "model.modules=5"])
  assert cfg.model.modules == 5 and cfg.model.dims == (1, 2)
  with pytest.raises(ConfigError, match=r"--cfg.model.dims=\(1, 2\): modules must be"):
    config.apply_overrides(Paired(), ["model.dims=(1, 2)"])
  assert config.apply_overrides(Paired(), []) == Paired()


def test_experiment_configs_import_no_jax():
  """Loading (and checking) every config in experiments/configs imports no jax, flax, optax or
  grain: the config classes live in jaxskel.experiment."""
  import subprocess
  import sys
  from pathlib import Path

  root = Path(__file__).resolve().parents[1]
  script = (
      "import glob, sys\n"
      "sys.path.insert(0, 'experiments/configs')\n"
      "from jaxskel import config\n"
      "for path in sorted(glob.glob('experiments/configs/*.py')):\n"
      "  if path.endswith('__init__.py'):\n"
      "    continue\n"
      "  for arg in ('', ':runlocal'):\n"
      "    config.load_config(path + arg)\n"
      "  for name in ('channels', 'modules', 'control'):\n"
      "    if path.endswith('ablations.py'):\n"
      "      _, arg, points = config.load_sweep(path + ':' + name)\n"
      "      for p in points:\n"
      "        config.load_config(path, [f'--cfg.{k}={v!r}' for k, v in p.items()])\n"
      "heavy = sorted(m for m in sys.modules if m.split('.')[0] in {'jax', 'flax', 'optax',\n"
      "                                                                'grain'})\n"
      "assert not heavy, heavy[:5]\n")
  subprocess.run([sys.executable, "-c", script], check=True, cwd=root, timeout=300)


def test_experiment_config_refuses_in_channels_that_differ_from_the_channels():
  """No silent rewrite: model.in_channels must equal the number of data.channels; a channel
  ablation sets both in one command."""
  from jaxskel import experiment

  with pytest.raises(ValueError, match=r"model.in_channels 5 differs from the 1 data.channels "
                     r"\(0,\): set model.in_channels=1 too"):
    experiment.ExperimentConfig(data=experiment.DataConfig(channels=(0,)))
  with pytest.raises(ConfigError, match="in_channels=2 too"):
    config.apply_overrides(experiment.ExperimentConfig(), ["data.channels=(0, 3)"])
  cfg = config.apply_overrides(experiment.ExperimentConfig(),
                               ["data.channels=(0, 3)", "model.in_channels=2"])
  assert cfg.model.in_channels == 2 and cfg.data.channels == (0, 3)
