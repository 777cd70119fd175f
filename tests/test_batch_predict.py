"""`jaxskel predict` over a batch (issue 18): folders and glob patterns as MESH, a summary CSV,
a bad mesh reported and skipped (exit 2 at the end), --jobs N giving the same files as one
process."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest

from jaxskel import cli

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
BAD = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"  # a face index out of range


@pytest.fixture(scope="module")
def meshes(tmp_path_factory) -> Path:
  """A folder of three good meshes (the example, a moved and scaled copy as PLY, a capsule),
  one corrupt OBJ and a rig file that is not a mesh."""
  import trimesh

  d = tmp_path_factory.mktemp("meshes")
  shutil.copy(EXAMPLES / "humanoid.obj", d / "a_humanoid.obj")
  big = trimesh.load(EXAMPLES / "humanoid.obj", force="mesh", process=False)
  big.apply_scale(2.0)
  big.apply_translation([1.0, 0.0, -3.0])
  big.export(d / "b_big.ply")
  trimesh.creation.capsule(height=1.5, radius=0.3).export(d / "c_capsule.obj")
  (d / "d_bad.obj").write_text(BAD)
  shutil.copy(EXAMPLES / "humanoid_rig.txt", d / "a_humanoid_rig.txt")
  return d


def _summary(path: Path) -> list[dict]:
  with open(path, newline="") as f:
    return list(csv.DictReader(f))


def _errors(text: str) -> list[str]:
  return [ln for ln in text.splitlines() if ln.startswith("jaxskel: error:")]


def test_a_folder_with_a_bad_mesh_goes_on_and_exits_2(meshes, tmp_path, capsys):
  out = tmp_path / "out"
  assert cli.main(["predict", str(meshes), "-o", str(out)]) == 2
  captured = capsys.readouterr()
  assert "Traceback" not in captured.err
  errors = _errors(captured.err)
  assert len(errors) == 1, captured.err
  assert errors[0].startswith(f"jaxskel: error: {meshes / 'd_bad.obj'}: ")
  assert "out of range" in errors[0]
  assert sorted(p.name for p in out.iterdir()) == [
      "a_humanoid.glb", "b_big.glb", "c_capsule.glb", "summary.csv"]  # nothing half-written
  rows = _summary(out / "summary.csv")
  assert list(rows[0]) == ["mesh", "output", "status", "joints", "seconds", "warnings", "error"]
  assert [Path(r["mesh"]).name for r in rows] == [
      "a_humanoid.obj", "b_big.ply", "c_capsule.obj", "d_bad.obj"]
  assert [r["status"] for r in rows] == ["ok", "ok", "ok", "error"]
  for r in rows[:3]:
    assert int(r["joints"]) > 1 and Path(r["output"]).is_file() and r["error"] == ""
    assert float(r["seconds"]) > 0
  assert rows[3]["output"] == rows[3]["joints"] == "" and "out of range" in rows[3]["error"]
  assert captured.out.count(" joints (granularity ") == 3


def test_a_glob_is_a_batch_and_a_glob_matching_nothing_is_one_line(meshes, tmp_path, capsys):
  out = tmp_path / "out"
  summary = tmp_path / "s.csv"
  assert cli.main(["predict", str(meshes / "a_*"), "-o", str(out), "--format", "json",
                   "--summary", str(summary)]) == 0  # the rig .txt it matches is no mesh
  assert sorted(p.name for p in out.iterdir()) == ["a_humanoid.json"]
  assert [r["status"] for r in _summary(summary)] == ["ok"]
  capsys.readouterr()
  empty = tmp_path / "empty"
  assert cli.main(["predict", str(meshes / "*.fbx"), "-o", str(empty)]) == 2
  errors = _errors(capsys.readouterr().err)
  assert len(errors) == 1 and "*.fbx" in errors[0] and "matches no mesh file" in errors[0]
  assert not empty.exists()


def test_two_meshes_with_one_name_are_refused_up_front(meshes, tmp_path, capsys):
  d = tmp_path / "in"
  d.mkdir()
  shutil.copy(meshes / "a_humanoid.obj", d / "x.obj")
  shutil.copy(meshes / "b_big.ply", d / "x.ply")
  assert cli.main(["predict", str(d), "-o", str(tmp_path / "out")]) == 2
  errors = _errors(capsys.readouterr().err)
  assert len(errors) == 1 and "x.obj" in errors[0] and "x.ply" in errors[0], errors
  assert "same name" in errors[0] and not (tmp_path / "out").exists()


def test_jobs_2_writes_the_same_files_as_one_process(meshes, tmp_path, capsys):
  args = ["predict", str(meshes / "a_humanoid.obj"), str(meshes / "d_bad.obj"),
          str(meshes / "c_capsule.obj")]
  assert cli.main([*args, "-o", str(tmp_path / "one")]) == 2
  assert cli.main([*args, "-o", str(tmp_path / "two"), "--jobs", "2"]) == 2
  assert len(_errors(capsys.readouterr().err)) == 2
  for name in ("a_humanoid.glb", "c_capsule.glb"):
    assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
  one, two = (_summary(tmp_path / d / "summary.csv") for d in ("one", "two"))
  drop = lambda rows: [{k: v for k, v in r.items() if k not in ("seconds", "output")}
                       for r in rows]
  assert drop(one) == drop(two) and [r["status"] for r in two] == ["ok", "error", "ok"]
