"""Sweeps: run every point of a sweep (a generator of dotted overrides beside its config) as its
own training run under ``WORKDIR/<point name>``, resumably, then tabulate the results.

    jaxskel sweep experiments/configs/ablations.py:modules --workdir W [--parallel 2]

A finished point has ``done.json``; an interrupted one resumes from its last checkpoint.  The
table (``results.csv`` and ``results.md``) lists each point's overrides, its steps, the best
validation loss and its final training loss.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import subprocess
import sys
from typing import Callable

from jaxskel import config as config_lib
from jaxskel.errors import JaxskelError
from jaxskel.io import atomic


def point_name(index: int, overrides: dict) -> str:
  parts = [f"{k.split('.')[-1]}={v}" for k, v in overrides.items()]
  text = re.sub(r"[^A-Za-z0-9_.=,-]+", "", ",".join(parts).replace(" ", ""))[:80]
  return f"{index:03d}_{text}" if text else f"{index:03d}"


def _override_args(overrides: dict) -> list[str]:
  return [f"--cfg.{k}={v!r}" for k, v in overrides.items()]


def run_sweep(spec: str, workdir: str, *, parallel: int = 1, extra_overrides=(),
              log: Callable[[str], None] | None = None, runner: Callable | None = None) -> str:
  """Runs the sweep; returns the Markdown table.  `runner(config_spec, overrides, workdir)`
  trains one point (default: in-process for parallel == 1, subprocesses otherwise)."""
  log = log or (lambda m: print(m, file=sys.stderr))
  path, arg, points = config_lib.load_sweep(spec)
  if not points:
    raise JaxskelError(f"sweep {spec!r} has no points")
  cfg_spec = f"{path}:{arg}" if arg else path
  extra = list(extra_overrides)
  # Validate every point before running any (a typo fails fast, with the valid keys).
  for p in points:
    config_lib.load_config(cfg_spec, _override_args(p) + extra)
  os.makedirs(workdir, exist_ok=True)
  jobs = []
  for i, p in enumerate(points):
    d = os.path.join(workdir, point_name(i, p))
    if os.path.exists(os.path.join(d, "done.json")):
      log(f"[{i + 1}/{len(points)}] {os.path.basename(d)}: done")
      continue
    jobs.append((i, p, d))
  if jobs:  # a missing procedural dataset (data.build_procedural) is built once, up front
    from jaxskel import train

    for _, p, _ in jobs:
      train.prepare_data(config_lib.load_config(cfg_spec, _override_args(p) + extra), log=log)
  if parallel <= 1 or runner is not None:
    run = runner or _run_inprocess
    for i, p, d in jobs:
      log(f"[{i + 1}/{len(points)}] {os.path.basename(d)}")
      run(cfg_spec, _override_args(p) + extra, d)
      _mark_done(d, p)
  else:
    _run_parallel(cfg_spec, jobs, extra, parallel, len(points), log)
  table = results_table(workdir, points)
  return table


def _run_inprocess(cfg_spec: str, overrides: list[str], d: str):
  from jaxskel import train

  cfg = config_lib.load_config(cfg_spec, overrides)
  train.fit(cfg, d, progress=False)


def _run_parallel(cfg_spec, jobs, extra, parallel, total, log):
  running = []
  pending = list(jobs)
  failed = []
  while pending or running:
    while pending and len(running) < parallel:
      i, p, d = pending.pop(0)
      os.makedirs(d, exist_ok=True)
      cmd = [sys.executable, "-m", "jaxskel", "train", "--config", cfg_spec, "--workdir", d,
             *_override_args(p), *extra]
      logf = open(os.path.join(d, "train.log"), "a")
      log(f"[{i + 1}/{total}] {os.path.basename(d)} (log: {os.path.join(d, 'train.log')})")
      running.append((subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT), logf, p, d))
    for job in list(running):
      proc, logf, p, d = job
      if proc.poll() is not None:
        logf.close()
        running.remove(job)
        if proc.returncode == 0:
          _mark_done(d, p)
        else:
          failed.append(d)
    if running:
      import time

      time.sleep(1.0)
  if failed:
    raise JaxskelError(f"{len(failed)} sweep point(s) failed: {', '.join(failed)} (see their "
                       "train.log; rerun to resume)")


def _mark_done(d: str, overrides: dict):
  atomic.write_text(os.path.join(d, "done.json"), json.dumps({"overrides": overrides}))


def results_table(workdir: str, points: list[dict]) -> str:
  from jaxskel.train import read_metrics

  rows = []
  for i, p in enumerate(points):
    d = os.path.join(workdir, point_name(i, p))
    m = read_metrics(d)
    train_rows = [r for r in m if r["split"] == "train"]
    val_rows = [r for r in m if r["split"] == "val"]
    best = min(val_rows, key=lambda r: r["loss"]) if val_rows else None
    rows.append({
        "point": point_name(i, p),
        "overrides": " ".join(f"{k}={v}" for k, v in p.items()),
        "steps": max((r["step"] for r in m), default=0),
        "best_val_loss": None if best is None else round(best["loss"], 6),
        "best_val_step": None if best is None else best["step"],
        "val_cd_joint": None if best is None or "cd_joint" not in best
        else round(best["cd_joint"], 3),
        "val_cd_joint2bone": None if best is None or "cd_joint2bone" not in best
        else round(best["cd_joint2bone"], 3),
        "final_train_loss": round(train_rows[-1]["loss"], 6) if train_rows else None,
        "done": os.path.exists(os.path.join(d, "done.json")),
    })
  buf = io.StringIO()
  writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
  writer.writeheader()
  writer.writerows(rows)
  atomic.write_text(os.path.join(workdir, "results.csv"), buf.getvalue())
  head = list(rows[0])
  md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  md += ["| " + " | ".join("" if r[h] is None else str(r[h]) for h in head) + " |" for r in rows]
  text = "\n".join(md) + "\n"
  atomic.write_text(os.path.join(workdir, "results.md"), text)
  return text


def read_results(workdir: str | os.PathLike) -> list[dict]:
  """The rows of a finished (or partial) sweep's ``results.csv``, numbers parsed."""
  path = os.path.join(os.fspath(workdir), "results.csv")
  if not os.path.exists(path):
    raise JaxskelError(f"{workdir}: no results.csv (run `jaxskel sweep` first)")

  def parse(v):
    if v in ("", None):
      return None
    if v in ("True", "False"):
      return v == "True"
    try:
      return int(v)
    except ValueError:
      try:
        return float(v)
      except ValueError:
        return v

  with open(path, newline="") as f:
    return [{k: parse(v) for k, v in row.items()} for row in csv.DictReader(f)]
