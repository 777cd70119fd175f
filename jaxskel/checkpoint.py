"""Checkpoints (the only module that imports orbax, and only when it needs it).

`Checkpointer` wraps an orbax `CheckpointManager` over ``WORKDIR/checkpoints/<step>/`` holding
two items: ``state`` (the train-state pytree: params, batch statistics, optimizer state, step)
and ``meta`` (JSON: the config, the data iterator's state, metrics, anything else).  It keeps the
last ``keep`` checkpoints and the best one by validation loss.  Saving is synchronous and atomic
(orbax writes to a temporary directory and renames it), so a process killed at any moment leaves
either a complete checkpoint or none; `restore` skips a checkpoint that fails to load (corrupt
files) with a message and falls back to the previous one, never loading it half.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sys
import warnings
from typing import Any, Callable, Iterator

import jax
import numpy as np

VAL_METRIC = "val_loss"


def _ocp():
  """orbax.checkpoint, imported on first use: `load_params` reads an exported model without it
  (its import cost 0.3 s of every `jaxskel predict` on a 2-core CPU)."""
  import orbax.checkpoint as ocp

  return ocp


def checkpoints_dir(path: str | os.PathLike) -> str:
  """The checkpoints folder `path` names: its ``checkpoints`` subfolder when it is a training
  workdir, else `path` itself."""
  path = os.fspath(path)
  sub = os.path.join(path, "checkpoints")
  return sub if os.path.isdir(sub) else path


class Checkpointer:
  """Save/restore train states under ``directory`` (see the module docstring)."""

  def __init__(self, directory: str | os.PathLike, *, keep: int = 3, keep_best: bool = True,
               log: Callable[[str], None] | None = None):
    self.directory = os.path.abspath(os.fspath(directory))
    self.log = log or (lambda msg: print(msg, file=sys.stderr))
    ocp = _ocp()
    from orbax.checkpoint import checkpoint_managers as policies

    preserve = [policies.LatestN(n=keep)]
    if keep_best:
      preserve.append(policies.BestN(get_metric_fn=lambda m: -float(m[VAL_METRIC]), n=1,
                                     keep_checkpoints_without_metrics=False))
    options = ocp.CheckpointManagerOptions(
        enable_async_checkpointing=False, create=True, cleanup_tmp_directories=True,
        best_fn=(lambda m: float(m[VAL_METRIC])) if keep_best else None, best_mode="min",
        preservation_policy=policies.AnyPreservationPolicy(preserve))
    self.manager = ocp.CheckpointManager(self.directory, options=options,
                                         item_names=("state", "meta"))
    self.ocp = ocp

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def latest_step(self) -> int | None:
    steps = self.steps()
    return steps[-1] if steps else None

  def best_step(self) -> int | None:
    """The kept step with the lowest validation loss (None when no save had one)."""
    best = None
    for s in self.steps():
      try:
        m = self.manager.metrics(s)
      except Exception:
        m = None
      if m and VAL_METRIC in m and (best is None or float(m[VAL_METRIC]) < best[0]):
        best = (float(m[VAL_METRIC]), s)
    return None if best is None else best[1]

  def save(self, step: int, state: Any, *, meta: dict, metrics: dict | None = None,
           force: bool = True) -> None:
    """Saves `state` (a pytree of arrays) and `meta` (JSON-able) as checkpoint `step`."""
    metrics = {k: float(v) for k, v in (metrics or {}).items()}
    if metrics and not all(np.isfinite(list(metrics.values()))):
      raise ValueError(f"refusing to save non-finite metrics {metrics}")
    self.manager.save(int(step), args=self.ocp.args.Composite(
        state=self.ocp.args.StandardSave(state), meta=self.ocp.args.JsonSave(_jsonable(meta))),
        metrics=metrics or None, force=force)
    self.manager.wait_until_finished()

  def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict, int] | None:
    """Restores the newest loadable checkpoint (or exactly `step`).

    `abstract_state` is a pytree of `jax.ShapeDtypeStruct` (e.g. from `jax.eval_shape`) or of
    arrays giving the structure.  Returns (state, meta, step), or None when there is none.
    """
    candidates = [step] if step is not None else list(reversed(self.steps()))
    abstract = jax.tree_util.tree_map(
        lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else jax.ShapeDtypeStruct(
            np.shape(x), np.asarray(x).dtype if not hasattr(x, "dtype") else x.dtype),
        abstract_state)
    for s in candidates:
      loaded = self._load(s, abstract)
      if loaded is not None:
        return (*loaded, int(s))
      if step is not None:
        return None
    return None

  def restore_saved(self, step: int) -> tuple[Any, dict] | None:
    """Checkpoint `step` as it was saved, without an abstract tree: (state as nested dicts of
    arrays, meta), or None when it cannot be loaded.  What reads only the parameters of a run
    (`jaxskel.inference.load_model`) uses it, so that it needs neither the optimizer nor the
    train state's class."""
    return self._load(step, None)

  def _load(self, step: int, abstract: Any) -> tuple[Any, dict] | None:
    """(state, meta) of checkpoint `step` restored into `abstract` (None: as saved), or None,
    logged, when it is corrupt or incompatible: never a half-loaded state."""
    try:
      verify_store(os.path.join(self.directory, str(step), "state"))
      restored = self.manager.restore(step, args=self.ocp.args.Composite(
          state=self.ocp.args.StandardRestore(abstract), meta=self.ocp.args.JsonRestore()))
      state, meta = restored["state"], restored["meta"]
      _check_finite(state)
      return state, dict(meta or {})
    except Exception as e:  # corrupt or incompatible: never load it half
      first = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
      self.log(f"jaxskel: skipping checkpoint {step} in {self.directory}: cannot load it ({first})")
      return None

  def restore_meta(self, step: int | None = None) -> dict | None:
    s = self.latest_step() if step is None else step
    if s is None:
      return None
    try:
      return dict(self.manager.restore(s, args=self.ocp.args.Composite(
          meta=self.ocp.args.JsonRestore()))["meta"] or {})
    except Exception:
      return None

  def close(self) -> None:
    self.manager.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def _check_finite(tree) -> None:
  for leaf in jax.tree_util.tree_leaves(tree):
    a = np.asarray(leaf)
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
      raise ValueError("checkpoint holds NaN or infinite values")


def _jsonable(obj):
  if isinstance(obj, dict):
    return {str(k): _jsonable(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [_jsonable(v) for v in obj]
  if isinstance(obj, (np.integer,)):
    return int(obj)
  if isinstance(obj, (np.floating,)):
    return float(obj)
  if isinstance(obj, np.ndarray):
    return obj.tolist()
  if isinstance(obj, bytes):
    return obj.decode("latin-1")
  return obj


def save_params(directory: str | os.PathLike, tree: Any) -> None:
  """Writes a standalone parameter pytree (the shipped model) with orbax, atomically."""
  directory = os.path.abspath(os.fspath(directory))
  tmp = directory + ".partial"
  if os.path.exists(tmp):
    shutil.rmtree(tmp)
  with _ocp().StandardCheckpointer() as ckptr:
    ckptr.save(tmp, tree)
  if os.path.exists(directory):
    shutil.rmtree(directory)
  os.replace(tmp, directory)


def verify_store(directory: str) -> None:
  """Reads every value of the OCDBT store in `directory` (when it is one) synchronously, so a
  truncated or corrupt checkpoint fails here, with a plain exception, instead of inside orbax's
  parallel restore: there the first failed read closes orbax's event loop while other reads are
  in flight, and their completions print "RuntimeError: Event loop is closed" tracebacks from
  tensorstore's threads, after the error, even at exit."""
  if not os.path.isfile(os.path.join(directory, "manifest.ocdbt")):
    return
  import tensorstore as ts

  kv = ts.KvStore.open({"driver": "ocdbt",
                        "base": "file://" + os.path.abspath(directory)}).result()
  for key in kv.list().result():
    kv.read(key).result()


@contextlib.contextmanager
def quiet() -> Iterator[None]:
  """Within the block orbax (through absl logging) and its Python warnings print nothing on
  stderr: a model that cannot be loaded is reported by the caller as one line."""
  logger = logging.getLogger("absl")
  level = logger.level
  try:
    from absl import logging as absl_logging
    verbosity = absl_logging.get_verbosity()
  except ImportError:  # pragma: no cover - orbax depends on absl
    absl_logging = None
  logger.setLevel(logging.CRITICAL + 1)
  if absl_logging is not None:
    absl_logging.set_verbosity(absl_logging.FATAL)
  try:
    with warnings.catch_warnings():
      warnings.simplefilter("ignore")
      yield
  finally:
    logger.setLevel(level)
    if absl_logging is not None:
      absl_logging.set_verbosity(verbosity)


def load_params(directory: str | os.PathLike, abstract: Any | None = None) -> Any:
  """A parameter pytree written by `save_params`; a missing, truncated or foreign folder is a
  one-line `InputError` naming it (orbax's own log lines are silenced)."""
  from jaxskel.errors import InputError

  given = os.fspath(directory)
  directory = os.path.abspath(given)
  if not os.path.isdir(directory):
    raise InputError(given, "missing (a model folder keeps its parameters in params/)")
  for name in ("_METADATA", "manifest.ocdbt"):
    if not os.path.isfile(os.path.join(directory, name)):
      raise InputError(given, f"incomplete parameter checkpoint (no {name})")
  try:
    # The tensorstore read fails plainly on a bad store; orbax's parallel restore needs the
    # store verified first (`verify_store`).
    tree = _read_saved_arrays(directory) if abstract is None else None
    if tree is not None:
      return tree
    verify_store(directory)
    with quiet(), _ocp().StandardCheckpointer() as ckptr:
      return ckptr.restore(directory, abstract)
  except MemoryError:
    raise
  except Exception as e:  # corrupt, truncated or foreign: orbax/tensorstore raise anything
    first = str(e).splitlines()[0][:200] if str(e) else ""
    raise InputError(given, f"unreadable parameters ({type(e).__name__}"
                     f"{': ' + first if first else ''})") from None


def _read_saved_arrays(directory: str) -> dict | None:
  """The tree `save_params` wrote, read with tensorstore from orbax's own files without
  importing orbax (0.3 s of start-up and 0.1 s of reading, of every `jaxskel predict`): orbax's
  ``_METADATA`` lists every leaf by its key path, each a zarr array in the OCDBT store under the
  dotted path.  The same arrays, bit for bit (tested against orbax's restore).  None, for orbax
  to read it, when the folder holds anything else than nested dicts of numpy arrays in that
  layout, or a read fails (orbax's error then names the problem, as before)."""
  import json

  import tensorstore as ts

  try:
    with open(os.path.join(directory, "_METADATA"), "rb") as f:
      meta = json.loads(f.read())
    entries = list(meta["tree_metadata"].values())
    if meta.get("use_ocdbt") is not True or meta.get("use_zarr3") is not False or not entries:
      return None
    store = {"driver": "ocdbt", "base": "file://" + directory}
    pending = []
    for entry in entries:
      keys = [k["key"] for k in entry["key_metadata"]]
      value = entry["value_metadata"]
      if (value.get("value_type") != "np.ndarray" or value.get("skip_deserialize")
          or not keys or any(k.get("key_type") != 2 for k in entry["key_metadata"])
          or any(not isinstance(k, str) or not k or "." in k or "/" in k for k in keys)):
        return None
      spec = {"driver": "zarr", "kvstore": {**store, "path": ".".join(keys)}}
      pending.append((keys, ts.open(spec, open=True, read=True)))
    reads = [(keys, opened.result().read()) for keys, opened in pending]  # all in flight
    tree: dict = {}
    for keys, read in reads:
      node = tree
      for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
          return None
      if keys[-1] in node:
        return None
      node[keys[-1]] = np.asarray(read.result())
    return tree
  except Exception:  # anything unexpected: orbax reads it (and reports what is wrong)
    return None


def carry_state(directory: str | os.PathLike, out_dir: str | os.PathLike, *,
                step: int | None = None) -> int:
  """Copies one complete checkpoint (the latest, or `step`) of a checkpoints folder into
  `out_dir` as a checkpoints folder of its own (train state: params, batch statistics,
  optimizer state, step; and its meta), replacing what was there atomically.  This is what a
  run carried across machines in a repository resumes from (``train.resume_from``).
  Returns the step."""
  directory, out_dir = os.path.abspath(os.fspath(directory)), os.path.abspath(os.fspath(out_dir))
  with Checkpointer(directory, keep_best=False) as c:
    steps = c.steps()
  if not steps:
    raise ValueError(f"{directory}: no complete checkpoint")
  s = steps[-1] if step is None else int(step)
  if s not in steps:
    raise ValueError(f"{directory}: no checkpoint {s} (have {steps})")
  tmp = out_dir + ".partial"
  if os.path.exists(tmp):
    shutil.rmtree(tmp)
  os.makedirs(tmp)
  shutil.copytree(os.path.join(directory, str(s)), os.path.join(tmp, str(s)))
  if os.path.exists(out_dir):
    shutil.rmtree(out_dir)
  os.replace(tmp, out_dir)
  return s
