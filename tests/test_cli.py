"""The command line as a user meets it: help, version, reports, and one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxskel
from jaxskel import cli

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(*args, cwd=None):
  env = {k: v for k, v in os.environ.items() if k != "JAXSKEL_DEBUG"}
  return subprocess.run([sys.executable, "-m", "jaxskel", *map(str, args)], capture_output=True,
                        text=True, cwd=cwd, env=env, timeout=300)


def assert_one_line_error(proc, *needles):
  assert proc.returncode == 2, proc.stderr
  assert "Traceback" not in proc.stderr
  lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("jaxskel: error:")]
  assert len(lines) == 1, proc.stderr
  for needle in needles:
    assert needle in lines[0], lines[0]


def test_version_and_help():
  proc = run("--version")
  assert proc.returncode == 0 and proc.stdout.strip() == f"jaxskel {jaxskel.__version__}"
  proc = run("--help")
  assert proc.returncode == 0
  for command in ("info", "convert", "bind"):
    assert command in proc.stdout
  for command in ("info", "convert", "bind"):
    assert run(command, "--help").returncode == 0


def test_info_reports_the_example(capsys):
  assert cli.main(["info", str(EXAMPLES / "humanoid.obj"), "--json"]) == 0
  report = json.loads(capsys.readouterr().out)
  assert report["components"] == 17  # one capsule per bone and a head sphere
  assert report["watertight"] is True
  assert report["faces"] == 7552
  assert report["volume"] > 0
  assert cli.main(["info", str(EXAMPLES / "humanoid.obj")]) == 0
  assert "watertight   yes" in capsys.readouterr().out


def test_bad_inputs_one_line_exit_2(tmp_path):
  (tmp_path / "empty.obj").write_bytes(b"")
  (tmp_path / "garbage.glb").write_bytes(os.urandom(256))
  (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
  (tmp_path / "noface.obj").write_text("v 0 0 0\nv 1 0 0\n")
  (tmp_path / "degenerate.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
  (tmp_path / "range.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
  (tmp_path / "model.fbx").write_bytes(b"Kaydara FBX Binary  \x00")
  (tmp_path / "cycle_rig.txt").write_text(
      "joints a 0 0 0\njoints b 0 1 0\njoints c 0 2 0\nroot a\nhier a b\nhier c b\nhier b c\n")
  (tmp_path / "unknown_rig.txt").write_text("joints a 0 0 0\njoints b 0 1 0\nroot a\nhier q b\n")
  cases = [
      (("info", tmp_path / "empty.obj"), ["empty.obj", "empty file"]),
      (("info", tmp_path / "garbage.glb"), ["garbage.glb", "corrupt"]),
      (("info", tmp_path / "nan.obj"), ["nan.obj", "NaN"]),
      (("info", tmp_path / "noface.obj"), ["no faces"]),
      (("info", tmp_path / "degenerate.obj"), ["degenerate"]),
      (("info", tmp_path / "range.obj"), ["out of range"]),
      (("info", tmp_path / "model.fbx"), ["model.fbx", "OBJ, PLY, STL, OFF, GLB"]),
      (("info", EXAMPLES / "humanoid.obj", "--max-faces", "100"), ["over the limit"]),
      (("bind", EXAMPLES / "humanoid.obj", tmp_path / "cycle_rig.txt", "-o", tmp_path / "o.json"),
       ["cycle_rig.txt"]),
      (("bind", EXAMPLES / "humanoid.obj", tmp_path / "unknown_rig.txt", "-o",
        tmp_path / "o.json"), ["unknown joint 'q'"]),
      (("bind", EXAMPLES / "humanoid.obj", EXAMPLES / "humanoid_rig.txt", "-o",
        tmp_path / "o.fbx"), ["unsupported output format"]),
      (("convert", EXAMPLES / "humanoid.obj", "--rig-out", tmp_path / "r.txt"), ["supported"]),
      (("info",), ["give a MESH, --model CONFIG or --runtime"]),
      (("train", "--config", "nope.py", "--workdir", tmp_path / "w"), ["not found"]),
      (("train", "--config", EXAMPLES.parent / "experiments" / "configs" / "cpu.py", "--workdir",
        tmp_path / "w", "--cfg.optim.lrr=1"), ["unknown config key", "valid keys"]),
      (("train", "--config", EXAMPLES.parent / "experiments" / "configs" / "cpu.py", "--workdir",
        tmp_path / "w", "--cfg.train.steps=many"), ["expected an integer"]),
      (("frobnicate",), ["invalid choice"]),
  ]
  for args, needles in cases:
    assert_one_line_error(run(*args), *needles)
  # Nothing half-written was left behind.
  assert not list(tmp_path.glob("o.*")) and not list(tmp_path.glob(".*partial*"))


def test_convert_of_unrigged_glb(tmp_path):
  import trimesh

  trimesh.creation.box().export(tmp_path / "box.glb")
  assert_one_line_error(run("convert", tmp_path / "box.glb", "--rig-out", tmp_path / "r.txt"),
                        "has no skin")
  assert not (tmp_path / "r.txt").exists()


def test_predict_without_a_model_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
  """No shipped model and no --checkpoint: one error line naming the missing model, exit 2,
  no output (the features are not computed either)."""
  from jaxskel import features, inference

  monkeypatch.setattr(inference, "default_model_path", lambda: None)
  monkeypatch.setattr(features, "extract", lambda *a, **k: pytest.fail("features computed"))
  out = tmp_path / "h.glb"
  assert cli.main(["predict", str(EXAMPLES / "humanoid.obj"), "-o", str(out)]) == 2
  captured = capsys.readouterr()
  lines = captured.err.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("jaxskel: error: predict: no model"), lines
  assert "--checkpoint" in lines[0] and str(out) in lines[0]
  assert captured.out == "" and list(tmp_path.iterdir()) == []
  # `--checkpoint default` names the same (missing) model, as in evaluate and tune.
  assert cli.main(["predict", str(EXAMPLES / "humanoid.obj"), "-o", str(out), "--checkpoint",
                   "default"]) == 2
  assert capsys.readouterr().err.startswith("jaxskel: error: predict: no model")


def test_predict_program_ends_without_finalisation_but_says_everything(tmp_path):
  # `jaxskel predict` as a program skips Python's finalisation (cli._end_now): its stdout
  # line (piped, so block-buffered), its exit code and its output file are all there.
  out = tmp_path / "h.json"
  proc = run("predict", EXAMPLES / "humanoid.obj", "-o", out, "--timings")
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.strip().endswith(f"-> {out}") and "joints" in proc.stdout
  assert "timings: " in proc.stderr and "Traceback" not in proc.stderr
  assert json.loads(out.read_text())["format"] == "jaxskel-skeleton/1"


def test_help_lists_every_command_in_order():
  names = [a for a in cli.build_parser()._subparsers._group_actions[0].choices]
  assert tuple(names) == cli.COMMANDS


def test_cpu_process_env_merges_glibc_tunables():
  """The malloc settings are added to GLIBC_TUNABLES; a tunable the user already set keeps its
  value; the result counts as tuned and adding again changes nothing."""
  from jaxskel import model

  env = model.cpu_process_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=4:glibc.foo=1",
                               "OTHER": "x"})
  got = env["GLIBC_TUNABLES"].split(":")
  assert got[:2] == ["glibc.malloc.arena_max=4", "glibc.foo=1"]
  assert sorted(got[2:]) == sorted(t for t in model.CPU_GLIBC_TUNABLES
                                   if not t.startswith("glibc.malloc.arena_max="))
  assert env["OTHER"] == "x"
  assert model.cpu_malloc_tuned(env) and not model.cpu_malloc_tuned({"OTHER": "x"})
  assert model.cpu_process_env(env) == env
  assert model.cpu_process_env({})["GLIBC_TUNABLES"] == ":".join(model.CPU_GLIBC_TUNABLES)


@pytest.mark.skipif(sys.platform != "linux" or __import__("platform").libc_ver()[0] != "glibc",
                    reason="the malloc settings are glibc tunables (Linux with glibc only)")
def test_the_command_runs_with_tuned_malloc():
  """`python -m jaxskel` re-executes itself with the glibc malloc settings (reported by
  `info --runtime`) and, with them, synchronous dispatch (an execution's buffers come from
  the calling thread's malloc arena); JAXSKEL_MALLOC=system runs with the system's settings
  and jax's asynchronous dispatch, as does JAXSKEL_ASYNC_DISPATCH=1."""
  def runtime(**env):
    e = {k: v for k, v in os.environ.items()
         if k not in ("GLIBC_TUNABLES", "JAXSKEL_MALLOC", "JAXSKEL_ASYNC_DISPATCH")}
    out = subprocess.run([sys.executable, "-m", "jaxskel", "info", "--runtime", "--json"],
                         capture_output=True, text=True, env={**e, **env}, check=True)
    return json.loads(out.stdout)

  from jaxskel import model
  tuned = runtime()
  assert tuned["malloc_tuned"] is True and tuned["async_dispatch"] is False
  assert tuned["glibc_tunables"] == ":".join(model.CPU_GLIBC_TUNABLES)
  plain = runtime(JAXSKEL_MALLOC="system")
  assert plain["malloc_tuned"] is False and plain["glibc_tunables"] == ""
  assert plain["async_dispatch"] is True
  assert runtime(JAXSKEL_ASYNC_DISPATCH="1")["async_dispatch"] is True
  assert tuned["backend"] == plain["backend"] == "cpu"
