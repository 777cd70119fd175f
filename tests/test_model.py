"""The hourglass network: shapes, purity, conv formulations against lax's own 3D convolution."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxskel import model
from jaxskel.model import ModelConfig


def np_conv3d(x, w, stride):
  """Direct NumPy reference, SAME padding as XLA (extra padding at the end)."""
  b, n, _, _, cin = x.shape
  k = w.shape[0]
  out_n = -(-n // stride)
  total = max((out_n - 1) * stride + k - n, 0)
  lo = total // 2
  xp = np.pad(x, ((0, 0), (lo, total - lo), (lo, total - lo), (lo, total - lo), (0, 0)))
  out = np.zeros((b, out_n, out_n, out_n, w.shape[-1]))
  for i in range(k):
    for j in range(k):
      for l in range(k):
        patch = xp[:, i: i + stride * out_n: stride, j: j + stride * out_n: stride,
                   l: l + stride * out_n: stride]
        out += patch @ w[i, j, l]
  return out


IMPLS = [i for i in model.CONV_IMPLS if i != "xla"]


@pytest.mark.parametrize("impl", model.CONV_IMPLS)
@pytest.mark.parametrize("k,stride", [(3, 1), (5, 1), (2, 2), (1, 1)])
def test_conv_formulations_match_numpy(impl, k, stride, rng):
  x = rng.normal(size=(2, 8, 8, 8, 3))
  w = rng.normal(size=(k, k, k, 3, 4))
  got = model.conv3d(jnp.asarray(x, jnp.float32), jnp.asarray(w, jnp.float32), stride=stride,
                     impl=impl)
  np.testing.assert_allclose(np.asarray(got), np_conv3d(x, w, stride), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("k,stride,n", [(3, 1, 6), (5, 1, 6), (2, 2, 6), (1, 1, 4), (3, 2, 6)])
def test_conv_gradients_match_xla(impl, k, stride, n, rng):
  """Every formulation's gradients (input and kernel) against lax's own 3D convolution,
  including the custom weight gradient of "wide_out" and the space-to-depth path (the
  formulations jaxskel no longer ships: `python benchmarks/conv3d_variants.py`)."""
  x = jnp.asarray(rng.normal(size=(2, n, n, n, 2)), jnp.float32)
  w = jnp.asarray(rng.normal(size=(k, k, k, 2, 3)), jnp.float32)
  f = lambda impl: jax.grad(lambda x, w: jnp.sum(jnp.sin(model.conv3d(x, w, stride=stride,
                                                                      impl=impl))),
                            argnums=(0, 1))(x, w)
  for a, b in zip(f("xla"), f(impl)):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4,
                               atol=1e-4 * float(np.max(np.abs(np.asarray(a)))))


@pytest.mark.parametrize("impl", ["wide_out", "wide_mix"])
@pytest.mark.parametrize("k", [2, 3, 5])
def test_conv_formulations_on_a_box_grid(impl, k, rng):
  """x, y and z of different sizes (the wide_out image mixes y and z: a transposed reshape
  would pass on a cube), values and gradients against lax's 3D convolution."""
  x = jnp.asarray(rng.normal(size=(2, 5, 6, 7, 3)), jnp.float32)
  w = jnp.asarray(rng.normal(size=(k, k, k, 3, 4)), jnp.float32)
  f = lambda impl: jax.value_and_grad(
      lambda x, w: jnp.sum(jnp.sin(model.conv3d(x, w, impl=impl))), argnums=(0, 1))(x, w)
  (v0, g0), (v1, g1) = f("xla"), f(impl)
  np.testing.assert_allclose(float(v1), float(v0), rtol=1e-4)
  np.testing.assert_allclose(np.asarray(model.conv3d(x, w, impl=impl)),
                             np.asarray(model.conv3d(x, w, impl="xla")), rtol=1e-4, atol=1e-4)
  for a, b in zip(g0, g1):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4,
                               atol=1e-4 * float(np.max(np.abs(np.asarray(a)))))


@pytest.mark.parametrize("k", [2, 3, 5])
def test_flat_weight_gradient_patches_are_bitwise_the_shifted_ones(k, rng, monkeypatch):
  """wide_out's weight gradient from windows of the flattened rows (zero_tail) is bitwise the
  one from 2D-shifted copies; without zero_tail a gradient that is not zero in the last
  columns still gets the exact weight gradient (against lax's own)."""
  from jaxskel.ops import conv3d as ops
  x = jnp.asarray(rng.normal(size=(2, 5, 6, 7, 4)), jnp.float32)
  w = jnp.asarray(rng.normal(size=(k, k, k, 4, 3)), jnp.float32)
  grad = jax.jit(jax.grad(lambda x, w: jnp.sum(jnp.sin(model.conv3d(x, w, impl="wide_out"))),
                          argnums=(0, 1)))
  flat = grad(x, w)
  plain = ops.conv2d_mmgrad
  monkeypatch.setattr(ops, "conv2d_mmgrad",
                      lambda x, w, pads, pet=None, zero_tail=False: plain(x, w, pads, pet, False))
  shifted = jax.jit(jax.grad(lambda x, w: jnp.sum(jnp.sin(model.conv3d(x, w, impl="wide_out"))),
                             argnums=(0, 1)))(x, w)
  for a, b in zip(flat, shifted):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  x2 = jnp.asarray(rng.normal(size=(2, 6, 9, 4)), jnp.float32)
  w2 = jnp.asarray(rng.normal(size=(k, k, 4, 3)), jnp.float32)
  pads = (((k - 1) // 2, k // 2), (0, k - 1))
  conv = lambda f: lambda w: jnp.sum(jnp.sin(f(w)))
  lax_w = jax.grad(conv(lambda w: jax.lax.conv_general_dilated(
      x2, w, (1, 1), pads, dimension_numbers=("NHWC", "HWIO", "NHWC"))))(w2)
  got = jax.grad(conv(lambda w: plain(x2, w, pads)))(w2)
  np.testing.assert_allclose(np.asarray(got), np.asarray(lax_w), rtol=1e-4,
                             atol=1e-4 * float(np.max(np.abs(np.asarray(lax_w)))))


def test_bfloat16_conv_accumulates_in_float32(rng):
  x = jnp.asarray(rng.normal(size=(1, 8, 8, 8, 8)), jnp.float32)
  w = jnp.asarray(rng.normal(size=(3, 3, 3, 8, 8)) * 0.1, jnp.float32)
  ref = np.asarray(model.conv3d(x, w, impl="xla"))
  for impl in ("xla", "wide_out", "wide_mix"):
    got = model.conv3d(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), impl=impl,
                       preferred_element_type=jnp.float32)
    assert got.dtype == jnp.float32
    # bf16 inputs (8-bit mantissa): relative error of the sum ~ 2^-8.
    assert float(np.max(np.abs(np.asarray(got) - ref)) / np.max(np.abs(ref))) < 2e-2


def test_wide_mix_is_wide_out_forward_with_the_dilated_gradients(rng):
  """"wide_mix" computes wide_out's forward pass bit for bit (inference does not change) and
  the gradients of the dilated formulation, which agree with lax's own (box grid, bf16 too)."""
  from jaxskel.ops import conv3d as ops
  x = jnp.asarray(rng.normal(size=(2, 5, 6, 7, 3)), jnp.float32)
  w = jnp.asarray(rng.normal(size=(3, 3, 3, 3, 4)), jnp.float32)
  np.testing.assert_array_equal(np.asarray(model.conv3d(x, w, impl="wide_mix")),
                                np.asarray(model.conv3d(x, w, impl="wide_out")))
  pads = ops.conv_pads(x.shape, w.shape, 1, "SAME")
  f = lambda conv: jax.grad(lambda x, w: jnp.sum(jnp.sin(conv(x, w))), argnums=(0, 1))(x, w)
  mixed = f(lambda x, w: model.conv3d(x, w, impl="wide_mix"))
  dilated = f(lambda x, w: ops.wide_dil_conv3d(x, w, pads))
  for a, b in zip(mixed, dilated):  # (the cotangents differ in the last bits of the forward)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5,
                               atol=1e-5 * float(np.max(np.abs(np.asarray(b)))))
  np.testing.assert_allclose(np.asarray(ops.wide_dil_conv3d(x, w, pads)),
                             np.asarray(model.conv3d(x, w, impl="xla")), rtol=1e-4, atol=1e-4)


def test_auto_impl_per_backend(monkeypatch):
  assert model.resolve_impl("auto") == model.AUTO_IMPL.get(jax.default_backend(), "xla")
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  assert model.resolve_impl("auto") == "xla"
  assert model.resolve_impl("wide_out") == "wide_out"
  with pytest.raises(ValueError, match="unknown conv impl"):
    model.conv3d(jnp.zeros((1, 4, 4, 4, 1)), jnp.zeros((3, 3, 3, 1, 1)), impl="slices")


def test_configure_cpu_sets_flags_once(monkeypatch):
  monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
  jax.numpy.zeros(1).block_until_ready()  # the backend is running: nothing may change
  assert model.configure_cpu(["--xla_foo=1"]) is False
  assert "xla_foo" not in __import__("os").environ["XLA_FLAGS"]


def test_transposed_conv_is_block_scatter(rng):
  """Each input voxel writes kernel-weighted copies into its own 2×2×2 output block."""
  conv = model.ConvTranspose(3, use_bias=False)
  x = jnp.asarray(rng.normal(size=(1, 3, 3, 3, 2)), jnp.float32)
  params = conv.init(jax.random.key(0), x)
  y = np.asarray(conv.apply(params, x))
  w = np.asarray(params["params"]["kernel"])  # (cin, 2, 2, 2, cout)
  ref = np.zeros((1, 6, 6, 6, 3))
  xn = np.asarray(x)
  for i in range(3):
    for j in range(3):
      for k in range(3):
        ref[0, 2 * i: 2 * i + 2, 2 * j: 2 * j + 2, 2 * k: 2 * k + 2] = np.einsum(
            "c,cxyzo->xyzo", xn[0, i, j, k], w)
  np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


SMALL = ModelConfig(grid=16, num_modules=2, encoder_features=(8, 8, 8))


def test_shapes_without_allocation_and_forward():
  params_shape, state_shape = model.shapes(cfg=ModelConfig())  # the paper's 88³ network
  n = model.num_params(params_shape)
  assert 1_000_000 < n < 3_000_000
  assert all(isinstance(l, jax.ShapeDtypeStruct) for l in jax.tree_util.tree_leaves(params_shape))
  params, state = model.init(jax.random.key(0), cfg=SMALL)
  vol = jnp.asarray(np.random.default_rng(0).normal(size=(2, 16, 16, 16, 5)), jnp.float32)
  outs, new_state = model.apply(params, state, vol, jnp.array([0.02, 0.5]), train=True,
                                rng=jax.random.key(1), cfg=SMALL)
  assert len(outs) == 2 and all(o.shape == (2, 16, 16, 16) for pair in outs for o in pair)
  # Training mode updates batch statistics; inference returns them unchanged and is pure.
  changed = jax.tree_util.tree_map(lambda a, b: bool(jnp.any(a != b)), state, new_state)
  assert any(jax.tree_util.tree_leaves(changed))
  e1, s1 = model.apply(params, new_state, vol, jnp.array([0.02, 0.5]), train=False, rng=None,
                       cfg=SMALL)
  e2, _ = model.apply(params, new_state, vol, jnp.array([0.02, 0.5]), train=False, rng=None,
                      cfg=SMALL)
  assert s1 is new_state
  np.testing.assert_array_equal(np.asarray(e1[-1][0]), np.asarray(e2[-1][0]))
  # The granularity input changes the output; without control it cannot.
  e3, _ = model.apply(params, new_state, vol, jnp.array([0.9, 0.1]), train=False, rng=None,
                      cfg=SMALL)
  assert float(jnp.max(jnp.abs(e3[-1][0] - e1[-1][0]))) > 0
  print(model.describe(cfg=SMALL))


def test_conv_impls_give_the_same_network():
  """Every formulation (and "auto") gives the "xla" network's outputs and parameter gradients
  in training mode (batch statistics), from the same parameters."""
  cfg0 = ModelConfig(grid=16, num_modules=1, encoder_features=(8, 8, 8))
  params, state = model.init(jax.random.key(3), cfg=cfg0)
  vol = jnp.asarray(np.random.default_rng(1).normal(size=(1, 16, 16, 16, 5)), jnp.float32)

  def run(impl):
    cfg = ModelConfig(**{**cfg0.__dict__, "conv_impl": impl})
    def loss(p):
      outs, _ = model.apply(p, state, vol, jnp.array([0.1]), train=True,
                            rng=jax.random.key(0), cfg=cfg)
      return sum(jnp.mean(jax.nn.softplus(o) - 0.3 * o) for pair in outs for o in pair), outs
    (l, outs), g = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    inf, _ = model.apply(params, state, vol, jnp.array([0.1]), train=False, rng=None, cfg=cfg)
    return outs, g, inf

  ref_outs, ref_g, ref_inf = run("xla")
  for impl in IMPLS:
    outs, g, inf = run(impl)
    for a, b in zip(jax.tree_util.tree_leaves(ref_outs + ref_inf),
                    jax.tree_util.tree_leaves(outs + inf)):
      np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-3)
    for a, b in zip(jax.tree_util.tree_leaves(ref_g), jax.tree_util.tree_leaves(g)):
      scale = max(float(np.max(np.abs(np.asarray(a)))), 1e-6)
      np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-3 * scale)
    assert jax.tree_util.tree_structure(g) == jax.tree_util.tree_structure(ref_g)


def test_torch_mirror_agrees():
  """The benchmark's PyTorch reference (benchmarks/torch_hourglass.py) computes jaxskel's
  network from the same weights (skipped without torch: it is only a benchmark peer)."""
  pytest.importorskip("torch")
  import sys
  from pathlib import Path
  sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
  import argparse

  import hourglass

  args = argparse.Namespace(modules=2, impl="auto", dtype="float32", threads=2)
  cfg, params, state, volume, control, targets = hourglass._setup(args, 16)
  jf, _ = hourglass._jax_fns(cfg, params, state, volume, control, targets)
  tf, _ = hourglass._torch_fns(cfg, params, state, volume, control, targets, 2)
  assert hourglass.agreement(jf(), tf()) < hourglass.TOL


def test_ab_benchmark_compares_variants():
  """benchmarks/ab_hourglass.py: the channel-padding rules switched off and a formulation
  jaxskel no longer ships (benchmarks/conv3d_variants.py) give the same network (the padded
  channels are zeros that are dropped), and a row of timings per variant."""
  import re
  import subprocess
  import sys
  from pathlib import Path
  script = Path(__file__).resolve().parents[1] / "benchmarks" / "ab_hourglass.py"
  out = subprocess.run([sys.executable, str(script), "", "ynnmin=0,cinm=1", "impl=xla",
                        "impl=slices_out", "--resolution", "16", "--modules", "1", "--reps", "1"],
                       capture_output=True, text=True, timeout=600, check=True).stdout
  diffs = [float(x) for x in re.findall(r"max rel\. difference from defaults: (\S+)", out)]
  assert len(diffs) == 3 and max(diffs) < 1e-4, out
  rows = [l for l in out.splitlines()
          if l.startswith(("defaults", "ynnmin=0", "impl=")) and "difference" not in l]
  assert len(rows) == 4 and all(float(l.split()[1]) > 0 for l in rows), out


def test_benchmark_formulations_replace_the_networks_conv(monkeypatch, rng):
  """benchmarks/conv3d_variants.py runs the network with a formulation jaxskel no longer ships
  by replacing the conv3d that model.py's layers call, for a `with` block or (`use`) for good."""
  import gc
  import sys
  from pathlib import Path
  sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
  import conv3d_variants

  original = model.conv3d
  with conv3d_variants.network_formulation("wide_out"):
    assert model.conv3d is original  # shipped, with its default settings: nothing to replace
  with conv3d_variants.network_formulation("slices_out"):
    assert model.conv3d is not original
  assert model.conv3d is original
  monkeypatch.setattr(model, "conv3d", original)  # put back after the test
  assert conv3d_variants.use("im2col") == "auto"
  gc.collect()
  assert model.conv3d is not original
  x = jnp.asarray(rng.normal(size=(1, 5, 5, 5, 2)), jnp.float32)
  w = jnp.asarray(rng.normal(size=(3, 3, 3, 2, 3)), jnp.float32)
  np.testing.assert_allclose(np.asarray(model.conv3d(x, w, impl="xla")),
                             np.asarray(original(x, w, impl="xla")), rtol=1e-4, atol=1e-4)


def test_config_variants():
  no_control = ModelConfig(**{**SMALL.__dict__, "use_control": False, "num_modules": 1})
  p, s = model.init(jax.random.key(0), cfg=no_control)
  assert "control_dense" not in p["module_0"]
  vol = jnp.ones((1, 16, 16, 16, 5))
  a, _ = model.apply(p, s, vol, jnp.array([0.0]), train=False, rng=None, cfg=no_control)
  b, _ = model.apply(p, s, vol, jnp.array([1.0]), train=False, rng=None, cfg=no_control)
  np.testing.assert_array_equal(np.asarray(a[0][0]), np.asarray(b[0][0]))
  first = ModelConfig(**{**SMALL.__dict__, "stacking": "refine_first", "num_modules": 3})
  p3, _ = model.init(jax.random.key(0), cfg=first)
  assert sorted(k for k in p3 if k.startswith("module_")) == ["module_0", "module_1", "module_2"]
  with pytest.raises(ValueError, match="divisible by 8"):
    ModelConfig(grid=20)
  with pytest.raises(ValueError, match="conv_impl"):
    ModelConfig(conv_impl="fast")
