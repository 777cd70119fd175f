"""The training loop: `fit` trains (or resumes) an experiment under a workdir.

Each step feeds a batch of the grain pipeline (`jaxskel.train.pipeline`) to the jitted step
(`jaxskel.train.step`); every ``train.eval_every`` steps the validation set is scored
(`jaxskel.train.validation`); ``WORKDIR/metrics.jsonl`` and TensorBoard events are written
(`jaxskel.train.metrics_log`), and `jaxskel.checkpoint.Checkpointer` keeps the last K
checkpoints and the best by validation loss.  Rerunning the same command resumes from the last
complete checkpoint (on CPU the resumed run is bit-identical), or from ``train.resume_from`` (a
run carried across machines); ``train.init_from`` warm-starts a new run from a model folder.
`fit` reads existing data only: `jaxskel.train.prepare_data` builds what a config asks for.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxskel import model
from jaxskel.errors import JaxskelError
from jaxskel.experiment import ExperimentConfig
from jaxskel.progress import Progress
from jaxskel.train.metrics_log import MetricsWriter
from jaxskel.train.pipeline import check_data, train_iterator, val_batches
from jaxskel.train.step import (TrainState, abstract_state, create_state, data_mesh,
                                make_eval_step, make_train_step, replicate, shard_batch)
from jaxskel.train.validation import evaluate_val


def fit(cfg: ExperimentConfig, workdir: str, *, log: Callable[[str], None] | None = None,
        progress: bool = True) -> dict:
  """Trains (or resumes) under `workdir`.  Returns a summary dict."""
  from jaxskel import config as config_lib
  from jaxskel.checkpoint import Checkpointer, checkpoints_dir

  log = log or (lambda m: print(m, file=sys.stderr))
  # Everything that can be refused is checked before anything is created in the workdir (no
  # checkpoints folder, no TensorBoard files for a run that cannot start).
  if cfg.data.batch_size < 1:
    raise JaxskelError(f"data.batch_size {cfg.data.batch_size} must be at least 1")
  if cfg.data.batch_size % jax.process_count():
    raise JaxskelError(f"batch_size {cfg.data.batch_size} is not divisible by "
                       f"{jax.process_count()} processes")
  if cfg.data.batch_size % jax.device_count():
    raise JaxskelError(f"batch_size {cfg.data.batch_size} is not divisible by "
                       f"{jax.device_count()} devices")
  check_data(cfg)
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise JaxskelError(f"--workdir {workdir}: exists and is not a folder")
  has_checkpoints = os.path.isdir(os.path.join(workdir, "checkpoints")) and any(
      n.isdigit() for n in os.listdir(os.path.join(workdir, "checkpoints")))
  if cfg.train.resume_from and not has_checkpoints and not os.path.isdir(cfg.train.resume_from):
    raise JaxskelError(f"train.resume_from {cfg.train.resume_from!r}: no such folder")
  if cfg.train.init_from and not has_checkpoints and not cfg.train.resume_from:
    load_warm_start(cfg.train.init_from)  # a broken model folder: one line, nothing created
  os.makedirs(workdir, exist_ok=True)
  mesh = data_mesh()
  ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), keep=cfg.train.keep, log=log)
  cfg_dict = config_lib.to_dict(cfg)
  restored = ckpt.restore(abstract_state(cfg=cfg))
  if restored is None and cfg.train.resume_from:
    if not os.path.isdir(cfg.train.resume_from):
      raise JaxskelError(f"train.resume_from {cfg.train.resume_from!r}: no such folder")
    with Checkpointer(checkpoints_dir(cfg.train.resume_from), keep=cfg.train.keep,
                      log=log) as carried:
      restored = carried.restore(abstract_state(cfg=cfg))
    if restored is None:
      raise JaxskelError(f"train.resume_from {cfg.train.resume_from!r}: no loadable checkpoint")
    log(f"carrying {cfg.name} over from {cfg.train.resume_from} (step {restored[2]})")
  if restored is None:
    state = create_state(jax.random.key(cfg.train.seed), cfg=cfg)
    if cfg.train.init_from:
      state = warm_start(state, cfg.train.init_from, log=log,
                         partial=cfg.train.init_partial, grow=cfg.train.init_grow)
    start = 0
    log(f"starting {cfg.name}: {model.num_params(state.params):,} parameters, "
        f"{jax.device_count()} device(s) ({jax.devices()[0].platform})")
  else:
    state, meta, start = restored
    if meta.get("config") and meta["config"] != json.loads(json.dumps(cfg_dict)):
      log("jaxskel: warning: the config differs from the checkpoint's; resuming with the new one")
    log(f"resuming {cfg.name} from step {start}")
  state = replicate(state, mesh)
  writer = MetricsWriter(workdir)
  writer.truncate_after(start)
  train_step, eval_step = make_train_step(cfg), make_eval_step(cfg)
  val = val_batches(cfg)
  it = train_iterator(cfg, start)
  bar = Progress(cfg.train.steps, "training", unit="steps", start=start) if progress else None
  best = None
  t_last, last_step = time.perf_counter(), start
  deadline = (time.perf_counter() + 60 * cfg.train.stop_after_minutes
              if cfg.train.stop_after_minutes else None)
  step = start
  summary = {"start_step": start}
  try:
    while step < cfg.train.steps:
      batch = shard_batch(next(it), mesh)
      state, metrics = train_step(state, batch)
      step += 1
      last = step == cfg.train.steps or (deadline is not None and time.perf_counter() > deadline)
      log_now = step % cfg.train.log_every == 0 or last
      eval_now = bool(val) and (step % cfg.train.eval_every == 0 or last)
      save_now = step % cfg.train.checkpoint_every == 0 or last or eval_now
      if log_now or save_now:
        m = jax.device_get(metrics)
        if not np.isfinite(m["loss"]):  # checked before anything is logged or saved
          raise JaxskelError(f"loss became {m['loss']} at step {step}; stopped. The last good "
                             f"checkpoint (step {ckpt.latest_step()}) is kept; lower "
                             "--cfg.optim.lr or enable --cfg.optim.grad_clip_norm")
      if log_now:
        now = time.perf_counter()
        eps = (step - last_step) * cfg.data.batch_size / max(now - t_last, 1e-9)
        t_last, last_step = now, step
        writer.write(step, "train", {**m, "examples_per_second": eps})
        if bar:
          bar.update(step - bar.done, extra=f"loss {float(m['loss']):.4f} {eps:.2f} ex/s")
      val_loss = None
      if eval_now:
        vm = evaluate_val(state, val, eval_step, mesh, skeletons=cfg.train.val_skeletons)
        writer.write(step, "val", vm)
        val_loss = vm["loss"]
        best = val_loss if best is None else min(best, val_loss)
        summary.setdefault("val_history", []).append((step, val_loss))
      if save_now:
        ckpt.save(step, jax.device_get(state), meta={
            "config": cfg_dict, "data_iterator": {"next_batch": step}, "step": step},
            metrics=None if val_loss is None else {"val_loss": val_loss})
      if last and step < cfg.train.steps:
        log(f"stopping at step {step} after {cfg.train.stop_after_minutes:g} minutes "
            "(train.stop_after_minutes); rerun the same command to go on")
        break
  finally:
    if bar:
      bar.close()
    writer.close()
    ckpt.close()
  summary.update(final_step=step, best_val_loss=best, state=state)
  return summary


def load_warm_start(path: str):
  """The model folder of ``train.init_from`` (``"default"``: the shipped model), loaded; every
  problem a one-line error naming the setting."""
  from jaxskel import inference

  if path == "default":
    path = inference.default_model_path() or ""
    if not path:
      raise JaxskelError("train.init_from='default': no model ships with this installation")
  try:
    return inference.load_model(path)
  except JaxskelError as e:
    raise JaxskelError(f"train.init_from: {e}") from None


def _grown_inputs(loaded: tuple, here: tuple) -> bool:
  """A 3D convolution kernel (k, k, k, cin, cout) with the three position channels more here
  than in the loaded model and otherwise the same (`ModelConfig.position_input` added to a
  model without it)."""
  return (len(loaded) == len(here) == 5 and loaded[:3] == here[:3]
          and loaded[4] == here[4] and here[3] == loaded[3] + 3)


def _module_index(key: tuple) -> int | None:
  """k of a parameter path under ``module_k`` (an hourglass of the stack), else None."""
  head = str(key[0])
  return int(head[7:]) if head.startswith("module_") and head[7:].isdigit() else None


def _widen(source, shape: tuple, leaf: str):
  """A loaded array in a larger shape: the loaded values in the leading block, zeros around
  them (a kernel's weights for extra inputs, so the network computes what the loaded one did
  whatever those inputs hold; a norm's scale and variance 1 over channels that are zero
  whatever it does); None when `shape` is not at least as large in every axis."""
  source = np.asarray(source)
  if source.ndim != len(shape) or any(a > b for a, b in zip(source.shape, shape)):
    return None
  out = np.full(shape, 0.0 if source.ndim == 5 else _norm_fill(leaf), source.dtype)
  out[tuple(slice(0, n) for n in source.shape)] = source
  return out


def _identity_skip(shape: tuple, leaf: str, dtype):
  """A projection skip that passes its input through: a 3D kernel with 1 at the centre from
  input channel i to output channel i; its norm's scale and variance 1, bias and mean 0."""
  if len(shape) == 5:
    out = np.zeros(shape, dtype)
    centre = tuple(n // 2 for n in shape[:3])
    for i in range(min(shape[3], shape[4])):
      out[centre + (i, i)] = 1.0
    return out
  return np.full(shape, _norm_fill(leaf), dtype)


def _norm_fill(leaf: str) -> float:
  """A normalisation array's neutral value: 1 for its scale and variance, 0 for its bias and
  mean."""
  return {"scale": 1.0, "var": 1.0}.get(leaf, 0.0)


def _grow_modules(old: dict, new: dict, loaded_modules: int) -> list[str]:
  """Fills `new` (the loaded model's flat arrays) with the arrays of this model's modules
  beyond the loaded ones, each copied from the loaded last module (`_widen`; a
  projection skip the copy lacks made the identity).  Returns the paths it made."""
  last = loaded_modules - 1
  made = []
  for k, v in old.items():
    m = _module_index(k)
    if m is None or m <= last or k in new:
      continue
    src = (f"module_{last}",) + tuple(k[1:])
    shape, leaf = np.shape(v), str(k[-1])
    if src in new:
      grown = _widen(new[src], shape, leaf)
    elif any(str(part) in ("skip_conv", "skip_bn") for part in k):
      grown = _identity_skip(shape, leaf, np.asarray(v).dtype)
    else:
      grown = None
    if grown is not None:
      new[k] = grown
      made.append("/".join(map(str, k)))
  return made


def warm_start(state: TrainState, path: str, *, log: Callable[[str], None],
               partial: bool = False, grow: bool = False) -> TrainState:
  """`state` with parameters and batch statistics from a model folder or training workdir
  (``"default"``: the shipped model).  Every array of the loaded model must exist here with
  the same shape (with `partial`, those that do not are skipped); arrays only this model has
  (a layer added to the architecture, e.g. FiLM conditioning) keep their initial values and
  are listed; the stem's kernel of a model with position input, warm-started from one
  without, gets the loaded weights and zeros for the three position channels.  `grow`
  (``train.init_grow``): modules beyond the loaded model's start as copies of its last one
  (`_grow_modules`), so the deeper stack computes the loaded network's function."""
  from flax import traverse_util

  from jaxskel import inference

  if path == "default":
    path = inference.default_model_path() or ""
    if not path:
      raise JaxskelError("train.init_from='default': no model ships with this installation")
  loaded = inference.load_model(path)
  if grow and loaded.cfg.num_modules != 1:
    # a copy of a later module would read its own module's maps, not the ones it was trained
    # on: the stack would not start as the loaded function
    raise JaxskelError(f"train.init_grow: {path!r} has {loaded.cfg.num_modules} modules; "
                       "growing starts from a one-module model")
  out = {}
  fresh, extended, grown = [], [], []
  for part in ("params", "batch_stats"):
    old = traverse_util.flatten_dict(jax.device_get(getattr(state, part)) or {})
    new = traverse_util.flatten_dict(jax.device_get(getattr(loaded, part)) or {})
    if grow:
      grown += _grow_modules(old, new, loaded.cfg.num_modules)
    for k in list(new):
      if (k in old and k[0] == "stem_conv" and not loaded.cfg.position_input
          and _grown_inputs(np.shape(new[k]), np.shape(old[k]))):
        new[k] = _widen(new[k], np.shape(old[k]), str(k[-1]))
        extended.append("/".join(map(str, k)))
    bad = [k for k in new if k not in old or np.shape(new[k]) != np.shape(old[k])]
    if partial:
      new = {k: v for k, v in new.items() if k not in bad}
    elif bad:
      raise JaxskelError(f"train.init_from {path!r}: its parameters do not match this model "
                         f"({'/'.join(map(str, bad[0]))} and {len(bad) - 1} more)")
    fresh += ["/".join(map(str, k)) for k in old if k not in new]
    out[part] = traverse_util.unflatten_dict(
        {k: jnp.asarray(new[k], np.asarray(v).dtype) if k in new else v for k, v in old.items()})
  log(f"warm start from {loaded.source}" + (f"; {len(fresh)} new arrays keep their "
                                            f"initial values ({', '.join(fresh[:4])}...)"
                                            if fresh else "")
      + (f"; zero-extended to more input channels: {', '.join(extended)}" if extended else "")
      + (f"; {len(grown)} arrays of new modules copied from module_{loaded.cfg.num_modules - 1}"
         if grown else ""))
  # Adam's moments start at zero whatever the parameters, so the fresh state's optimizer
  # state stays valid.
  return state.replace(params=out["params"], batch_stats=out["batch_stats"])
