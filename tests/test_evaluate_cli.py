"""`jaxskel evaluate` (stored predictions, the geometric baseline, model options) and
`jaxskel data export` (a built dataset's split back to meshes and rigs)."""

from __future__ import annotations

import csv
import json
import os
import types
from pathlib import Path

import numpy as np
import pytest

from jaxskel import cli, metrics
from jaxskel.data import dataset, procedural
from jaxskel.io import export, meshes, rig


@pytest.fixture(scope="module")
def characters(tmp_path_factory) -> Path:
  """Two procedural characters: NAME.obj + NAME_rig.txt (+ NAME.json, their metadata)."""
  out = tmp_path_factory.mktemp("chars")
  procedural.generate_many(2, 0, out_dir=out)
  return out


def names_in(folder: Path) -> list[str]:
  return sorted(p.name[:-4] for p in folder.glob("*.obj"))


def read_csv(path) -> list[dict]:
  with open(path) as f:
    return list(csv.DictReader(f))


def one_error_line(err: str) -> str:
  lines = [ln for ln in err.splitlines() if ln.startswith("jaxskel: error:")]
  assert len(lines) == 1, err
  return lines[0]


def test_reference_skeletons_as_predictions_score_exactly(characters, tmp_path, capsys):
  pred = tmp_path / "pred"
  pred.mkdir()
  for name in names_in(characters):
    export.write_skeleton_json(pred / f"{name}.json",
                               rig.read_rig_info(characters / f"{name}_rig.txt").skeleton)
  out = tmp_path / "ref.csv"
  assert cli.main(["evaluate", "--data", str(characters), "--pred", str(pred), "-o",
                   str(out)]) == 0
  printed = capsys.readouterr().out
  rows = read_csv(out)
  assert list(rows[0]) == ["name", *metrics.COLUMNS]
  assert [r["name"] for r in rows] == names_in(characters)
  for r in rows:
    for k in ("cd_joint", "cd_joint2bone", "cd_bone2bone"):
      assert float(r[k]) == 0.0
    for k in ("mr_pred", "mr_ref", "iou", "precision", "recall"):
      assert float(r[k]) == 100.0
  assert "| CD-joint | CD-joint2bone |" in printed and "(2 characters)" in printed
  assert f"| {pred} | 0.00% | 0.00% | 0.00% | 100.00% | 100.00% |" in printed


def test_geometric_baseline_with_limit_and_saved_predictions(characters, tmp_path, capsys):
  pytest.importorskip("skeletor", reason="the geometric baseline needs skeletor")
  saved = tmp_path / "geo"
  out = tmp_path / "geo.csv"
  assert cli.main(["evaluate", "--data", str(characters), "--baseline", "geometric",
                   "--limit", "1", "--save-pred", str(saved), "-o", str(out)]) == 0
  printed = capsys.readouterr().out
  first = names_in(characters)[0]
  rows = read_csv(out)
  assert [r["name"] for r in rows] == [first]  # the first character by name only
  assert sorted(os.listdir(saved)) == [f"{first}.json"]
  assert "| geometric |" in printed and "(1 characters)" in printed
  sk = export.read_skeleton_json(saved / f"{first}.json")
  mesh = meshes.load_mesh(characters / f"{first}.obj")
  lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
  assert sk.num_joints >= 5  # a skeleton, not the one-joint fallback
  assert np.all((sk.joints >= lo - 1e-9) & (sk.joints <= hi + 1e-9))  # in the mesh's frame
  assert 0 < float(rows[0]["cd_joint2bone"]) < 15  # % of the longest side
  # the saved predictions, fed back with --pred, give the same row
  again = tmp_path / "again.csv"
  assert cli.main(["evaluate", "--data", str(characters), "--pred", str(saved), "--limit", "1",
                   "-o", str(again)]) == 0
  assert read_csv(again) == rows


def test_checkpoint_options_reach_predict(characters, tmp_path, monkeypatch, capsys):
  from jaxskel import inference
  from jaxskel.io.rig import Skeleton

  loaded, configs = [], []
  monkeypatch.setattr(inference, "default_model_path", lambda: "/the/shipped/model")
  stand_in = inference.LoadedModel(None, None, None, (), "stand-in")  # no card: paper values
  monkeypatch.setattr(inference, "load_model",
                      lambda path, **kw: loaded.append(path) or stand_in)

  def fake_predict(mesh, *, model, control=None, cfg=inference.PredictConfig(), **kw):
    assert model is stand_in
    configs.append((control, cfg))
    return types.SimpleNamespace(skeleton=Skeleton(mesh.vertices.mean(0)[None], [-1], ("r",)))

  monkeypatch.setattr(inference, "predict", fake_predict)
  out = tmp_path / "m.csv"
  assert cli.main(["evaluate", "--data", str(characters), "--checkpoint", "default",
                   "--mst-cost", "euclidean", "--no-symmetry", "--control", "0.1", "-o",
                   str(out)]) == 0
  assert loaded == ["/the/shipped/model"]
  assert len(configs) == 2
  for control, cfg in configs:
    assert control == 0.1 and cfg.mst.cost == "euclidean" and cfg.use_symmetry is False
  assert "| default (Euclidean MST) (no symmetry) |" in capsys.readouterr().out
  configs.clear()
  assert cli.main(["evaluate", "--data", str(characters), "--checkpoint", "/a/workdir",
                   "--limit", "1", "-o", str(out)]) == 0
  assert loaded[-1] == "/a/workdir"
  assert [(c, cfg.mst.cost, cfg.use_symmetry) for c, cfg in configs] == [(None, "bone", True)]
  # no shipped model: one line, exit 2
  monkeypatch.setattr(inference, "default_model_path", lambda: None)
  capsys.readouterr()
  assert cli.main(["evaluate", "--data", str(characters), "--checkpoint", "default", "-o",
                   str(out)]) == 2
  assert "has no default model" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("argv, needle", [
    (["--data", "{missing}", "--baseline", "geometric"], "not a directory"),
    (["--data", "{chars}", "--baseline", "geometric", "--limit", "0"], "--limit"),
    (["--data", "{chars}", "--pred", "{chars}", "--mst-cost", "euclidean"], "--checkpoint"),
    (["--data", "{chars}", "--pred", "{chars}", "--no-symmetry"], "--checkpoint"),
    (["--data", "{chars}", "--pred", "{missing}"], "not a directory"),
    (["--data", "{chars}", "--pred", "{empty}"], "no prediction for"),
    (["--data", "{chars}", "--pred", "{chars}"], "no 'format' key"),  # the metadata JSONs
    (["--data", "{chars}", "--pred", "{chars}", "--baseline", "geometric"], "not allowed"),
    (["--data", "{chars}", "--baseline", "medial"], "invalid choice"),
])
def test_bad_evaluate_input_is_one_line_exit_2(characters, tmp_path, capsys, argv, needle):
  (tmp_path / "empty").mkdir()
  fill = {"missing": str(tmp_path / "nope"), "chars": str(characters),
          "empty": str(tmp_path / "empty")}
  argv = [a.format(**fill) for a in argv]
  out = tmp_path / "x.csv"
  assert cli.main(["evaluate", *argv, "-o", str(out)]) == 2
  assert needle in one_error_line(capsys.readouterr().err)
  assert not out.exists()


# ----------------------------------------------------------------------------- data export


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
  """A tiny procedural dataset at 16³: procedural_0 lands in val, procedural_1 in train."""
  out = tmp_path_factory.mktemp("ds")
  dataset.build(dataset.procedural_items(2, 0), out,
                cfg=dataset.BuildConfig(resolution=16, augment=0), log=lambda m: None)
  return out


def test_export_regenerates_the_split_exactly(built, tmp_path, capsys):
  splits = {s: [json.loads(l)["name"] for l in open(built / "index" / f"{s}.jsonl")]
            for s in dataset.SPLITS}
  assert sorted(sum(splits.values(), [])) == ["procedural_0", "procedural_1"]
  for split, names in splits.items():
    out = tmp_path / split
    assert cli.main(["data", "export", str(built), "--split", split, "-o", str(out)]) == 0
    assert f"{len(names)} {split} characters" in capsys.readouterr().out
    assert names_in(out) == sorted(names)
    for name in names:
      direct = procedural.generate(int(name.split("_")[1]))  # procedural_items(n, 0): seed i
      exported = rig.read_rig_info(out / f"{name}_rig.txt")
      np.testing.assert_allclose(exported.skeleton.joints, direct.rig.skeleton.joints, atol=1e-6)
      np.testing.assert_array_equal(exported.skeleton.parents, direct.rig.skeleton.parents)
      assert exported.skeleton.names == direct.rig.skeleton.names
      mesh = meshes.load_mesh(out / f"{name}.obj", cfg=meshes.LoadConfig(weld=False))
      np.testing.assert_allclose(mesh.vertices, direct.mesh.vertices, atol=1e-6)
      np.testing.assert_array_equal(mesh.faces, direct.mesh.faces)
      assert exported.weights is not None  # skin weights come along
    assert not list(out.glob(".*partial*"))  # atomic writes leave nothing behind


def test_export_limit_folder_sources_and_errors(built, tmp_path, capsys):
  # a copy of the dataset with two folder-sourced test characters: one records its files
  import shutil

  ds = tmp_path / "ds"
  shutil.copytree(built, ds)
  src = tmp_path / "src"
  src.mkdir()
  ch = procedural.generate(7)
  procedural.write_character(ch, src)
  markers = {"copied_one": {"path": str(src / f"{ch.name}.obj")}, "no_path": {}}
  with open(ds / "index" / "test.jsonl", "a") as index:
    for name, meta in markers.items():
      (ds / "items" / f"{name}.json").write_text(json.dumps(
          {"name": name, "identity": name, "category": "x", "source": "folder", "split": "test",
           "meta": meta}))
      index.write(json.dumps({"name": name, "variant": 0}) + "\n")
  files = dataset.export_split(ds, "test", tmp_path / "out", log=print)
  log = capsys.readouterr().out
  assert "no_path: source 'folder' records no file path; skipped" in log
  assert names_in(tmp_path / "out") == ["copied_one"]
  assert (tmp_path / "out" / "copied_one.obj").read_bytes() == (src / f"{ch.name}.obj").read_bytes()
  assert (tmp_path / "out" / "copied_one_rig.txt").read_bytes() == (
      src / f"{ch.name}_rig.txt").read_bytes()
  assert sorted(map(os.path.basename, files)) == ["copied_one.obj", "copied_one_rig.txt"]
  # --limit: the first N by name
  assert cli.main(["data", "export", str(ds), "--split", "test", "--limit", "1", "-o",
                   str(tmp_path / "one")]) == 0
  assert names_in(tmp_path / "one") == ["copied_one"]
  capsys.readouterr()
  for argv, needle in ((["data", "export", str(tmp_path / "src"), "-o", str(tmp_path / "e")],
                        "not a jaxskel dataset"),
                       (["data", "export", str(ds), "--limit", "0", "-o", str(tmp_path / "e")],
                        "limit")):
    assert cli.main(argv) == 2
    assert needle in one_error_line(capsys.readouterr().err)
