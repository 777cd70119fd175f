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

import dataclasses
import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Hyper-parameters of the network (defaults: the paper's).

  grid: input resolution (divisible by 8: three stride-2 levels).
  num_modules: hourglass modules in the stack (1–4).
  stem_features / encoder_features / control_features: widths (8; 16, 24, 36; 4).
  head_features: width of the prediction branches (4).
  dropout: dropout rate in the heads (0.2).
  stacking: "previous" (paper: module k refines module k-1) or "refine_first" (authors' code:
    every later module refines module 1's maps).
  control: how the granularity scalar becomes the control map: "dense" (a learned linear map to
    the full bottleneck map, position dependent) or "tile" (a learned 4-vector tiled over space).
  use_control: False removes the granularity input (the paper's "no control" ablation).
  control_encoding: how the granularity value g enters the network: "raw" (g itself, as the
    paper's code) or "log" (standardised log, clipped: ``clip((log(max(g, 1e-4)) −
    control_log_mean) / control_log_std, ±control_clip)``).  Raw values span 0.004–0.07 in the
    training data, too narrow a range for the dense layer to pick up in a short run: the model
    trained that way ignored its control.  control_log_mean / control_log_std: the training
    data's statistics of log g (set by the preset from a built dataset, `jaxskel data stats`).
  control_film: also condition every decoder level and the heads' input on the encoded
    granularity by FiLM (``x · (1 + γ(z)) + β(z)``, per channel, γ and β linear in z and
    initialised at zero, so a warm-started network starts out unchanged).  The paper's
    network sees the granularity only at the bottleneck; FiLM gives it a direct path to the
    fine levels where joints of thin parts appear or vanish.
  in_channels: input channels (5: sdf, k1, k2, lsd, density; fewer for channel ablations).
  conv_impl: convolution formulation, see `jaxskel.model.conv3d` ("auto": "wide_out" on the CPU,
    "xla" (lax's own 3D conv, cuDNN on a GPU) elsewhere; every choice shares one parameter tree).
  dtype: computation dtype ("float32" or "bfloat16"); parameters stay float32.
  bn_momentum / bn_epsilon: BatchNorm running-average momentum and epsilon.
  """

  grid: int = 88
  num_modules: int = 4
  stem_features: int = 8
  encoder_features: tuple[int, int, int] = (16, 24, 36)
  control_features: int = 4
  head_features: int = 4
  dropout: float = 0.2
  stacking: str = "previous"
  control: str = "dense"
  use_control: bool = True
  control_encoding: str = "raw"
  control_log_mean: float = 0.0
  control_log_std: float = 1.0
  control_clip: float = 3.0
  control_film: bool = False
  in_channels: int = 5
  conv_impl: str = "auto"
  dtype: str = "float32"
  bn_momentum: float = 0.9
  bn_epsilon: float = 1e-5

  def __post_init__(self):
    if self.grid % 8:
      raise ValueError(f"model grid {self.grid} is not divisible by 8")
    if not 1 <= self.num_modules <= 8:
      raise ValueError(f"num_modules {self.num_modules} outside 1..8")
    if self.stacking not in ("previous", "refine_first"):
      raise ValueError(f"stacking {self.stacking!r}: use 'previous' or 'refine_first'")
    if self.control not in ("dense", "tile"):
      raise ValueError(f"control {self.control!r}: use 'dense' or 'tile'")
    if self.conv_impl not in CONV_IMPLS:
      raise ValueError(f"conv_impl {self.conv_impl!r}: use one of {CONV_IMPLS}")
    if self.control_encoding not in ("raw", "log"):
      raise ValueError(f"control_encoding {self.control_encoding!r}: use 'raw' or 'log'")
    if not self.control_log_std > 0 or not self.control_clip > 0:
      raise ValueError("control_log_std and control_clip must be > 0")


CONV_IMPLS = ("auto", "xla", "slices", "slices_cat", "slices_out", "wide_out", "im2col")

# What "auto" resolves to, per JAX backend (see BUILD_NOTES.md, "CPU speed"): on a GPU/TPU the
# plain convolution goes to cuDNN / the TPU's conv unit, which no reformulation beats.
AUTO_IMPL = {"cpu": "wide_out"}


def resolve_impl(impl: str) -> str:
  """The concrete formulation for `impl` on the default backend ("auto" → `AUTO_IMPL`)."""
  if impl == "auto":
    return AUTO_IMPL.get(jax.default_backend(), "xla")
  return impl


# CPU runtime settings (XLA flags, glibc malloc) live in `jaxskel.runtime`, which imports no jax
# (the `jaxskel` command reads them before it starts jax); re-exported here.
from jaxskel.runtime import (CPU_GLIBC_TUNABLES, CPU_XLA_FLAGS, configure_cpu,  # noqa: E402,F401
                             cpu_malloc_tuned, cpu_process_env)


# ------------------------------------------------------------------------------ convolutions


def conv3d(x: Array, kernel: Array, *, stride: int = 1, padding: str = "SAME",
           impl: str = "xla", preferred_element_type=None) -> Array:
  """3D convolution, channels-last: x (B, X, Y, Z, Cin), kernel (kx, ky, kz, Cin, Cout).

  Formulations (all compute the same function; tests check them against "xla"):
    "xla":        lax.conv_general_dilated on the 5-D tensors.
    "slices":     a sum over the kx kernel planes of 2D convolutions over (y, z) on x-slices.
    "slices_cat": the kx shifted x-slices stacked on the channel axis (kx·Cin channels), one 2D
                  convolution over (y, z) with batch = x-slices.
    "slices_out": one 2D convolution over (y, z) of the unshifted x-slices with the kx kernel
                  planes stacked on the *output* axis (Cin → kx·Cout), then a shifted sum over x
                  (fuses with what follows: BN, ReLU).  No input copy at all.
    "wide_out":   the volume as one x × (y·z) image: a (kx, kz) 2D convolution with the ky
                  taps stacked on the output axis, then a shifted sum over y
                  (`_conv3d_wide_out`; the CPU default: its wide rows let YNNPACK use every core).
    "im2col":     patches gathered per output voxel, then one matrix multiply.
    "auto":       per backend (`AUTO_IMPL`; "xla" off the CPU).
  Every formulation except "xla" also turns a kernel equal to its stride (the 2³/2 convs) into
  a space-to-depth reshape + one matrix multiply, and a 1³ kernel into a matrix multiply.
  preferred_element_type: accumulation dtype (float32 for bfloat16 inputs).
  """
  impl = resolve_impl(impl)
  pet = dict(preferred_element_type=preferred_element_type)
  if impl == "xla":
    return jax.lax.conv_general_dilated(
        x, kernel, window_strides=(stride,) * 3, padding=padding,
        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"), **pet)
  kx, ky, kz, cin, cout = kernel.shape
  b = x.shape[0]
  if kx == ky == kz == 1 and stride == 1:
    return jnp.matmul(x, kernel.reshape(cin, cout), **pet)
  if (kx == ky == kz == stride and all(n % stride == 0 for n in x.shape[1:4])):
    # Non-overlapping windows: SAME and VALID both pad nothing.  Space-to-depth + matmul.
    s = stride
    _, nx, ny, nz, _ = x.shape
    p = x.reshape(b, nx // s, s, ny // s, s, nz // s, s, cin).transpose(0, 1, 3, 5, 2, 4, 6, 7)
    p = p.reshape(b, nx // s, ny // s, nz // s, s * s * s * cin)
    return jnp.matmul(p, kernel.reshape(s * s * s * cin, cout), **pet)
  if padding == "SAME":
    pads = [_same_pad(s, k, stride) for s, k in zip(x.shape[1:4], kernel.shape[:3])]
  else:
    pads = [(0, 0)] * 3
  if impl == "wide_out" and stride == 1:
    return _conv3d_wide_out(x, kernel, pads, preferred_element_type)
  if impl in ("slices_cat", "slices_out") and stride == 1:
    if impl == "slices_out":
      conv2d = lambda v, w: _conv2d_mmgrad(v, w, tuple(pads[1:]), preferred_element_type)
    else:
      conv2d = lambda v, w: jax.lax.conv_general_dilated(
          v, w, window_strides=(1, 1), padding=pads[1:],
          dimension_numbers=("NHWC", "HWIO", "NHWC"), **pet)
    _, nx, ny, nz, _ = x.shape
    if impl == "slices_cat":
      xp = jnp.pad(x, ((0, 0), pads[0], (0, 0), (0, 0), (0, 0)))
      s = jnp.concatenate([xp[:, i: i + nx] for i in range(kx)], axis=-1)
      w = jnp.transpose(kernel, (1, 2, 0, 3, 4)).reshape(ky, kz, kx * cin, cout)
      y = conv2d(s.reshape(b * nx, ny, nz, kx * cin), w)
      return y.reshape(b, nx, ny, nz, cout)
    w = jnp.transpose(kernel, (1, 2, 3, 0, 4)).reshape(ky, kz, cin, kx * cout)
    # out[x] = sum_i y[x + i - pad_lo, ..., i, :].  The x padding goes on the (Cin-channel)
    # input, not on the kx·Cout-channel conv output: XLA materialised that padded output as a
    # separate copy in the full network (a quarter of the 88³ forward), while slices of the
    # unpadded conv output fuse into the sum and its consumers.
    if any(pads[0]):
      x = jnp.pad(x, ((0, 0), pads[0], (0, 0), (0, 0), (0, 0)))
    nxp = x.shape[1]
    y = conv2d(x.reshape(b * nxp, ny, nz, cin), w).reshape(b, nxp, ny, nz, kx, cout)
    out = y[:, 0: nx, :, :, 0]
    for i in range(1, kx):
      out = out + y[:, i: i + nx, :, :, i]
    return out
  x = jnp.pad(x, ((0, 0), *pads, (0, 0)))
  b, nx, ny, nz, _ = x.shape
  ox, oy, oz = ((nx - kx) // stride + 1, (ny - ky) // stride + 1, (nz - kz) // stride + 1)
  if impl in ("slices", "slices_cat", "slices_out", "wide_out"):
    out = None
    for i in range(kx):
      sl = x[:, i: i + stride * (ox - 1) + 1: stride]  # (B, ox, ny, nz, C)
      y = jax.lax.conv_general_dilated(
          sl.reshape(b * ox, ny, nz, cin), kernel[i], window_strides=(stride, stride),
          padding="VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"), **pet)
      out = y if out is None else out + y
    return out.reshape(b, ox, oy, oz, cout)
  if impl == "im2col":
    cols = []
    for i in range(kx):
      for j in range(ky):
        for k in range(kz):
          cols.append(x[:, i: i + stride * (ox - 1) + 1: stride,
                        j: j + stride * (oy - 1) + 1: stride,
                        k: k + stride * (oz - 1) + 1: stride])
    patches = jnp.concatenate(cols, axis=-1)  # (B, ox, oy, oz, k³·Cin), tap-major
    return jnp.matmul(patches, kernel.reshape(kx * ky * kz * cin, cout), **pet)
  raise ValueError(f"unknown conv impl {impl!r}")


# See _conv3d_wide_out.  Input channels are zero-padded to a multiple of _CIN_MULTIPLE: YNNPACK's
# 10-channel convolution (the module inputs, stem features + the two probability maps) took
# 118 ms at 88³ against 81 ms for 12 or 16 channels (88³ forward 1.46 → 1.25 s, training step
# unchanged).  Output channels are padded so that the 2D convolution has at least
# _YNN_MIN_CHANNELS of them (XLA's rule for handing a convolution to YNNPACK: more than 16).
_CIN_MULTIPLE = 4
_YNN_MIN_CHANNELS = 17


def _conv3d_wide_out(x, kernel, pads, preferred_element_type):
  """Stride-1 3D convolution as one 2D convolution over an x × (y·z) image ("wide_out").

  The (y, z)-padded volume (B, X, Y', Z', Cin) is, without a copy, a 2D image of X rows and
  Y'·Z' columns.  A (kx, kz) 2D convolution over it (x padded by the convolution itself; the
  columns VALID, the z padding inside each y-row keeping taps from crossing rows) with the ky
  y-taps stacked on the output channels gives at column y'·Z' + z every y-tap's partial sum;
  a shifted sum over y' finishes it.  The seam columns (z >= Z) are computed and dropped:
  Y'·Z' / (Y·Z) - 1 = 4.6 % more products at 88³.

  Why: XLA's YNNPACK convolution splits its work over threads only along wide rows (it ran
  on one of the two cores for the 88-column, 8-channel x-slices of "slices_out" and on both
  for rows of 16k values or more); here a row is Y'·Z'·Cin = 64,800 values at 88³.
  """
  b, nx, ny, nz, cin = x.shape
  kx, ky, kz, _, cout = kernel.shape
  (py0, py1), (pz0, pz1) = pads[1], pads[2]
  cin_p = -(-cin // _CIN_MULTIPLE) * _CIN_MULTIPLE
  # XLA hands a 2D convolution to YNNPACK only if its input or output has more than 16
  # channels; the heads' 8 → 4 and 4 → 4 convolutions (12 output channels here) went to
  # Eigen's im2col instead, 1.6–2.2× slower at 88³ even with the extra zero channels.
  m = _YNN_MIN_CHANNELS
  cout_p = -(-m // ky) if max(cin_p, ky * cout) < m else cout
  if (cin_p, cout_p) != (cin, cout):
    kernel = jnp.pad(kernel, ((0, 0),) * 3 + ((0, cin_p - cin), (0, cout_p - cout)))
  if any(pads[1]) or any(pads[2]) or cin_p != cin:
    x = jnp.pad(x, ((0, 0), (0, 0), pads[1], pads[2], (0, cin_p - cin)))
  cin = cin_p
  yp, zp = ny + py0 + py1, nz + pz0 + pz1
  w = jnp.transpose(kernel, (0, 2, 3, 1, 4)).reshape(kx, kz, cin, ky * cout_p)
  y = _conv2d_mmgrad(x.reshape(b, nx, yp * zp, cin), w, (tuple(pads[0]), (0, kz - 1)),
                     preferred_element_type)
  y = y.reshape(b, nx, yp, zp, ky, cout_p)
  out = y[:, :, 0: ny, :nz, 0, :cout]
  for i in range(1, ky):
    out = out + y[:, :, i: i + ny, :nz, i, :cout]
  return out


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv2d_mmgrad(x, w, pads, preferred_element_type=None):
  """Stride-1 2D convolution (NHWC, HWIO) whose weight gradient is a batched matrix multiply.

  The forward pass and the input gradient are XLA's own convolutions.  XLA's CPU weight gradient
  (a convolution with batch and feature swapped: a GEMM with a tiny M·N and a K of every voxel)
  was 2–2.5× slower than this: gather the ky·kz shifted copies of x on the channel axis and
  contract them with the output gradient as a dot batched over the leading (x-slice) axis, then
  sum the per-slice (ky·kz·Cin, Cout) products.
  """
  return _conv2d(x, w, pads, preferred_element_type)


def _conv2d(x, w, pads, preferred_element_type):
  return jax.lax.conv_general_dilated(x, w, window_strides=(1, 1), padding=pads,
                                      dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                      preferred_element_type=preferred_element_type)


def _conv2d_mmgrad_fwd(x, w, pads, preferred_element_type):
  return _conv2d(x, w, pads, preferred_element_type), (x, w)


def _conv2d_mmgrad_bwd(pads, preferred_element_type, res, g):
  x, w = res
  _, vjp_x = jax.vjp(lambda v: _conv2d(v, w, pads, preferred_element_type), x)
  (dx,) = vjp_x(g)
  ky, kz, cin, cout = w.shape
  n, ny, nz, _ = x.shape
  xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
  patches = jnp.concatenate([xp[:, j: j + ny, k: k + nz] for j in range(ky) for k in range(kz)],
                            axis=-1).reshape(n, ny * nz, ky * kz * cin)
  dw = jnp.einsum("bvk,bvo->bko", patches, g.astype(x.dtype).reshape(n, ny * nz, cout),
                  preferred_element_type=jnp.float32).sum(0)
  return dx.astype(x.dtype), dw.reshape(ky, kz, cin, cout).astype(w.dtype)


_conv2d_mmgrad.defvjp(_conv2d_mmgrad_fwd, _conv2d_mmgrad_bwd)


def _same_pad(size: int, k: int, stride: int) -> tuple[int, int]:
  out = -(-size // stride)
  total = max((out - 1) * stride + k - size, 0)
  return total // 2, total - total // 2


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
    c = encode_control(control, cfg=self.cfg).reshape(-1, 1)
    f = self.cfg.control_features
    if self.cfg.control == "dense":
      m = nn.Dense(int(np.prod(spatial)) * f, name="control_dense")(c)
      return m.reshape(-1, *spatial, f)
    v = nn.Dense(f, name="control_dense")(c)
    return jnp.broadcast_to(v[:, None, None, None, :], (c.shape[0], *spatial, f))


def encode_control(control, *, cfg: ModelConfig):
  """The granularity as the network sees it (``cfg.control_encoding``): a pure function of the
  value, so training and inference always agree."""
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
  except Exception:  # an XLA without the option: the ordinary compile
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
