"""The ``jaxskel train``, ``jaxskel sweep`` and ``jaxskel export-model`` commands: run training
(one config or a sweep of them) and write a trained model as a self-contained folder."""

from __future__ import annotations

import json
import os

from jaxskel.cli.common import overrides
from jaxskel.errors import InputError, JaxskelError


def cmd_train(args) -> int:
  from jaxskel import config, train

  if args.distributed:
    import jax

    jax.distributed.initialize()
  cfg = config.load_config(args.config, overrides(args))
  from jaxskel.io import atomic

  atomic.check_output_dir(args.workdir, what="workdir")
  train.prepare_data(cfg, log=print)  # a config's build_procedural data, built once, here
  summary = train.fit(cfg, args.workdir, log=print)
  print(f"finished at step {summary['final_step']}; best validation loss "
        f"{summary['best_val_loss'] if summary['best_val_loss'] is not None else 'n/a'}; "
        f"metrics in {os.path.join(args.workdir, 'metrics.jsonl')}")
  return 0


def cmd_sweep(args) -> int:
  from jaxskel import sweep

  table = sweep.run_sweep(args.sweep, args.workdir, parallel=args.parallel,
                          extra_overrides=overrides(args), log=print)
  print(table)
  return 0


def _folder_size(path: str) -> int:
  return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def cmd_export_model(args) -> int:
  """A trained model's parameters and batch statistics (no optimizer state) as a model folder
  (model.json with the config and a data card, params/), as shipped in the package; with
  --state the whole train state as a checkpoints folder."""
  from jaxskel import inference
  from jaxskel.io import atomic

  atomic.check_output_dir(args.output)
  out_real = os.path.realpath(args.output)
  src_real = os.path.realpath(args.checkpoint)
  if out_real == src_real or src_real.startswith(out_real + os.sep) or out_real.startswith(
      src_real + os.sep):
    raise InputError(args.output, f"overlaps the model being exported ({args.checkpoint}); "
                     "export into another folder")
  if args.state:
    if args.average:
      raise JaxskelError("--state writes one checkpoint's train state; --average cannot be used "
                         "with it")
    from jaxskel import checkpoint

    try:
      s = checkpoint.carry_state(checkpoint.checkpoints_dir(args.checkpoint), args.output,
                                 step=args.step)
    except ValueError as e:
      raise InputError(args.checkpoint, str(e)) from None
    from jaxskel.train.metrics_log import carry_log

    log_rows = carry_log(args.checkpoint, args.output, s)
    print(f"wrote the train state of step {s} to {args.output} "
          f"({_folder_size(args.output) / 2**20:.2f} MiB); "
          f"resume it anywhere with --cfg.train.resume_from={args.output}"
          + (f"; with the run's metrics log up to that step ({log_rows} rows: "
             f"experiments/report.py --workdir {args.output} draws its curve)" if log_rows else ""))
    return 0
  if args.average:
    if args.step is not None:
      raise JaxskelError("--average and --step: give the steps in --average")
    model = inference.average_models(
        [inference.load_model(path, step=step)
         for path, step in _average_sources(args.checkpoint, args.average)])
  else:
    model = inference.load_model(args.checkpoint, step=args.step)
  card = {}
  if args.card:
    try:
      card = json.loads(open(args.card).read())
    except (OSError, json.JSONDecodeError) as e:
      raise InputError(args.card, f"not a readable JSON data card ({e})")
  card.setdefault("source", model.source)
  inference.export_model(model, args.output, card=card)
  print(f"wrote {args.output} ({_folder_size(args.output) / 2**20:.2f} MiB) from {model.source}")
  return 0


def _average_sources(checkpoint: str, spec: str) -> list[tuple[str, int | None]]:
  """``--average`` entries, comma-separated: STEP (of `checkpoint`), PATH@STEP (another run's
  checkpoint) or PATH (an exported model, or a run's best checkpoint)."""
  out = []
  for item in (x.strip() for x in spec.split(",")):
    if not item:
      raise JaxskelError(f"--average: an empty entry in {spec!r}")
    path, at, step = item.rpartition("@")
    if not at and not step.isdigit():
      out.append((item, None))
      continue
    try:
      n = int(step)
    except ValueError:
      raise JaxskelError(f"--average: {item!r} is not STEP, PATH@STEP or PATH") from None
    if n < 0:
      raise JaxskelError(f"--average: step {n} is negative")
    out.append((path or checkpoint, n))
  if len(out) < 2:
    raise JaxskelError("--average: give at least two checkpoints")
  return out


def add_train(sub, common) -> None:
  p = sub.add_parser("train", help="train a model", description="Train (or resume) a model. "
                     "Override any config field with --cfg.KEY=VALUE.")
  p.add_argument("--config", required=True, help="config file, FILE[:ARG]")
  p.add_argument("--workdir", required=True)
  p.add_argument("--host-devices", type=int, default=None, metavar="N",
                 help="split the CPU into N XLA devices and train data-parallel over them "
                 "(on a 2-core machine one device is faster: 2 ran the cpu preset's step at "
                 "0.69x of 1; the batch must divide by N)")
  p.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() "
                 "first (multi-host)")
  p.set_defaults(run=cmd_train, allow_unknown=True)


def add_sweep(sub, common) -> None:
  p = sub.add_parser("sweep", help="run a sweep of configs", description="Run every point of a "
                     "sweep (FILE:SWEEP[@ARG]) under WORKDIR/NAME, resumably, then write a table.")
  p.add_argument("sweep")
  p.add_argument("--workdir", required=True)
  p.add_argument("--parallel", type=int, default=1)
  p.set_defaults(run=cmd_sweep, allow_unknown=True)


def add_export_model(sub, common) -> None:
  p = sub.add_parser("export-model", help="write a trained model as a self-contained folder",
                     description="Parameters + batch statistics of a checkpoint (the best by "
                     "validation loss unless --step) with its config and a data card, in the "
                     "form `--checkpoint` and the shipped default model use.")
  p.add_argument("checkpoint", help="a training workdir or its checkpoints folder")
  p.add_argument("-o", "--output", required=True, help="output folder")
  p.add_argument("--card", default=None, help="JSON file with the data card")
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--average", default=None, metavar="STEPS", help="export the mean of several "
                 "checkpoints' parameters and batch statistics (checkpoint averaging): "
                 "comma-separated steps of CHECKPOINT, PATH@STEP for another run's or PATH for an "
                 "exported model, e.g. 750,875,1000 or runs/a@1000,runs/b@500")
  p.add_argument("--state", action="store_true", help="write the whole train state (params, "
                 "batch statistics, optimizer state; the latest checkpoint unless --step) as a "
                 "checkpoints folder that --cfg.train.resume_from continues from, e.g. on "
                 "another machine (commit it to carry a run), with the workdir's metrics log "
                 "up to that step (the run's curve for experiments/report.py --workdir)")
  p.set_defaults(run=cmd_export_model)


PARSERS = {"train": add_train, "sweep": add_sweep, "export-model": add_export_model}
