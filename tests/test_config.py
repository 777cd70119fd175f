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
