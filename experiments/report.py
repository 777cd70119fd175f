"""The Table-1 report: a model, its ablations and the geometric baseline on evaluation folders.

    python experiments/report.py --model default \\
        --data procedural-test=runs/eval/proc-test --data makehuman-test=runs/eval/mh-test \\
        --data real-dev=../shared/data/real-dev/converted --out runs/report

Every folder holds NAME.obj + NAME_rig.txt (`jaxskel data export DATASET --split test -o DIR`
writes a built dataset's test split in that form).  Methods:

  model            the network + symmetry + soft-NMS + MST (bone-probability edge costs)
  euclidean-mst    the same joints, Prim with Euclidean edge costs (supplementary ablation)
  geometric        mesh contraction (skeletor) made a tree (`jaxskel.baselines`)

Writes OUT/NAME-METHOD.csv per folder and method (per-character rows), OUT/table.md (the mean
table in the paper's layout plus RigNet's measures), OUT/granularity.csv and, with --plot,
the joint count against the granularity (mean over the characters of the first folder).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import sys
import time
import warnings

import numpy as np

import jaxskel as jsk
from jaxskel import baselines, inference, metrics, skeleton, tune

COLUMNS = ("cd_joint", "cd_joint2bone", "mr_pred", "mr_ref", "cd_bone2bone", "iou",
           "precision", "recall")
HEAD = ("CD-joint", "CD-joint2bone", "MR-pred", "MR-ref", "CD-bone2bone", "IoU", "Precision",
        "Recall")


def run_methods(chars, model, methods, control):
  """{method: [row per character]}; the network runs once per character (the Euclidean
  ablation reuses its maps through `reuse`)."""
  out = {m: [] for m in methods}
  seconds = {m: 0.0 for m in methods}
  base = inference.model_config(model)
  eucl = dataclasses.replace(base, mst=skeleton.MSTConfig(cost="euclidean"))
  for name, mesh, ref in chars:
    diam = metrics.local_shape_diameter(mesh, ref)
    pred = None
    for m in methods:
      t = time.perf_counter()
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if m == "model":
          pred = inference.predict(mesh, model=model, control=control, cfg=base)
          sk = pred.skeleton
        elif m == "euclidean-mst":
          sk = inference.predict(mesh, model=model, control=control, cfg=eucl,
                                 reuse=pred).skeleton
        elif m == "geometric":
          sk = baselines.geometric_skeleton(mesh)
        else:
          raise SystemExit(f"unknown method {m}")
      seconds[m] += time.perf_counter() - t
      row = metrics.evaluate(sk, ref, mesh, ref_diameter=diam)
      out[m].append({"name": name, "joints": sk.num_joints, "ref_joints": ref.num_joints, **row})
    print(f"  {name}: " + ", ".join(f"{m} {out[m][-1]['cd_joint']:.2f}" for m in methods),
          file=sys.stderr, flush=True)
  return out, seconds


def write_csv(path, rows):
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows([{k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}
                 for r in rows])


def granularity_curve(chars, model, controls):
  rows = []
  for name, mesh, _ in chars:
    pred = None
    for c in controls:
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pred = inference.predict(mesh, model=model, control=c, reuse=pred)
      rows.append({"name": name, "control": c, "joints": pred.skeleton.num_joints})
  return rows


def plot_curve(rows, path):
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  controls = sorted({r["control"] for r in rows})
  names = sorted({r["name"] for r in rows})
  fig = Figure(figsize=(6, 4), dpi=120, layout="constrained")
  FigureCanvasAgg(fig)
  ax = fig.subplots()
  for n in names:
    ax.plot(controls, [next(r["joints"] for r in rows if r["name"] == n and r["control"] == c)
                       for c in controls], color="0.75", lw=0.8)
  ax.plot(controls, [np.mean([r["joints"] for r in rows if r["control"] == c]) for c in controls],
          color="tab:red", lw=2, marker="o", label=f"mean over {len(names)} characters")
  ax.set_xlabel("granularity (control input)")
  ax.set_ylabel("predicted joints")
  ax.set_title("Granularity against joint count")
  ax.legend()
  fig.savefig(path)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--model", default="default", help="'default' (shipped) or a workdir/folder")
  p.add_argument("--data", action="append", required=True, help="LABEL=FOLDER (repeatable)")
  p.add_argument("--methods", default="model,euclidean-mst,geometric")
  p.add_argument("--limit", type=int, default=None, help="first N characters per folder")
  p.add_argument("--control", type=float, default=None, help="granularity (default: the "
                 "model's card, else 0.02)")
  p.add_argument("--granularity", default="0,0.01,0.02,0.05,0.1,0.2,0.4,0.7,1",
                 help="granularities of the joint-count curve")
  p.add_argument("--plot", default=None, help="write the granularity plot here (.png)")
  p.add_argument("--out", required=True)
  args = p.parse_args(argv)
  os.makedirs(args.out, exist_ok=True)
  path = inference.default_model_path() if args.model == "default" else args.model
  model = inference.load_model(path)
  control = inference.model_config(model).control if args.control is None else args.control
  methods = args.methods.split(",")
  table = ["| data | method | " + " | ".join(HEAD) + " | joints (ref) | s / character |",
           "|" + "---|" * (len(HEAD) + 4)]
  first_chars = None
  for spec in args.data:
    label, folder = spec.split("=", 1)
    chars = tune.characters_in(folder, limit=args.limit)
    first_chars = first_chars or chars
    print(f"{label}: {len(chars)} characters", file=sys.stderr)
    res, secs = run_methods(chars, model, methods, control)
    for m in methods:
      rows = res[m]
      write_csv(os.path.join(args.out, f"{label}-{m}.csv"), rows)
      mean = {k: float(np.mean([r[k] for r in rows])) for k in COLUMNS}
      table.append(f"| {label} ({len(rows)}) | {m} | " + " | ".join(f"{mean[k]:.2f}%" for k in COLUMNS)
                   + f" | {np.mean([r['joints'] for r in rows]):.1f} "
                   f"({np.mean([r['ref_joints'] for r in rows]):.1f}) | {secs[m] / len(rows):.1f} |")
  text = "\n".join(table) + f"\n\n(granularity {control:g}; model {path})\n"
  with open(os.path.join(args.out, "table.md"), "w") as f:
    f.write(text)
  print(text)
  if args.granularity:
    controls = [float(c) for c in args.granularity.split(",")]
    rows = granularity_curve(first_chars, model, controls)
    write_csv(os.path.join(args.out, "granularity.csv"), rows)
    for c in controls:
      print(f"granularity {c:g}: {np.mean([r['joints'] for r in rows if r['control'] == c]):.1f} "
            "joints on average")
    if args.plot:
      plot_curve(rows, args.plot)


if __name__ == "__main__":
  main()
