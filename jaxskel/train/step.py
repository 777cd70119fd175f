"""The training state and the jitted steps: optimizer, loss, train and eval steps, sharding.

    state = create_state(key, cfg=cfg)                    # a pytree (TrainState)
    step_fn = make_train_step(cfg)                        # jit, donates the state
    state, metrics = step_fn(state, batch)

Data parallelism: the batch is sharded over every device along a ``data`` mesh axis and the
state is replicated (`jax.sharding`); gradients are all-reduced by XLA's partitioner.
"""

from __future__ import annotations

from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxskel import losses, model, targets
from jaxskel.experiment import ExperimentConfig, OptimConfig, TargetConfig


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
  if cfg.schedule == "cosine":
    lr = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(cfg.warmup_steps, 0),
                                            max(total_steps, cfg.warmup_steps + 1), 0.0)
  elif cfg.warmup_steps > 0:
    lr = optax.linear_schedule(0.0, cfg.lr, cfg.warmup_steps)
  else:
    lr = cfg.lr
  parts = []
  if cfg.grad_clip_norm:
    parts.append(optax.clip_by_global_norm(cfg.grad_clip_norm))
  if cfg.weight_decay and cfg.weight_decay_mode == "l2":
    parts.append(optax.add_decayed_weights(cfg.weight_decay))
    parts.append(optax.adam(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps))
  elif cfg.weight_decay:
    parts.append(optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                             weight_decay=cfg.weight_decay))
  else:
    parts.append(optax.adam(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps))
  return optax.chain(*parts)


def create_state(key: jax.Array, *, cfg: ExperimentConfig) -> TrainState:
  params, batch_stats = model.init(key, cfg=cfg.model)
  opt = make_optimizer(cfg.optim, cfg.train.steps)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=batch_stats,
                    opt_state=opt.init(params))


def abstract_state(*, cfg: ExperimentConfig) -> TrainState:
  """The state's shapes and dtypes without allocating it (`jax.eval_shape`)."""
  return jax.eval_shape(lambda k: create_state(k, cfg=cfg), jax.random.key(0))


# ------------------------------------------------------------------------------------ the step


def batch_targets(batch: dict, *, grid: int, cfg: TargetConfig):
  """Joint and bone target maps for a batch of padded skeletons (vmapped)."""
  def one(joints, valid, parents):
    heads = joints[jnp.maximum(parents, 0)]
    bone_valid = valid & (parents >= 0)
    sk = {"joints": joints, "joint_valid": valid, "bone_heads": heads, "bone_tails": joints,
          "bone_valid": bone_valid}
    return targets.heatmaps(sk, grid=grid, cfg=cfg)

  return jax.vmap(one)(batch["joints"], batch["joint_valid"], batch["parents"])


def targets_of(batch: dict, *, cfg: ExperimentConfig):
  """The batch's joint and bone target maps: from the pipeline (``targets.where="host"``)
  or computed densely here."""
  if "joint_target" in batch:
    return batch["joint_target"], batch["bone_target"]
  return batch_targets(batch, grid=cfg.model.grid, cfg=cfg.targets)


def auto_controls(granularity, coarse, rng, *, p: float):
  """The batch's granularities with each example that is not a coarsened copy replaced, with
  probability `p`, by the ``auto`` token (−1; `jaxskel.model` ``control_auto``)."""
  if p <= 0:
    return granularity
  drop = jax.random.bernoulli(rng, p, granularity.shape)
  if coarse is not None:
    drop = drop & ~coarse
  return jnp.where(drop, jnp.asarray(-1.0, granularity.dtype), granularity)


def loss_fn(params, batch_stats, batch, rng, *, cfg: ExperimentConfig, train: bool):
  jt, bt = targets_of(batch, cfg=cfg)
  control = batch["granularity"]
  if train and cfg.train.auto_control_prob > 0:
    control = auto_controls(control, batch.get("coarse"), jax.random.fold_in(rng, 1),
                            p=cfg.train.auto_control_prob)
  outputs, new_stats = model.apply(params, batch_stats, batch["volume"], control,
                                   train=train, rng=rng, cfg=cfg.model)
  loss, parts = losses.batch_loss(outputs, jt, bt, batch["mask"], cfg=cfg.loss)
  return loss, (new_stats, parts)


def make_train_step(cfg: ExperimentConfig) -> Callable:
  """`train_step(state, batch) -> (state, metrics)`, jitted, donating the old state."""
  opt = make_optimizer(cfg.optim, cfg.train.steps)
  base = jax.random.key(cfg.train.seed)

  def train_step(state: TrainState, batch: dict):
    rng = jax.random.fold_in(base, state.step)
    (loss, (new_stats, parts)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params, state.batch_stats, batch, rng, cfg=cfg, train=True)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), **parts}
    return TrainState(step=state.step + 1, params=params, batch_stats=new_stats,
                      opt_state=opt_state), metrics

  return jax.jit(train_step, donate_argnums=(0,))


def make_eval_step(cfg: ExperimentConfig) -> Callable:
  """`eval_step(state, batch) -> (metrics, (joint_prob, bone_prob))`: the losses and the last
  module's probability maps (B, G, G, G) in inference mode."""
  def eval_step(state: TrainState, batch: dict):
    jt, bt = targets_of(batch, cfg=cfg)
    outputs, _ = model.apply(state.params, state.batch_stats, batch["volume"],
                             batch["granularity"], train=False, rng=None, cfg=cfg.model)
    loss, parts = losses.batch_loss(outputs, jt, bt, batch["mask"], cfg=cfg.loss)
    joint, bone = outputs[-1]
    return {"loss": loss, **parts}, (jax.nn.sigmoid(joint), jax.nn.sigmoid(bone))

  return jax.jit(eval_step)


# ------------------------------------------------------------------------------------ sharding


def data_mesh() -> jax.sharding.Mesh:
  return jax.make_mesh((jax.device_count(),), ("data",),
                       axis_types=(jax.sharding.AxisType.Auto,))


def shard_batch(batch: dict, mesh: jax.sharding.Mesh) -> dict:
  """Local (per-process) numpy batch → global arrays sharded over ``data`` on the batch axis."""
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
          for k, v in batch.items()}


def replicate(tree, mesh: jax.sharding.Mesh):
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
  return jax.device_put(tree, sharding)
