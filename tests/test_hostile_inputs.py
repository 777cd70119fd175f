"""Hostile inputs (issue 17): every bad input is one line, ``jaxskel: error: FILE: problem``, exit
code 2; no traceback, no unbounded allocation, no read outside the input's folder, no lost or
half-written output, no overwritten input.  Most cases run the CLI in-process
(``jaxskel.cli.main``); the process-level ones (what reaches the real stderr, threads at exit)
run it as a subprocess.  ``tests/hostile_corpus.py`` writes the corpus the runner at the end
feeds to the CLI."""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from jaxskel import cli
from jaxskel.errors import InputError, JaxskelError
from jaxskel.io import atomic

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hostile_corpus  # noqa: E402

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "jaxskel" / "assets" / "default_model"


# ------------------------------------------------------------------------------------ helpers


def digest(paths) -> dict[str, str]:
  out = {}
  for p in paths:
    p = Path(p)
    files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()) \
        if p.is_dir() else []
    for f in files:
      out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
  return out


def listing(folder) -> set[str]:
  return {str(p) for p in Path(folder).rglob("*")} if Path(folder).exists() else set()


def refused(capsys, argv, blame, *, outputs=(), inputs=()):
  """Runs the CLI in-process: exit 2, one stderr line `jaxskel: error: ...BLAME...`, no
  traceback, no output (nor a .partial file) left, inputs byte-identical.  Returns the line."""
  before = digest(inputs)
  rc = cli.main([str(a) for a in argv])
  out, err = capsys.readouterr()
  lines = err.strip().splitlines()
  assert rc == 2, err
  assert "Traceback" not in err and "Warning:" not in err, err
  assert len(lines) == 1 and lines[0].startswith("jaxskel: error: "), err
  assert blame in lines[0], lines[0]
  for o in outputs:
    assert not os.path.lexists(o), o
    parent = Path(o).parent
    if parent.is_dir():
      assert not list(parent.glob(f".{Path(o).stem}.*partial*")), list(parent.iterdir())
  assert digest(inputs) == before
  return lines[0]


@pytest.fixture
def tetra(tmp_path) -> Path:
  return hostile_corpus._write(tmp_path / "m.obj", hostile_corpus.TETRA)


@pytest.fixture
def rig_txt(tmp_path) -> Path:
  return hostile_corpus._write(tmp_path / "s_rig.txt", hostile_corpus.RIG)


@pytest.fixture
def no_work(monkeypatch):
  """Fails the test if a mesh is loaded: the output must be refused before any work."""
  from jaxskel.io import meshes, rigged

  def boom(*a, **k):
    raise AssertionError("the command did work before refusing its output")

  monkeypatch.setattr(meshes, "load_mesh", boom)
  monkeypatch.setattr(rigged, "import_rig", boom)


# -------------------------------------------------------------- 2. outputs that are inputs


def test_features_output_is_the_input(capsys, tetra, tmp_path, no_work):
  refused(capsys, ["features", tetra, "-o", tetra], "m.obj", inputs=[tetra])
  link = tmp_path / "link.npz"
  os.symlink(tetra, link)
  line = refused(capsys, ["features", tetra, "-o", link], "link.npz", inputs=[tetra])
  assert "input" in line
  hard = tmp_path / "hard.npz"
  os.link(tetra, hard)
  assert "input" in refused(capsys, ["features", tetra, "-o", hard], "hard.npz", inputs=[tetra])
  assert os.path.islink(link)


def test_convert_outputs_that_are_the_input(capsys, tmp_path, no_work):
  glb = hostile_corpus._write(tmp_path / "in.glb", b"glTF" + os.urandom(100))
  for flag in ("--rig-out", "--mesh-out"):
    refused(capsys, ["convert", glb, flag, glb], "in.glb", inputs=[glb])
  link = tmp_path / "in_rig.txt"
  os.symlink(glb, link)
  assert "input" in refused(capsys, ["convert", glb, "--rig-out", link], "in_rig.txt",
                            inputs=[glb])
  # the two outputs are one file (a link between them)
  hostile_corpus._write(tmp_path / "a.obj", "old")
  os.symlink(tmp_path / "a.obj", tmp_path / "a_rig.txt")
  assert "two different outputs" in refused(
      capsys, ["convert", glb, "--mesh-out", tmp_path / "a.obj", "--rig-out",
               tmp_path / "a_rig.txt"], "a_rig.txt", inputs=[glb, tmp_path / "a.obj"])


def test_bind_and_predict_outputs_that_are_inputs(capsys, tetra, rig_txt, tmp_path, no_work):
  assert "input" in refused(capsys, ["bind", tetra, rig_txt, "-o", rig_txt], "s_rig.txt",
                            inputs=[tetra, rig_txt])
  glb = hostile_corpus._write(tmp_path / "in.glb", b"glTF" + os.urandom(100))
  assert "input" in refused(capsys, ["predict", glb, "-o", glb], "in.glb", inputs=[glb])
  # several meshes into their own folder: in.glb's output would be in.glb itself
  other = hostile_corpus._write(tmp_path / "b.obj", hostile_corpus.TETRA)
  refused(capsys, ["predict", glb, other, "-o", tmp_path], "in.glb", inputs=[glb, other])
  # two outputs of one command that are the same file
  refused(capsys, ["predict", tetra, "-o", tmp_path / "p.json", "--save-volumes",
                   tmp_path / "m.obj"], "m.obj", inputs=[tetra])


def test_atomic_helper_refuses_inputs(tmp_path):
  src = hostile_corpus._write(tmp_path / "a.txt", "keep")
  with pytest.raises(InputError, match="input"):
    atomic.write_text(src, "lost", inputs=[src])
  with atomic.protected_inputs([src]):
    with pytest.raises(InputError, match="input"):
      atomic.write_text(tmp_path / "." / "a.txt", "lost")
    atomic.write_text(tmp_path / "b.txt", "fine")
  atomic.write_text(src, "now allowed")  # the registry ends with the block
  assert src.read_text() == "now allowed" and atomic.protected() == ()
  assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


# ----------------------------------------------------- 3. outputs that cannot be written


@pytest.mark.parametrize("argv,blame", [
    (["features", "{mesh}", "-o", "{tmp}"], "is a folder"),
    (["features", "{mesh}", "-o", "{tmp}/a_file/x.npz"], "not a folder"),
    (["features", "{mesh}", "-o", "/proc/jaxskel-test.npz"], "cannot write"),
    (["features", "{mesh}", "-o", "{tmp}/x.xyz"], "unsupported"),
    (["show", "{tmp}/v.npz", "-o", "{tmp}/x.xyz"], "unsupported"),
    (["bind", "{mesh}", "{rig}", "-o", "{tmp}/x.zzz"], "unsupported"),
    (["convert", "{tmp}/in.glb", "--mesh-out", "{tmp}/x.abc"], "unsupported"),
    (["convert", "{tmp}/in.glb", "--rig-out", "{tmp}/x.json"], "unsupported"),
    (["render", "{tmp}/in.glb", "-o", "{tmp}/x.glb"], "unsupported"),
    (["predict", "{mesh}", "-o", "{tmp}/x.obj"], "unsupported"),
    (["predict", "{mesh}", "-o", "{tmp}/p.json", "--save-volumes", "{tmp}/v.txt"], "unsupported"),
    (["evaluate", "--data", "{tmp}", "--baseline", "geometric", "-o", "{tmp}/x.txt"],
     "unsupported"),
    (["tune", "--data", "{tmp}", "-o", "{tmp}"], "is a folder"),
    (["data", "gallery", "-o", "{tmp}/g.obj"], "unsupported"),
    (["data", "export", "{tmp}", "-o", "{tmp}/a_file"], "not a folder"),
    (["export-model", "{tmp}", "-o", "{tmp}/a_file"], "not a folder"),
    (["data", "procedural", "-n", "1", "-o", "{tmp}/a_file"], "not a folder"),
    (["data", "build", "--source", "procedural", "-n", "1", "--out", "{tmp}/a_file/d"],
     "not a folder"),
    (["data", "stats", "{tmp}", "--png", "{tmp}/h.svg"], "unsupported"),
])
def test_bad_output_locations(capsys, tmp_path, tetra, rig_txt, no_work, argv, blame):
  hostile_corpus._write(tmp_path / "a_file", "x")
  hostile_corpus._write(tmp_path / "in.glb", b"glTF" + os.urandom(64))
  hostile_corpus._write(tmp_path / "v.npz", b"PK")
  argv = [a.format(mesh=tetra, rig=rig_txt, tmp=tmp_path) for a in argv]
  before = listing(tmp_path)
  refused(capsys, argv, blame, inputs=[tetra, rig_txt, tmp_path / "a_file"])
  assert listing(tmp_path) == before  # nothing created, not even a folder


def test_atomic_write_into_a_file_or_folder(tmp_path):
  hostile_corpus._write(tmp_path / "f", "x")
  with pytest.raises(InputError, match="not a folder"):
    atomic.write_text(tmp_path / "f" / "y.txt", "data")
  with pytest.raises(InputError, match="is a folder"):
    atomic.write_text(tmp_path, "data")
  with pytest.raises(InputError, match="cannot write"):
    atomic.write_text("/proc/jaxskel-test.txt", "data")


# --------------------------------------------------------------------- 4. model folders


@pytest.fixture(scope="module")
def broken(tmp_path_factory) -> dict[str, Path]:
  return hostile_corpus.broken_models(tmp_path_factory.mktemp("models"), DEFAULT_MODEL)


FAST_MODELS = ["truncated_json", "binary_json", "no_model_key", "no_params",
               "params_metadata_truncated", "params_truncated", "bad_grid", "grid_wrong_type",
               "channel_out_of_range"]


@pytest.mark.parametrize("name", FAST_MODELS)
def test_broken_model_folders(capsys, broken, tetra, tmp_path, name):
  out = tmp_path / "p.json"
  line = refused(capsys, ["predict", tetra, "-o", out, "--checkpoint", broken[name]],
                 f"models/{name}", outputs=[out], inputs=[tetra, broken[name]])
  assert "absl" not in line and "orbax" not in line.lower()


@pytest.mark.slow
def test_model_whose_shapes_do_not_match_its_config(capsys, broken, tetra, tmp_path):
  out = tmp_path / "p.json"
  line = refused(capsys, ["predict", tetra, "-o", out, "--checkpoint", broken["shape_mismatch"]],
                 "models/shape_mismatch", outputs=[out])
  assert "do not match" in line


def test_broken_models_in_evaluate_tune_and_warm_start(capsys, broken, tmp_path):
  data = tmp_path / "data"
  hostile_corpus._write(data / "a.obj", hostile_corpus.TETRA)
  hostile_corpus._write(data / "a_rig.txt", hostile_corpus.RIG)
  refused(capsys, ["evaluate", "--data", data, "--checkpoint", broken["binary_json"], "-o",
                   tmp_path / "e.csv"], "models/binary_json", outputs=[tmp_path / "e.csv"])
  refused(capsys, ["tune", "--data", data, "--checkpoint", broken["no_params"], "-o",
                   tmp_path / "t.csv"], "models/no_params",
          outputs=[tmp_path / "t.csv", tmp_path / "t.md"])
  from jaxskel import train

  for name in ("truncated_json", "bad_grid", "no_params"):
    with pytest.raises(JaxskelError, match=f"train.init_from: .*models/{name}"):
      train.load_warm_start(str(broken[name]))
  with pytest.raises(JaxskelError, match="no such model folder"):
    train.load_warm_start(str(tmp_path / "nothing"))


def test_broken_training_checkpoint_is_one_line(capsys, tmp_path, tetra):
  ck = tmp_path / "run" / "checkpoints" / "5"
  hostile_corpus._write(ck / "garbage", os.urandom(100))
  refused(capsys, ["predict", tetra, "-o", tmp_path / "p.json", "--checkpoint", tmp_path / "run"],
          "run", outputs=[tmp_path / "p.json"])


def test_broken_model_as_a_process(tmp_path, broken):
  """What reaches the real stderr: no absl/orbax log lines, no thread traceback at exit."""
  mesh = hostile_corpus._write(tmp_path / "m.obj", hostile_corpus.TETRA)
  env = {k: v for k, v in os.environ.items() if k != "JAXSKEL_DEBUG"}
  proc = subprocess.run([sys.executable, "-m", "jaxskel", "predict", str(mesh), "-o",
                         str(tmp_path / "p.json"), "--checkpoint", str(broken["params_truncated"])],
                        capture_output=True, text=True, env=env, timeout=300)
  assert proc.returncode == 2, proc.stderr
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("jaxskel: error: "), proc.stderr
  assert "params_truncated" in lines[0]
  assert not (tmp_path / "p.json").exists()


# ------------------------------------------------------------------------------ 5. configs


def test_config_files_with_unknown_fields_or_wrong_types(capsys):
  for case in _CASES:
    if case.id.startswith(("info-model-", "train-")):
      line = refused(capsys, case.argv, case.blame, outputs=case.outputs)
      if "wrong_type" in case.id:
        assert "batch_size" in line
      if "unknown_field" in case.id:
        assert "nonsense" in line


def test_check_types_converts_and_refuses():
  from jaxskel import config, train

  cfg = config.check_types(train.ExperimentConfig(optim=train.OptimConfig(lr=1)), where="f.py")
  assert isinstance(cfg.optim.lr, float)
  with pytest.raises(config.ConfigError, match="f.py: field 'train.steps'"):
    config.check_types(train.ExperimentConfig(train=train.TrainConfig(steps="x")), where="f.py")


# ---------------------------------------------------------------- 6. warnings are one line


def test_extreme_coordinates_are_one_line(capsys, tmp_path):
  big = hostile_corpus._write(tmp_path / "big.obj", hostile_corpus.TETRA.replace(
      "v 1 0 0", "v 1e308 0 0").replace("v 0 0 0", "v -1e308 0 0"))
  refused(capsys, ["info", big], "big.obj", inputs=[big])
  refused(capsys, ["features", big, "-o", tmp_path / "b.npz", "--resolution", "16"], "big.obj",
          outputs=[tmp_path / "b.npz"])


def test_python_warnings_become_jaxskel_warning_lines(capsys, tetra, monkeypatch):
  from jaxskel.io import stats

  real = stats.mesh_stats

  def noisy(v, f):
    np.float64(1e308) * np.float64(10)  # numpy RuntimeWarning: overflow
    warnings.warn("something odd", UserWarning)
    warnings.warn("something odd", UserWarning)
    from jaxskel.inference import PredictionWarning
    warnings.warn("an empty joint map", PredictionWarning)
    return real(v, f)

  monkeypatch.setattr(stats, "mesh_stats", noisy)
  assert cli.main(["info", str(tetra)]) == 0
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 3 and all(l.startswith("jaxskel: warning: ") for l in err), err
  assert any("overflow" in l and "m.obj" in l for l in err)
  assert any("UserWarning: something odd" in l for l in err)
  assert any(l.endswith("m.obj: an empty joint map") for l in err)


# ------------------------------------------------------------------- 7. train checks data


def test_train_without_data_creates_nothing(capsys, tmp_path):
  cfg = hostile_corpus._write(tmp_path / "c.py", "from jaxskel import train\n"
                              "def get_config(arg=None):\n"
                              f"  return train.ExperimentConfig(data=train.DataConfig("
                              f"dir={str(tmp_path / 'missing')!r}))\n")
  work = tmp_path / "work"
  refused(capsys, ["train", "--config", cfg, "--workdir", work], "missing", outputs=[work])
  work.mkdir()
  refused(capsys, ["train", "--config", cfg, "--workdir", work], "missing")
  assert list(work.iterdir()) == []  # no checkpoints/, no tensorboard/, no metrics.jsonl
  # an empty dataset folder (no manifest) and an unreadable manifest
  data = tmp_path / "missing"
  data.mkdir()
  refused(capsys, ["train", "--config", cfg, "--workdir", work], "missing")
  hostile_corpus._write(data / "manifest.json", "{not json")
  refused(capsys, ["train", "--config", cfg, "--workdir", work], "manifest.json")
  assert list(work.iterdir()) == []


# ------------------------------------------------------------------------ 8. out of memory


def test_out_of_memory_names_the_file(capsys, tetra, tmp_path, monkeypatch):
  from jaxskel import features

  def oom(*a, **k):
    raise MemoryError()

  monkeypatch.setattr(features, "extract", oom)
  line = refused(capsys, ["features", tetra, "-o", tmp_path / "v.npz", "--resolution", "16"],
                 "m.obj", outputs=[tmp_path / "v.npz"], inputs=[tetra])
  assert "out of memory" in line

  class XlaRuntimeError(RuntimeError):
    pass

  def xla_oom(*a, **k):
    raise XlaRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 1e12 bytes")

  monkeypatch.setattr(features, "extract", xla_oom)
  assert "out of memory" in refused(capsys, ["features", tetra, "-o", tmp_path / "v.npz"],
                                    "m.obj", outputs=[tmp_path / "v.npz"])


# --------------------------------------------------- 1. dataset folders and .npz records


def _dataset(root: Path, names_and_markers: dict) -> Path:
  ds = root / "ds"
  hostile_corpus._write(ds / "manifest.json", json.dumps(
      {"format": "jaxskel-dataset/1", "resolution": 16, "splits": {}}))
  lines = []
  for name, marker in names_and_markers.items():
    lines.append(json.dumps({"name": name}))
    if marker is not None and "/" not in name:
      hostile_corpus._write(ds / "items" / f"{name}.json", json.dumps(
          {"name": name, "source": "folder", "meta": marker}))
  hostile_corpus._write(ds / "index" / "test.jsonl", "\n".join(lines) + "\n")
  return ds


@pytest.mark.parametrize("bad", ["../escaped", "a/b", "/abs/x", ".hidden", "..", "x\\..\\y"])
def test_export_refuses_names_that_leave_the_output(capsys, tmp_path, bad):
  ds = _dataset(tmp_path, {"fine": None, bad: {}})
  before = listing(tmp_path)
  refused(capsys, ["data", "export", ds, "-o", tmp_path / "out" / "exp"], "test.jsonl")
  assert listing(tmp_path) == before


def test_export_keeps_marker_paths_inside_their_source_folder(capsys, tmp_path):
  src = tmp_path / "src"
  hostile_corpus._write(src / "ok.obj", hostile_corpus.TETRA)
  hostile_corpus._write(src / "ok_rig.txt", hostile_corpus.RIG)
  secret = tmp_path / "secret"
  hostile_corpus._write(secret / "s.obj", "v 9 9 9\n")
  hostile_corpus._write(secret / "s_rig.txt", hostile_corpus.RIG)
  os.symlink(secret / "s.obj", src / "link.obj")
  os.symlink(secret / "s_rig.txt", src / "rigleak_rig.txt")
  hostile_corpus._write(src / "rigleak.obj", hostile_corpus.TETRA)
  root = str(src.resolve())
  ds = _dataset(tmp_path, {
      "good": {"root": root, "path": "ok.obj"},
      "dotdot": {"root": root, "path": "../secret/s.obj"},
      "absolute": {"root": root, "path": str(secret / "s.obj")},
      "symlink": {"root": root, "path": "link.obj"},
      "rig_symlink": {"root": root, "path": "rigleak.obj"},
      "relative_root": {"root": "src", "path": "ok.obj"},
      "nul": {"root": root, "path": "ok.obj\0x"},
  })
  out = tmp_path / "out"
  assert cli.main(["data", "export", str(ds), "-o", str(out)]) == 0
  res = capsys.readouterr()
  assert "1 test characters" in res.out
  assert sorted(p.name for p in out.iterdir()) == ["good.obj", "good_rig.txt"]
  warn = res.err.strip().splitlines()
  assert len(warn) == 6 and all(l.startswith("jaxskel: warning: ") for l in warn), res.err
  assert "Traceback" not in res.err
  for name in ("dotdot", "absolute", "symlink", "rig_symlink"):
    assert any(l.startswith(f"jaxskel: warning: {name}: ") and "source folder" in l
               for l in warn), (name, warn)


def test_export_into_the_dataset_itself_is_refused(capsys, tmp_path):
  ds = _dataset(tmp_path, {"manifest": {"root": str(tmp_path), "path": "x.obj"}})
  refused(capsys, ["data", "export", ds, "-o", ds], "ds", inputs=[ds])


def test_show_refuses_zip_bombs_before_inflating(capsys, tmp_path):
  import resource
  bomb = hostile_corpus.zip_bomb(tmp_path / "bomb.npz")  # 1 GiB of zeros in ~1 MB
  assert bomb.stat().st_size < 5 * 2**20
  lying = hostile_corpus.lying_npz(tmp_path / "lying.npz")  # a 4 TB shape over 64 bytes
  rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
  assert "inflates to 1,073,741,952 bytes" in refused(
      capsys, ["show", bomb, "-o", tmp_path / "b.png"], "bomb.npz", outputs=[tmp_path / "b.png"],
      inputs=[bomb])
  assert "claims shape (100000, 100000, 100)" in refused(
      capsys, ["show", lying, "-o", tmp_path / "b.png"], "lying.npz", inputs=[lying])
  # the peak memory did not grow by anything near the bomb's size
  assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 256 * 1024  # KiB


def test_npz_reader_limits(tmp_path):
  from jaxskel.features.volume import read_npz

  buf = io.BytesIO()
  np.savez(buf, a=np.arange(10, dtype=np.int32), b=np.ones((2, 3), np.float16, order="F"))
  got = read_npz(io.BytesIO(buf.getvalue()), path="x", max_array_bytes=100, max_total_bytes=1000)
  np.testing.assert_array_equal(got["a"], np.arange(10))
  assert got["b"].shape == (2, 3) and got["a"].flags.writeable
  with pytest.raises(InputError, match="more than the 16"):
    read_npz(io.BytesIO(buf.getvalue()), path="x", max_array_bytes=16, max_total_bytes=1000)
  with pytest.raises(InputError, match="more than 100 bytes"):
    read_npz(io.BytesIO(buf.getvalue()), path="x", max_array_bytes=1000, max_total_bytes=100)
  obj = io.BytesIO()
  np.savez(obj, o=np.array([{"a": 1}], dtype=object), allow_pickle=True)
  with pytest.raises(InputError, match="not plain numbers"):
    read_npz(io.BytesIO(obj.getvalue()), path="x", max_array_bytes=1000, max_total_bytes=1000)
  # a header smaller than its data ("lying" the other way) and a bad CRC
  z = io.BytesIO()
  with zipfile.ZipFile(z, "w") as zf:
    with zf.open("a.npy", "w") as f:
      np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False,
                                               "shape": (2,)})
      f.write(b"\0" * 400)
  with pytest.raises(InputError, match="holds 400"):
    read_npz(io.BytesIO(z.getvalue()), path="x", max_array_bytes=1000, max_total_bytes=1000)


def test_dataset_records_are_checked_before_inflating(tmp_path):
  from jaxskel.data import dataset
  from jaxskel.features.volume import FeatureVolume
  from jaxskel.io.rig import Skeleton

  n = 16
  vol = FeatureVolume(np.zeros((5, n, n, n), np.float32), np.zeros((n,) * 3, bool),
                      np.zeros((n,) * 3, bool), np.zeros(3), 0.1, 1.0, np.zeros(3))
  sk = Skeleton(np.array([[0.0, 0, 0], [0.1, 0.1, 0.1]]), [-1, 0], ("a", "b"))
  rec = dataset.encode_record(vol, sk, mirror=np.array([-1, -1]), granularity_value=0.01)
  out = dataset.decode_record(rec)
  assert out["channels"].shape == (5, n, n, n) and out["joints"].shape == (2, 3)
  bomb = hostile_corpus.zip_bomb(tmp_path / "r.npz", name="channels.npy",
                                 shape=(5, 512, 512, 256), dtype="<f2")
  with pytest.raises(InputError, match="shard 3: not a usable record"):
    dataset.decode_record(bomb.read_bytes(), where="shard 3")
  with pytest.raises(InputError, match="record"):
    dataset.decode_record(b"garbage")
  parents_bad = io.BytesIO()
  np.savez(parents_bad, **{**{k: v for k, v in out.items()}, "parents": np.array([5, 0])})
  with pytest.raises(InputError, match="parents"):
    dataset.decode_record(parents_bad.getvalue())


# ------------------------------------------------------------------------ the corpus runner


def _corpus() -> tuple[Path, list]:
  """The corpus, written once at collection (well under a second) into a temporary folder
  removed at exit."""
  import atexit
  import shutil
  import tempfile

  root = Path(tempfile.mkdtemp(prefix="jaxskel-hostile-")) / "corpus"
  atexit.register(shutil.rmtree, root.parent, True)
  return root, hostile_corpus.build(root, model=str(DEFAULT_MODEL))


CORPUS, _CASES = _corpus()


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=[pytest.mark.slow] if c.slow
                                               else []) for c in _CASES])
def test_hostile_corpus(capsys, case):
  root = CORPUS
  inputs = [a for a in case.argv if os.path.isfile(a) and not a.endswith("/run")]
  before = digest(inputs)
  outs = listing(root / "out")
  refused(capsys, case.argv, case.blame, outputs=case.outputs)
  assert digest(inputs) == before
  assert listing(root / "out") <= outs | set(), "the command left files in out/"
  assert not (root.parent / "escaped.obj").exists()
