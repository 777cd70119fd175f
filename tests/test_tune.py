"""`jaxskel.tune`: every grid point equals a direct prediction with that configuration."""

from __future__ import annotations

import dataclasses
import warnings

import jax
import numpy as np
import pytest

from jaxskel import inference as predict, metrics, model as model_lib, nms, tune
from jaxskel.errors import JaxskelError
from jaxskel.examples import capsule_humanoid

GRID = 24


@pytest.fixture(scope="module")
def tiny_model():
  cfg = model_lib.ModelConfig(grid=GRID, num_modules=1, encoder_features=(4, 6, 8),
                              stem_features=4)
  params, stats = model_lib.init(jax.random.key(1), cfg=cfg)
  return predict.LoadedModel(params, stats, cfg, (0, 1, 2, 3, 4), "test")


def test_grid_points_equal_direct_predictions(tiny_model):
  mesh, ref = capsule_humanoid(sections=8)
  base = predict.PredictConfig(nms=nms.NMSConfig(max_joints=10))
  grid = tune.TuneGrid(sigmas=(3.0, 6.0), thresholds=(0.013, 0.5), controls=(0.02, 0.4),
                       depth_scales=(0.0, 1.0), refines=(False, True))
  rows = tune.tune([("h", mesh, ref)], model=tiny_model, grid=grid, base=base)
  assert len(rows) == grid.size == 32
  assert [tuple(r[k] for k in tune.KEYS) for r in rows[:3]] == [
      (10.0, 0.02, 3.0, 0.013, 0.0, False), (10.0, 0.02, 3.0, 0.013, 0.0, True),
      (10.0, 0.02, 3.0, 0.013, 1.0, False)]
  for r in (rows[0], rows[1], rows[2], rows[-1]):
    cfg = dataclasses.replace(base, nms=dataclasses.replace(
        base.nms, sigma=r["sigma"], threshold=r["threshold"], depth_scale=r["depth_scale"],
        refine=r["refine"]))
    with warnings.catch_warnings():
      warnings.simplefilter("ignore", UserWarning)  # an empty map: a one-joint skeleton
      pred = predict.predict(mesh, model=tiny_model, control=r["control"], cfg=cfg)
    m = metrics.evaluate(pred.skeleton, ref, mesh)
    assert r["joints"] == pred.skeleton.num_joints
    for k in metrics.COLUMNS:
      assert r[k] == pytest.approx(m[k], rel=1e-6, abs=1e-9), k
  best = tune.best_row(rows, metric="cd_joint")
  assert best["cd_joint"] == min(r["cd_joint"] for r in rows)
  assert tune.best_row(rows, metric="mr_ref")["mr_ref"] == max(r["mr_ref"] for r in rows)


def test_a_sigma_threshold_grid_compiles_soft_nms_once(tiny_model, monkeypatch):
  """2 σ × 2 thresholds (× 2 granularities): one soft-NMS compilation for the whole grid (the
  jit under `aot.jit`, with no programs kept on disk)."""
  monkeypatch.setenv("JAXSKEL_EXPORT_CACHE", "0")
  mesh, ref = capsule_humanoid(sections=8)
  grid = tune.TuneGrid(sigmas=(2.5, 5.0), thresholds=(0.05, 0.3), controls=(0.02, 0.4))
  jitted = nms._soft_nms_compiled.jitted
  jitted.clear_cache()
  rows = tune.tune([("h", mesh, ref)], model=tiny_model, grid=grid,
                   base=predict.PredictConfig(nms=nms.NMSConfig(max_joints=6)))
  assert len(rows) == 8
  assert jitted._cache_size() == 1


def test_table_and_bad_grids(tmp_path):
  rows = [{"bandwidth": 10.0, "control": 0.02, "sigma": 4.5, "threshold": 0.013, "joints": 3.0,
           **{k: 1.0 for k in metrics.COLUMNS}, "characters": 1}]
  md = tune.write_table(rows, tmp_path / "t.csv")
  assert (tmp_path / "t.csv").read_text().startswith("bandwidth,control,sigma,threshold")
  assert (tmp_path / "t.md").read_text() == md and "| 4.5 |" in md
  with pytest.raises(JaxskelError, match="granularities"):
    tune.TuneGrid(controls=(1.5,))
  with pytest.raises(JaxskelError, match="no sigmas"):
    tune.TuneGrid(sigmas=())
  with pytest.raises(JaxskelError, match="refines must be true or false"):
    tune.TuneGrid(refines=(0.5,))
  assert tune.TuneGrid(refines=(np.True_, False)).refines == (True, False)
  with pytest.raises(JaxskelError, match="unknown metric"):
    tune.best_row(rows, metric="speed")
  # Eligibility by joint count: the flooding point (4× the references) is passed over.
  grid_rows = [{**rows[0], "sigma": s, "joints": j, "ref_joints": 10.0, "cd_joint": cd}
               for s, j, cd in ((1.0, 40.0, 2.0), (1.5, 12.0, 2.5), (2.0, 8.0, 3.0))]
  assert tune.best_row(grid_rows)["sigma"] == 1.0
  assert tune.best_row(grid_rows, max_joints_ratio=1.25)["sigma"] == 1.5
  assert tune.best_row(grid_rows, max_joints_ratio=1.2)["sigma"] == 1.5
  assert tune.best_row(grid_rows, max_joints_ratio=0.8)["sigma"] == 2.0
  with pytest.raises(JaxskelError, match="no grid point predicts at most 0.5"):
    tune.best_row(grid_rows, max_joints_ratio=0.5)
  with pytest.raises(JaxskelError, match="must be > 0"):
    tune.best_row(grid_rows, max_joints_ratio=float("nan"))


def test_cli_tune_writes_the_table(tiny_model, tmp_path, capsys):
  import shutil
  from pathlib import Path

  from jaxskel import cli

  root = Path(__file__).resolve().parents[1] / "examples"
  data = tmp_path / "data"
  data.mkdir()
  shutil.copy(root / "humanoid.obj", data / "h.obj")
  shutil.copy(root / "humanoid_rig.txt", data / "h_rig.txt")
  model_dir = tmp_path / "model"
  predict.export_model(tiny_model, model_dir, card={})
  out = tmp_path / "tune.csv"
  assert cli.main(["tune", "--data", str(data), "--checkpoint", str(model_dir), "-o", str(out),
                   "--sigmas", "3,5", "--thresholds", "0.013", "--controls", "0.02",
                   "--depth-scales", "0,0.5", "--refines", "no,1"]) == 0
  lines = out.read_text().splitlines()
  assert len(lines) == 9 and lines[0].startswith(
      "bandwidth,control,sigma,threshold,depth_scale,refine,joints")
  assert [line.split(",")[4] for line in lines[1:]] == ["0.0"] * 2 + ["0.5"] * 2 + [
      "0.0"] * 2 + ["0.5"] * 2
  assert [line.split(",")[5] for line in lines[1:]] == ["False", "True"] * 4
  out_text = capsys.readouterr().out
  assert "best cd_joint" in out_text and "the references 1" in out_text
  assert cli.main(["tune", "--data", str(data), "--checkpoint", str(model_dir), "-o", str(out),
                   "--controls", "0.02,2"]) == 2
  assert "granularities" in capsys.readouterr().err
  per = tmp_path / "per.csv"
  assert cli.main(["tune", "--data", str(data), "--checkpoint", str(model_dir), "-o", str(out),
                   "--sigmas", "3,5", "--thresholds", "0.013", "--controls", "0.02",
                   "--per-character", str(per), "--max-joints-ratio", "100"]) == 0
  lines = per.read_text().splitlines()
  assert lines[0].startswith("name,bandwidth,control,sigma,threshold,depth_scale,refine,joints,"
                             "ref_joints,cd_joint") and len(lines) == 3
  assert [line.split(",")[0] for line in lines[1:]] == ["h", "h"]
  assert [line.split(",")[6] for line in lines[1:]] == ["False", "False"]  # the card's (none)
  back = tune.read_per_character(per)
  assert [(r["name"], r["sigma"], r["refine"], r["control"]) for r in back] == [
      ("h", 3.0, False, 0.02), ("h", 5.0, False, 0.02)]
  assert back[0]["cd_joint"] == pytest.approx(float(lines[1].split(",")[9]))
  (tmp_path / "bad.csv").write_text("name,sigma\nh,3\n")
  with pytest.raises(JaxskelError, match="not a per-character row"):
    tune.read_per_character(tmp_path / "bad.csv")
  capsys.readouterr()
  assert cli.main(["tune", "--data", str(data), "--checkpoint", str(model_dir), "-o", str(out),
                   "--sigmas", "3", "--thresholds", "0.013", "--controls", "0.02",
                   "--max-joints-ratio", "0.001"]) == 2
  assert "no grid point predicts at most 0.001" in capsys.readouterr().err
  assert cli.main(["tune", "--data", str(data), "--checkpoint", str(model_dir), "-o", str(out),
                   "--per-character", str(out)]) == 2
  assert "two different outputs" in capsys.readouterr().err
  refined = tmp_path / "refined"  # a card with refine: tune refines unless told otherwise
  predict.export_model(tiny_model, refined, card={"nms": {"refine": True}})
  assert cli.main(["tune", "--data", str(data), "--checkpoint", str(refined), "-o", str(out),
                   "--sigmas", "3", "--thresholds", "0.013", "--controls", "0.02",
                   "--per-character", str(per)]) == 0
  assert [r["refine"] for r in tune.read_per_character(per)] == [True]
  assert cli.main(["tune", "--data", str(data), "--checkpoint", str(model_dir), "-o", str(out),
                   "--refines", "maybe"]) == 2
  assert "expected comma-separated 0/1" in capsys.readouterr().err


def test_per_character_rows_average_to_the_table_and_pair_up(tiny_model):
  """`tune_characters` gives one row per character and grid point; their means are `tune`'s
  rows; `paired` is the mean and standard error of the per-character differences, computed
  here directly, with `better` counting lower distances and higher rates."""
  mesh, ref = capsule_humanoid(sections=8)
  mesh2, ref2 = capsule_humanoid(sections=6)
  mesh3, ref3 = capsule_humanoid(sections=10)
  chars = [("a", mesh, ref), ("b", mesh2, ref2), ("c", mesh3, ref3)]
  base = predict.PredictConfig(nms=nms.NMSConfig(max_joints=12))
  grid = tune.TuneGrid(sigmas=(1.5, 3.0), thresholds=(0.013,), controls=(0.02, 0.4),
                       refines=(False, True))
  per = tune.tune_characters(chars, model=tiny_model, grid=grid, base=base)
  assert len(per) == 3 * grid.size
  assert [r["name"] for r in per[::grid.size]] == ["a", "b", "c"]
  assert {r["ref_joints"] for r in per if r["name"] == "b"} == {ref2.num_joints}
  rows = tune.summarize(per, grid=grid)
  assert rows == tune.tune(chars, model=tiny_model, grid=grid, base=base)
  for row in rows:
    mine = [r for r in per if all(r[k] == row[k] for k in tune.KEYS)]
    assert len(mine) == 3 and row["characters"] == 3
    assert row["cd_joint"] == pytest.approx(np.mean([r["cd_joint"] for r in mine]))
  a, b = {"sigma": 1.5, "control": 0.02, "refine": True}, {"sigma": 3.0, "control": 0.4,
                                                           "refine": False}
  pick = lambda p, m: np.array([next(r[m] for r in per if r["name"] == n and all(
      r[k] == v for k, v in p.items())) for n in "abc"])
  for metric in ("cd_joint", "mr_ref"):
    got = tune.paired(per, a, b, metric=metric)
    d = pick(a, metric) - pick(b, metric)
    assert got["n"] == 3
    assert got["diff"] == pytest.approx(d.mean()) and got["mean_a"] == pytest.approx(
        pick(a, metric).mean())
    assert got["se"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
    assert got["better"] == int(np.sum(d < 0) if metric == "cd_joint" else np.sum(d > 0))
  # Two models on the same characters: `b` from the other's rows.
  shifted = [{**r, "cd_joint": r["cd_joint"] + (1.0 if r["name"] == "a" else 0.5)} for r in per]
  two = tune.paired(per, a, a, other=shifted)
  assert two["diff"] == pytest.approx(-2.0 / 3) and two["better"] == 3
  assert two["se"] == pytest.approx(np.std([-1.0, -0.5, -0.5], ddof=1) / np.sqrt(3))
  with pytest.raises(JaxskelError, match="several grid points"):
    tune.paired(per, {"sigma": 1.5}, b)
  with pytest.raises(JaxskelError, match="no grid key"):
    tune.paired(per, {"nms_sigma": 1.5}, b)
  with pytest.raises(JaxskelError, match="unknown metric"):
    tune.paired(per, a, b, metric="speed")
  with pytest.raises(JaxskelError, match="0 characters"):
    tune.paired(per, {**a, "sigma": 9.0}, b)
