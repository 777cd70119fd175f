"""The training loss: masked soft-target binary cross-entropy on logits, per shape, vmapped.

For logits x and soft targets t in [0, 1], the BCE is ``softplus(x) - x t`` with softplus
computed as ``logaddexp(x, 0)``: stable for any |x|, and its gradient is exactly
``sigmoid(x) - t`` everywhere (the textbook ``max(x, 0) - x t + log1p(exp(-|x|))`` has kinks
whose subgradients are wrong at x = 0).  Each shape's loss is normalised by its mask size (the
voxels on or inside the surface), joint and bone terms are added, every module's output counts
(intermediate supervision, as in stacked hourglasses), and the batch is averaged.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from jaxskel.experiment import LossConfig  # noqa: F401  (re-exported)

Array = jax.Array


def bce_with_logits(logits: Array, targets: Array) -> Array:
  x = logits.astype(jnp.float32)
  return jnp.logaddexp(x, 0.0) - x * targets


def masked_bce(logits: Array, targets: Array, mask: Array) -> Array:
  """One shape: mean BCE over the voxels where mask is true (0 for an empty mask)."""
  m = mask.astype(jnp.float32)
  return jnp.sum(bce_with_logits(logits, targets) * m) / jnp.maximum(jnp.sum(m), 1.0)


def shape_loss(outputs: Sequence[tuple[Array, Array]], joint_target: Array, bone_target: Array,
               mask: Array, *, cfg: LossConfig = LossConfig()) -> tuple[Array, dict]:
  """Loss of one shape over all modules' (joint_logits, bone_logits), unbatched (G, G, G)."""
  weights = cfg.module_weights or (1.0,) * len(outputs)
  total, parts = 0.0, {}
  for m, ((jl, bl), w) in enumerate(zip(outputs, weights)):
    lj = masked_bce(jl, joint_target, mask)
    lb = masked_bce(bl, bone_target, mask)
    total = total + w * (cfg.joint_weight * lj + cfg.bone_weight * lb)
    parts[f"joint_{m}"], parts[f"bone_{m}"] = lj, lb
  return total, parts


def batch_loss(outputs, joint_target, bone_target, mask, *, cfg: LossConfig = LossConfig()):
  """Batched (B, G, G, G) inputs: the mean over shapes of `shape_loss` (via jax.vmap)."""
  per_shape, parts = jax.vmap(lambda o, jt, bt, m: shape_loss(o, jt, bt, m, cfg=cfg))(
      outputs, joint_target, bone_target, mask)
  return jnp.mean(per_shape), {k: jnp.mean(v) for k, v in parts.items()}
