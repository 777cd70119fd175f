"""The volumetric stacked hourglass of Xu et al. (3DV 2019), supplementary "Architecture details".

Layout is channels-last, ``(batch, x, y, z, channels)``.  The network::

    stem:    ReLU(BN(Conv 5³, 5→8)) → ResBlock(8)                                  = S¹
    module:  ReLU(BN(Conv 2³/2)) → ResBlock(16) → ReLU(BN(Conv 2³/2)) → ResBlock(24)
             → ReLU(BN(Conv 2³/2)) → ResBlock(36)                   (88 → 44 → 22 → 11)
             ⊕ control map (4 channels at 11³) → ResBlock(40)
             → ResBlock(36) → ReLU(BN(ConvT 2³/2)) → ResBlock(24) → ReLU(BN(ConvT 2³/2))
             → ResBlock(16) → ReLU(BN(ConvT 2³/2))                  (11 → 22 → 44 → 88)
             each decoder level adds the encoder feature of the same size, processed by its own
             ResBlock (the hourglass skip);
    heads:   joint and bone: ResBlock(8→4) → Dropout(0.2, ReLU(BN(Conv 1³, 4→4))) → Conv 1³ 4→1
    stack:   module k ≥ 2 takes [S¹, P_joint^(k-1), P_bone^(k-1)] (10 channels); the authors'
             variant ("refine_first") feeds module 1's maps to every later module instead.

A ResBlock is Conv 3³ → BN → ReLU → Conv 3³ → BN, plus the input (through Conv 3³ → BN when the
channel count changes), then ReLU.

`apply(params, state, volume, control, *, train, rng, cfg)` is the pure entry point: parameters
and batch statistics are pytrees, the dropout key is an argument, and the function jit-compiles.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxskel.experiment import CONV_IMPLS, ModelConfig  # noqa: F401  (re-exported)

Array = jax.Array


# CPU runtime settings (XLA flags, glibc malloc) live in `jaxskel.runtime`, which imports no jax
# (the `jaxskel` command reads them before it starts jax); re-exported here.
from jaxskel.runtime import (CPU_GLIBC_TUNABLES, CPU_XLA_FLAGS, configure_cpu,  # noqa: E402,F401
                             cpu_malloc_tuned, cpu_process_env)


# ------------------------------------------------------------------------------ convolutions

# The 3D convolution's formulations live in `jaxskel.ops.conv3d` (re-exported here); the layers
# below look `conv3d` up in this module when they are traced.
from jaxskel.ops.conv3d import AUTO_IMPL, conv3d, resolve_impl  # noqa: E402,F401


class Conv(nn.Module):
  """A 3D convolution with a selectable formulation (`conv3d`)."""

  features: int
  kernel: int = 3
  stride: int = 1
  use_bias: bool = True
  impl: str = "xla"
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, kernel_only: bool = False):
    cin = x.shape[-1]
    k = self.kernel
    w = self.param("kernel", nn.initializers.he_normal(), (k, k, k, cin, self.features),
                   jnp.float32)
    if kernel_only:
      return w
    y = self.apply_kernel(x, w)
    if self.use_bias:
      y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32).astype(
          self.dtype)
    return y

  def apply_kernel(self, x, w):
    """This layer's convolution (stride, formulation, dtype) with kernel `w`, no bias."""
    pet = jnp.float32 if self.dtype != jnp.float32 else None  # bf16 products, f32 accumulation
    return conv3d(x.astype(self.dtype), w.astype(self.dtype), stride=self.stride, impl=self.impl,
                  preferred_element_type=pet).astype(self.dtype)


class ConvTranspose(nn.Module):
  """2³ transposed convolution with stride 2 (each input voxel writes a 2×2×2 block).

  With kernel size equal to the stride there is no overlap, so it is exactly one matrix multiply
  (Cin → 8·Cout) followed by a depth-to-space reshape, on every backend.
  """

  features: int
  use_bias: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    b, nx, ny, nz, cin = x.shape
    w = self.param("kernel", nn.initializers.he_normal(), (cin, 2, 2, 2, self.features),
                   jnp.float32)
    pet = jnp.float32 if self.dtype != jnp.float32 else None
    y = jnp.matmul(x.astype(self.dtype), w.reshape(cin, 8 * self.features).astype(self.dtype),
                   preferred_element_type=pet).astype(self.dtype)
    y = y.reshape(b, nx, ny, nz, 2, 2, 2, self.features)
    y = y.transpose(0, 1, 4, 2, 5, 3, 6, 7).reshape(b, 2 * nx, 2 * ny, 2 * nz, self.features)
    if self.use_bias:
      y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32).astype(
          self.dtype)
    return y


# ------------------------------------------------------------------------------------ blocks


class _Ctx(nn.Module):
  """Base carrying the shared settings of every block."""

  cfg: ModelConfig

  @property
  def dtype(self):
    return jnp.bfloat16 if self.cfg.dtype == "bfloat16" else jnp.float32

  def bn(self, train: bool, name: str | None = None):
    return nn.BatchNorm(use_running_average=not train, momentum=self.cfg.bn_momentum,
                        epsilon=self.cfg.bn_epsilon, dtype=self.dtype, param_dtype=jnp.float32,
                        name=name)

  def conv(self, features, kernel=3, stride=1, name=None):
    return Conv(features, kernel, stride, use_bias=False, impl=self.cfg.conv_impl,
                dtype=self.dtype, name=name)


class ConvBNReLU(_Ctx):
  features: int = 8
  kernel: int = 3
  stride: int = 1

  @nn.compact
  def __call__(self, x, train: bool):
    x = self.conv(self.features, self.kernel, self.stride)(x)
    return nn.relu(self.bn(train)(x))


class ResBlock(_Ctx):
  features: int = 8

  @nn.compact
  def __call__(self, x, train: bool):
    f = self.features
    conv0 = self.conv(f)
    if x.shape[-1] != f:
      # The first convolution and the skip convolution read the same input: one convolution
      # with both kernels side by side (the same parameters, Conv_0 and skip_conv) builds the
      # input's gradient patches once and runs one weight-gradient product (88³ training
      # step 10.4 → 9.3 s on the CPU, forward unchanged).
      w = jnp.concatenate([conv0(x, kernel_only=True),
                           self.conv(f, name="skip_conv")(x, kernel_only=True)], -1)
      both = conv0.apply_kernel(x, w)
      y, s = both[..., :f], both[..., f:]
    else:
      y, s = conv0(x), None
    y = nn.relu(self.bn(train)(y))
    y = self.conv(f)(y)
    y = self.bn(train)(y)
    if s is not None:
      x = self.bn(train, name="skip_bn")(s)
    return nn.relu(y + x)


class Head(_Ctx):

  @nn.compact
  def __call__(self, x, train: bool):
    f = self.cfg.head_features
    x = ResBlock(self.cfg, f)(x, train)
    x = Conv(f, 1, use_bias=False, impl=self.cfg.conv_impl, dtype=self.dtype)(x)
    x = nn.relu(self.bn(train)(x))
    x = nn.Dropout(self.cfg.dropout, deterministic=not train)(x)
    x = Conv(1, 1, use_bias=True, impl=self.cfg.conv_impl, dtype=self.dtype)(x)
    return x[..., 0].astype(jnp.float32)


class Hourglass(_Ctx):
  """One hourglass module: (B, G, G, G, C) features → (joint logits, bone logits).

  The encoder (three stride-2 levels, G → G/8) does not depend on the granularity; the
  bottleneck, where the control map joins, and the decoder do.  ``encode_only`` returns the
  encoder's three levels; ``encoded`` supplies them (the encoder is then not run), so a new
  granularity reruns only the rest.  Submodules carry explicit names (those flax would give
  them in this order), so either path finds the same parameters."""

  @nn.compact
  def __call__(self, x, control, train: bool, encoded=None, encode_only: bool = False):
    cfg = self.cfg
    f1, f2, f3 = cfg.encoder_features
    e0 = x
    if encoded is None:
      levels = []
      for k, f in enumerate((f1, f2, f3)):
        h = levels[-1] if levels else e0
        h = ConvBNReLU(cfg, h.shape[-1], 2, 2, name=f"ConvBNReLU_{k}")(h, train)
        levels.append(ResBlock(cfg, f, name=f"ResBlock_{k}")(h, train))
      e1, e2, e3 = levels
    else:
      e1, e2, e3 = encoded
    if encode_only:
      return e1, e2, e3
    b = e3
    if cfg.use_control:
      b = jnp.concatenate([b, self.control_map(control, e3.shape[1:4]).astype(b.dtype)], -1)
    b = ResBlock(cfg, b.shape[-1], name="ResBlock_3")(b, train)
    d = ResBlock(cfg, f3, name="ResBlock_4")(b, train)
    d = self.up(f2, d, train, 0) + ResBlock(cfg, f2, name="ResBlock_5")(e2, train)
    d = self.film(ResBlock(cfg, f2, name="ResBlock_6")(d, train), control, 0)
    d = self.up(f1, d, train, 1) + ResBlock(cfg, f1, name="ResBlock_7")(e1, train)
    d = self.film(ResBlock(cfg, f1, name="ResBlock_8")(d, train), control, 1)
    d = (self.up(cfg.stem_features, d, train, 2)
         + ResBlock(cfg, cfg.stem_features, name="ResBlock_9")(e0, train))
    d = self.film(d, control, 2)
    return Head(cfg, name="joint_head")(d, train), Head(cfg, name="bone_head")(d, train)

  def film(self, x, control, k: int):
    if not (self.cfg.control_film and self.cfg.use_control):
      return x
    z = encode_control(control, cfg=self.cfg).reshape(-1, 1)
    gb = nn.Dense(2 * x.shape[-1], kernel_init=nn.initializers.zeros, name=f"film_{k}")(z)
    gamma, beta = jnp.split(gb.astype(x.dtype), 2, axis=-1)
    return x * (1 + gamma[:, None, None, None, :]) + beta[:, None, None, None, :]

  def up(self, features, x, train, k: int):
    x = ConvTranspose(features, use_bias=False, dtype=self.dtype, name=f"ConvTranspose_{k}")(x)
    return nn.relu(self.bn(train, name=f"BatchNorm_{k}")(x))

  def control_map(self, control, spatial):
    cfg = self.cfg
    g = jnp.asarray(control, jnp.float32).reshape(-1)
    c = encode_control(g, cfg=cfg).reshape(-1, 1)
    f = cfg.control_features
    n = int(np.prod(spatial)) * f if cfg.control == "dense" else f
    dense = nn.Dense(n, name="control_dense")
    m = dense(c)
    if cfg.control_auto:  # a negative granularity: the map at control_auto_ref + a learned offset
      ref = encode_control(jnp.full((1, 1), cfg.control_auto_ref), cfg=cfg)
      auto = dense(ref) + self.param("control_auto", nn.initializers.zeros, (n,), jnp.float32)
      m = jnp.where((g < 0)[:, None], auto, m)
    if cfg.control == "dense":
      return m.reshape(-1, *spatial, f)
    return jnp.broadcast_to(m[:, None, None, None, :], (c.shape[0], *spatial, f))


def position_channels(spatial, dtype=jnp.float32):
  """(X, Y, Z, 3): each voxel's place in the grid, (|x|, y, z) with x, y, z = 2 i / (N - 1) - 1
  along each axis (`ModelConfig.position_input`); |x|, so a reflection across the grid's x
  mid-plane leaves them unchanged."""
  # (2 i - (N - 1)) / (N - 1): integers over one divisor, so mirrored voxels get exactly
  # opposite values
  axes = [(2.0 * jnp.arange(n, dtype=jnp.float32) - (n - 1)) / max(n - 1, 1) for n in spatial]
  x, y, z = jnp.meshgrid(*axes, indexing="ij")
  return jnp.stack([jnp.abs(x), y, z], -1).astype(dtype)


def encode_control(control, *, cfg: ModelConfig):
  """The granularity as the network sees it (``cfg.control_encoding``): a pure function of the
  value, so training and inference always agree.  (A negative value, ``auto`` with
  ``cfg.control_auto``, is replaced by its learned map in `Hourglass.control_map`.)"""
  c = jnp.asarray(control, jnp.float32)
  if cfg.control_encoding == "raw":
    return c
  z = (jnp.log(jnp.maximum(c, 1e-4)) - cfg.control_log_mean) / cfg.control_log_std
  return jnp.clip(z, -cfg.control_clip, cfg.control_clip)


class SkeletonNet(_Ctx):
  """The stack.  Returns a list over modules of (joint_logits, bone_logits), each (B, G, G, G).

  ``encode_only``: return the granularity-independent part instead, ``{"stem", "encoder"}``
  (the stem features and the first module's encoder levels); ``encoded``: start from it."""

  @nn.compact
  def __call__(self, volume, control, train: bool = False, encoded=None,
               encode_only: bool = False):
    cfg = self.cfg
    if encoded is None:
      if cfg.position_input:
        pos = position_channels(volume.shape[1:4], volume.dtype)
        volume = jnp.concatenate([volume, jnp.broadcast_to(pos, (*volume.shape[:4], 3))], -1)
      x = ConvBNReLU(cfg, cfg.stem_features, 5, 1, name="stem_conv")(volume, train)
      s1 = ResBlock(cfg, cfg.stem_features, name="stem_res")(x, train)
    else:
      s1 = encoded["stem"]
    outputs = []
    inp = s1
    first = None
    for m in range(cfg.num_modules):
      hourglass = Hourglass(cfg, name=f"module_{m}")
      if m == 0 and encode_only:
        return {"stem": s1, "encoder": hourglass(inp, None, train, encode_only=True)}
      joint, bone = hourglass(inp, control, train,
                              encoded=encoded["encoder"] if m == 0 and encoded else None)
      outputs.append((joint, bone))
      probs = jnp.stack([jax.nn.sigmoid(joint), jax.nn.sigmoid(bone)], -1).astype(s1.dtype)
      if first is None:
        first = probs
      prev = first if cfg.stacking == "refine_first" else probs
      inp = jnp.concatenate([s1, prev], -1)
    return outputs


# ------------------------------------------------------------------------------ pure functions


def init(rng: Array, *, cfg: ModelConfig, batch_size: int = 1) -> tuple[dict, dict]:
  """Returns (params, state): the parameter pytree and the batch-statistics pytree."""
  net = SkeletonNet(cfg)
  g = cfg.grid
  volume = jnp.zeros((batch_size, g, g, g, cfg.in_channels), jnp.float32)
  control = jnp.zeros((batch_size,), jnp.float32)
  # The initialisers (truncated normals: threefry + erf_inv per parameter) take LLVM minutes to
  # optimise on a small CPU and run once: compile them without backend optimisation (same bits).
  fn = jax.jit(lambda r: net.init({"params": r}, volume, control, train=False))
  try:
    variables = fn.lower(rng).compile(
        compiler_options={"xla_backend_optimization_level": 0})(rng)
  except (RuntimeError, TypeError):
    # RuntimeError (JaxRuntimeError "No such compile option"): an XLA without the option;
    # TypeError: `rng` is a tracer (`shapes` runs init under eval_shape), which a compiled
    # executable cannot take.  Either way, the ordinary jitted call.
    variables = fn(rng)
  return variables["params"], variables.get("batch_stats", {})


def apply(params, state, volume: Array | None, control: Array, *, train: bool,
          rng: Array | None, cfg: ModelConfig, encoded=None):
  """Runs the network.  Returns (outputs, new_state); outputs is a list over modules of
  (joint_logits, bone_logits), each (B, G, G, G) float32.  In inference (train=False) the state
  is returned unchanged and `rng` may be None.  `encoded` (from `encode`, inference only)
  replaces `volume`: only the granularity-dependent part runs."""
  net = SkeletonNet(cfg)
  variables = {"params": params, "batch_stats": state}
  if encoded is not None and train:
    raise ValueError("apply(encoded=...) is for inference (train=False)")
  if train:
    outputs, updates = net.apply(variables, volume, control, train=True,
                                 rngs={"dropout": rng}, mutable=["batch_stats"])
    return outputs, updates["batch_stats"]
  return net.apply(variables, volume, control, train=False, encoded=encoded), state


def encode(params, state, volume: Array, *, cfg: ModelConfig) -> dict:
  """The granularity-independent part of the inference forward pass (the stem and the first
  module's encoder): a pytree for `apply(..., encoded=)`.  Identical results to `apply` alone."""
  return SkeletonNet(cfg).apply({"params": params, "batch_stats": state}, volume, None,
                                train=False, encode_only=True)


def shapes(*, cfg: ModelConfig, batch_size: int = 1):
  """Parameter and state shapes without allocating them (`jax.eval_shape`)."""
  return jax.eval_shape(lambda r: init(r, cfg=cfg, batch_size=batch_size), jax.random.key(0))


def describe(*, cfg: ModelConfig) -> str:
  """A table of parameter shapes and counts per layer, and the total (for `jaxskel info`)."""
  params, state = shapes(cfg=cfg)
  rows = []
  for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
    name = "/".join(str(getattr(k, "key", k)) for k in path)
    rows.append((name, tuple(leaf.shape), int(np.prod(leaf.shape))))
  total = sum(r[2] for r in rows)
  n_state = sum(int(np.prod(l.shape)) for l in jax.tree_util.tree_leaves(state))
  width = max(len(r[0]) for r in rows)
  lines = [f"{'parameter':<{width}}  {'shape':<22} {'count':>9}"]
  lines += [f"{n:<{width}}  {str(s):<22} {c:>9,}" for n, s, c in rows]
  lines.append(f"{'total parameters':<{width}}  {'':<22} {total:>9,}")
  lines.append(f"{'batch statistics':<{width}}  {'':<22} {n_state:>9,}")
  return "\n".join(lines)


def num_params(params) -> int:
  return int(sum(np.prod(l.shape) for l in jax.tree_util.tree_leaves(params)))
