"""Targets and the loss against NumPy references written independently here."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxskel import losses, targets


def np_segment_dist(p, a, b):
  ab = b - a
  t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0, 1)
  return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def test_heatmaps_match_numpy(rng):
  g, sigma = 12, 1.3
  joints = rng.uniform(0, g - 1, size=(5, 3))
  parents = np.array([-1, 0, 1, 1, 3])
  sk = targets.pad_skeleton(joints, parents, max_joints=8)
  jm, bm = jax.jit(lambda s: targets.heatmaps(s, grid=g, cfg=targets.TargetConfig(sigma)))(sk)
  pts = np.stack(np.meshgrid(*[np.arange(g)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
  ref_j = np.max([np.exp(-np.sum((pts - p) ** 2, 1) / (2 * sigma ** 2)) for p in joints], 0)
  ref_b = np.max([np.exp(-np_segment_dist(pts, joints[parents[i]], joints[i]) ** 2 /
                         (2 * sigma ** 2)) for i in range(1, 5)], 0)
  np.testing.assert_allclose(np.asarray(jm).reshape(-1), ref_j, atol=1e-5)
  np.testing.assert_allclose(np.asarray(bm).reshape(-1), ref_b, atol=1e-5)
  # Unit peak at a joint on a voxel centre; padding entries contribute nothing.
  sk2 = targets.pad_skeleton(np.array([[3.0, 4.0, 5.0]]), np.array([-1]), max_joints=4)
  jm2, bm2 = targets.heatmaps(sk2, grid=g)
  assert float(jm2[3, 4, 5]) == pytest.approx(1.0)
  assert float(jnp.max(bm2)) == 0.0  # a lone root has no bone


def test_dense_samples_converge_to_segment_distance(rng):
  """The paper's construction (Gaussians at dense samples along the bone) tends to ours."""
  g = 10
  a, b = np.array([1.0, 2.0, 3.0]), np.array([8.0, 6.5, 4.0])
  sk = targets.pad_skeleton(np.stack([a, b]), np.array([-1, 0]), max_joints=2)
  _, bm = targets.heatmaps(sk, grid=g)
  pts = np.stack(np.meshgrid(*[np.arange(g)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
  samples = a + np.linspace(0, 1, 2000)[:, None] * (b - a)
  dense = np.max(np.exp(-((pts[:, None] - samples[None]) ** 2).sum(-1) / 2), axis=1)
  np.testing.assert_allclose(np.asarray(bm).reshape(-1), dense, atol=1e-4)


def np_loss(outputs, jt, bt, mask):
  def bce(x, t):
    p = 1 / (1 + np.exp(-x.astype(np.float64)))
    return -(t * np.log(p) + (1 - t) * np.log(1 - p))
  per = []
  for b in range(jt.shape[0]):
    m = mask[b].astype(float)
    tot = 0.0
    for jl, bl in outputs:
      tot += (bce(jl[b], jt[b]) * m).sum() / m.sum() + (bce(bl[b], bt[b]) * m).sum() / m.sum()
    per.append(tot)
  return np.mean(per)


def test_loss_matches_numpy(rng):
  shape = (3, 6, 6, 6)
  outputs = [(rng.normal(size=shape) * 3, rng.normal(size=shape) * 3) for _ in range(2)]
  jt, bt = rng.uniform(size=shape), rng.uniform(size=shape)
  mask = rng.uniform(size=shape) > 0.4
  got, parts = jax.jit(losses.batch_loss)(
      [(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)) for a, b in outputs],
      jnp.asarray(jt, jnp.float32), jnp.asarray(bt, jnp.float32), jnp.asarray(mask))
  assert float(got) == pytest.approx(np_loss(outputs, jt, bt, mask), rel=1e-5)
  assert set(parts) == {"joint_0", "bone_0", "joint_1", "bone_1"}


def test_loss_is_stable_and_masked():
  big = jnp.full((1, 4, 4, 4), 1e4)
  t = jnp.zeros((1, 4, 4, 4))
  mask = jnp.zeros((1, 4, 4, 4), bool).at[0, 0, 0, 0].set(True)
  val, _ = losses.batch_loss([(big, -big)], t, t, mask)
  assert np.isfinite(float(val)) and float(val) == pytest.approx(1e4, rel=1e-6)
  # Voxels outside the mask do not matter.
  other = big.at[0, 1:].set(-3.0)
  val2, _ = losses.batch_loss([(other, -big)], t, t, mask)
  assert float(val2) == float(val)
  # The gradient with respect to a logit is sigmoid(x) - t, over the mask size.
  g = jax.grad(lambda x: losses.masked_bce(x, jnp.full((2,), 0.25), jnp.array([True, True])))(
      jnp.array([0.0, 2.0]))
  np.testing.assert_allclose(g, (1 / (1 + np.exp(-np.array([0.0, 2.0]))) - 0.25) / 2, rtol=1e-6)


@pytest.mark.parametrize("sigma", [1.0, 1.7])
def test_windowed_host_heatmaps_match_the_dense_maps(rng, sigma):
  """`heatmaps_numpy` (windows of cutoff·σ) equals the dense jitted maps up to the Gaussian's
  value at the cutoff, and exactly where the dense value is above it; joints at the border and
  a zero-length bone included."""
  g = 20
  n = 12
  joints = rng.uniform(-1, g, size=(n, 3)).astype(np.float32)
  joints[3] = joints[2]  # a zero-length bone
  parents = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
  parents[3] = 2
  cfg = targets.TargetConfig(sigma=sigma)
  jt, bt = targets.heatmaps_numpy(joints, parents, grid=g, cfg=cfg)
  padded = targets.pad_skeleton(joints, parents, 16)
  djt, dbt = (np.asarray(m) for m in targets.heatmaps(padded, grid=g, cfg=cfg))
  floor = np.exp(-cfg.cutoff ** 2 / 2)
  for host, dense in ((jt, djt), (bt, dbt)):
    assert np.abs(host - dense).max() <= floor + 1e-6
    above = dense > floor * 1.01
    np.testing.assert_allclose(host[above], dense[above], rtol=1e-5, atol=1e-7)
    assert host.dtype == np.float32 and host.shape == (g, g, g)


def test_target_config_is_checked():
  with pytest.raises(ValueError, match="host"):
    targets.TargetConfig(where="gpu")
  with pytest.raises(ValueError, match="> 0"):
    targets.TargetConfig(sigma=0.0)
