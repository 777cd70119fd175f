"""The hourglass's 3D convolution (channels-last), in the formulations a config can choose.

    "xla":      lax.conv_general_dilated on the 5-D tensors (cuDNN on a GPU).
    "wide_out": the volume as one x × (y·z) image: a (kx, kz) 2D convolution with the ky taps
                stacked on the output axis, then a shifted sum over y (`wide_out_conv3d`; the
                CPU's forward pass: its wide rows let YNNPACK use every core).  It also turns a
                kernel equal to its stride (the 2³/2 convolutions) into a space-to-depth reshape
                + one matrix multiply and a 1³ kernel into a matrix multiply (`matmul_conv3d`).
    "wide_mix": "wide_out"'s forward pass with the gradients XLA derives for the dilated
                formulation (`wide_dil_conv3d`: a (kx, ky) 2D convolution with column dilation
                Z' over the same image, the kz z-taps as contiguous windows on the input
                channels), cheaper than "wide_out"'s own backward (`wide_mix_conv3d`; the CPU
                default since session 9: the same forward, so inference is unchanged).
    "auto":     per backend (`AUTO_IMPL`; "xla" off the CPU).

All compute the same function from the same kernel; the network's parameter tree does not
depend on the choice.  The other formulations measured on the way (slices, slices_cat,
slices_out, im2col) are in benchmarks/conv3d_variants.py, which builds on the helpers here.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

Array = jax.Array

# What "auto" resolves to, per JAX backend (see BUILD_NOTES.md, "CPU speed"): on a GPU/TPU the
# plain convolution goes to cuDNN / the TPU's conv unit, which no reformulation beats.  On the
# CPU "wide_mix" (wide_out's forward, the dilated formulation's gradients): the cpu preset's
# training step 1.22x c8577a3's examples/s where wide_out gave 0.98x (docs/LOG.md, session 9;
# 1.02-1.03x on session 10's VM, where the two were within 1 % of each other).
AUTO_IMPL = {"cpu": "wide_mix"}

# See `wide_out_conv3d`.  Input channels are zero-padded to a multiple of CIN_MULTIPLE: YNNPACK's
# 10-channel convolution (the module inputs, stem features + the two probability maps) took
# 118 ms at 88³ against 81 ms for 12 or 16 channels (88³ forward 1.46 → 1.25 s, training step
# unchanged).  Output channels are padded so that the 2D convolution has at least
# YNN_MIN_CHANNELS of them (XLA's rule for handing a convolution to YNNPACK: more than 16).
CIN_MULTIPLE = 4
YNN_MIN_CHANNELS = 17


def resolve_impl(impl: str) -> str:
  """The concrete formulation for `impl` on the default backend ("auto" → `AUTO_IMPL`)."""
  if impl == "auto":
    return AUTO_IMPL.get(jax.default_backend(), "xla")
  return impl


def conv3d(x: Array, kernel: Array, *, stride: int = 1, padding: str = "SAME",
           impl: str = "xla", preferred_element_type=None) -> Array:
  """3D convolution, channels-last: x (B, X, Y, Z, Cin), kernel (kx, ky, kz, Cin, Cout).

  impl: "xla", "wide_out" or "auto" (module docstring).  "wide_out" handles stride 1 and
  kernels equal to their stride itself; any other strided convolution goes to "xla" (the
  network has none).  preferred_element_type: accumulation dtype (float32 for bfloat16 inputs).
  """
  impl = resolve_impl(impl)
  if impl not in ("xla", "wide_out", "wide_mix"):
    raise ValueError(f"unknown conv impl {impl!r}: use 'xla', 'wide_out', 'wide_mix' or 'auto'")
  if impl in ("wide_out", "wide_mix"):
    y = matmul_conv3d(x, kernel, stride=stride, preferred_element_type=preferred_element_type)
    if y is not None:
      return y
    if stride == 1:
      pads = conv_pads(x.shape, kernel.shape, stride, padding)
      if impl == "wide_mix":
        return wide_mix_conv3d(x, kernel, tuple(map(tuple, pads)), preferred_element_type)
      return wide_out_conv3d(x, kernel, pads, preferred_element_type)
  return xla_conv3d(x, kernel, stride=stride, padding=padding,
                    preferred_element_type=preferred_element_type)


def xla_conv3d(x: Array, kernel: Array, *, stride: int = 1, padding="SAME",
               preferred_element_type=None) -> Array:
  """lax's own 3D convolution ("xla")."""
  return jax.lax.conv_general_dilated(
      x, kernel, window_strides=(stride,) * 3, padding=padding,
      dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
      preferred_element_type=preferred_element_type)


def matmul_conv3d(x: Array, kernel: Array, *, stride: int,
                  preferred_element_type=None) -> Array | None:
  """A 1³ kernel (stride 1) as a matrix multiply; a kernel equal to its stride (non-overlapping
  windows, every spatial size divisible by it) as space-to-depth + one matrix multiply.  None
  for any other convolution."""
  kx, ky, kz, cin, cout = kernel.shape
  pet = dict(preferred_element_type=preferred_element_type)
  if kx == ky == kz == 1 and stride == 1:
    return jnp.matmul(x, kernel.reshape(cin, cout), **pet)
  if kx == ky == kz == stride and all(n % stride == 0 for n in x.shape[1:4]):
    # Non-overlapping windows: SAME and VALID both pad nothing.
    s = stride
    b, nx, ny, nz, _ = x.shape
    p = x.reshape(b, nx // s, s, ny // s, s, nz // s, s, cin).transpose(0, 1, 3, 5, 2, 4, 6, 7)
    p = p.reshape(b, nx // s, ny // s, nz // s, s * s * s * cin)
    return jnp.matmul(p, kernel.reshape(s * s * s * cin, cout), **pet)
  return None


def conv_pads(x_shape, kernel_shape, stride: int, padding: str) -> list[tuple[int, int]]:
  """(low, high) padding of x, y and z: XLA's SAME (the extra voxel at the end) or VALID."""
  if padding == "SAME":
    return [same_pad(s, k, stride) for s, k in zip(x_shape[1:4], kernel_shape[:3])]
  return [(0, 0)] * 3


def same_pad(size: int, k: int, stride: int) -> tuple[int, int]:
  out = -(-size // stride)
  total = max((out - 1) * stride + k - size, 0)
  return total // 2, total - total // 2


def wide_out_conv3d(x: Array, kernel: Array, pads, preferred_element_type=None, *,
                    cin_multiple: int = CIN_MULTIPLE,
                    min_channels: int = YNN_MIN_CHANNELS) -> Array:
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

  pads: `conv_pads`.  cin_multiple / min_channels: the channel padding rules (`CIN_MULTIPLE`,
  `YNN_MIN_CHANNELS`; 1 and 0 turn them off, as benchmarks/ab_hourglass.py does).
  """
  b, nx, ny, nz, cin = x.shape
  kx, ky, kz, _, cout = kernel.shape
  (py0, py1), (pz0, pz1) = pads[1], pads[2]
  cin_p = -(-cin // cin_multiple) * cin_multiple
  # XLA hands a 2D convolution to YNNPACK only if its input or output has more than 16
  # channels; the heads' 8 → 4 and 4 → 4 convolutions (12 output channels here) went to
  # Eigen's im2col instead, 1.6–2.2× slower at 88³ even with the extra zero channels.
  m = min_channels
  cout_p = -(-m // ky) if max(cin_p, ky * cout) < m else cout
  if (cin_p, cout_p) != (cin, cout):
    kernel = jnp.pad(kernel, ((0, 0),) * 3 + ((0, cin_p - cin), (0, cout_p - cout)))
  if any(pads[1]) or any(pads[2]) or cin_p != cin:
    x = jnp.pad(x, ((0, 0), (0, 0), pads[1], pads[2], (0, cin_p - cin)))
  cin = cin_p
  yp, zp = ny + py0 + py1, nz + pz0 + pz1
  w = jnp.transpose(kernel, (0, 2, 3, 1, 4)).reshape(kx, kz, cin, ky * cout_p)
  # The last kz - 1 columns of the wide image are seams (z >= Z) when the z padding is kz - 1:
  # never read below, their gradient is zero (conv2d_mmgrad's zero_tail).
  y = conv2d_mmgrad(x.reshape(b, nx, yp * zp, cin), w, (tuple(pads[0]), (0, kz - 1)),
                    preferred_element_type, pz0 + pz1 >= kz - 1)
  y = y.reshape(b, nx, yp, zp, ky, cout_p)
  out = y[:, :, 0: ny, :nz, 0, :cout]
  for i in range(1, ky):
    out = out + y[:, :, i: i + ny, :nz, i, :cout]
  return out


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv2d_mmgrad(x, w, pads, preferred_element_type=None, zero_tail=False):
  """Stride-1 2D convolution (NHWC, HWIO) whose weight gradient is a batched matrix multiply.

  The forward pass and the input gradient are XLA's own convolutions.  XLA's CPU weight gradient
  (a convolution with batch and feature swapped: a GEMM with a tiny M·N and a K of every voxel)
  was 2–2.5× slower than this: gather the ky·kz shifted copies of x on the channel axis and
  contract them with the output gradient as a dot batched over the leading (x-slice) axis, then
  sum the per-slice (ky·kz·Cin, Cout) products.

  zero_tail: the caller guarantees that the output gradient is zero in the last kz - 1 columns
  of every row (wide_out's seam columns, which its shifted sum never reads) and that the columns
  are padded (0, kz - 1); the shifted copies are then windows of the flattened rows
  (`_flat_patches`), the same products in the same order, written faster.
  """
  return _conv2d(x, w, pads, preferred_element_type)


def _conv2d(x, w, pads, preferred_element_type):
  return jax.lax.conv_general_dilated(x, w, window_strides=(1, 1), padding=pads,
                                      dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                      preferred_element_type=preferred_element_type)


def _conv2d_mmgrad_fwd(x, w, pads, preferred_element_type, zero_tail):
  return _conv2d(x, w, pads, preferred_element_type), (x, w)


def _conv2d_mmgrad_bwd(pads, preferred_element_type, zero_tail, res, g):
  x, w = res
  _, vjp_x = jax.vjp(lambda v: _conv2d(v, w, pads, preferred_element_type), x)
  (dx,) = vjp_x(g)
  ky, kz, cin, cout = w.shape
  n, ny, nz, _ = x.shape
  g = g.astype(x.dtype)
  if zero_tail and tuple(pads[1]) == (0, kz - 1):
    patches = _flat_patches(x, g.shape[1], ky, kz, pads[0])
  else:
    xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    patches = jnp.concatenate(
        [xp[:, j: j + g.shape[1], k: k + g.shape[2]] for j in range(ky) for k in range(kz)],
        axis=-1)
  patches = patches.reshape(n, -1, ky * kz * cin)
  dw = jnp.einsum("bvk,bvo->bko", patches, g.reshape(n, -1, cout),
                  preferred_element_type=jnp.float32).sum(0)
  return dx.astype(x.dtype), dw.reshape(ky, kz, cin, cout).astype(w.dtype)


def _flat_patches(x, rows: int, ky: int, kz: int, row_pads) -> Array:
  """The ky·kz shifted copies of x (N, H, W, C) along channels, for a convolution whose columns
  are padded (0, kz - 1): with the rows padded and flattened, tap (j, k) is the contiguous
  window at offset j·W + k, so each copy is one slice of a flat array (XLA writes the
  concatenation of 2D-shifted copies at 0.7-2 GB/s; with these the 8-channel weight gradient
  of the 48³ batch-4 step ran 1.26-1.36x faster).  Returns (N, rows·W, ky·kz·C).  At the last
  kz - 1 columns of a row a tap reads the next row's first ones instead of the padding's
  zeros, so the output gradient must be zero there (`conv2d_mmgrad`'s zero_tail); for a finite
  x the weight gradient is then bitwise that of the 2D-shifted copies."""
  n, _, nw, c = x.shape
  xf = jnp.pad(x, ((0, 0), row_pads, (0, 0), (0, 0))).reshape(n, -1, c)
  xf = jnp.pad(xf, ((0, 0), (0, kz - 1), (0, 0)))
  length = rows * nw
  return jnp.concatenate([xf[:, j * nw + k: j * nw + k + length]
                          for j in range(ky) for k in range(kz)], axis=-1)


conv2d_mmgrad.defvjp(_conv2d_mmgrad_fwd, _conv2d_mmgrad_bwd)


def wide_dil_conv3d(x: Array, kernel: Array, pads, preferred_element_type=None) -> Array:
  """Stride-1 3D convolution as one *dilated* 2D convolution over the x × (y·z) image: the
  (y, z)-padded volume's kz z-taps are kz contiguous windows of its flattened rows, stacked on
  the input channels (kz·Cin), and a (kx, ky) kernel with column dilation Z' (one padded
  z-row) takes the x and y taps.  The output needs no shifted sum; its seam columns (z >= Z)
  are dropped.  Slower than "wide_out" forward at 48³ × 8 channels (34 against 22 ms), but
  XLA's gradients of it are cheaper than "wide_out"'s (see `wide_mix_conv3d`)."""
  b, nx, ny, nz, cin = x.shape
  kx, ky, kz, _, cout = kernel.shape
  xp = jnp.pad(x, ((0, 0), (0, 0), pads[1], pads[2], (0, 0)))
  yp, zp = xp.shape[2], xp.shape[3]
  oy, oz = yp - ky + 1, zp - kz + 1
  xf = xp.reshape(b, nx, yp * zp, cin)
  length = yp * zp - (kz - 1)
  x3 = jnp.concatenate([xf[:, :, k: k + length] for k in range(kz)], axis=-1)
  w = kernel.reshape(kx, ky, kz * cin, cout)
  y = jax.lax.conv_general_dilated(
      x3, w, window_strides=(1, 1), padding=(tuple(pads[0]), (0, 0)), rhs_dilation=(1, zp),
      dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=preferred_element_type)
  y = jnp.pad(y, ((0, 0), (0, 0), (0, kz - 1), (0, 0))).reshape(b, y.shape[1], oy, zp, cout)
  return y[:, :, :, :oz]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def wide_mix_conv3d(x: Array, kernel: Array, pads, preferred_element_type=None) -> Array:
  """"wide_mix": the forward pass of "wide_out" (`wide_out_conv3d`) with the gradients XLA
  derives for `wide_dil_conv3d` (the same function): one 3×3×3 convolution with both
  gradients at 48³ × batch 4, 8 channels, 84 against 120 ms, at 24³ × 16 channels 32 against
  45 ms (AMD EPYC, 2 cores; `benchmarks/conv_backward.py`)."""
  return wide_out_conv3d(x, kernel, pads, preferred_element_type)


def _wide_mix_fwd(x, kernel, pads, preferred_element_type):
  return wide_out_conv3d(x, kernel, pads, preferred_element_type), (x, kernel)


def _wide_mix_bwd(pads, preferred_element_type, res, g):
  x, kernel = res
  _, vjp = jax.vjp(lambda v, w: wide_dil_conv3d(v, w, pads, preferred_element_type), x, kernel)
  return vjp(g.astype(x.dtype))


wide_mix_conv3d.defvjp(_wide_mix_fwd, _wide_mix_bwd)
