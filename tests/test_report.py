"""experiments/report.py: categories, the report's groups, the training curve and the notes
section it rewrites (the model runs themselves are the library's, tested elsewhere)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from jaxskel.io.rig import Skeleton

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import report  # noqa: E402


def _sk(parents):
  return Skeleton(np.arange(len(parents) * 3, dtype=float).reshape(-1, 3), parents, ())


def test_groups_chain_rigs_by_the_tree_and_the_rest_by_label():
  blob = _sk([1, -1, 1, 2])  # Body <- Head -> Head2 -> Head3: one path, rooted in the middle
  star = _sk([-1, 0, 0, 0])
  assert report.group_of("humanoid creature", blob) == "chain rigs"
  assert report.group_of("blob creature (4-joint chain)", star) == "creature"
  assert report.group_of("winged humanoid creature", star) == "humanoid"
  assert report.group_of("biped", star) == "humanoid"
  assert report.group_of("quadruped", star) == "quadruped"
  assert report.group_of("fish", star) == "creature"


def test_categories_from_readme_tables_and_json(tmp_path):
  (tmp_path / "README.md").write_text(
      "| # | name | category | joints |\n|---|---|---|---|\n| 1 | a_Cat | blob creature | 4 |\n")
  conv = tmp_path / "converted"
  conv.mkdir()
  (conv / "a_Cat.obj").write_text("")
  (conv / "p_1.obj").write_text("")
  (conv / "p_1.json").write_text(json.dumps({"category": "robot", "source": "procedural"}))
  (conv / "m_1.json").write_text(json.dumps({"category": "humanoid", "source": "makehuman"}))
  cats = report.categories_of(str(conv))
  assert cats["a_Cat"] == "blob creature" and cats["p_1"] == "robot"
  assert cats["m_1"] == "humanoid"


def test_curve_rows_and_run_time(tmp_path):
  rows = [{"step": 10, "split": "train", "loss": 1.0, "time": 100.0, "examples_per_second": 2},
          {"step": 20, "split": "train", "loss": 0.5, "time": 160.0, "examples_per_second": 4},
          {"step": 20, "split": "val", "loss": 0.7, "cd_joint": 5.0, "cd_joint2bone": 3.0,
           "pred_joints": 10, "ref_joints": 12, "time": 161.0},
          {"step": 30, "split": "train", "loss": 0.25, "time": 220.0, "examples_per_second": 4}]
  (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
  (c,) = report.curve_rows(str(tmp_path))
  assert c["step"] == 20 and c["train_loss"] == 0.75 and c["val_loss"] == 0.7
  t = report.run_time(str(tmp_path))
  assert t["steps"] == 30 and t["wall_minutes"] == 2.0 and t["examples_per_second"] == 4
  # the curve as a report wrote it reads back (for a run whose log is gone), its run time
  # from the model card
  report.write_csv(str(tmp_path / "curve.csv"), [c, {**c, "step": 40, "val_cd_joint": None}])
  back = report.read_curve(str(tmp_path / "curve.csv"))
  assert back[0] == c and back[1]["step"] == 40 and back[1]["val_cd_joint"] is None
  (tmp_path / "model.json").write_text(json.dumps({"card": {"training": {
      "steps": 1200, "wall_time_minutes": 41.4, "median_examples_per_second": 1.976}}}))
  assert report.card_run_time(str(tmp_path)) == {"steps": 1200, "wall_minutes": 41.4,
                                                 "examples_per_second": 1.976}
  assert report.card_run_time(str(tmp_path / "nowhere")) == {}


def test_the_committed_state_carries_its_runs_curve():
  """experiments/state/cpu (the shipped run's train state, `export-model --state`) carries the
  run's metrics log, so the report draws its curve on a fresh machine (`--workdir
  experiments/state/cpu`); the curve ends at the selected step."""
  root = Path(__file__).resolve().parents[1]
  rows = report.curve_rows(str(root / "experiments" / "state" / "cpu"))
  card = json.loads((root / "jaxskel" / "assets" / "default_model" / "model.json").read_text())
  assert rows and rows[-1]["step"] == card["card"]["training"]["selected_step"]
  assert all(a["step"] < b["step"] for a, b in zip(rows, rows[1:]))
  assert report.run_time(str(root / "experiments" / "state" / "cpu"))["steps"] == rows[-1]["step"]


def test_replace_section_keeps_the_rest(tmp_path):
  p = tmp_path / "NOTES.md"
  p.write_text(f"# a\n\n{report.BEGIN}\nold\n{report.END}\n\n# b\n")
  assert report.replace_section(str(p), "new table", "python experiments/report.py --x")
  text = p.read_text()
  assert "old" not in text and "new table" in text and text.startswith("# a")
  assert text.endswith(f"{report.END}\n\n# b\n") and "--x" in text
  assert report.replace_section(str(p), "newer", "c")
  assert "new table" not in p.read_text()
  q = tmp_path / "OTHER.md"
  q.write_text("no markers")
  assert not report.replace_section(str(q), "x", "c") and q.read_text() == "no markers"


def test_kept_data_table_is_the_sections_own(tmp_path):
  """--keep-data: the data table of the section being replaced, up to the next heading or the
  section's end, and None where the section or its table is missing."""
  table = "### Data\n\n| dataset | train |\n|---|---|\n| a-48 | 3 (1) |"
  p = tmp_path / "NOTES.md"
  p.write_text(f"# a\n\n### Data\n\nnot this\n\n{report.BEGIN}\n### Held-out results\n\nx\n\n"
               f"{table}\n\n### Later\n\ny\n{report.END}\n")
  assert report.kept_data_table(str(p)) == table
  p.write_text(f"{report.BEGIN}\n{table}\n{report.END}\n")
  assert report.kept_data_table(str(p)) == table
  p.write_text(f"### Data\n{report.BEGIN}\nno table\n{report.END}\n")
  assert report.kept_data_table(str(p)) is None
  p.write_text("no markers\n### Data\n")
  assert report.kept_data_table(str(p)) is None
