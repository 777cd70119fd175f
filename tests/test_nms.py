"""Jittable soft-NMS against the plain NumPy loop."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from jaxskel import nms
from jaxskel.nms import NMSConfig


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("with_depth", [False, True])
def test_matches_numpy_on_random_maps(seed, with_depth):
  rng = np.random.default_rng(seed)
  shape = tuple(rng.integers(8, 20, size=3))
  prob = gaussian_filter(rng.uniform(size=shape), 1.5)
  prob = (prob - prob.min()) / (prob.max() - prob.min()) * rng.uniform(0.2, 1.0)
  depth = (rng.uniform(0, 6, size=shape).astype(np.float32) if with_depth else None)
  cfg = NMSConfig(sigma=float(rng.uniform(1.5, 5.0)), threshold=float(rng.uniform(0.03, 0.15)),
                  max_joints=64, depth_scale=float(rng.uniform(0.3, 1.0)) if with_depth else 0.)
  ref_pos, ref_score = nms.soft_nms_numpy(prob, cfg=cfg, depth=depth)
  pos, score, valid = nms.soft_nms_jit(prob, cfg=cfg, depth=depth)
  k = int(valid.sum())
  assert k == len(ref_pos) > 0
  assert not np.any(np.asarray(valid)[k:])
  np.testing.assert_array_equal(np.asarray(pos)[:k], ref_pos)
  np.testing.assert_allclose(np.asarray(score)[:k], ref_score, rtol=1e-5)


def test_known_peaks_and_stopping():
  prob = np.zeros((20, 20, 20), np.float32)
  prob[3, 4, 5], prob[15, 15, 15], prob[3, 5, 5] = 0.9, 0.5, 0.8
  pos, score, valid = nms.soft_nms_jit(prob, cfg=NMSConfig(sigma=2.0, threshold=0.1))
  got = np.asarray(pos)[np.asarray(valid)].tolist()
  # (3, 5, 5) sits next to the strongest peak and is suppressed to 0.8·(1 - e^{-1/8}) < 0.1.
  assert got == [[3, 4, 5], [15, 15, 15]]
  np.testing.assert_allclose(np.asarray(score)[:2], [0.9, 0.5])
  empty = nms.soft_nms_jit(np.full((5, 5, 5), 0.01, np.float32), cfg=NMSConfig())
  assert not np.any(np.asarray(empty[2]))
  capped = nms.soft_nms_jit(np.random.default_rng(0).uniform(0.5, 1, (10, 10, 10)),
                            cfg=NMSConfig(sigma=0.5, max_joints=7))
  assert int(np.asarray(capped[2]).sum()) == 7


def test_depth_scale_widens_the_decay_of_deep_joints():
  """A ridge of equal probability along x: with a constant σ of 1.5 voxels soft-NMS takes a
  row of peaks (one every few voxels); where the ridge runs 8 voxels deep and depth_scale is
  0.5, each peak's σ is 4 and the peaks are as far apart as σ 4 alone gives, while in a thin
  part (depth 1: σ stays 1.5) the row is unchanged."""
  prob = np.zeros((40, 9, 9), np.float32)
  prob[:, 4, 4] = 0.6
  row = lambda cfg, d=None: np.asarray(nms.soft_nms_numpy(prob, cfg=cfg, depth=d)[0])[:, 0]
  flat = NMSConfig(sigma=1.5, threshold=0.15)
  deep = np.full(prob.shape, 8.0, np.float32)
  thin = np.full(prob.shape, 1.0, np.float32)
  scaled = NMSConfig(sigma=1.5, threshold=0.15, depth_scale=0.5)
  wide = row(NMSConfig(sigma=4.0, threshold=0.15))
  assert len(row(flat)) > 2 * len(wide)
  np.testing.assert_array_equal(row(scaled, deep), wide)
  np.testing.assert_array_equal(row(scaled, thin), row(flat))
  pos, _, valid = nms.soft_nms_jit(prob, cfg=scaled, depth=deep)
  np.testing.assert_array_equal(np.sort(np.asarray(pos)[np.asarray(valid)][:, 0]), np.sort(wide))
  with pytest.raises(ValueError, match="needs a depth map"):
    nms.soft_nms_jit(prob, cfg=scaled)
  with pytest.raises(ValueError, match="shape"):
    nms.soft_nms_jit(prob, cfg=scaled, depth=deep[:-1])
  with pytest.raises(ValueError, match="depth_scale"):
    NMSConfig(depth_scale=-1.0)


def test_sigma_and_threshold_do_not_recompile(monkeypatch):
  """σ, the depth scale and the threshold are traced: a 3 × 3 grid over them at one max_joints
  traces the loop once; another max_joints (a static size) once more.  Every point still
  equals the loop.
  (The jit under `aot.jit`, with no programs kept on disk, whatever an earlier test set.)"""
  monkeypatch.setenv("JAXSKEL_EXPORT_CACHE", "0")
  prob = gaussian_filter(np.random.default_rng(7).uniform(size=(11, 7, 5)), 1.2)
  prob = (prob / prob.max()).astype(np.float32)
  jitted = nms._soft_nms_compiled.jitted
  jitted.clear_cache()
  assert jitted._cache_size() == 0
  depth = np.random.default_rng(8).uniform(0, 5, size=prob.shape).astype(np.float32)
  for sigma, scale in ((1.5, 0.0), (2.5, 0.7), (4.0, 0.3)):
    for threshold in (0.05, 0.2, 0.6):
      cfg = NMSConfig(sigma=sigma, threshold=threshold, max_joints=16, depth_scale=scale)
      pos, score, valid = nms.soft_nms_jit(prob, cfg=cfg, depth=depth)
      ref_pos, ref_score = nms.soft_nms_numpy(prob, cfg=cfg, depth=depth)
      k = int(np.asarray(valid).sum())
      assert k == len(ref_pos)
      np.testing.assert_array_equal(np.asarray(pos)[:k], ref_pos)
      np.testing.assert_allclose(np.asarray(score)[:k], ref_score, rtol=1e-5)
      assert jitted._cache_size() == 1
  nms.soft_nms_jit(prob, cfg=NMSConfig(max_joints=8))
  assert jitted._cache_size() == 2


def test_unjitted_equals_jitted():
  prob = gaussian_filter(np.random.default_rng(3).uniform(size=(9, 8, 7)), 1.0)
  cfg = NMSConfig(sigma=2.0, threshold=0.3, max_joints=12)
  for a, b in zip(nms.soft_nms(prob, cfg=cfg), nms.soft_nms_jit(prob, cfg=cfg)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _gaussian(shape, centre, sigma, amp=1.0):
  g = np.indices(shape, dtype=np.float64)
  d2 = sum((g[a] - centre[a]) ** 2 for a in range(3))
  return amp * np.exp(-d2 / (2 * sigma ** 2))


def test_refine_recovers_the_centre_of_a_gaussian_blob():
  """The logarithm of a Gaussian is a parabola along each axis, so the fit is exact: a blob
  centred between voxels comes back at its centre, to float32 rounding, however far from
  the voxel centre (up to ½ voxel) and whatever its width."""
  rng = np.random.default_rng(0)
  for _ in range(10):
    centre = rng.uniform(6, 14, size=3)
    prob = _gaussian((20, 21, 22), centre, rng.uniform(1.0, 3.0), rng.uniform(0.3, 1.0))
    cfg = NMSConfig(sigma=2.0, threshold=0.05, max_joints=4)
    pos, score, valid = nms.soft_nms_jit(prob.astype(np.float32), cfg=cfg)
    first = np.asarray(pos)[:1]
    np.testing.assert_array_equal(first[0], np.round(centre))
    off = nms.refine_peaks(prob, first, cfg=cfg)
    assert np.all(np.abs(off) <= 0.5)
    np.testing.assert_allclose(first[0] + off[0], centre, atol=2e-4)


def _vertex(p, c, a):
  e = np.eye(3, dtype=int)[a]
  lm, l0, lp = (np.log(p[tuple(c + s * e)]) for s in (-1, 0, 1))
  if lm - 2 * l0 + lp < 0 and l0 >= max(lm, lp):
    return float(np.clip(0.5 * (lm - lp) / (lm - 2 * l0 + lp), -0.5, 0.5))
  return None


def test_refine_fits_the_input_map_else_the_map_each_joint_was_picked_from():
  """Per axis: the input map's fit where it has a maximum at the peak; else (a peak on an
  earlier peak's flank) the fit on the map soft-NMS picked it from, the input times the
  earlier peaks' decays, computed here over the whole array as `soft_nms_numpy` does.  Two
  separated blobs come back at their centres (a neighbour's decay does not tilt them); a broad
  blob under a small σ gives flank peaks that need the decayed map.  Also with a depth-scaled
  σ."""
  shape = (28, 16, 16)
  # 11.3 voxels apart: each blob's tail at the other is e^-16 of it; σ 6 decays it by 0.83.
  two = (_gaussian(shape, (8.3, 8.0, 7.6), 2.0) + _gaussian(shape, (19.6, 8.2, 8.4), 2.0, 0.8))
  cfg = NMSConfig(sigma=6.0, threshold=0.3)
  pos, _ = nms.soft_nms_numpy(two, cfg=cfg)
  assert len(pos) == 2
  off = nms.refine_peaks(two, pos, cfg=cfg)
  np.testing.assert_allclose(pos + off, [[8.3, 8.0, 7.6], [19.6, 8.2, 8.4]], atol=1e-4)
  picked = two * (1 - np.exp(-np.sum((np.indices(shape).T - pos[0]).T ** 2, 0) / 72.0))
  tilted = pos[1, 0] + _vertex(picked, pos[1], 0)
  assert tilted - 19.6 > 0.05  # the decayed map's fit would have tilted it away
  broad = _gaussian(shape, (11.7, 7.8, 8.2), 4.0)
  depth = np.full(shape, 3.0, np.float32)
  used_decayed = 0
  for cfg, dmap in ((NMSConfig(sigma=1.5, threshold=0.3), None),
                    (NMSConfig(sigma=1.0, threshold=0.3, depth_scale=0.6), depth)):
    pos, _ = nms.soft_nms_numpy(broad, cfg=cfg, depth=dmap)
    assert len(pos) >= 3
    off = nms.refine_peaks(broad, pos, cfg=cfg, depth=dmap)
    p = broad.copy()
    axes = np.indices(shape, dtype=np.float64)
    for k, c in enumerate(pos):
      for a in range(3):
        raw, picked = _vertex(broad, c, a), _vertex(p, c, a)
        used_decayed += raw is None and picked is not None
        want = raw if raw is not None else (picked if picked is not None else 0.0)
        assert off[k, a] == pytest.approx(want, abs=1e-5), (k, a)
      sj = max(cfg.sigma, cfg.depth_scale * (0 if dmap is None else dmap[tuple(c)]))
      p = p * (1 - np.exp(-sum((axes[a] - c[a]) ** 2 for a in range(3)) / (2 * sj * sj)))
  assert used_decayed > 4  # the flank peaks: the fallback is exercised


def test_refine_leaves_axes_it_cannot_fit():
  """Zero offsets at the grid's edge, next to a zero (or negative) value, and on a plateau;
  `depth_scale` without a depth map is refused as in `soft_nms`."""
  prob = np.zeros((5, 5, 5), np.float32)
  prob[0, 2, 2], prob[1, 2, 2], prob[0, 3, 2] = 1.0, 0.5, 0.7  # x at the edge; +y 0.7, -y 0
  prob[3, 3, 3], prob[2, 3, 3], prob[4, 3, 3] = 0.6, 0.6, 0.6  # a plateau along x
  prob[3, 2, 3], prob[3, 4, 3], prob[3, 3, 2], prob[3, 3, 4] = 0.3, 0.3, 0.3, 0.3
  off = nms.refine_peaks(prob, np.array([[0, 2, 2], [3, 3, 3]]), cfg=NMSConfig(sigma=0.1))
  np.testing.assert_array_equal(off, [[0, 0, 0], [0, 0, 0]])
  with pytest.raises(ValueError, match="depth map"):
    nms.refine_peaks(prob, np.array([[3, 3, 3]]), cfg=NMSConfig(depth_scale=0.5))
