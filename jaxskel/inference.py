"""Mesh → skeleton: features, the network, symmetry averaging, soft-NMS, host MST.

    model = load_model("WORKDIR")                      # a training workdir or checkpoints dir
    result = predict(mesh, model=model, control=0.02)
    result.skeleton                                    # in the input mesh's coordinates
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from typing import Any, Sequence

import jax
import numpy as np

from jaxskel import aot
from jaxskel import postprocess, symmetry
from jaxskel.errors import InputError, JaxskelError
from jaxskel.experiment import ModelConfig
from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Skeleton
# The post-processing's names, importable from here as before.
from jaxskel.postprocess import (  # noqa: F401
    DEFAULT_CONTROL, PredictConfig, PredictionWarning, pair_mirrored, skeleton_from_maps,
    symmetrize_maps)


@dataclasses.dataclass(frozen=True)
class LoadedModel:
  params: Any
  batch_stats: Any
  cfg: ModelConfig
  channels: tuple[int, ...]
  source: str
  card: dict = dataclasses.field(default_factory=dict)

  @property
  def default_control(self) -> float | str | None:
    """The granularity the model's card recommends (set by tuning; ``"auto"`` for a model
    trained with ``model.control_auto``), if any."""
    c = self.card.get("default_control")
    return None if c is None else postprocess.check_control(c)

  @property
  def grid(self) -> int:
    return self.cfg.grid


@dataclasses.dataclass(frozen=True, eq=False)
class Prediction:
  """skeleton: in the input mesh's coordinates.  joint_prob / bone_prob: the final maps (after
  symmetry averaging).  volume: the input features.  plane: the detected symmetry plane
  (normalised coordinates) or None.  encoded: the network's granularity-independent
  activations (pass the prediction as ``predict(..., reuse=)`` to try another granularity).
  symmetry_checked: whether the plane search ran (``use_symmetry``).  timings: seconds per
  stage of this call (features, encoder, decoder, symmetry, skeleton)."""

  skeleton: Skeleton
  joint_prob: np.ndarray
  bone_prob: np.ndarray
  volume: Any  # FeatureVolume
  plane: symmetry.Plane | None
  control: float | str
  encoded: Any = None
  symmetry_checked: bool = False
  timings: dict = dataclasses.field(default_factory=dict)


def default_model_path() -> str | None:
  """The model shipped inside the package (``jaxskel/assets/default_model``), or None when
  this installation has none."""
  path = os.path.join(os.path.dirname(__file__), "assets", "default_model")
  return path if os.path.exists(os.path.join(path, "model.json")) else None


def load_model(path: str | os.PathLike, *, step: int | None = None) -> LoadedModel:
  """A trained model from a training workdir, its checkpoints folder, or an exported model
  folder (``model.json`` + ``params/``, as shipped inside the package)."""
  from jaxskel import checkpoint, config, experiment

  path = os.fspath(path)
  if os.path.lexists(os.path.join(path, "model.json")):
    return load_exported(path)
  if not os.path.isdir(path):
    raise InputError(path, "no such model folder (expected a training workdir, its checkpoints "
                     "folder or an exported model folder)")
  ck = checkpoint.checkpoints_dir(path)
  if not any(n.isdigit() for n in os.listdir(ck)):
    raise InputError(path, "no checkpoints here (expected a training workdir or an exported "
                     "model folder)")
  problems = []
  with checkpoint.quiet(), checkpoint.Checkpointer(ck, log=problems.append) as c:
    s = step if step is not None else (c.best_step() or c.latest_step())
    if s is None:
      raise InputError(path, "no complete checkpoint")
    if s not in c.steps():
      raise InputError(path, f"no checkpoint {s} (steps: {', '.join(map(str, c.steps()))})")
    meta = c.restore_meta(s)
    if not meta or not isinstance(meta.get("config"), dict):
      raise InputError(path, f"checkpoint {s} has no readable config")
    cfg = _config_of(path, f"checkpoint {s}", lambda: config.from_dict(
        experiment.ExperimentConfig, meta["config"]))
    # As saved (no abstract tree): only the parameters are kept, so reading a run needs
    # neither the optimizer nor the train state's class (the train layer sits above this one).
    restored = c.restore_saved(s)
  if restored is None:
    why = problems[-1].split("cannot load it", 1)[-1].strip(" ()") if problems else ""
    raise InputError(path, f"checkpoint {s} cannot be loaded{': ' + why if why else ''}")
  state = restored[0]
  if not isinstance(state, dict) or not {"params", "batch_stats"} <= set(state):
    raise InputError(path, f"checkpoint {s} is not a jaxskel train state")
  return LoadedModel(state["params"], state["batch_stats"], cfg.model, tuple(cfg.data.channels),
                     f"{ck}@{s}")


def average_models(models: Sequence[LoadedModel]) -> LoadedModel:
  """The uniform mean of several models' parameters and batch statistics (checkpoint
  averaging: points along one training trajectory, or runs warm-started from each other).
  Every model must have the same config, input channels and parameter tree; the mean is taken
  in float32 and cast back to each array's dtype.  The card is the last model's."""
  models = list(models)
  if not models:
    raise JaxskelError("average_models: no models")
  first = models[0]
  for m in models[1:]:
    if m.cfg != first.cfg or tuple(m.channels) != tuple(first.channels):
      raise JaxskelError(f"average_models: {m.source} has another config than {first.source}")
    for part in ("params", "batch_stats"):
      a, b = getattr(first, part), getattr(m, part)
      if (jax.tree.structure(a) != jax.tree.structure(b)
          or jax.tree.map(np.shape, a) != jax.tree.map(np.shape, b)):
        raise JaxskelError(f"average_models: {m.source}'s {part} differ in layout from "
                           f"{first.source}'s")

  def mean(*xs):
    x0 = np.asarray(xs[0])
    return (np.sum([np.asarray(x, np.float32) for x in xs], axis=0, dtype=np.float32)
            / np.float32(len(xs))).astype(x0.dtype)

  return dataclasses.replace(
      models[-1], params=jax.tree.map(mean, *[m.params for m in models]),
      batch_stats=jax.tree.map(mean, *[m.batch_stats for m in models]),
      source="mean of " + ", ".join(m.source for m in models))


def _config_of(path: str, what: str, make):
  """`make()` (a config from a model's JSON), every problem an `InputError` naming `path`."""
  from jaxskel.errors import JaxskelError as _E

  try:
    return make()
  except _E as e:
    raise InputError(path, f"{what}: bad model config: {e}") from None
  except (TypeError, ValueError, KeyError, AttributeError) as e:
    raise InputError(path, f"{what}: bad model config: {type(e).__name__}: "
                     f"{str(e).splitlines()[0] if str(e) else ''}") from None


def export_model(model: LoadedModel, out_dir: str | os.PathLike, *, card: dict) -> None:
  """Writes params + batch statistics (orbax) with model.json (config and data card)."""
  import json

  from jaxskel import checkpoint, config
  from jaxskel.io import atomic

  out_dir = os.fspath(out_dir)
  os.makedirs(out_dir, exist_ok=True)
  tree = {"params": jax.device_get(model.params), "batch_stats": jax.device_get(model.batch_stats)}
  checkpoint.save_params(os.path.join(out_dir, "params"), tree)
  atomic.write_text(os.path.join(out_dir, "model.json"), json.dumps(
      {"format": "jaxskel-model/1", "model": config.to_dict(model.cfg),
       "channels": list(model.channels), "card": card}, indent=1))


def load_exported(path: str) -> LoadedModel:
  import json

  from jaxskel import checkpoint, config

  from jaxskel.features import CHANNELS

  mj = os.path.join(path, "model.json")
  if not os.path.isfile(mj):
    raise InputError(mj, "not a file")
  if os.path.getsize(mj) > MAX_MODEL_JSON_BYTES:
    raise InputError(mj, f"{os.path.getsize(mj):,} bytes, more than a model.json can be "
                     f"({MAX_MODEL_JSON_BYTES:,})")
  try:
    with open(mj, "rb") as f:
      meta = json.loads(f.read().decode("utf-8"))
  except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
    raise InputError(mj, f"not a readable JSON model description "
                     f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
                     ) from None
  if not isinstance(meta, dict) or meta.get("format") != "jaxskel-model/1":
    raise InputError(mj, "not a jaxskel model description (no \"format\": "
                     "\"jaxskel-model/1\")")
  for key, kind, word in (("model", dict, "object"), ("channels", list, "array")):
    if not isinstance(meta.get(key), kind):
      raise InputError(mj, f"{key!r} is missing or not a JSON {word}")
  if not isinstance(meta.get("card", {}), (dict, type(None))):
    raise InputError(mj, "'card' is not a JSON object")
  mcfg = _config_of(mj, "'model'", lambda: config.from_dict(ModelConfig,
                                                            meta["model"]))
  channels = meta["channels"]
  if (not channels or len(channels) > len(CHANNELS) or any(
      not isinstance(c, int) or isinstance(c, bool) or not 0 <= c < len(CHANNELS)
      for c in channels) or len(set(channels)) != len(channels)):
    raise InputError(mj, f"'channels' {channels!r}: expected distinct indices into "
                     f"{', '.join(CHANNELS)} (0..{len(CHANNELS) - 1})")
  if mcfg.in_channels != len(channels):
    raise InputError(mj, f"the model takes {mcfg.in_channels} input channels, 'channels' "
                     f"lists {len(channels)}")
  # Restored from the checkpoint's own metadata (numpy leaves): tracing `init` for the
  # abstract tree would cost 2-4 s of every `jaxskel predict` on a small CPU; the shapes are
  # checked when the network first runs (`encode`).
  tree = checkpoint.load_params(os.path.join(path, "params"))
  if not isinstance(tree, dict) or set(tree) != {"params", "batch_stats"}:
    raise InputError(path, "params/ is not a jaxskel parameter tree")
  bad = [leaf for leaf in jax.tree_util.tree_leaves(tree)
         if not hasattr(leaf, "dtype") or not np.issubdtype(leaf.dtype, np.floating)
         or not np.all(np.isfinite(np.asarray(leaf)))]
  if bad:
    raise InputError(path, "params/ holds non-float, NaN or infinite values")
  return LoadedModel(tree["params"], tree["batch_stats"], mcfg, tuple(channels), path,
                     dict(meta.get("card") or {}))


MAX_MODEL_JSON_BYTES = 16 * 2**20


def _checked_call(model: LoadedModel, fn, *args):
  """Runs the network; parameters that do not fit the model's config (a hand-edited or
  mismatched model folder) are an `InputError` naming the model, not a flax traceback.  (flax
  is imported only where a program is traced: a flax error can only come from there.)"""
  try:
    return fn(*args)
  except (TypeError, ValueError) as e:
    if "shape" not in str(e) and "dimension" not in str(e):
      raise
    raise InputError(model.source, "its parameters do not match its config: "
                     f"{str(e).splitlines()[0][:300]}") from None
  except Exception as e:
    errors = sys.modules.get("flax.errors")
    if errors is None or not isinstance(e, errors.FlaxError):
      raise
    raise InputError(model.source, "its parameters do not match its config: "
                     f"{str(e).split(' (https://')[0].splitlines()[0]}") from None


@aot.jit(static_argnames=("cfg",))
def _encode(params, stats, volume, *, cfg: ModelConfig):
  from jaxskel import model as model_lib  # flax: only to trace (aot keeps the traced program)

  return model_lib.encode(params, stats, volume, cfg=cfg)


@aot.jit(static_argnames=("cfg",))
def _decode(params, stats, encoded, control, *, cfg: ModelConfig):
  from jaxskel import model as model_lib

  outs, _ = model_lib.apply(params, stats, None, control, train=False, rng=None, cfg=cfg,
                            encoded=encoded)
  joint, bone = outs[-1]
  return jax.nn.sigmoid(joint[0]), jax.nn.sigmoid(bone[0])


def encode(model: LoadedModel, volume) -> Any:
  """The network's granularity-independent activations for `volume` (stem features and the
  first module's encoder), computed once per mesh; `probability_maps(..., encoded=)` reuses
  them for any granularity."""
  x = np.moveaxis(volume.channels[list(model.channels)], 0, -1)[None].astype(np.float32)
  return _checked_call(model, functools.partial(_encode, cfg=model.cfg), model.params,
                       model.batch_stats, x)


def network_control(model: LoadedModel, control) -> float:
  """The network's input for granularity `control` (a number in [0, 1] or ``"auto"``, which
  only models trained with ``model.control_auto`` have)."""
  c = postprocess.check_control(control)
  if c == postprocess.AUTO_CONTROL and not model.cfg.control_auto:
    raise JaxskelError("granularity 'auto': this model was trained without it "
                       "(model.control_auto); give a number in [0, 1]")
  return postprocess.control_input(c)


def probability_maps(model: LoadedModel, volume, control: float | str, *, encoded: Any = None
                     ) -> tuple[np.ndarray, np.ndarray]:
  """(joint, bone) probability maps, G³ each, of the last module for granularity `control`
  (a number in [0, 1] or ``"auto"``; no symmetry averaging).  `encoded` (from `encode`) skips
  the granularity-independent part."""
  value = network_control(model, control)
  if encoded is None:
    encoded = encode(model, volume)
  jp, bp = _checked_call(model, functools.partial(_decode, cfg=model.cfg), model.params,
                         model.batch_stats, encoded, np.asarray([value], np.float32))
  return np.asarray(jp), np.asarray(bp)


NMS_KEYS = ("sigma", "threshold", "depth_scale", "refine")  # what a card's ``nms`` may set


def model_config(model: LoadedModel) -> PredictConfig:
  """The post-processing a model was tuned with (its card's ``default_control`` and
  ``nms`` {sigma, threshold, depth_scale, refine}, as `jaxskel tune` finds them), else the
  paper's values."""
  cfg = PredictConfig()
  if model.default_control is not None:
    cfg = dataclasses.replace(cfg, control=model.default_control)
  tuned = model.card.get("nms") or {}
  if tuned:
    cfg = dataclasses.replace(cfg, nms=dataclasses.replace(
        cfg.nms, **{k: (v is True if k == "refine" else float(v))
                    for k, v in tuned.items() if k in NMS_KEYS}))
  return cfg


def predict(mesh: Mesh, *, model: LoadedModel, control: float | str | None = None,
            cfg: PredictConfig | None = None, volume=None,
            reuse: Prediction | None = None, path: str | None = None,
            welded: bool = False) -> Prediction:
  """Predicts the skeleton of `mesh` (any coordinates; the result is in the same ones).

  `volume`: precomputed features (`jaxskel.features.extract` at the model's grid).
  `control`: the granularity in [0, 1], or ``"auto"`` (None: ``cfg.control``).  `cfg`: None takes the
  model's tuned post-processing (`model_config`).  `reuse`: a previous prediction of the same
  mesh with the same model: its features, symmetry plane and encoder activations are reused,
  so a new `control` reruns only the bottleneck, the decoders, soft-NMS and the MST.
  `path`: the file the mesh came from, named in its input errors and warnings.  `welded`: the
  mesh is as `load_mesh` returned it (checked and welded with the default settings), so the
  features do not weld it again (`jaxskel.features.extract`)."""
  from jaxskel import features

  if cfg is None:
    cfg = model_config(model)
  timings = {}
  clock = [time.perf_counter()]

  def lap(name):
    now = time.perf_counter()
    timings[name] = now - clock[0]
    clock[0] = now

  encoded = None
  plane, checked = None, False
  if reuse is not None:
    volume, encoded = reuse.volume, reuse.encoded
    if reuse.symmetry_checked and cfg.use_symmetry:
      plane, checked = reuse.plane, True
  if volume is None:
    volume = features.extract(mesh.vertices, mesh.faces, path=path, welded=welded,
                              cfg=features.FeatureConfig(resolution=model.grid))
    lap("features")
  if volume.resolution != model.grid:
    raise JaxskelError(f"feature grid {volume.resolution} differs from the model's {model.grid}")
  c = postprocess.check_control(cfg.control if control is None else control)
  network_control(model, c)
  if encoded is None:
    encoded = jax.block_until_ready(encode(model, volume))
    lap("encoder")
  jp, bp = probability_maps(model, volume, c, encoded=encoded)
  lap("decoder")
  if cfg.use_symmetry and not checked:
    normalised = volume.transform.apply(mesh.vertices)
    plane, checked = symmetry.detect(normalised, mesh.faces, cfg=cfg.symmetry_cfg), True
  jp, bp = symmetrize_maps(jp, bp, plane=plane, volume=volume)
  lap("symmetry")
  sk = skeleton_from_maps(jp, bp, volume, centroid_input=mesh.vertices.mean(0), plane=plane,
                          cfg=cfg)
  lap("skeleton")
  return Prediction(sk, jp, bp, volume, plane, c, encoded, checked, timings)
