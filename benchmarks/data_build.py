"""Characters per minute of `jaxskel data build` (48³, augmentation and a coarsened copy, as the
cpu preset's data is built) and where a character's time goes.

    python benchmarks/data_build.py [-n 12] [--workers 2] [--reps 2] [--json OUT]
    python benchmarks/data_build.py --ab /tmp/c8577a3 -n 12 --reps 3   # A/B against a checkout
    python benchmarks/data_build.py --source gltf -n 4                 # a few artist .glb files
    python benchmarks/data_build.py --source makehuman -n 2            # 2 bodies × 5 rigs
    python benchmarks/data_build.py --stages-only                      # the stage table alone

Two measurements, because they answer different questions:

* **Stages** (in this process, one worker, this checkout's package): `dataset.build` with the
  library calls it makes wrapped in timers, so the table says where a character's seconds go:
  generation (the item's loader), augmentation (`augment.variants`, with its posing and its
  self-penetration test, the winding numbers, as sub-rows), features per record, coarsening
  (bone diameters and `augment.coarsen`), granularity, record encoding, writing (items and
  markers) and packing.  The first character is built apart (its seconds include compiling
  the feature and winding-number programs, which every worker process pays once) and left out
  of the per-character figures.
* **Throughput**: the shipped command, ``python -m jaxskel data build ... --workers W`` as a fresh
  process into a fresh folder, timed from process start to exit (imports, worker start-up,
  their compilations and packing included) and as the build's own seconds
  (``last_build.seconds`` in the manifest, what the command prints), and the CPU seconds of
  the process and its workers (less sensitive than wall time to other jobs on the machine).
  ``--ab DIR`` runs the same build from another checkout (its own ``PYTHONPATH``),
  interleaved A B B A A B ..., and compares the two builds' records byte for byte
  (``items/*.npz``: same seed, same records).

The machine is shared and its speed changes from day to day, so compare ratios taken in one
run.  Every build gets a fresh ``JAXSKEL_CACHE`` (an empty XLA compilation cache, the wheels
linked), so no build reuses another's compiled programs.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import glob
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the stages measure this checkout, not an installed jaxskel
ARTIST = ROOT.parent / "shared" / "data" / "train-artist" / "originals"


def cpu_model() -> str:
  try:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} CPUs)"
  except OSError:
    pass
  return f"{platform.processor() or platform.machine()} ({os.cpu_count()} CPUs)"


def artist_files(n: int, folder: Path) -> Path:
  """A temporary folder with links to `n` self-contained .glb files of the artist data (one
  pack after another, sorted), for ``--source gltf``."""
  files = sorted(folder.rglob("*.glb"))[:n]
  if not files:
    raise SystemExit(f"no .glb files under {folder}")
  tmp = Path(tempfile.mkdtemp(prefix="jaxskel-artist-"))
  for f in files:
    os.symlink(f, tmp / f"{f.parent.name}_{f.name}")
  return tmp


def build_args(args, out: str) -> list[str]:
  """The `jaxskel data build` arguments of this benchmark's build."""
  cmd = ["data", "build", "--source", args.source]
  if args.source == "gltf":
    cmd.append(str(args.artist))
  else:
    cmd += ["-n", str(args.n)]
  return cmd + ["--resolution", str(args.resolution), "--augment", str(args.augment),
                "--coarse", str(args.coarse), "--workers", str(args.workers), "--out", out]


# ------------------------------------------------------------------------------------ stages


class Timers:
  """Seconds and calls per stage name; `wrap` times a function under a name."""

  def __init__(self):
    self.seconds: dict[str, float] = {}
    self.calls: dict[str, int] = {}

  def wrap(self, name, fn):
    @functools.wraps(fn)
    def timed(*a, **k):
      t0 = time.perf_counter()
      try:
        return fn(*a, **k)
      finally:
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
        self.calls[name] = self.calls.get(name, 0) + 1
    return timed

  def take(self) -> tuple[dict, dict]:
    out = dict(self.seconds), dict(self.calls)
    self.seconds.clear()
    self.calls.clear()
    return out


STAGES = ("generation", "augmentation", "  posing (LBS)", "  penetration test",
          "features", "coarsening", "granularity", "record encoding", "writing", "packing")


@contextlib.contextmanager
def instrumented(timers: Timers):
  """Wraps the library calls `dataset.build` makes (module attributes, restored after)."""
  from jaxskel import augment, features
  from jaxskel.data import dataset
  from jaxskel.io import atomic

  patches = [(augment, "variants", "augmentation"), (augment, "pose", "  posing (LBS)"),
             (augment, "self_penetration", "  penetration test"),
             (features, "extract", "features"), (dataset, "bone_diameters", "coarsening"),
             (augment, "coarsen", "coarsening"), (dataset, "granularity", "granularity"),
             (dataset, "encode_record", "record encoding"), (atomic, "write_bytes", "writing"),
             (atomic, "write_text", "writing"), (dataset, "pack", "packing")]
  saved = [(mod, attr, getattr(mod, attr)) for mod, attr, _ in patches]
  try:
    for mod, attr, name in patches:
      setattr(mod, attr, timers.wrap(name, getattr(mod, attr)))
    yield
  finally:
    for mod, attr, fn in saved:
      setattr(mod, attr, fn)


def items_of(args) -> list:
  from jaxskel.data import dataset

  if args.source == "procedural":
    return dataset.procedural_items(args.n, 0)
  if args.source == "makehuman":
    return dataset.makehuman_items(args.n, 0)
  return dataset.gltf_items(args.artist)


def stages(args) -> dict:
  """Builds the items in this process (one worker), the first apart; per-stage seconds."""
  import dataclasses

  from jaxskel.data import dataset

  timers = Timers()
  items = [dataclasses.replace(it, load=timers.wrap("generation", it.load))
           for it in items_of(args)]
  cfg = dataset.BuildConfig(resolution=args.resolution, augment=args.augment, coarse=args.coarse)
  out = tempfile.mkdtemp(prefix="jaxskel-stages-")
  quiet = lambda m: None  # noqa: E731
  try:
    with instrumented(timers):
      t0 = time.perf_counter()
      dataset.build(items[:1], out, cfg=cfg, log=quiet)
      first_wall = time.perf_counter() - t0
      first, _ = timers.take()
      t0 = time.perf_counter()
      manifest = dataset.build(items, out, cfg=cfg, log=quiet)
      wall = time.perf_counter() - t0
      seconds, calls = timers.take()
  finally:
    shutil.rmtree(out, ignore_errors=True)
  rest = len(items) - 1
  inner = ("  posing (LBS)", "  penetration test")
  other = wall - sum(v for k, v in seconds.items() if k not in inner)
  records = sum(s["records"] for s in manifest["splits"].values())
  return {"characters": rest, "records": records, "wall_s": wall,
          "first_character_s": first_wall, "first_character_stages_s": first,
          "seconds": {**seconds, "other": other}, "calls": calls,
          "per_character_s": {k: v / max(rest, 1) for k, v in {**seconds, "other": other}.items()}}


def print_stages(st: dict) -> None:
  n = max(st["characters"], 1)
  print(f"\nstages, one worker in-process: {st['characters']} characters after the first "
        f"({st['records']} records in all), {st['wall_s']:.1f} s = "
        f"{st['wall_s'] / n:.2f} s per character; the first character "
        f"{st['first_character_s']:.1f} s (compilations included)")
  print(f"{'stage':<22} {'s total':>8} {'s / char':>9} {'share':>6} {'calls':>6}")
  for name in (*STAGES, "other"):
    s = st["seconds"].get(name)
    if s is None:
      continue
    print(f"{name:<22} {s:8.2f} {s / n:9.3f} {100 * s / st['wall_s']:5.1f}% "
          f"{st['calls'].get(name, ''):>6}")


# -------------------------------------------------------------------------------- throughput


def fresh_cache() -> str:
  """A new ``JAXSKEL_CACHE`` folder: an empty XLA compilation cache (as on a first build) with
  the downloaded wheels (MakeHuman's assets) linked from the user's cache."""
  cache = tempfile.mkdtemp(prefix="jaxskel-cache-")
  base = Path(os.environ.get("JAXSKEL_CACHE") or Path.home() / ".cache" / "jaxskel")
  if (base / "wheels").is_dir():
    os.symlink(base / "wheels", os.path.join(cache, "wheels"))
  return cache


def one_build(tree: Path, args) -> dict:
  """`python -m jaxskel data build` from checkout `tree` into a fresh folder; wall seconds,
  the build's own seconds and the records' bytes by file name."""
  out = tempfile.mkdtemp(prefix="jaxskel-build-")
  cache = fresh_cache()
  env = {**os.environ, "PYTHONPATH": str(tree), "JAXSKEL_CACHE": cache}
  env.pop("JAX_COMPILATION_CACHE_DIR", None)
  cmd = [sys.executable, "-m", "jaxskel", *build_args(args, os.path.join(out, "d"))]
  try:
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if proc.returncode != 0:
      raise SystemExit(f"{tree}: build failed ({proc.returncode}): {proc.stderr.strip()[-600:]}")
    d = os.path.join(out, "d")
    manifest = json.loads(Path(d, "manifest.json").read_text())
    records = {os.path.basename(p): Path(p).read_bytes()
               for p in sorted(glob.glob(os.path.join(d, "items", "*.npz")))}
    skipped = manifest["last_build"]["skipped"]
  finally:
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(cache, ignore_errors=True)
  built = manifest["last_build"]["characters"] - skipped
  return {"wall_s": wall, "build_s": manifest["last_build"]["seconds"], "cpu_s": cpu,
          "characters": built, "skipped": skipped, "records": records}


def throughput(args) -> dict:
  trees = {"this checkout": ROOT}
  if args.ab:
    trees = {"A " + str(args.ab): Path(args.ab).resolve(), "B this checkout": ROOT}
  runs = {k: [] for k in trees}
  first_records = {}
  for rep in range(args.reps):
    order = list(trees.items()) if rep % 2 == 0 else list(trees.items())[::-1]
    for name, tree in order:
      r = one_build(tree, args)
      first_records.setdefault(name, r.pop("records"))
      r.pop("records", None)
      runs[name].append(r)
      print(f"  rep {rep + 1} {name}: {r['characters']} characters, wall {r['wall_s']:.1f} s, "
            f"build {r['build_s']:.1f} s, CPU {r['cpu_s']:.1f} s", file=sys.stderr)
  summary = {}
  for name, rs in runs.items():
    wall = statistics.median(r["wall_s"] for r in rs)
    build = statistics.median(r["build_s"] for r in rs)
    cpu = statistics.median(r["cpu_s"] for r in rs)
    n = rs[0]["characters"]
    summary[name] = {"runs": rs, "median_wall_s": wall, "median_build_s": build,
                     "median_cpu_s": cpu, "characters": n,
                     "characters_per_min_wall": 60 * n / wall,
                     "characters_per_min_build": 60 * n / build,
                     "characters_per_cpu_min": 60 * n / cpu}
  out = {"builds": summary}
  if args.ab:
    (a, ra), (b, rb) = first_records.items()
    same = sorted(set(ra) & set(rb))
    out["records_identical"] = (set(ra) == set(rb) and all(ra[k] == rb[k] for k in same))
    out["records_differing"] = [k for k in same if ra[k] != rb[k]] + sorted(set(ra) ^ set(rb))
    sa, sb = summary[a], summary[b]
    out["speedup_wall"] = sa["median_wall_s"] / sb["median_wall_s"]
    out["speedup_build"] = sa["median_build_s"] / sb["median_build_s"]
    out["speedup_cpu"] = sa["median_cpu_s"] / sb["median_cpu_s"]
  return out


def print_throughput(tp: dict, args) -> None:
  print(f"\nthroughput: `jaxskel {' '.join(build_args(args, 'OUT'))}`, median of {args.reps}")
  print(f"{'checkout':<28} {'chars':>6} {'wall s':>8} {'build s':>8} {'CPU s':>7} "
        f"{'chars/min wall':>15} {'chars/min build':>16} {'chars/CPU-min':>14}")
  for name, s in tp["builds"].items():
    print(f"{name[-28:]:<28} {s['characters']:6d} {s['median_wall_s']:8.1f} "
          f"{s['median_build_s']:8.1f} {s['median_cpu_s']:7.1f} "
          f"{s['characters_per_min_wall']:15.1f} {s['characters_per_min_build']:16.1f} "
          f"{s['characters_per_cpu_min']:14.1f}")
  if "speedup_wall" in tp:
    print(f"B / A characters per minute: {tp['speedup_wall']:.2f}× (wall), "
          f"{tp['speedup_build']:.2f}× (build seconds), {tp['speedup_cpu']:.2f}× (per CPU "
          f"second); records byte-identical: "
          f"{tp['records_identical']}" + ("" if tp["records_identical"] else
                                          f" (differ: {', '.join(tp['records_differing'][:8])})"))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("-n", type=int, default=12, help="characters (makehuman: bodies, 5 rigs each; "
                 "gltf: files)")
  p.add_argument("--source", choices=("procedural", "gltf", "makehuman"), default="procedural")
  p.add_argument("--artist", type=Path, default=ARTIST, help="folder of the artist originals")
  p.add_argument("--resolution", type=int, default=48)
  p.add_argument("--augment", type=int, default=1)
  p.add_argument("--coarse", type=int, default=1)
  p.add_argument("--workers", type=int, default=2)
  p.add_argument("--reps", type=int, default=2, help="builds per checkout (interleaved)")
  p.add_argument("--ab", type=Path, help="another checkout to build with, A/B against this one")
  p.add_argument("--stages-only", action="store_true")
  p.add_argument("--no-stages", action="store_true")
  p.add_argument("--json", type=Path, help="also write the results here")
  args = p.parse_args(argv)
  if args.source == "gltf":
    args.artist = artist_files(args.n, args.artist)
  result = {"cpu": cpu_model(), "command": " ".join([sys.executable, *sys.argv]),
            "build_command": "jaxskel " + " ".join(build_args(args, "OUT"))}
  print(f"CPU: {result['cpu']}\ncommand: {result['command']}")
  try:
    if not args.no_stages:
      result["stages"] = stages(args)
      print_stages(result["stages"])
    if not args.stages_only:
      result["throughput"] = throughput(args)
      print_throughput(result["throughput"], args)
  finally:
    if args.source == "gltf":
      shutil.rmtree(args.artist, ignore_errors=True)
  text = json.dumps(result, indent=1, default=str)
  print("\n" + text)
  if args.json:
    args.json.write_text(text)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
