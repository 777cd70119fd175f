"""The ``jaxskel predict`` command: one mesh to one skeleton file, or a batch of meshes (files,
folders, glob patterns) into a folder.  It checks every output before any work, then calls
`jaxskel.inference.predict` (which computes the features) and `jaxskel.rigging.save_skeleton`.

A batch never ends at a bad mesh: its error is one line, a row of the summary CSV, and the exit
code (2) at the end; the other meshes are still predicted.  ``--jobs N`` runs N worker
processes (spawned, not forked: jax's threads do not survive a fork), each loading the model
once, with the CPU settings of the command itself (`jaxskel.runtime`)."""

from __future__ import annotations

import argparse
import csv
import gc
import glob
import io
import os
import sys
import time

import numpy as np

from jaxskel.cli.common import control as control_type
from jaxskel.cli.common import (OUT_OF_MEMORY, WarningLines, check_out, distinct_outputs,
                                internal_error, load_mesh, model_path, out_of_memory,
                                warn_features, working_on)
from jaxskel.errors import InputError, JaxskelError

SUMMARY_COLUMNS = ("mesh", "output", "status", "joints", "seconds", "warnings", "error")


def _mesh_files(arg: str, recursive: bool, output: str) -> tuple[list[str], bool]:
  """(the mesh files MESH argument `arg` names, whether it names a batch): a file as it is (a
  missing one fails when it is read, like any bad mesh); a folder's mesh files and a glob's
  matches by extension, sorted, hidden files (a writer's temporary ``.x.partial.glb``) and
  the files in the `output` folder (an earlier run's GLBs) left out.  A folder or pattern
  without a mesh file is refused up front."""
  from jaxskel.io.meshes import MESH_FORMATS

  outdir = os.path.join(os.path.abspath(output), "")

  def mesh_like(p):
    name = os.path.basename(p)
    return (os.path.isfile(p) and not name.startswith(".")
            and os.path.splitext(name)[1].lower() in MESH_FORMATS
            and not os.path.abspath(p).startswith(outdir))

  kinds = ", ".join(f.lstrip(".").upper() for f in MESH_FORMATS)
  if os.path.isfile(arg):
    return [arg], False
  if os.path.isdir(arg):
    if recursive:
      found = [os.path.join(d, f) for d, _, files in os.walk(arg) for f in files]
    else:
      found = [os.path.join(arg, f) for f in os.listdir(arg)]
    found = sorted(p for p in found if mesh_like(p))
    if not found:
      raise InputError(arg, f"a folder without mesh files ({kinds})" +
                       ("" if recursive else "; --recursive also reads its subfolders"))
    return found, True
  if any(c in arg for c in "*?["):
    found = sorted(p for p in glob.glob(arg, recursive=recursive) if mesh_like(p))
    if not found:
      raise InputError(arg, f"the pattern matches no mesh file ({kinds})")
    return found, True
  return [arg], False


def expand_meshes(args) -> tuple[list[str], bool]:
  """(the mesh files of the command's MESH arguments, duplicates removed in order, whether this
  is a batch: several meshes, or any folder or pattern, even one matching a single mesh)."""
  meshes, seen, batch = [], set(), len(args.meshes) > 1
  for arg in args.meshes:
    found, many = _mesh_files(arg, getattr(args, "recursive", False), args.output)
    batch = batch or many
    for p in found:
      key = os.path.abspath(p)
      if key not in seen:
        seen.add(key)
        meshes.append(p)
  return meshes, batch


def _outputs(args, meshes: list[str], many: bool) -> tuple[callable, callable, str | None]:
  """(out_of, volumes_of, summary): the output paths of a mesh and the summary CSV (None for
  one mesh unless asked for); every output checked before any work."""
  from jaxskel.io import atomic, export

  ext = "." + args.format.lstrip(".").lower()
  check = ext if many else os.path.splitext(args.output)[1].lower()
  if check not in export.OUTPUT_FORMATS:
    raise InputError(args.output, f"unsupported output format {check or '(none)'!r}; "
                     f"supported: {', '.join(export.OUTPUT_FORMATS)}")

  def stem(path):
    return os.path.join(args.output, os.path.splitext(os.path.basename(path))[0])

  def out_of(path):
    return stem(path) + ext if many else args.output

  def volumes_of(path):
    return stem(path) + "_volumes.npz" if many else args.save_volumes

  summary = args.summary or (os.path.join(args.output, "summary.csv") if many else None)
  if many:
    if os.path.splitext(args.output)[1] and not os.path.isdir(args.output):
      raise JaxskelError(f"{len(meshes)} mesh{'es' if len(meshes) > 1 else ''} (a batch): -o "
                         f"must be a folder (got {args.output})")
    atomic.check_output_dir(args.output)
    outs = {}
    for p in meshes:
      for o in [out_of(p)] + ([volumes_of(p)] if args.save_volumes else []):
        other = outs.setdefault(os.path.abspath(o), p)
        if other != p:
          raise JaxskelError(f"-o {args.output}: {other} and {p} have the same name, so their "
                             "outputs would overwrite each other (rename one, or predict them "
                             "into different folders)")
    if os.path.isdir(args.output):
      for o in outs:
        check_out(o)
    if os.path.abspath(summary) in outs:
      raise InputError(summary, "is also the output of a mesh; choose another --summary")
  else:
    check_out(args.output, export.OUTPUT_FORMATS)
    if args.save_volumes:
      check_out(args.save_volumes, (".npz",), "--save-volumes output")
    distinct_outputs(args.output, args.save_volumes, summary)
  if summary:
    check_out(summary, (".csv",), "--summary output")
  return out_of, volumes_of, summary


def _predict(predict_lib, mesh, path: str, *, model, control):
  """`inference.predict` on a mesh `load_mesh` read from `path` (welded once), its feature
  warnings as lines; its other warnings reach the command's collector."""
  return warn_features(lambda: predict_lib.predict(mesh, model=model, control=control,
                                                   path=path, welded=True),
                       keep_others=True)


def _predict_to(path: str, out: str, volumes: str | None, model, opts, t_model: float,
                predict=None, say_timings=None):
  """Reads, predicts and writes one mesh; (joints, the stdout line, the timings line or "",
  unless `say_timings` printed it as soon as it was known)."""
  from jaxskel import inference as predict_lib
  from jaxskel import rigging

  t0 = time.perf_counter()
  mesh = load_mesh(path, opts)
  t_load = time.perf_counter() - t0
  if predict is None:
    result = predict_lib.predict(mesh, model=model, control=opts.control, path=path,
                                 welded=True)
  else:
    result = predict(predict_lib, mesh, path, model=model, control=opts.control)
  t0 = time.perf_counter()
  rigging.save_skeleton(result.skeleton, out, mesh=mesh)
  t_write = time.perf_counter() - t0
  timings = ""
  if opts.timings:
    stages = {"model": t_model, "load": t_load, **result.timings, "bind+write": t_write}
    timings = "timings: " + ", ".join(f"{k} {v:.2f}s" for k, v in stages.items())
    if say_timings:
      say_timings(timings)
      timings = ""
  if volumes:
    save_prediction_volumes(volumes, result)
  sk = result.skeleton
  from jaxskel.postprocess import format_control

  line = (f"{path}: {sk.num_joints} joints (granularity {format_control(result.control)}"
          f"{', symmetric' if result.plane is not None else ''}) -> {out}")
  return sk.num_joints, line, timings


def _one(task, model, opts, t_model: float = 0.0) -> dict:
  """One mesh of a batch as its summary row (plus the lines to print): a user error, running
  out of memory or an internal error becomes the row's error, never an exception."""
  path, out, volumes = task
  row = dict(mesh=path, output="", status="ok", joints="", seconds=0.0, warnings=[], error="",
             line="", timings="", internal=False)
  t0 = time.perf_counter()
  from jaxskel.features import FeatureWarning

  with WarningLines(always=(FeatureWarning,)) as caught:  # each mesh has its own
    try:
      row["joints"], row["line"], row["timings"] = _predict_to(path, out, volumes, model, opts,
                                                               t_model)
      row["output"] = out
    except JaxskelError as e:
      row["status"], row["error"] = "error", str(e)
    except Exception as e:  # noqa: BLE001 - one mesh's failure must not end the batch
      oom = out_of_memory(e)
      if not oom and os.environ.get("JAXSKEL_DEBUG"):
        raise
      row["status"] = "error"
      row["error"] = OUT_OF_MEMORY if oom else internal_error(e)
      row["internal"] = not oom
  prefix = f"{path}: "
  if row["error"].startswith(prefix):
    row["error"] = row["error"][len(prefix):]
  row["seconds"] = time.perf_counter() - t0
  row["warnings"] = caught.lines()
  return row


_WORKER: dict = {}


def _start_worker(model_path: str, opts) -> None:
  """A `--jobs` worker's start: the command's process settings, then the model, once."""
  from jaxskel import runtime

  runtime.quiet_absl()
  runtime.configure_cpu()
  runtime.enable_compilation_cache()
  from jaxskel import inference

  t0 = time.perf_counter()
  _WORKER.update(model=inference.load_model(model_path), opts=opts,
                 t_model=time.perf_counter() - t0)


def _work(task) -> dict:
  row = _one(task, _WORKER["model"], _WORKER["opts"], _WORKER.pop("t_model", 0.0))
  gc.collect()
  return row


def _rows(tasks, jobs: int, model_path: str, model, opts, t_model: float):
  """Yields (index, row) for each task as it finishes: in this process (`jobs` 1) or in
  `jobs` spawned worker processes started with the command's malloc settings."""
  if jobs <= 1:
    for i, task in enumerate(tasks):
      yield i, _one(task, model, opts, t_model)
      t_model = 0.0
      if not gc.isenabled():  # the program runs without the collector (cli._END_NOW)
        gc.collect()
    return
  import concurrent.futures as cf
  import multiprocessing
  from concurrent.futures.process import BrokenProcessPool

  from jaxskel import runtime

  saved = os.environ.get("GLIBC_TUNABLES")
  if os.environ.get("JAXSKEL_MALLOC", "tuned") != "system":
    os.environ["GLIBC_TUNABLES"] = runtime.cpu_process_env()["GLIBC_TUNABLES"]
  pool = cf.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                initializer=_start_worker, initargs=(model_path, opts))
  try:
    futures = {pool.submit(_work, task): i for i, task in enumerate(tasks)}
  finally:  # the workers are started by now; this process keeps its environment
    if saved is None:
      os.environ.pop("GLIBC_TUNABLES", None)
    else:
      os.environ["GLIBC_TUNABLES"] = saved
  try:
    for f in cf.as_completed(futures):
      i = futures[f]
      try:
        yield i, f.result()
      except BrokenProcessPool:
        yield i, dict(mesh=tasks[i][0], output="", status="error", joints="", seconds=0.0,
                      warnings=[], error="its worker process ended unexpectedly (out of "
                      "memory?)", line="", timings="", internal=False)
  finally:
    pool.shutdown(wait=True, cancel_futures=True)


def write_summary(path: str, rows: list[dict]) -> None:
  """The batch's summary CSV (`SUMMARY_COLUMNS`, one row per mesh in input order), atomically."""
  from jaxskel.io import atomic

  buf = io.StringIO()
  w = csv.writer(buf, lineterminator="\n")
  w.writerow(SUMMARY_COLUMNS)
  for r in rows:
    w.writerow([r["mesh"], r["output"], r["status"], r["joints"], f"{r['seconds']:.2f}",
                " | ".join(r["warnings"]), r["error"]])
  atomic.write_text(path, buf.getvalue())


def _model_path(args) -> str:
  return model_path(args.checkpoint, command="predict",
                    unwritten=f", so nothing was predicted and {args.output} was not written")


def cmd_predict(args) -> int:
  from jaxskel import inference as predict_lib
  from jaxskel.io import atomic

  model_path = _model_path(args)
  if args.jobs < 1:
    raise JaxskelError(f"--jobs {args.jobs}: must be at least 1")
  meshes, many = expand_meshes(args)
  atomic.protect(meshes)  # no output may overwrite a mesh a folder or pattern named
  out_of, volumes_of, summary = _outputs(args, meshes, many)
  t0 = time.perf_counter()
  working_on(args, model_path)
  model = predict_lib.load_model(model_path)  # with --jobs too: a bad model is one line here
  t_model = time.perf_counter() - t0
  if not many:
    return _predict_single(args, meshes[0], out_of, volumes_of, summary, model, t_model)
  atomic.make_output_dir(args.output)
  from jaxskel.progress import Progress

  tasks = [(p, out_of(p), volumes_of(p) if args.save_volumes else None) for p in meshes]
  rows: list = [None] * len(tasks)
  bar = Progress(len(tasks), "predicting", unit="meshes")

  def say(text, stream=sys.stderr):  # above the bar on a terminal, else a plain line
    if bar.tty and stream.isatty():
      bar.console.print(text, markup=False, highlight=False, soft_wrap=True)
    else:
      print(text, file=stream)

  jobs = min(args.jobs, len(tasks))
  for i, row in _rows(tasks, jobs, model_path, model, args, t_model):
    rows[i] = row
    working_on(args, row["mesh"])
    for w in row["warnings"]:
      say(f"jaxskel: warning: {row['mesh']}: {w}")
    if row["timings"]:
      say(row["timings"])
    if row["status"] == "ok":
      say(row["line"], sys.stdout)
    else:
      say(f"jaxskel: error: {row['mesh']}: {row['error']}")
    bar.update(extra=os.path.basename(row["mesh"]))
  bar.close()
  working_on(args, None)
  write_summary(summary, rows)
  failed = [r for r in rows if r["status"] != "ok"]
  if failed:
    print(f"jaxskel: {len(failed)} of {len(rows)} meshes failed (see {summary})",
          file=sys.stderr)
  return 0 if not failed else 1 if any(r["internal"] for r in failed) else 2


def _predict_single(args, path, out_of, volumes_of, summary, model, t_model) -> int:
  """One mesh, as before batches existed: its error ends the command (after its --summary
  row, when one was asked for)."""
  working_on(args, path)
  t0 = time.perf_counter()
  try:
    joints, line, _ = _predict_to(path, out_of(path), volumes_of(path), model, args,
                                  t_model, predict=_predict,
                                  say_timings=lambda t: print(t, file=sys.stderr))
  except JaxskelError as e:
    if summary:
      error = str(e)[len(path) + 2:] if str(e).startswith(f"{path}: ") else str(e)
      write_summary(summary, [dict(mesh=path, output="", status="error", joints="",
                                   seconds=time.perf_counter() - t0, warnings=[], error=error)])
    raise
  if summary:
    write_summary(summary, [dict(mesh=path, output=out_of(path), status="ok", joints=joints,
                                 seconds=time.perf_counter() - t0, warnings=[], error="")])
  print(line)
  return 0


def save_prediction_volumes(path: str, result) -> None:
  """The joint and bone probability maps of a prediction with its input channels, as .npz."""
  from jaxskel.io import atomic

  with atomic.atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      np.savez_compressed(f, joint_prob=result.joint_prob.astype(np.float32),
                          bone_prob=result.bone_prob.astype(np.float32),
                          mask=result.volume.mask, channels=result.volume.channels,
                          origin=result.volume.origin, voxel_size=result.volume.voxel_size,
                          scale=result.volume.scale, translation=result.volume.translation,
                          joints=result.volume.input_to_index(result.skeleton.joints),
                          parents=result.skeleton.parents)


def add_predict(sub, common) -> None:
  p = sub.add_parser(
      "predict", parents=[common], help="predict a skeleton for meshes",
      description="Predict an animation skeleton for each mesh.  MESH is a mesh file, a "
      "folder (its mesh files) or a glob pattern (quote it); several meshes, a folder or a "
      "pattern make a batch: one output per mesh in the -o folder (STEM.FORMAT), a progress "
      "bar and a summary CSV.  A mesh that fails in a batch is reported (one line, its CSV "
      "row) and skipped.  Exit code: 0 when every mesh succeeded, 2 when any failed (or on "
      "a usage error), 1 after an internal error.")
  p.add_argument("meshes", nargs="+", metavar="MESH")
  p.add_argument("-o", "--output", required=True, help="output .glb, .json, .txt or .bvh "
                 "(a folder for a batch)")
  p.add_argument("--checkpoint", default=None, help="a training workdir, its checkpoints folder "
                 "or an exported model (default, or 'default': the model shipped with jaxskel)")
  p.add_argument("--control", type=control_type, default=None, help="granularity in [0, 1]: "
                 "larger values give coarser skeletons; 'auto': the rig the model's training "
                 "data gives such a shape (default: the model's tuned value)")
  p.add_argument("--format", default="glb", help="output format of a batch "
                 "(glb, json, txt, bvh)")
  p.add_argument("--save-volumes", default=None, metavar="X.npz", help="also keep the joint "
                 "and bone probability maps and the input channels (a batch: STEM_volumes.npz "
                 "beside each output)")
  p.add_argument("--recursive", action="store_true", help="a folder's subfolders too (and ** "
                 "in patterns)")
  p.add_argument("--summary", default=None, metavar="FILE.csv", help="one row per mesh: mesh, "
                 "output, status, joints, seconds, warnings, error (default for a batch: "
                 "OUTDIR/summary.csv; none for one mesh)")
  p.add_argument("--jobs", type=int, default=1, metavar="N", help="predict a batch in N worker "
                 "processes, each loading the model once (default 1).  XLA already uses every "
                 "core for one mesh, so N > 1 gains little on a small CPU and costs N times the "
                 "memory")
  p.add_argument("--resolution", type=int, default=None, help=argparse.SUPPRESS)
  p.add_argument("--timings", action="store_true", help="print the seconds of each stage")
  p.set_defaults(run=cmd_predict)


PARSERS = {"predict": add_predict}
