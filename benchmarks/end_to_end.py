"""The README's main command end to end: `jaxskel predict MESH -o OUT.glb` on a ~20k-face mesh,
from process start to the written GLB, with the seconds of each stage.

    python benchmarks/end_to_end.py [--mesh examples/makehuman_body.obj] [--runs 3] [--json OUT]
    python benchmarks/end_to_end.py --faces 20000        # a generated capsule humanoid instead

The mesh is the README's example (`examples/makehuman_body.obj`, a MakeHuman body of 26,756
faces) unless --faces asks for the project's capsule humanoid with enough sections for that
face count (written to a temporary OBJ).  Each run is a fresh `python -m jaxskel predict` process, timed
from before `subprocess.run` to its exit (Python start-up and imports included); the CLI's
`--timings` line gives the stages (model load, mesh load, features, encoder, decoder,
symmetry, skeleton = soft-NMS + MST, bind+write = bone-heat skinning + GLB).  The first run uses
an empty XLA compilation cache (as on a fresh install: it includes compiling the network and
the feature kernels); the following runs reuse the cache the first one wrote, as every later
invocation on that machine does.  The machine is the 2-core CPU unless JAX finds an accelerator.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make_mesh(faces: int, path: Path) -> int:
  from jaxskel.examples import capsule_humanoid
  from jaxskel.io.meshes import save_mesh

  sections = 8
  while True:
    mesh, _ = capsule_humanoid(sections=sections)
    if len(mesh.faces) >= faces:
      break
    sections += 1
  save_mesh(path, mesh)
  return len(mesh.faces)


def run_once(mesh: Path, out: Path, cache: Path, model: str | None) -> dict:
  cmd = [sys.executable, "-m", "jaxskel", "predict", str(mesh), "-o", str(out), "--timings"]
  if model:
    cmd += ["--checkpoint", model]
  env = {**os.environ, "JAXSKEL_CACHE": str(cache)}
  t0 = time.perf_counter()
  proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
  wall = time.perf_counter() - t0
  if proc.returncode != 0 or not out.exists():
    raise SystemExit(f"predict failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
  line = next((l for l in proc.stderr.splitlines() if l.startswith("timings: ")), "")
  stages = {}
  for part in line[len("timings: "):].split(", "):
    if part:
      name, sec = part.rsplit(" ", 1)
      stages[name] = float(sec.rstrip("s"))
  return {"wall_s": wall, "stages": stages, "stdout": proc.stdout.strip()}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--mesh", type=Path, default=ROOT / "examples" / "makehuman_body.obj")
  p.add_argument("--faces", type=int, default=None, help="use a generated capsule humanoid "
                 "of at least this many faces instead of --mesh")
  p.add_argument("--runs", type=int, default=3, help="runs in all (the first with a cold cache)")
  p.add_argument("--model", default=None, help="a model folder (default: the shipped one)")
  p.add_argument("--json", type=Path, default=None)
  args = p.parse_args(argv)
  with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    if args.faces:
      mesh = tmp / "humanoid.obj"
      n = make_mesh(args.faces, mesh)
      label = f"capsule humanoid, {n} faces"
    else:
      from jaxskel.io.meshes import load_mesh

      mesh = args.mesh
      n = len(load_mesh(mesh).faces)
      label = f"{mesh.name}, {n} faces"
    runs = []
    for i in range(args.runs):
      out = tmp / f"out{i}.glb"
      runs.append(run_once(mesh, out, tmp / "cache", args.model))
      r = runs[-1]
      print(f"run {i + 1} ({'cold' if i == 0 else 'warm'} cache): {r['wall_s']:.2f} s  "
            + ", ".join(f"{k} {v:.2f}" for k, v in r["stages"].items()), flush=True)
  warm = runs[1:] or runs
  stages = sorted({k for r in warm for k in r["stages"]}, key=list(warm[0]["stages"]).index)
  print(f"\nmesh: {label}; {len(runs)} runs, medians of the warm ones\n")
  print(f"{'stage':<12} {'seconds':>8}")
  for k in stages:
    print(f"{k:<12} {statistics.median(r['stages'].get(k, 0.0) for r in warm):8.2f}")
  wall = statistics.median(r["wall_s"] for r in warm)
  print(f"{'wall':<12} {wall:8.2f}   (process start to GLB written; cold cache: "
        f"{runs[0]['wall_s']:.2f} s)")
  if args.json:
    args.json.write_text(json.dumps({"mesh": label, "faces": n, "runs": runs, "warm_wall_s": wall,
                                     "cold_wall_s": runs[0]["wall_s"]}, indent=1))


if __name__ == "__main__":
  main()
