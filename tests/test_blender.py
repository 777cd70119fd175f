"""Blender round trip (issue 18): the rigged GLBs jaxskel writes, imported in headless Blender.

The validator says a GLB is well formed; this says Blender reads it as a character: one armature
with the joints as bones in the same tree, every mesh bound to it (an Armature modifier, vertex
groups named after the joints), posing a bone moves the vertices it weights and leaves the rest
of the body still, and Blender's own export reads back with `jaxskel convert` as the same joints,
parents and positions.  Three GLBs: the README's example prediction, a real-dev character bound to
its own rig (`jaxskel bind`), and a procedural quadruped with its own rig and weights.

`tests/blender_roundtrip.py` runs inside Blender (no jaxskel there) and reports JSON; the
comparisons are made here.  Skips where `blender` is not on the PATH (`.ci/run` installs it).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxskel.io.export import read_skeleton, write_skeleton
from jaxskel.io.rig import read_rig_info

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "blender_roundtrip.py"
BLENDER = shutil.which("blender")
REAL_DEV_CHARACTER = "quaternius_Stag"  # 34 joints, IK helpers included, 5.5k vertices

pytestmark = pytest.mark.skipif(
    BLENDER is None, reason="blender is not on the PATH (.ci/run installs Debian's blender)")


def _jaxskel(*args) -> subprocess.CompletedProcess:
  proc = subprocess.run([sys.executable, "-m", "jaxskel", *map(str, args)], capture_output=True,
                        text=True, timeout=300, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr
  return proc


def _readme_example() -> Path:
  """The mesh of the README's first `jaxskel predict` command, so this follows the README."""
  text = (ROOT / "README.md").read_text(encoding="utf-8")
  return ROOT / re.search(r"jaxskel predict (\S+)", text).group(1)


def _glb(case: str, tmp_path: Path, request) -> Path:
  out = tmp_path / f"{case}.glb"
  if case == "readme":
    _jaxskel("predict", _readme_example(), "-o", out)
  elif case == "real_dev":
    conv = request.getfixturevalue("real_dev") / "converted"
    _jaxskel("bind", conv / f"{REAL_DEV_CHARACTER}.obj", conv / f"{REAL_DEV_CHARACTER}_rig.txt",
             "-o", out)
  else:
    from jaxskel.data.procedural import generate

    c = generate(0, category="quadruped")
    write_skeleton(c.rig.skeleton, out, mesh=c.mesh, weights=c.rig.weights)
  return out


def _parents(skeleton) -> dict[str, str | None]:
  return {n: (skeleton.names[p] if p >= 0 else None)
          for n, p in zip(skeleton.names, skeleton.parents)}


@pytest.mark.parametrize("case", ["readme", "real_dev", "procedural"])
def test_blender_round_trip(case, tmp_path, request):
  src = _glb(case, tmp_path, request)
  dst, result = tmp_path / f"{case}_blender.glb", tmp_path / f"{case}.json"
  # Blender finds its Python's home from `python3.X` on the PATH: put Blender's own folder
  # first, or a pyenv/virtualenv interpreter running pytest lends Blender its stdlib, without
  # the system numpy the glTF add-on needs.  --python-exit-code: a failing script fails here.
  env = dict(os.environ, PATH=os.pathsep.join([str(Path(BLENDER).resolve().parent),
                                               os.environ.get("PATH", "")]))
  proc = subprocess.run([BLENDER, "-b", "--factory-startup", "--python-exit-code", "1",
                         "--python", str(SCRIPT), "--", str(src), str(dst), str(result)],
                        capture_output=True, text=True, timeout=120, env=env)
  assert proc.returncode == 0 and result.is_file(), proc.stdout[-3000:] + proc.stderr[-3000:]
  r = json.loads(result.read_text())
  skeleton = read_skeleton(src)
  parents = _parents(skeleton)

  # One armature, the joints as its bones, in the same tree (Blender keeps glTF node names).
  assert len(r["armatures"]) == 1, r["armatures"]
  assert {b["name"]: b["parent"] for b in r["bones"]} == parents

  # Every mesh skinned to that armature; groups are joints and cover every weighted joint.
  assert r["meshes"]
  weighted = _weighted_joints(src, tmp_path)
  for m in r["meshes"]:
    assert m["modifier_armatures"] == r["armatures"], m["modifier_armatures"]
    assert set(m["groups"]) <= set(skeleton.names)
    assert set(m["weighted_groups"]) == weighted
    assert m["rest_max"] < 1e-5 * r["size"]  # the rest pose is the bind pose

  # Posing: each bone moves its heavily weighted vertices and leaves unrelated ones exactly.
  poses = {p["bone"]: p for p in r["poses"]}
  assert set(poses) == set(skeleton.names)
  moved = [p for p in poses.values() if p["heavy"]]
  assert len(moved) >= min(10, len(weighted)), len(moved)
  for p in moved:
    assert p["moved_median"] > 1e-3 * r["size"], p
  stills = [p for p in poses.values() if p["still"]]
  assert len(stills) >= 0.8 * skeleton.num_joints  # not the root: every vertex is its family's
  for p in stills:
    assert p["still_max"] < 1e-5 * r["size"], p

  # Blender's export reads back as the same skeleton: names, parents, world positions.
  rig_out = tmp_path / f"{case}_blender_rig.txt"
  _jaxskel("convert", dst, "--rig-out", rig_out)
  back = read_rig_info(rig_out).skeleton
  assert _parents(back) == parents
  diag = float(np.linalg.norm(np.ptp(skeleton.joints, axis=0)))
  where = dict(zip(skeleton.names, skeleton.joints))
  err = max(float(np.abs(where[n] - j).max()) for n, j in zip(back.names, back.joints))
  assert err < 1e-4 * max(diag, r["size"]), err


def _weighted_joints(glb: Path, tmp_path: Path) -> set[str]:
  """The joints some vertex of the GLB jaxskel wrote is weighted to, as `jaxskel convert` reads
  them (an unweighted joint gets no vertex group from Blender's importer, or an empty one)."""
  out = tmp_path / f"{glb.stem}_rig.txt"
  _jaxskel("convert", glb, "--rig-out", out)
  rig = read_rig_info(out)
  return {n for n, w in zip(rig.skeleton.names, rig.weights.sum(0)) if w > 0}
