"""The model that ships inside the package, and the README's main command with it.

The main command is read from README.md (the line under "Set up and run the main job"), run
in-process exactly as written (minus the install), and its GLB is checked by the Khronos
validator and against the example's reference rig."""

from __future__ import annotations

import json
import os
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

import jaxskel as jsk
from jaxskel import cli
from tests.gltf_validator import assert_valid, gltf_validator  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]


def test_the_package_ships_a_model_within_budget():
  path = jsk.default_model_path()
  assert path is not None, "jaxskel/assets/default_model/model.json is missing"
  size = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
  assert size <= 10 * 2**20, f"shipped model is {size / 2**20:.1f} MiB > 10 MiB"
  meta = json.loads((Path(path) / "model.json").read_text())
  card = meta["card"]
  for key in ("trained_on", "training", "machine", "metrics", "default_control", "license"):
    assert key in card, f"data card lacks {key!r}"
  model = jsk.load_model(path)
  assert model.grid == meta["model"]["grid"]
  # parameters and batch statistics only: no optimizer state
  assert not (Path(path) / "opt_state").exists()


def test_the_committed_train_state_is_the_shipped_models_step():
  """`--cfg.train.resume_from=experiments/state/cpu` carries the shipped model's run to a
  fresh machine: the committed state is that step, with the same parameters and statistics
  (and the optimizer state the shipped folder leaves out).  A shipped mean of checkpoints
  (``training.averaged_steps``) carries the last of them: same layout, other values."""
  import jax

  card = json.loads((Path(jsk.default_model_path()) / "model.json").read_text())["card"]
  averaged = card["training"].get("averaged_steps")
  state_dir = ROOT / "experiments" / "state" / "cpu"
  steps = [int(n) for n in os.listdir(state_dir) if n.isdigit()]
  assert steps == [averaged[-1] if averaged else card["training"]["selected_step"]]
  shipped, carried = jsk.load_model(jsk.default_model_path()), jsk.load_model(state_dir)
  assert carried.cfg == shipped.cfg
  differ = []
  for part in ("params", "batch_stats"):
    a, b = getattr(shipped, part), getattr(carried, part)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
      assert np.shape(x) == np.shape(y)
      if averaged:
        differ.append(not np.array_equal(np.asarray(x), np.asarray(y)))
      else:
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  if averaged:
    assert len(averaged) > 1 and sum(differ) > len(differ) // 2
  assert (state_dir / str(steps[0]) / "state").is_dir()


def _main_command() -> list[str]:
  text = (ROOT / "README.md").read_text()
  m = re.search(r"python3 -m pip install -e \. && (jaxskel predict [^\n`]+)", text)
  assert m, "README has no `pip install -e . && jaxskel predict ...` main command"
  return shlex.split(m.group(1))


def test_readme_main_command_writes_a_valid_plausible_rig(tmp_path, monkeypatch,
                                                          gltf_validator, capsys):
  argv = _main_command()
  assert argv[:2] == ["jaxskel", "predict"]
  mesh_arg = argv[2]
  out_name = argv[argv.index("-o") + 1]
  # run from a scratch folder (the output lands there), with the example mesh's absolute path
  argv[2] = str(ROOT / mesh_arg)
  monkeypatch.chdir(tmp_path)
  assert cli.main(argv[1:]) == 0
  out = tmp_path / out_name
  assert out.exists(), f"the main command did not write {out_name}"
  assert out_name in capsys.readouterr().out  # it says where the result is
  assert_valid(gltf_validator(out))
  sk = jsk.read_skeleton(out)
  ref = jsk.read_rig_info(ROOT / mesh_arg.replace(".obj", "_rig.txt")).skeleton
  mesh = jsk.load_mesh(ROOT / mesh_arg)
  m = jsk.evaluate(sk, ref, mesh)
  # A plausible humanoid skeleton: a sensible joint count and joints near the artist's ones
  # (bounds from the measured result, BUILD_NOTES.md "The shipped default model").
  assert 12 <= sk.num_joints <= 80, sk.num_joints
  assert m["cd_joint"] < 5.0 and m["cd_joint2bone"] < 3.5, m  # measured: 2.04 and 1.30 (61 joints)
  lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
  assert np.all(sk.joints >= lo - 0.02 * (hi - lo).max())
  assert np.all(sk.joints <= hi + 0.02 * (hi - lo).max())


# Validation characters the shipped model never trained on: procedural ones (seeds of the
# procedural dataset's validation split, regenerated) and, where ../shared is present, the
# train-artist validation split (rigs of templates held out of training).
GRANULARITY_SEEDS = (0, 128, 137)
ARTIST_VAL = ("quaternius_AnimMonster_Bat", "quaternius_FishPack_Fish3",
              "quaternius_Platformer_Bee", "quaternius_Man_Adventurer")
GRANULARITIES = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0)


def test_the_granularity_input_coarsens_the_skeleton(train_artist_or_none):
  """The control input is alive: on validation characters the mean joint count falls as the
  granularity grows, by at least 2× across [0, 1] (issue 14; the previous model gave the same
  skeleton at every value)."""
  import warnings

  from jaxskel.data import procedural

  model = jsk.load_model(jsk.default_model_path())
  meshes = [procedural.generate(s).mesh for s in GRANULARITY_SEEDS]
  if train_artist_or_none is not None:
    meshes += [jsk.load_mesh(train_artist_or_none / "converted" / f"{n}.obj")
               for n in ARTIST_VAL]
  counts = []
  for mesh in meshes:
    pred, row = None, []
    for g in GRANULARITIES:
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pred = jsk.predict(mesh, model=model, control=g, reuse=pred)
      row.append(pred.skeleton.num_joints)
    counts.append(row)
  mean = np.mean(counts, axis=0)
  assert mean[0] >= 2 * mean[-1], (mean, counts)
  assert np.all(np.diff(mean) <= 1.0), (mean, counts)  # falls (up to one joint of noise)
