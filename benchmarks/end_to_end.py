"""The README's main command end to end: `jaxskel predict MESH -o OUT.glb` on a ~20k-face mesh,
from process start to the written GLB, with the seconds of each stage.

    python benchmarks/end_to_end.py [--mesh examples/makehuman_body.obj] [--runs 3] [--json OUT]
    python benchmarks/end_to_end.py --faces 20000        # a generated capsule humanoid instead
    python benchmarks/end_to_end.py --ab /work/base --runs 5   # this checkout against another

The mesh is the README's example (`examples/makehuman_body.obj`, a MakeHuman body of 26,756
faces) unless --faces asks for the project's capsule humanoid with enough sections for that
face count (written to a temporary OBJ).  Each run is a fresh `python -m jaxskel predict`
process, timed from before `subprocess.run` to its exit (Python start-up and imports included); the CLI's
`--timings` line gives the stages (model load, mesh load, features, encoder, decoder,
symmetry, skeleton = soft-NMS + MST, bind+write = bone-heat skinning + GLB).  The first run uses
an empty XLA compilation cache (as on a fresh install: it includes compiling the network and
the feature kernels); the following runs reuse the cache the first one wrote, as every later
invocation on that machine does.  The machine is the 2-core CPU unless JAX finds an accelerator.

`--ab OTHER` times another checkout (a folder with its own ``jaxskel`` package, e.g. the commit
before a change) the same way in the same run, runs alternating (this, other, this, ...; each
with its own cache, the first run of each cold), and prints both medians and their ratio per
stage and in all, and whether every run wrote the same GLB bytes: on a loaded or drifting
machine only such ratios compare.  The JSON holds the CPU model, the command and every run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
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


def cpu_model() -> str:
  """The CPU's model name (lscpu's "Model name", from /proc/cpuinfo) and core count."""
  name = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as f:
      name = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), name)
  except OSError:
    pass
  return f"{name}, {os.cpu_count()} logical CPUs"


def environment(bytecode_cache: bool) -> str:
  """What besides the checkout sets the start-up time: the bytecode cache and the versions."""
  from importlib import metadata

  vers = ", ".join(f"{d} {metadata.version(d)}" for d in ("jax", "ml_dtypes", "numpy", "scipy"))
  return f"bytecode cache {'on' if bytecode_cache else 'off'}; {vers}"


def predict_command(mesh: Path, out: Path, model: str | None) -> list[str]:
  cmd = [sys.executable, "-m", "jaxskel", "predict", str(mesh), "-o", str(out), "--timings"]
  return cmd + (["--checkpoint", model] if model else [])


def run_once(mesh: Path, out: Path, cache: Path, model: str | None, root: Path = ROOT, *,
             bytecode_cache: bool = True) -> dict:
  """One `jaxskel predict` process of the checkout at `root` (its working directory and only
  entry on PYTHONPATH, so it imports that checkout's package).  `bytecode_cache`: the process may
  keep compiled modules, as a user's Python does (this work area sets PYTHONDONTWRITEBYTECODE=1,
  which makes every process compile jaxskel's sources again, ~0.1 s)."""
  env = {**os.environ, "JAXSKEL_CACHE": str(cache), "PYTHONPATH": str(root)}
  if bytecode_cache:
    env.pop("PYTHONDONTWRITEBYTECODE", None)
  t0 = time.perf_counter()
  proc = subprocess.run(predict_command(mesh, out, model), capture_output=True, text=True,
                        env=env, cwd=root)
  wall = time.perf_counter() - t0
  if proc.returncode != 0 or not out.exists():
    raise SystemExit(f"predict failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
  line = next((l for l in proc.stderr.splitlines() if l.startswith("timings: ")), "")
  stages = {}
  for part in line[len("timings: "):].split(", "):
    if part:
      name, sec = part.rsplit(" ", 1)
      stages[name] = float(sec.rstrip("s"))
  digest = hashlib.sha256(out.read_bytes()).hexdigest()
  return {"wall_s": wall, "stages": stages, "stdout": proc.stdout.strip(), "sha256": digest}


def medians(runs: list[dict]) -> dict:
  """Median seconds of each stage and of the wall time over `runs` (stages in run order)."""
  names = sorted({k for r in runs for k in r["stages"]}, key=list(runs[0]["stages"]).index)
  out = {k: statistics.median(r["stages"].get(k, 0.0) for r in runs) for k in names}
  out["wall"] = statistics.median(r["wall_s"] for r in runs)
  return out


def ab(mesh: Path, label: str, args, tmp: Path) -> dict:
  """This checkout (A) against `args.ab` (B), runs alternating; prints medians and B/A."""
  roots = {"A": ROOT, "B": args.ab.resolve()}
  runs = {"A": [], "B": []}
  for i in range(args.runs):
    for side, root in roots.items():
      r = run_once(mesh, tmp / f"{side}{i}.glb", tmp / f"cache{side}", args.model, root,
                   bytecode_cache=not args.no_bytecode_cache)
      runs[side].append(r)
      print(f"run {i + 1} {side} ({'cold' if i == 0 else 'warm'} cache): {r['wall_s']:.2f} s  "
            + ", ".join(f"{k} {v:.2f}" for k, v in r["stages"].items()), flush=True)
  warm = {side: rs[1:] or rs for side, rs in runs.items()}
  med = {side: medians(rs) for side, rs in warm.items()}
  same = len({r["sha256"] for rs in runs.values() for r in rs}) == 1
  print(f"\nmesh: {label}; CPU: {cpu_model()}; {args.runs} runs each, alternating, "
        "medians of the warm ones")
  print(environment(not args.no_bytecode_cache))
  print(f"A = {roots['A']}\nB = {roots['B']}\n")
  print(f"{'stage':<12} {'A s':>8} {'B s':>8} {'A/B':>7}")
  for k in med["A"]:
    a, b = med["A"][k], med["B"].get(k, float("nan"))
    print(f"{k:<12} {a:8.2f} {b:8.2f} {a / b if b > 0 else float('nan'):7.3f}")
  print(f"\nwall = process start to GLB written; cold cache: A {runs['A'][0]['wall_s']:.2f} s, "
        f"B {runs['B'][0]['wall_s']:.2f} s; every run wrote the same GLB bytes: "
        f"{'yes' if same else 'NO'}")
  return {"A": str(roots["A"]), "B": str(roots["B"]), "runs": runs, "medians": med,
          "ratio_A_over_B": {k: med["A"][k] / med["B"][k] for k in med["A"]
                             if med["B"].get(k, 0) > 0},
          "same_glb": same}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--mesh", type=Path, default=ROOT / "examples" / "makehuman_body.obj")
  p.add_argument("--faces", type=int, default=None, help="use a generated capsule humanoid "
                 "of at least this many faces instead of --mesh")
  p.add_argument("--runs", type=int, default=3, help="runs in all (the first with a cold cache)")
  p.add_argument("--model", default=None, help="a model folder (default: the shipped one)")
  p.add_argument("--json", type=Path, default=None)
  p.add_argument("--ab", type=Path, default=None, metavar="OTHER_CHECKOUT",
                 help="also time this other checkout, runs alternating, and print the ratios")
  p.add_argument("--no-bytecode-cache", action="store_true",
                 help="keep PYTHONDONTWRITEBYTECODE from the environment (default: unset it, "
                      "as a user's Python keeps compiled modules)")
  args = p.parse_args(argv)
  with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    if args.faces:
      mesh = tmp / "humanoid.obj"
      n = make_mesh(args.faces, mesh)
      label = f"capsule humanoid, {n} faces"
    else:
      from jaxskel.io.meshes import load_mesh

      mesh = args.mesh.resolve()
      n = len(load_mesh(mesh).faces)
      label = f"{mesh.name}, {n} faces"
    info = {"mesh": label, "faces": n, "cpu": cpu_model(), "benchmark": sys.argv,
            "predict": predict_command(mesh, Path("OUT.glb"), args.model)}
    if args.ab:
      info.update(ab(mesh, label, args, tmp))
    else:
      info.update(single(mesh, label, args, tmp))
  if args.json:
    args.json.write_text(json.dumps(info, indent=1))


def single(mesh: Path, label: str, args, tmp: Path) -> dict:
  runs = []
  for i in range(args.runs):
    out = tmp / f"out{i}.glb"
    runs.append(run_once(mesh, out, tmp / "cache", args.model,
                         bytecode_cache=not args.no_bytecode_cache))
    r = runs[-1]
    print(f"run {i + 1} ({'cold' if i == 0 else 'warm'} cache): {r['wall_s']:.2f} s  "
          + ", ".join(f"{k} {v:.2f}" for k, v in r["stages"].items()), flush=True)
  warm = runs[1:] or runs
  med = medians(warm)
  print(f"\nmesh: {label}; CPU: {cpu_model()}; {len(runs)} runs, medians of the warm ones")
  print(environment(not args.no_bytecode_cache) + "\n")
  print(f"{'stage':<12} {'seconds':>8}")
  for k, v in med.items():
    if k != "wall":
      print(f"{k:<12} {v:8.2f}")
  print(f"{'wall':<12} {med['wall']:8.2f}   (process start to GLB written; cold cache: "
        f"{runs[0]['wall_s']:.2f} s)")
  return {"runs": runs, "medians": med, "warm_wall_s": med["wall"],
          "cold_wall_s": runs[0]["wall_s"]}


if __name__ == "__main__":
  main()
