"""Times the feature channels (`jaxskel.features.extract`) at 88³ on the real-dev meshes and on
subdivided ones of 20k and 51k faces, and compares the SDF with `trimesh.proximity.signed_distance`
on the same grid points.

    python benchmarks/features.py                       # table on stdout
    python benchmarks/features.py --json bench.json     # and the numbers as JSON
    python benchmarks/features.py --cases Frog-20k Ghost-51k --resolution 64

Every case runs in a fresh subprocess (so the peak RSS is that case's, and the first, "cold"
extraction includes JAX's compilations); the "warm" row is the second extraction in the same
process, what a long-running process (training-data preparation, a server) pays.  Times are
wall-clock seconds; on a shared machine they are noisy.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REAL_DEV = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-dev" / "converted"
STAGES = ("prepare", "sdf", "sampling", "curvature", "lsd", "density", "mask")
SYNTHETIC = {"Frog-20k": ("Frog", 1), "Ghost-51k": ("Ghost", 2)}  # mesh, midpoint subdivisions


def _load_case(name: str):
  import numpy as np
  import trimesh

  from jaxskel.io.meshes import load_mesh

  base, levels = SYNTHETIC.get(name, (name, 0))
  mesh = load_mesh(REAL_DEV / f"quaternius_{base}.obj")
  v, f = mesh.vertices, mesh.faces
  for _ in range(levels):
    v, f = trimesh.remesh.subdivide(v, f)
  return np.asarray(v), np.asarray(f)


def run_case(name: str, resolution: int, engine: str, trimesh_points: int, seed: int) -> dict:
  """One case, in this process: cold and warm extraction, then the trimesh comparison."""
  import numpy as np
  import trimesh

  from jaxskel.features import FeatureConfig, extract_timed, grid_for, prepare_mesh
  from jaxskel.io.meshes import normalize

  t_import = time.perf_counter()
  v, f = _load_case(name)
  cfg = FeatureConfig(resolution=resolution, lsd_engine=engine)
  rows = {}
  for label in ("cold", "warm"):
    t0 = time.perf_counter()
    vol, info = extract_timed(v, f, cfg=cfg)
    total = time.perf_counter() - t0
    rows[label] = {**{k: round(info["seconds"][k], 4) for k in STAGES}, "total": round(total, 4)}
  peak_extract = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  out = {"case": name, "faces": int(len(f)), "vertices": int(len(v)), "resolution": resolution,
         "lsd_engine": info["lsd_engine"], "samples": info["samples"], **rows,
         "peak_rss_mib": round(peak_extract, 1),
         "interior_voxels": int(vol.interior.sum()), "surface_voxels": int(vol.surface.sum())}
  if trimesh_points:
    # the same grid points: a random subset of the voxel centres, in the normalised frame
    vc, fc, _ = prepare_mesh(v, f, cfg=cfg)
    vn, _ = normalize(vc)
    grid = grid_for(vn, cfg=cfg)
    rng = np.random.default_rng(seed)
    flat = rng.choice(resolution ** 3, min(trimesh_points, resolution ** 3), replace=False)
    ijk = np.stack(np.unravel_index(flat, (resolution,) * 3), 1)
    pts = grid.index_to_point(ijk)
    mesh = trimesh.Trimesh(vn, fc, process=False)
    t0 = time.perf_counter()
    # trimesh: positive inside; in chunks (its candidate search refuses large batches)
    ref = -np.concatenate([trimesh.proximity.signed_distance(mesh, pts[s:s + 500])
                           for s in range(0, len(pts), 500)])
    t_tm = time.perf_counter() - t0
    ours = vol.sdf.reshape(-1)[flat].astype(np.float64)
    h = vol.voxel_size
    mag = np.abs(np.abs(ours) - np.abs(ref)) / h
    away = np.abs(ref) > 0.5 * h
    disagree = np.flatnonzero(away & (np.sign(ours) != np.sign(ref)))
    judge = disagree[:300]
    from jaxskel.data.procedural import winding_numbers  # exact, float64
    from jaxskel.io.meshes import Mesh

    w = winding_numbers(Mesh(vn, fc), pts[judge])
    ours_right = int(np.sum((ours[judge] < 0) == (w > 0.5)))
    ours_per_point = rows["warm"]["sdf"] / resolution ** 3
    out["trimesh_sdf"] = {
        "points": int(len(pts)), "seconds": round(t_tm, 3),
        "seconds_per_point": t_tm / len(pts), "ours_seconds_per_point": ours_per_point,
        "time_ratio_trimesh_over_ours": round((t_tm / len(pts)) / ours_per_point, 1),
        "abs_distance_error_voxels_max": float(mag.max()),
        "abs_distance_error_voxels_mean": float(mag.mean()),
        "sign_disagreements_beyond_half_voxel": int(len(disagree)),
        "disagreements_judged_by_exact_winding_number": int(len(judge)),
        "judged_ours_right": ours_right, "judged_trimesh_right": int(len(judge) - ours_right),
    }
  out["wall_seconds_case"] = round(time.perf_counter() - t_import, 2)
  return out


def _cases() -> list[str]:
  real = sorted(Path(p).stem.split("quaternius_", 1)[1]
                for p in glob.glob(str(REAL_DEV / "quaternius_*.obj")))
  return real + list(SYNTHETIC)


def _table(results: list[dict]) -> str:
  head = (f"{'case':16s} {'faces':>6s} {'run':>4s} " + " ".join(f"{s:>9s}" for s in STAGES)
          + f" {'total':>7s} {'peakMiB':>8s} {'trimesh×':>8s} {'errmax':>7s}")
  lines = [head, "-" * len(head)]
  for r in results:
    for label in ("cold", "warm"):
      row = r[label]
      tm = r.get("trimesh_sdf", {})
      ratio = tm.get("time_ratio_trimesh_over_ours", float("nan"))
      err = tm.get("abs_distance_error_voxels_max", float("nan"))
      tail = f" {r['peak_rss_mib']:8.0f} {ratio:8.1f} {err:7.3f}" if label == "warm" else ""
      lines.append(f"{r['case']:16s} {r['faces']:6d} {label:>4s} "
                   + " ".join(f"{row[s]:9.3f}" for s in STAGES) + f" {row['total']:7.3f}" + tail)
  return "\n".join(lines)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--resolution", type=int, default=88)
  ap.add_argument("--cases", nargs="*", default=None, help=f"default: all ({', '.join(_cases())})")
  ap.add_argument("--lsd-engine", default="auto", choices=("auto", "embree", "builtin"))
  ap.add_argument("--trimesh-points", type=int, default=20000,
                  help="voxel centres for the trimesh SDF comparison (0: skip)")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--json", type=Path, default=None, help="write the results here")
  ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: run one case
  args = ap.parse_args(argv)
  if args.one:
    res = run_case(args.one, args.resolution, args.lsd_engine, args.trimesh_points, args.seed)
    print("RESULT " + json.dumps(res))
    return 0
  if not REAL_DEV.is_dir():
    print(f"real-dev meshes not found at {REAL_DEV}", file=sys.stderr)
    return 2
  results, failed = [], []
  for case in args.cases or _cases():
    cmd = [sys.executable, __file__, "--one", case, "--resolution", str(args.resolution),
           "--lsd-engine", args.lsd_engine, "--trimesh-points", str(args.trimesh_points),
           "--seed", str(args.seed)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy(), check=False)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not line:
      print(f"{case}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
      failed.append(case)
      continue
    results.append(json.loads(line[-1][len("RESULT "):]))
    last = results[-1]
    print(f"{case}: warm {last['warm']['total']:.2f} s, cold {last['cold']['total']:.2f} s",
          file=sys.stderr, flush=True)
  print(_table(results))
  big = [r for r in results if r["case"] in SYNTHETIC]
  for r in big:
    print(f"{r['case']}: {r['faces']} faces, warm total {r['warm']['total']:.2f} s, cold "
          f"{r['cold']['total']:.2f} s, peak RSS {r['peak_rss_mib']:.0f} MiB, LSD engine "
          f"{r['lsd_engine']}")
  tm = [r["trimesh_sdf"] for r in results if "trimesh_sdf" in r]
  if tm:
    print(f"SDF vs trimesh.proximity.signed_distance: max |distance| difference "
          f"{max(t['abs_distance_error_voxels_max'] for t in tm):.2e} voxels; trimesh is "
          f"{min(t['time_ratio_trimesh_over_ours'] for t in tm):.0f}-"
          f"{max(t['time_ratio_trimesh_over_ours'] for t in tm):.0f}× slower per point; sign "
          "disagreements beyond half a voxel: "
          f"{sum(t['sign_disagreements_beyond_half_voxel'] for t in tm)}"
          f" (judged by the exact winding number: ours right in "
          f"{sum(t['judged_ours_right'] for t in tm)}, trimesh right in "
          f"{sum(t['judged_trimesh_right'] for t in tm)})")
  if args.json:
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"resolution": args.resolution, "cpu_count": os.cpu_count(),
                                     "load_average": os.getloadavg(), "failed": failed,
                                     "results": results}, indent=1))
  return 1 if failed else 0


if __name__ == "__main__":
  raise SystemExit(main())
