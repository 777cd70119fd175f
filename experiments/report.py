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
table in the paper's layout plus RigNet's measures, then the same per category: humanoid,
quadruped, creature, and chain rigs, i.e. references whose bones form one path), OUT/granularity.csv
and, with --plot, the joint count against the granularity (mean over the characters of the
first folder).  --workdir adds the training curve (OUT/curve.csv, --curve-plot PNG), the
wall time and examples per second of that run (a training workdir, or a train state carried with
`jaxskel export-model --state`, which keeps the run's metrics log); --curve CSV takes the curve
from an earlier report's curve.csv instead, for a run whose log is gone; --dataset adds record counts per split of the
datasets it trained on.  --notes BUILD_NOTES.md replaces the text between
``<!-- report:begin -->`` and ``<!-- report:end -->`` there with OUT/report.md.

Categories come from NAME.json beside a character (``jaxskel data export`` writes it) or from
the table of a README.md in the folder or its parent (the real-dev and train-artist layout).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import re
import sys
import time
import warnings

import numpy as np

import jaxskel as jsk
from jaxskel import baselines, inference, metrics, mst, postprocess, tune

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
  eucl = dataclasses.replace(base, mst=mst.MSTConfig(cost="euclidean"))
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


def categories_of(folder) -> dict[str, str]:
  """name → category label, from NAME.json files and README tables ("| # | name | category |")."""
  out = {}
  dirs = {folder} | {os.path.dirname(os.path.realpath(os.path.join(folder, f)))
                     for f in os.listdir(folder) if f.endswith(".obj")}
  readmes = {os.path.join(d, name) for d in dirs for name in ("README.md", "../README.md")}
  for readme in sorted(readmes):
    if os.path.exists(readme):
      for line in open(readme, encoding="utf-8", errors="replace"):
        m = re.match(r"\|\s*\d+\s*\|\s*([^|\s]+)\s*\|\s*([^|]+?)\s*\|", line)
        if m:
          out.setdefault(m.group(1), m.group(2))
  for f in os.listdir(folder):
    if f.endswith(".json"):
      try:
        info = json.load(open(os.path.join(folder, f)))
      except (OSError, ValueError):
        continue
      if isinstance(info, dict) and info.get("category"):
        out[f[:-5]] = str(info["category"])
        if info.get("source") == "makehuman":
          out[f[:-5]] = "humanoid"
  return out


def group_of(label: str, ref) -> str:
  """The report's four groups: chain rigs (the bones form one path: no joint has more than
  two bone neighbours, as the 4-joint Body-Head-Head2-Head3 blob rigs), else by the label."""
  degree = np.bincount(ref.parents[ref.parents >= 0], minlength=ref.num_joints) + (
      ref.parents >= 0)
  if degree.max(initial=0) <= 2:
    return "chain rigs"
  label = (label or "").lower()
  if "humanoid" in label or label in ("biped", "makehuman"):
    return "humanoid"
  if "quadruped" in label:
    return "quadruped"
  return "creature"


def curve_rows(workdir: str) -> list[dict]:
  """Per evaluation step: validation loss and skeleton CDs, and the mean training loss over
  the steps since the previous evaluation."""
  from jaxskel import train

  rows = train.read_metrics(workdir)
  out, window = [], []
  for r in rows:
    if r["split"] == "train":
      window.append(r["loss"])
    elif r["split"] == "val":
      out.append({"step": r["step"], "train_loss": float(np.mean(window)) if window else None,
                  "val_loss": r["loss"], "val_cd_joint": r.get("cd_joint"),
                  "val_cd_joint2bone": r.get("cd_joint2bone"),
                  "val_pred_joints": r.get("pred_joints"), "val_ref_joints": r.get("ref_joints")})
      window = []
  return out


def run_time(workdir: str) -> dict:
  from jaxskel import train

  rows = [r for r in train.read_metrics(workdir) if r["split"] == "train"]
  if len(rows) < 2:
    return {}
  eps = [r["examples_per_second"] for r in rows if "examples_per_second" in r]
  return {"steps": rows[-1]["step"], "wall_minutes": (rows[-1]["time"] - rows[0]["time"]) / 60,
          "examples_per_second": float(np.median(eps)) if eps else None}


def read_curve(path: str) -> list[dict]:
  """The rows of a curve.csv (`curve_rows` as `write_csv` wrote them; empty cells None)."""
  with open(path, newline="") as f:
    rows = list(csv.DictReader(f))
  return [{k: (None if v in ("", None) else int(v) if k == "step" else float(v))
           for k, v in r.items()} for r in rows]


def card_run_time(model_path: str) -> dict:
  """The run time a model folder's card records (``card.training``), as `run_time` gives."""
  try:
    with open(os.path.join(model_path, "model.json")) as f:
      t = json.load(f)["card"]["training"]
    return {"steps": int(t["steps"]), "wall_minutes": float(t["wall_time_minutes"]),
            "examples_per_second": float(t["median_examples_per_second"])}
  except (OSError, KeyError, TypeError, ValueError):
    return {}


def plot_training_curve(rows, path):
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  fig = Figure(figsize=(7, 3.4), dpi=120, layout="constrained")
  FigureCanvasAgg(fig)
  a, b = fig.subplots(1, 2)
  steps = [r["step"] for r in rows]
  a.plot(steps, [r["train_loss"] for r in rows], marker="o", label="train (mean since last eval)")
  a.plot(steps, [r["val_loss"] for r in rows], marker="o", label="validation")
  a.set_xlabel("step"), a.set_ylabel("loss"), a.legend()
  b.plot(steps, [r["val_cd_joint"] for r in rows], marker="o", label="CD-joint")
  b.plot(steps, [r["val_cd_joint2bone"] for r in rows], marker="o", label="CD-joint2bone")
  b.set_xlabel("step"), b.set_ylabel("% of the voxel extent (validation)"), b.legend()
  fig.savefig(path)


def write_csv(path, rows):
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows([{k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}
                 for r in rows])


BEGIN, END = "<!-- report:begin -->", "<!-- report:end -->"


def replace_section(path: str, text: str, command: str) -> bool:
  """Replaces what lies between the BEGIN and END markers of `path` with `text` (and a line
  naming the command that wrote it); False when the file has no such section."""
  notes = open(path, encoding="utf-8").read()
  if BEGIN not in notes or END not in notes.split(BEGIN, 1)[1]:
    return False
  head, rest = notes.split(BEGIN, 1)
  _, tail = rest.split(END, 1)
  with open(path, "w", encoding="utf-8") as f:
    f.write(f"{head}{BEGIN}\n<!-- written by: {command} -->\n\n{text.strip()}\n{END}{tail}")
  return True


def kept_data_table(path: str) -> str | None:
  """The "### Data" table of the report section of `path` (None when it has none)."""
  notes = open(path, encoding="utf-8").read()
  if BEGIN not in notes or END not in notes.split(BEGIN, 1)[1]:
    return None
  section = notes.split(BEGIN, 1)[1].split(END, 1)[0]
  if "### Data" not in section:
    return None
  block = "### Data" + section.split("### Data", 1)[1]
  return block.split("\n### ", 1)[0].strip()


def _f(v, digits=2):
  return "–" if v is None else f"{v:.{digits}f}"


def _row(label, method, rows, seconds):
  mean = {k: float(np.mean([r[k] for r in rows])) for k in COLUMNS}
  return (f"| {label} | {method} | " + " | ".join(f"{mean[k]:.2f}%" for k in COLUMNS)
          + f" | {np.mean([r['joints'] for r in rows]):.1f} "
          f"({np.mean([r['ref_joints'] for r in rows]):.1f}) | "
          + ("" if seconds is None else f"{seconds:.1f}") + " |")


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
  p.add_argument("--control", default=None, help="granularity, a number or 'auto' (default: "
                 "the model's card, else 0.02)")
  p.add_argument("--granularity", default="0,0.01,0.02,0.05,0.1,0.2,0.4,0.7,1",
                 help="granularities of the joint-count curve")
  p.add_argument("--plot", default=None, help="write the granularity plot here (.png)")
  p.add_argument("--workdir", default=None, help="the training workdir of the model (curve, time)")
  p.add_argument("--curve", default=None, help="a curve.csv an earlier report wrote "
                 "(OUT/curve.csv), for a run whose metrics log is gone; its wall time and "
                 "examples per second then come from the model card's 'training'")
  p.add_argument("--curve-plot", default=None, help="write the training curve here (.png)")
  p.add_argument("--dataset", action="append", default=[], help="a dataset it trained on "
                 "(record counts per split; repeatable)")
  p.add_argument("--keep-data", action="store_true", help="with --notes and no --dataset: "
                 "keep the data table of the section being replaced (the same weights, whose "
                 "datasets are not on this machine)")
  p.add_argument("--notes", default=None, help="replace the report section of this file")
  p.add_argument("--out", required=True)
  args = p.parse_args(argv)
  if args.keep_data and (args.dataset or not args.notes):
    p.error("--keep-data needs --notes and no --dataset")
  kept = kept_data_table(args.notes) if args.keep_data else None
  if args.keep_data and kept is None:
    p.error(f"--keep-data: {args.notes} has no data table in its report section")
  os.makedirs(args.out, exist_ok=True)
  path = inference.default_model_path() if args.model == "default" else args.model
  model = inference.load_model(path)
  control = inference.model_config(model).control if args.control is None else args.control
  methods = args.methods.split(",")
  table = ["| data | method | " + " | ".join(HEAD) + " | joints (ref) | s / character |",
           "|" + "---|" * (len(HEAD) + 4)]
  first_chars = None
  cat_table = list(table)
  for spec in args.data:
    label, folder = spec.split("=", 1)
    chars = tune.characters_in(folder, limit=args.limit)
    first_chars = first_chars or chars
    cats = categories_of(folder)
    groups = {name: group_of(cats.get(name, ""), ref) for name, _, ref in chars}
    print(f"{label}: {len(chars)} characters", file=sys.stderr)
    res, secs = run_methods(chars, model, methods, control)
    for m in methods:
      rows = [{**r, "group": groups[r["name"]]} for r in res[m]]
      write_csv(os.path.join(args.out, f"{label}-{m}.csv"), rows)
      table.append(_row(f"{label} ({len(rows)})", m, rows, secs[m] / len(rows)))
      for g in ("humanoid", "quadruped", "creature", "chain rigs"):
        sub = [r for r in rows if r["group"] == g]
        if sub:
          cat_table.append(_row(f"{label}: {g} ({len(sub)})", m, sub, None))
  text = "\n".join(table) + (f"\n\n(granularity {postprocess.format_control(control)}; "
                              f"model {path})\n")
  text += "\nPer category (chain rigs: references whose bones form one path):\n\n"
  text += "\n".join(cat_table) + "\n"
  with open(os.path.join(args.out, "table.md"), "w") as f:
    f.write(text)
  print(text)
  report = ["### Held-out results", "", text]
  if args.workdir or args.curve:
    rows = curve_rows(args.workdir) if args.workdir else read_curve(args.curve)
    if rows:
      write_csv(os.path.join(args.out, "curve.csv"), rows)
      if args.curve_plot:
        plot_training_curve(rows, args.curve_plot)
      rt = run_time(args.workdir) if args.workdir else card_run_time(path)
      report += ["### Training curve", "",
                 "| step | train loss | val loss | val CD-joint | val CD-joint2bone | joints pred / ref |",
                 "|---|---|---|---|---|---|"]
      report += [f"| {r['step']} | {_f(r['train_loss'], 4)} | {_f(r['val_loss'], 4)} | "
                 f"{_f(r['val_cd_joint'])} | {_f(r['val_cd_joint2bone'])} | "
                 f"{_f(r['val_pred_joints'], 1)} / {_f(r['val_ref_joints'], 1)} |" for r in rows]
      if rt:
        report += ["", f"{rt['steps']} steps in {rt['wall_minutes']:.1f} min of wall time "
                   f"(median {_f(rt['examples_per_second'])} examples/s)."]
      report.append("")
  if args.dataset:
    from jaxskel.data import dataset as dataset_lib

    report += ["### Data", "", "| dataset | train records (characters) | val | test |",
               "|---|---|---|---|"]
    for d in args.dataset:
      sp = dataset_lib.read_manifest(d)["splits"]
      report.append(f"| {os.path.basename(os.path.normpath(d))} | " + " | ".join(
          f"{sp[k]['records']} ({sp[k]['characters']})" for k in ("train", "val", "test")) + " |")
    report.append("")
  if kept is not None:
    report += [kept, ""]
  with open(os.path.join(args.out, "report.md"), "w") as f:
    f.write("\n".join(report))
  if args.notes:
    cmd = "python experiments/report.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if not replace_section(args.notes, "\n".join(report), cmd):
      print(f"{args.notes}: no {BEGIN} ... {END} section; not changed", file=sys.stderr)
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
