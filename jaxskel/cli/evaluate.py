"""The ``jaxskel evaluate`` and ``jaxskel tune`` commands: the paper's metrics of predictions
(a model, stored NAME.json files or a learning-free baseline) against reference rigs, and the
grid search of the post-processing on held-out characters."""

from __future__ import annotations

import os
from typing import Callable

from jaxskel.cli.common import control as control_type
from jaxskel.cli.common import controls as controls_type
from jaxskel.cli.common import (bools, check_out, distinct_outputs, floats, load_cfg, load_mesh,
                                model_path, warn_as_lines, warn_features, working_on)
from jaxskel.errors import InputError, JaxskelError


def _warn_geometric(name: str, fn):
  from jaxskel.baselines import GeometricWarning

  return warn_as_lines(fn, GeometricWarning, prefix=f"{name}: ")


def evaluation_pairs(data: str, limit: int | None = None) -> list[tuple[str, str, str]]:
  """(name, NAME.obj, NAME_rig.txt) of every rigged OBJ in `data` (`rig.rigged_obj_pairs`)."""
  from jaxskel.io.rig import rigged_obj_pairs

  if limit is not None and limit < 1:
    raise JaxskelError(f"--limit must be at least 1, got {limit}")
  return rigged_obj_pairs(data, limit)


def evaluation_predictor(args) -> tuple[Callable, str]:
  """(predict(name, mesh) → Skeleton, default table label) for the evaluate command's
  --checkpoint, --pred or --baseline."""
  from jaxskel.io import export

  if args.checkpoint is None and (args.mst_cost is not None or args.no_symmetry):
    raise JaxskelError("evaluate: --mst-cost and --no-symmetry apply to --checkpoint "
                       "predictions only")
  if args.baseline:
    from jaxskel import baselines

    def geometric(name, mesh):
      return _warn_geometric(name, lambda: baselines.geometric_skeleton(mesh))

    return geometric, args.baseline
  if args.checkpoint:
    import dataclasses

    from jaxskel import inference as predict_lib
    from jaxskel import mst

    path = model_path(args.checkpoint, command="evaluate")
    model = predict_lib.load_model(path)
    # the model's tuned post-processing (its card), with the ablation switches on top
    cfg = dataclasses.replace(predict_lib.model_config(model),
                              mst=mst.MSTConfig(cost=args.mst_cost or "bone"),
                              use_symmetry=not args.no_symmetry)

    def network(name, mesh):
      return warn_features(lambda: predict_lib.predict(mesh, model=model, control=args.control,
                                                       cfg=cfg)).skeleton

    label = args.checkpoint + "".join(
        [" (Euclidean MST)" if args.mst_cost == "euclidean" else "",
         " (no symmetry)" if args.no_symmetry else ""])
    return network, label
  if not os.path.isdir(args.pred):
    raise InputError(args.pred, "not a directory (--pred takes a folder of NAME.json "
                     "predictions)")

  def stored(name, mesh):
    path = os.path.join(args.pred, name + ".json")
    if not os.path.exists(path):
      raise InputError(path, f"no prediction for {name}")
    return export.read_skeleton_json(path)

  return stored, args.pred


def cmd_evaluate(args) -> int:
  import csv
  import io

  from jaxskel import metrics
  from jaxskel.io import atomic, export, rig

  check_out(args.output, (".csv",), "table")
  if args.save_pred:
    atomic.check_output_dir(args.save_pred, what="--save-pred folder")
  pairs = evaluation_pairs(args.data, args.limit)
  atomic.protect(p for _, obj, rig_path in pairs for p in (obj, rig_path))
  check_out(args.output, (".csv",), "table")  # again, now that the data files are known
  if args.save_pred:
    for name, _, _ in pairs:
      check_out(os.path.join(args.save_pred, name + ".json"), what="prediction")
  predict_fn, label = evaluation_predictor(args)
  if args.save_pred:
    atomic.make_output_dir(args.save_pred, what="--save-pred folder")
  rows = []
  from jaxskel.progress import Progress

  bar = Progress(len(pairs), "evaluating", unit="characters")
  for name, obj, rig_path in pairs:
    working_on(args, obj)
    mesh = load_mesh(obj, args)
    ref = rig.read_rig_info(rig_path).skeleton
    pred = predict_fn(name, mesh)
    if args.save_pred:
      export.write_skeleton_json(os.path.join(args.save_pred, name + ".json"), pred)
    m = metrics.evaluate(pred, ref, mesh)
    rows.append({"name": name, **{k: round(v, 4) for k, v in m.items()}})
    bar.update(extra=name)
  bar.close()
  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=["name", *metrics.COLUMNS])
  w.writeheader()
  w.writerows(rows)
  atomic.write_text(args.output, buf.getvalue())
  print(metrics.mean_table(rows, label=args.label or label))
  if args.save_pred:
    print(f"wrote {len(rows)} predictions to {args.save_pred}")
  print(f"wrote {args.output}")
  return 0


def cmd_tune(args) -> int:
  from jaxskel import inference, postprocess, tune

  path = model_path(args.checkpoint, command="tune")
  from jaxskel.io import atomic
  from jaxskel.io import rig as rig_lib

  md = os.path.splitext(args.output)[0] + ".md"
  try:
    atomic.protect(p for _, obj, r in rig_lib.rigged_obj_pairs(args.data, args.limit)
                   for p in (obj, r))
  except JaxskelError:
    pass  # reported below, by tune.characters_in
  check_out(args.output, (".csv",), "table")
  check_out(md, what="table (.md beside the .csv)")
  outputs = [args.output, md]
  if args.per_character:
    check_out(args.per_character, (".csv",), "per-character table")
    outputs.append(args.per_character)
  distinct_outputs(*outputs)
  working_on(args, path)
  model = inference.load_model(path)
  given = {k: getattr(args, k) for k in ("sigmas", "thresholds", "controls", "bandwidths",
                                     "depth_scales", "refines") if getattr(args, k) is not None}
  # refinement: as the model's card has it unless asked (the rest: TuneGrid's defaults)
  given.setdefault("refines", (inference.model_config(model).nms.refine,))
  grid = tune.TuneGrid(**given)
  if args.limit is not None and args.limit < 1:
    raise JaxskelError(f"--limit must be at least 1, got {args.limit}")
  working_on(args, args.data)
  chars = tune.characters_in(args.data, limit=args.limit, load_cfg=load_cfg(args))
  print(f"tuning on {len(chars)} characters, {grid.size} grid points")
  from jaxskel.progress import Progress

  bar = Progress(len(chars), "tuning", unit="characters")
  per_char = warn_features(lambda: tune.tune_characters(
      chars, model=model, grid=grid, log=lambda m: bar.update(extra=m.split(":")[0])))
  bar.close()
  rows = tune.summarize(per_char, grid=grid)
  print(tune.write_table(rows, args.output), end="")
  if args.per_character:
    tune.write_csv(per_char, args.per_character)
  best = tune.best_row(rows, metric=args.metric, max_joints_ratio=args.max_joints_ratio)
  point = {k: f"{best[k]:g}" for k in tune.KEYS if k != "control"}
  point["control"] = postprocess.format_control(best["control"])
  print(f"best {args.metric}: {best[args.metric]:.3f} at "
        + ", ".join(f"{k} {point[k]}" for k in tune.KEYS)
        + f" ({best['joints']:.1f} joints on average, the references {best['ref_joints']:.1f});"
        f" wrote {args.output}")
  return 0


def add_evaluate(sub, common) -> None:
  p = sub.add_parser("evaluate", parents=[common], help="compare predicted and reference "
                     "skeletons (the paper's metrics)", description="Evaluate every NAME.obj + "
                     "NAME_rig.txt in --data against predictions (a model, NAME.json files or "
                     "a learning-free baseline).")
  p.add_argument("--data", required=True, help="folder of NAME.obj + NAME_rig.txt")
  g = p.add_mutually_exclusive_group(required=True)
  g.add_argument("--checkpoint", help="predict with this model: a training workdir, its "
                 "checkpoints folder or an exported model ('default': the shipped model)")
  g.add_argument("--pred", help="folder of NAME.json predictions")
  g.add_argument("--baseline", choices=("geometric",), help="a learning-free baseline: "
                 "'geometric' (mesh-contraction curve skeleton made a tree, jaxskel.baselines)")
  p.add_argument("--control", type=control_type, default=None, help="with --checkpoint: the "
                 "granularity, a number in [0, 1] or 'auto' (default: the model's tuned value)")
  p.add_argument("--mst-cost", choices=("bone", "euclidean"), default=None,
                 help="with --checkpoint: the MST edge cost, bone (-sum log P_bone, the paper; "
                 "default) or euclidean (the supplementary ablation)")
  p.add_argument("--no-symmetry", action="store_true", help="with --checkpoint: no symmetry "
                 "averaging of the probability maps")
  p.add_argument("--limit", type=int, default=None, metavar="N",
                 help="only the first N characters (sorted by name)")
  p.add_argument("--save-pred", default=None, metavar="DIR", help="also write each predicted "
                 "skeleton as DIR/NAME.json (reusable with --pred)")
  p.add_argument("--label", default=None, help="row label of the printed table")
  p.add_argument("-o", "--output", required=True, help="per-model CSV")
  p.set_defaults(run=cmd_evaluate)


def add_tune(sub, common) -> None:
  p = sub.add_parser("tune", parents=[common], help="grid-search soft-NMS σ and threshold, the "
                     "granularity and the density bandwidth on held-out characters",
                     description="Tune the post-processing on every NAME.obj + NAME_rig.txt in "
                     "--data (e.g. a validation split exported with `jaxskel data export`); "
                     "writes OUT.csv and OUT.md with the mean metrics of every grid point.")
  p.add_argument("--data", required=True, help="folder of NAME.obj + NAME_rig.txt")
  p.add_argument("--checkpoint", default="default",
                 help="a training workdir or exported model (default: the shipped model)")
  p.add_argument("-o", "--output", required=True, help="output .csv (a .md is written beside)")
  p.add_argument("--sigmas", type=floats, default=None,
                 help="soft-NMS σ values in voxels, comma-separated (default 2.5,3.5,4.5,6)")
  p.add_argument("--thresholds", type=floats, default=None,
                 help="soft-NMS stop thresholds (default 0.005,0.013,0.03,0.06)")
  p.add_argument("--controls", type=controls_type, default=None,
                 help="granularities in [0, 1] or 'auto' (default 0,0.02,0.05,0.1)")
  p.add_argument("--bandwidths", type=floats, default=None,
                 help="vertex-density bandwidths in mean edge lengths; each recomputes the "
                 "features (default 10, the paper's)")
  p.add_argument("--depth-scales", type=floats, default=None, help="soft-NMS depth scales: "
                 "a joint's σ is max(σ, scale × its depth inside the shape in voxels) "
                 "(default 0: constant σ)")
  p.add_argument("--refines", type=bools, default=None, help="sub-voxel joint positions "
                 "(soft-NMS peaks refined by a log-parabola fit), e.g. 0,1 (default: as the "
                 "model's card has it)")
  p.add_argument("--metric", default="cd_joint", help="the metric that picks the best point")
  p.add_argument("--max-joints-ratio", type=float, default=None, metavar="R",
                 help="the best point only among those predicting at most R times the "
                 "references' mean joint count (e.g. 1.25)")
  p.add_argument("--per-character", default=None, metavar="CSV", help="also write every "
                 "character's metrics at every grid point (for paired comparisons, "
                 "jaxskel.tune.paired)")
  p.add_argument("--limit", type=int, default=None, help="the first N characters only")
  p.set_defaults(run=cmd_tune)


PARSERS = {"evaluate": add_evaluate, "tune": add_tune}
