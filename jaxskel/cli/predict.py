"""The ``jaxskel predict`` command: one mesh to one skeleton file, or several meshes into a
folder.  It checks every output before any work, then calls `jaxskel.inference.predict` (which
computes the features) and `jaxskel.rigging.save_skeleton`."""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time

import numpy as np

from jaxskel.cli.common import check_out, distinct_outputs, load_mesh, warn_features, working_on
from jaxskel.errors import InputError, JaxskelError


def _outputs(args) -> tuple[callable, callable]:
  """(out_of, volumes_of): the output paths of a mesh; every output checked before any work."""
  from jaxskel.io import atomic, export

  many = len(args.meshes) > 1
  ext = "." + args.format.lstrip(".").lower()
  check = ext if many else os.path.splitext(args.output)[1].lower()
  if check not in export.OUTPUT_FORMATS:
    raise InputError(args.output, f"unsupported output format {check or '(none)'!r}; "
                     f"supported: {', '.join(export.OUTPUT_FORMATS)}")

  def out_of(path):
    if not many:
      return args.output
    return os.path.join(args.output, os.path.splitext(os.path.basename(path))[0] + ext)

  def volumes_of(path):
    if not many:
      return args.save_volumes
    return os.path.join(args.output, os.path.splitext(os.path.basename(path))[0] +
                        "_volumes.npz")

  if many:
    if os.path.splitext(args.output)[1] and not os.path.isdir(args.output):
      raise JaxskelError(f"{len(args.meshes)} meshes: -o must be a folder (got {args.output})")
    atomic.check_output_dir(args.output)
    outs = [out_of(p) for p in args.meshes]
    if args.save_volumes:
      outs += [volumes_of(p) for p in args.meshes]
    if len(set(map(os.path.abspath, outs))) < len(outs):
      raise JaxskelError(f"-o {args.output}: two meshes have the same name, so their outputs "
                         "would overwrite each other")
    if os.path.isdir(args.output):
      for o in outs:
        check_out(o)
  else:
    check_out(args.output, export.OUTPUT_FORMATS)
    if args.save_volumes:
      check_out(args.save_volumes, (".npz",), "--save-volumes output")
    distinct_outputs(args.output, args.save_volumes)
  return out_of, volumes_of


def _predict(predict_lib, mesh, path: str, *, model, control):
  """`inference.predict` on a mesh `load_mesh` read from `path` (welded once), its feature
  warnings as lines; its other warnings reach the command's collector."""
  return warn_features(lambda: predict_lib.predict(mesh, model=model, control=control,
                                                   path=path, welded=True),
                       keep_others=True)


def cmd_predict(args) -> int:
  from jaxskel import inference as predict_lib
  from jaxskel import rigging

  model_path = args.checkpoint or predict_lib.default_model_path()
  if model_path is None:
    raise JaxskelError("predict: no model: this installation ships none (jaxskel/assets/"
                       f"default_model is missing), so nothing was predicted and {args.output} "
                       "was not written; pass --checkpoint WORKDIR to use a model you trained "
                       "with `jaxskel train`")
  out_of, volumes_of = _outputs(args)
  many = len(args.meshes) > 1
  t0 = time.perf_counter()
  working_on(args, model_path)
  model = predict_lib.load_model(model_path)
  t_model = time.perf_counter() - t0
  if many:
    from jaxskel.io import atomic

    atomic.make_output_dir(args.output)
  from jaxskel.progress import Progress

  bar = Progress(len(args.meshes), "predicting", unit="meshes") if many else None
  for path in args.meshes:
    working_on(args, path)
    t0 = time.perf_counter()
    mesh = load_mesh(path, args)
    t_load = time.perf_counter() - t0
    result = _predict(predict_lib, mesh, path, model=model, control=args.control)
    out = out_of(path)
    t0 = time.perf_counter()
    rigging.save_skeleton(result.skeleton, out, mesh=mesh)
    t_write = time.perf_counter() - t0
    if args.timings:
      stages = {"model": t_model, "load": t_load, **result.timings, "bind+write": t_write}
      t_model = 0.0
      print("timings: " + ", ".join(f"{k} {v:.2f}s" for k, v in stages.items()),
            file=sys.stderr)
    if args.save_volumes:
      save_prediction_volumes(volumes_of(path), result)
    sk = result.skeleton
    line = (f"{path}: {sk.num_joints} joints (granularity {result.control:g}"
            f"{', symmetric' if result.plane is not None else ''}) -> {out}")
    if bar:
      bar.update(extra=os.path.basename(path))
    print(line)
    if many and not gc.isenabled():  # the program runs without the collector (cli._END_NOW)
      gc.collect()
  if bar:
    bar.close()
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
  p = sub.add_parser("predict", parents=[common], help="predict a skeleton for meshes",
                     description="Predict an animation skeleton for each mesh.")
  p.add_argument("meshes", nargs="+", metavar="MESH")
  p.add_argument("-o", "--output", required=True, help="output .glb, .json, .txt or .bvh "
                 "(or a folder for several meshes)")
  p.add_argument("--checkpoint", default=None, help="a training workdir, its checkpoints folder "
                 "or an exported model (default: the model shipped with jaxskel)")
  p.add_argument("--control", type=float, default=None, help="granularity in [0, 1] (default "
                 "0.02): larger values give coarser skeletons")
  p.add_argument("--format", default="glb", help="output format for several meshes "
                 "(glb, json, txt, bvh)")
  p.add_argument("--save-volumes", default=None, metavar="X.npz", help="also keep the joint "
                 "and bone probability maps and the input channels")
  p.add_argument("--resolution", type=int, default=None, help=argparse.SUPPRESS)
  p.add_argument("--timings", action="store_true", help="print the seconds of each stage")
  p.set_defaults(run=cmd_predict)


PARSERS = {"predict": add_predict}
