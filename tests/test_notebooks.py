"""The notebooks under notebooks/: committed without outputs, written against the public API only
(``import jaxskel as jsk``), and executed top to bottom on small inputs (a tiny random-weight
model unless the package ships one, a procedural character, a fake-but-real training workdir and
sweep written by the library's own writers)."""

from __future__ import annotations

import ast
import os
import time
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ("inspect_volumes", "skeletons", "training")
# What a notebook may import besides ``import jaxskel as jsk`` (top-level package names).
ALLOWED_IMPORTS = {"os", "json", "pathlib", "numpy", "matplotlib", "ipywidgets", "plotly",
                   "IPython"}
CELL_TIMEOUT = 300  # seconds per cell; each notebook takes well under a minute on 2 cores


def _read(name: str):
  nbformat = pytest.importorskip("nbformat", reason="nbformat is not installed (dev extra)")
  return nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)


def _code_cells(nb):
  return [c for c in nb.cells if c.cell_type == "code"]


# ------------------------------------------------------------------------- the committed files


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_is_stripped(name):
  nb = _read(name)
  for i, cell in enumerate(_code_cells(nb)):
    assert cell.get("outputs") == [], f"{name}.ipynb code cell {i} has outputs (run " \
        "`python notebooks/strip_outputs.py` before committing)"
    assert cell.get("execution_count") is None, f"{name}.ipynb code cell {i} has an " \
        "execution count (run `python notebooks/strip_outputs.py`)"
  assert "widgets" not in nb.metadata, f"{name}.ipynb stores widget state (strip it)"
  # strip_outputs.py must leave a stripped notebook byte-identical
  strip = _load_stripper()
  raw = (NOTEBOOKS / f"{name}.ipynb").read_text()
  assert strip(raw) == raw, f"{name}.ipynb is not in the form strip_outputs.py writes"


def _load_stripper():
  import importlib.util

  spec = importlib.util.spec_from_file_location("strip_outputs", NOTEBOOKS / "strip_outputs.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.strip_text


@pytest.mark.parametrize("name", NAMES)
def test_notebook_uses_only_the_public_api(name):
  pytest.importorskip("IPython", reason="IPython is not installed (dev extra)")
  from IPython.core.inputtransformer2 import TransformerManager

  import jaxskel

  public = set(jaxskel.__all__)
  for i, cell in enumerate(_code_cells(_read(name))):
    tree = ast.parse(TransformerManager().transform_cell(cell.source))  # magics → Python
    for node in ast.walk(tree):
      where = f"{name}.ipynb code cell {i}, line {getattr(node, 'lineno', '?')}"
      if isinstance(node, ast.Import):
        for alias in node.names:
          if alias.name.split(".")[0] == "jaxskel":
            assert alias.name == "jaxskel" and alias.asname == "jsk", \
                f"{where}: only `import jaxskel as jsk` is allowed, not `import {alias.name}`"
          else:
            assert alias.name.split(".")[0] in ALLOWED_IMPORTS, f"{where}: imports {alias.name}"
      elif isinstance(node, ast.ImportFrom):
        top = (node.module or "").split(".")[0]
        assert top != "jaxskel", f"{where}: `from {node.module} import ...` (use jsk.NAME)"
        assert top in ALLOWED_IMPORTS, f"{where}: imports from {node.module}"
      elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
          and node.value.id == "jsk":
        assert node.attr in public, f"{where}: jsk.{node.attr} is not in jaxskel.__all__"


# ------------------------------------------------------------------------------------ inputs


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> str:
  """The shipped model when there is one, otherwise a tiny random-weight model (grid 24)."""
  import jaxskel as jsk

  shipped = jsk.default_model_path()
  if shipped is not None:
    return shipped
  import jax

  from jaxskel import model as model_lib
  from jaxskel import inference as predict

  cfg = model_lib.ModelConfig(grid=24, num_modules=1, stem_features=4,
                              encoder_features=(4, 6, 8))
  params, stats = model_lib.init(jax.random.key(0), cfg=cfg)
  out = tmp_path_factory.mktemp("model")
  predict.export_model(predict.LoadedModel(params, stats, cfg, (0, 1, 2, 3, 4), "test"), out,
                       card={"note": "random weights for tests"})
  return str(out)


def _write_run(workdir: Path, *, steps: int, seed: float):
  """metrics.jsonl as `jaxskel train` writes it (through its MetricsWriter), for a short run."""
  from jaxskel.train import MetricsWriter

  w = MetricsWriter(str(workdir))
  try:
    for step in range(10, steps + 1, 10):
      loss = seed * 2.0 / (1 + step / 50)
      w.write(step, "train", {"loss": loss, "grad_norm": 1.0, "joint_0": 0.6 * loss,
                              "bone_0": 0.4 * loss, "examples_per_second": 3.0})
      if step % 50 == 0:
        w.write(step, "val", {"loss": 1.1 * loss, "joint_0": 0.7 * loss, "bone_0": 0.4 * loss,
                              "cd_joint": 8.0 * loss, "cd_joint2bone": 5.0 * loss,
                              "pred_joints": 10.0 + step / 20, "ref_joints": 20.0})
  finally:
    w.close()


@pytest.fixture(scope="module")
def training_dirs(tmp_path_factory) -> tuple[str, str]:
  """(workdir, sweep workdir): a 200-step run and a two-point sweep with its results table."""
  from jaxskel import sweep

  root = tmp_path_factory.mktemp("runs")
  _write_run(root / "run", steps=200, seed=1.0)
  points = [{"model.num_modules": 1}, {"model.num_modules": 2}]
  for i, p in enumerate(points):
    _write_run(root / "sweep" / sweep.point_name(i, p), steps=100 + 50 * i, seed=1.0 + 0.2 * i)
  sweep.results_table(str(root / "sweep"), points)
  return str(root / "run"), str(root / "sweep")


# --------------------------------------------------------------------------------- execution


# nbclient runs in a fresh interpreter per notebook: inside the pytest process (after other
# tests imported IPython and started jax's threads) a kernel's replies were sometimes lost and
# a cell waited out the whole timeout before the run went on.
_RUNNER = """
import sys, time, nbformat
from nbclient import NotebookClient
src, dst, cwd, timeout = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
nb = nbformat.read(src, as_version=4)
t0 = time.perf_counter()
NotebookClient(nb, timeout=timeout, kernel_name="python3",
               resources={"metadata": {"path": cwd}}).execute()
nbformat.write(nb, dst)
print(f"executed in {time.perf_counter() - t0:.1f} s")
"""


def _execute(name: str, cwd: Path, env: dict[str, str]):
  pytest.importorskip("nbclient", reason="nbclient is not installed (dev extra)")
  pytest.importorskip("ipykernel", reason="ipykernel is not installed (dev extra)")
  import subprocess
  import sys

  import nbformat

  out = cwd / f"{name}.executed.ipynb"
  proc = subprocess.run([sys.executable, "-c", _RUNNER, str(NOTEBOOKS / f"{name}.ipynb"),
                         str(out), str(cwd), str(CELL_TIMEOUT)], env={**os.environ, **env},
                        capture_output=True, text=True, timeout=4 * CELL_TIMEOUT)
  # a failing cell raises CellExecutionError in the runner, with the cell's traceback
  assert proc.returncode == 0, f"{name}.ipynb failed:\n{proc.stderr[-3000:]}"
  print(f"{name}.ipynb {proc.stdout.strip()}")
  nb = nbformat.read(out, as_version=4)
  for i, cell in enumerate(_code_cells(nb)):
    errors = [o for o in cell.outputs if o.output_type == "error"]
    assert not errors, f"{name}.ipynb cell {i}: {errors}"
  return nb


def _mime_types(nb) -> list[str]:
  return [m for c in _code_cells(nb) for o in c.outputs
          if o.output_type in ("display_data", "execute_result") for m in o.get("data", {})]


def _text(nb) -> str:
  return "".join(o.get("text", "") for c in _code_cells(nb) for o in c.outputs
                 if o.output_type == "stream")


def _widget_outputs(nb) -> list[dict]:
  """Outputs captured by the notebook's Output widgets (stored in the widget state)."""
  state = nb.metadata.get("widgets", {}).get("application/vnd.jupyter.widget-state+json", {})
  return [o for m in state.get("state", {}).values() if m.get("model_name") == "OutputModel"
          for o in m.get("state", {}).get("outputs", [])]


def test_inspect_volumes_notebook_runs(tmp_path, model_path):
  nb = _execute("inspect_volumes", tmp_path, {"JAXSKEL_NOTEBOOK_MODEL": model_path})
  mimes = _mime_types(nb)
  assert mimes.count("image/png") >= 2, mimes  # the channels and the probability maps
  assert (tmp_path / "notebook_outputs" / "channels_z.png").stat().st_size > 0
  assert (tmp_path / "notebook_outputs" / "probabilities_z.png").stat().st_size > 0
  assert "joints" in _text(nb)
  # the sliders' views rendered once with their defaults
  widget_mimes = [m for o in _widget_outputs(nb) for m in o.get("data", {})]
  assert widget_mimes.count("image/png") >= 2, widget_mimes


def test_skeletons_notebook_runs(tmp_path, model_path):
  nb = _execute("skeletons", tmp_path, {"JAXSKEL_NOTEBOOK_MODEL": model_path})
  mimes = _mime_types(nb)
  assert "application/vnd.plotly.v1+json" in mimes or any(
      "plotly" in o.get("data", {}).get("text/html", "") for c in _code_cells(nb)
      for o in c.outputs if o.output_type in ("display_data", "execute_result")), mimes
  assert "text/markdown" in mimes  # the metrics table
  assert "image/png" in mimes  # the draw_rig pictures
  table = next(o["data"]["text/markdown"] for c in _code_cells(nb) for o in c.outputs
               if "text/markdown" in o.get("data", {}))
  assert "cd_joint" in table and "recall" in table
  assert any("granularity" in o.get("text", "") for o in _widget_outputs(nb))


def test_training_notebook_runs(tmp_path, training_dirs):
  workdir, sweep_dir = training_dirs
  nb = _execute("training", tmp_path,
                {"JAXSKEL_NOTEBOOK_WORKDIR": workdir, "JAXSKEL_NOTEBOOK_SWEEP": sweep_dir})
  mimes = _mime_types(nb)
  assert mimes.count("image/png") >= 3, mimes  # losses, val skeletons, sweep
  text = _text(nb)
  assert "20 train rows, 4 val rows, last step 200" in text, text
  table = next(o["data"]["text/markdown"] for c in _code_cells(nb) for o in c.outputs
               if "text/markdown" in o.get("data", {}))
  assert "000_num_modules=1" in table and "001_num_modules=2" in table
