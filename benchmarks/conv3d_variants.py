"""Every 3D-convolution formulation measured for the hourglass, for the benchmarks.

jaxskel ships three (`jaxskel.ops.conv3d`: "xla", "wide_out" and "wide_mix", with "auto"
choosing per backend); the others, measured on the way to "wide_out" (BUILD_NOTES.md / docs/LOG.md, "CPU
speed"), live here so that those measurements stay reproducible:

  "slices":     a sum over the kx kernel planes of 2D convolutions over (y, z) on x-slices.
  "slices_cat": the kx shifted x-slices stacked on the channel axis (kx·Cin channels), one 2D
                convolution over (y, z) with batch = x-slices.
  "slices_out": one 2D convolution over (y, z) of the unshifted x-slices with the kx kernel
                planes stacked on the *output* axis (Cin → kx·Cout), then a shifted sum over x
                (fuses with what follows: BN, ReLU).  No input copy at all.
  "im2col":     patches gathered per output voxel, then one matrix multiply.

Every formulation except "xla" also turns a kernel equal to its stride (the 2³/2 convs) into a
space-to-depth reshape + one matrix multiply and a 1³ kernel into a matrix multiply.

`network_formulation(impl, ...)` makes jaxskel's network trace its convolutions through
`conv3d` here (a context manager; `use` for the rest of a benchmark process), which is how
benchmarks/ab_hourglass.py, hourglass.py and profile_hourglass.py run a formulation that
`ModelConfig.conv_impl` no longer accepts, or "wide_out" with its channel padding rules
changed.  ``python benchmarks/conv3d_variants.py`` checks every formulation's values and
gradients against lax's own 3D convolution (the tests that left tests/test_model.py).
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxskel.ops.conv3d as ops  # noqa: E402

VARIANTS = ("auto", "xla", "slices", "slices_cat", "slices_out", "wide_out", "im2col", "wide_mix")


def conv3d(x, kernel, *, stride: int = 1, padding: str = "SAME", impl: str = "xla",
           preferred_element_type=None, cin_multiple: int = ops.CIN_MULTIPLE,
           min_channels: int = ops.YNN_MIN_CHANNELS):
  """`jaxskel.ops.conv3d.conv3d` with every formulation of `VARIANTS` (module docstring).
  cin_multiple / min_channels: "wide_out"'s channel padding rules (1 and 0 turn them off)."""
  impl = ops.resolve_impl(impl)
  if impl not in VARIANTS:
    raise ValueError(f"unknown conv impl {impl!r}")
  pet = dict(preferred_element_type=preferred_element_type)
  if impl in ("xla", "wide_mix"):
    return ops.conv3d(x, kernel, stride=stride, padding=padding, impl=impl, **pet)
  y = ops.matmul_conv3d(x, kernel, stride=stride, **pet)
  if y is not None:
    return y
  kx, ky, kz, cin, cout = kernel.shape
  b = x.shape[0]
  pads = ops.conv_pads(x.shape, kernel.shape, stride, padding)
  if impl == "wide_out" and stride == 1:
    return ops.wide_out_conv3d(x, kernel, pads, preferred_element_type,
                               cin_multiple=cin_multiple, min_channels=min_channels)
  if impl in ("slices_cat", "slices_out") and stride == 1:
    if impl == "slices_out":
      conv2d = lambda v, w: ops.conv2d_mmgrad(v, w, tuple(pads[1:]), preferred_element_type)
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
  # "slices", and the strided convolutions of the other slice formulations.
  out = None
  for i in range(kx):
    sl = x[:, i: i + stride * (ox - 1) + 1: stride]  # (B, ox, ny, nz, C)
    y = jax.lax.conv_general_dilated(
        sl.reshape(b * ox, ny, nz, cin), kernel[i], window_strides=(stride, stride),
        padding="VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"), **pet)
    out = y if out is None else out + y
  return out.reshape(b, ox, oy, oz, cout)


def config_impl(impl: str) -> str:
  """The `ModelConfig.conv_impl` to build a network with while `impl` is in force: `impl`
  itself where jaxskel accepts it, else "auto" (the layers' conv is replaced anyway)."""
  from jaxskel.experiment import CONV_IMPLS
  return impl if impl in CONV_IMPLS else "auto"


def _needs_patch(impl, settings) -> bool:
  from jaxskel.experiment import CONV_IMPLS
  defaults = {"cin_multiple": ops.CIN_MULTIPLE, "min_channels": ops.YNN_MIN_CHANNELS}
  return impl not in CONV_IMPLS or any(settings[k] != defaults[k] for k in settings)


def _install(impl: str, settings: dict):
  """Replaces `jaxskel.model.conv3d` (see `network_formulation`); returns what it replaced, or
  None where nothing needed replacing."""
  from jaxskel import model
  unknown = set(settings) - {"cin_multiple", "min_channels"}
  if unknown:
    raise TypeError(f"unknown settings {sorted(unknown)}")
  if impl not in VARIANTS:
    raise SystemExit(f"unknown conv impl {impl!r}: use one of {', '.join(VARIANTS)}")
  if not _needs_patch(impl, settings):
    return None
  saved = model.conv3d

  def patched(x, kernel, *, impl=None, **kw):  # the config's impl is overridden
    return conv3d(x, kernel, impl=forced, **settings, **kw)
  forced = impl
  model.conv3d = patched
  return saved


@contextlib.contextmanager
def network_formulation(impl: str, **settings):
  """While active (it must cover the network's tracing: jit's first call or `lower`), every
  convolution of `jaxskel.model`'s layers is `conv3d(..., impl=impl, **settings)`, whatever
  the config's conv_impl says.  A formulation jaxskel ships with its default settings changes
  nothing.  settings: cin_multiple, min_channels."""
  saved = _install(impl, settings)
  try:
    yield
  finally:
    if saved is not None:
      from jaxskel import model
      model.conv3d = saved


def use(impl: str, **settings) -> str:
  """`network_formulation` for the rest of this process (benchmark scripts); returns
  `config_impl(impl)`, the conv_impl to build the network's config with."""
  _install(impl, settings)
  return config_impl(impl)


def self_check(seed: int = 0) -> None:
  """Every formulation's values and input / kernel gradients against "xla" (lax's own 3D
  convolution), on cubes and a box grid (x, y, z of different sizes), for the kernel sizes
  and strides the network uses and more."""
  import numpy as np
  rng = np.random.default_rng(seed)

  def close(b, a, what):
    a, b = np.asarray(a), np.asarray(b)
    tol = 1e-4 * max(float(np.max(np.abs(a))), 1.0)
    if not np.allclose(b, a, rtol=1e-4, atol=tol):
      raise AssertionError(f"{what}: max |diff| {float(np.max(np.abs(a - b))):.3g}")

  cases = [((2, n, n, n, 2), k, s) for k, s, n in
           [(3, 1, 6), (5, 1, 6), (2, 2, 6), (1, 1, 4), (3, 2, 6)]]
  cases += [((2, 5, 6, 7, 3), k, 1) for k in (2, 3, 5)]
  for shape, k, stride in cases:
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, k, k, shape[-1], 3)), jnp.float32)

    def f(impl):
      g = lambda x, w: jnp.sum(jnp.sin(conv3d(x, w, stride=stride, impl=impl)))
      return conv3d(x, w, stride=stride, impl=impl), jax.grad(g, argnums=(0, 1))(x, w)
    ref, (rx, rw) = f("xla")
    for impl in VARIANTS[2:]:
      y, (gx, gw) = f(impl)
      what = f"{impl} {shape} k={k} stride={stride}"
      close(y, ref, what + " value")
      close(gx, rx, what + " input gradient")
      close(gw, rw, what + " kernel gradient")
  print(f"{len(VARIANTS) - 2} formulations x {len(cases)} cases agree with xla")


if __name__ == "__main__":
  self_check()
