"""`jaxskel.postprocess`: maps → skeleton on analytic maps, the empty-map fallback, mirror
pairing, and predict, tune and `voxel_skeleton` giving one skeleton for the same maps."""

from __future__ import annotations

import dataclasses
import warnings

import jax
import numpy as np
import pytest

from jaxskel import inference, metrics, model as model_lib, nms, postprocess, symmetry, tune
from jaxskel.examples import capsule_humanoid
from jaxskel.mst import MSTConfig
from jaxskel.nms import NMSConfig

SHAPE = (16, 12, 12)
CENTRES = np.array([[4.0, 6.0, 6.0], [11.0, 6.0, 6.0]])  # symmetric about x = 7.5


def two_blobs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(joint map: two Gaussian blobs of peak 0.9, bone map: 0.9 on the segment between the
  blobs' centres and 0.001 elsewhere, mask: all voxels)."""
  grid = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in SHAPE],
                              indexing="ij"), -1)
  joint = sum(0.9 * np.exp(-np.sum((grid - c) ** 2, -1) / (2 * 1.2 ** 2)) for c in CENTRES)
  bone = np.full(SHAPE, 1e-3)
  bone[4:12, 6, 6] = 0.9
  return joint.astype(np.float32), bone.astype(np.float32), np.ones(SHAPE, bool)


def test_two_blobs_give_two_joints_and_one_bone():
  joint, bone, mask = two_blobs()
  centroid = np.array([5.0, 6.0, 6.0])  # nearer the first blob: the root
  joints, parents, scores, root = postprocess.voxel_skeleton(
      joint, bone, mask, centroid=centroid, nms_cfg=NMSConfig(sigma=3.0, threshold=0.1))
  assert joints.dtype == np.float64 and joints.shape == (2, 3)
  assert sorted(map(tuple, joints)) == sorted(map(tuple, CENTRES))
  assert root == int(np.argmin(np.linalg.norm(joints - centroid, axis=1)))
  np.testing.assert_array_equal(joints[root], CENTRES[0])
  assert parents[root] == -1 and parents[1 - root] == root  # one bone, between the blobs
  # The second peak after the first one's decay: 0.9 · (1 - exp(-7² / 2σ²)).
  np.testing.assert_allclose(scores, [0.9, 0.9 * (1 - np.exp(-49 / 18))], rtol=1e-4)
  # The mask limits the joints: without the second blob's half, one joint, no bone.
  half = mask.copy()
  half[8:] = False
  one, p1, _, r1 = postprocess.voxel_skeleton(joint, bone, half, centroid=centroid,
                                              nms_cfg=NMSConfig(sigma=3.0, threshold=0.1))
  np.testing.assert_array_equal(one, CENTRES[:1])
  assert p1.tolist() == [-1] and r1 == 0


def test_refine_moves_the_joints_to_the_blob_centres_and_keeps_the_tree():
  """Blobs centred between voxels: voxel centres without `refine`, the blobs' centres (to
  float rounding) with it; the same tree, scores and root either way, and the mask (cutting
  through both blobs' neighbourhoods) does not pull the fit."""
  centres = CENTRES + np.array([[0.3, -0.2, 0.45], [-0.3, -0.2, 0.45]])
  grid = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in SHAPE],
                              indexing="ij"), -1)
  joint = sum(0.9 * np.exp(-np.sum((grid - c) ** 2, -1) / (2 * 1.2 ** 2)) for c in centres)
  _, bone, mask = two_blobs()
  centroid = np.array([5.0, 6.0, 6.0])
  cfg = NMSConfig(sigma=3.0, threshold=0.1)
  plain = postprocess.voxel_skeleton(joint, bone, mask, centroid=centroid, nms_cfg=cfg)
  fine = postprocess.voxel_skeleton(joint, bone, mask, centroid=centroid,
                                    nms_cfg=dataclasses.replace(cfg, refine=True))
  np.testing.assert_array_equal(plain[0], np.round(plain[0]))
  np.testing.assert_array_equal(np.round(fine[0]), plain[0])
  np.testing.assert_allclose(sorted(map(tuple, fine[0])), sorted(map(tuple, centres)),
                             atol=1e-4)
  for a, b in zip(plain[1:], fine[1:]):
    np.testing.assert_array_equal(a, b)
  edge = mask.copy()
  edge[:, :, 7:] = False  # both blobs' +z neighbours masked: the fit still finds z = 6.45
  cut = postprocess.voxel_skeleton(joint, bone, edge, centroid=centroid,
                                   nms_cfg=dataclasses.replace(cfg, refine=True))
  np.testing.assert_allclose(cut[0][:, 2], fine[0][:, 2], atol=1e-9)


def test_mirror_pairing_across_a_voxel_plane():
  joint, bone, mask = two_blobs()
  plane = symmetry.Plane(np.array([1.0, 0.0, 0.0]), 7.5, 0.0)
  joints, parents, _, root = postprocess.voxel_skeleton(
      joint, bone, mask, centroid=np.array([7.5, 6.0, 6.0]), plane=plane,
      nms_cfg=NMSConfig(sigma=3.0, threshold=0.1))
  assert postprocess.pair_mirrored(joints, plane, 1.5).tolist() == [1, 0]
  assert postprocess.pair_mirrored(joints, None, 1.5) is None
  assert sorted(parents.tolist()) == [-1, root]
  # Reflections 2 voxels off their partners do not pair at the default tolerance.
  shifted = joints + np.array([[0.0, 2.0, 0.0], [0.0, 0.0, 0.0]])
  assert postprocess.pair_mirrored(shifted, plane, 1.5).tolist() == [-1, -1]


def test_empty_map_gives_one_joint_at_the_centroid_and_a_warning():
  _, bone, mask = two_blobs()
  centroid = np.array([7.25, 5.5, 6.0])
  with pytest.warns(postprocess.PredictionWarning, match="NMS threshold 0.013"):
    joints, parents, scores, root = postprocess.voxel_skeleton(
        np.zeros(SHAPE, np.float32), bone, mask, centroid=centroid)
  np.testing.assert_array_equal(joints, centroid[None])
  assert parents.tolist() == [-1] and scores.tolist() == [0.0] and root == 0
  # A map above the threshold only outside the mask is empty too.
  outside = np.zeros(SHAPE, np.float32)
  outside[0, 0, 0] = 1.0
  mask = mask.copy()
  mask[0, 0, 0] = False
  with pytest.warns(postprocess.PredictionWarning):
    assert len(postprocess.voxel_skeleton(outside, bone, mask, centroid=centroid)[0]) == 1
  assert inference.PredictionWarning is postprocess.PredictionWarning


def test_voxel_plane_equals_the_plane_transformed_to_voxels():
  plane = symmetry.Plane(np.array([0.6, 0.0, 0.8]), 0.3, 0.01)
  origin, h = np.array([-0.5, -0.04, -0.52]), 0.0125
  vol = type("V", (), {"origin": origin, "voxel_size": h})()
  pv = postprocess.voxel_plane(plane, vol)
  pt = plane.transformed(1 / h, -origin / h)
  np.testing.assert_array_equal(pv.normal, plane.normal)
  assert pv.offset == pytest.approx(pt.offset, rel=1e-12) and pv.score == plane.score
  x = np.array([[0.1, 0.2, -0.3], [0.4, 0.0, 0.05]])
  np.testing.assert_allclose(origin + h * pv.reflect((x - origin) / h), plane.reflect(x),
                             atol=1e-12)


# ------------------------------------------------------------- one result from every caller

GRID = 24


@pytest.fixture(scope="module")
def tiny_model():
  cfg = model_lib.ModelConfig(grid=GRID, num_modules=1, encoder_features=(4, 6, 8),
                              stem_features=4)
  params, stats = model_lib.init(jax.random.key(5), cfg=cfg)
  return inference.LoadedModel(params, stats, cfg, (0, 1, 2, 3, 4), "test")


def test_predict_tune_and_voxel_skeleton_agree(tiny_model, monkeypatch):
  mesh, ref = capsule_humanoid(sections=8)
  cfg = inference.PredictConfig(nms=NMSConfig(sigma=3.0, threshold=0.3, max_joints=8),
                                mst=MSTConfig())
  control = 0.02
  pred = inference.predict(mesh, model=tiny_model, control=control, cfg=cfg)
  volume, plane = pred.volume, pred.plane
  assert plane is not None  # the humanoid is symmetric: the mirror step runs
  # The symmetry step on the raw maps is the one predict ran.
  raw = inference.probability_maps(tiny_model, volume, control)
  jp, bp = postprocess.symmetrize_maps(*raw, plane=plane, volume=volume)
  np.testing.assert_array_equal(jp, pred.joint_prob)
  np.testing.assert_array_equal(bp, pred.bone_prob)
  assert postprocess.symmetrize_maps(*raw, plane=None, volume=volume) == raw
  # voxel_skeleton on those maps: predict's skeleton, in voxel coordinates.
  centroid = volume.input_to_index(mesh.vertices.mean(0)[None])[0]
  joints, parents, scores, root = postprocess.voxel_skeleton(
      jp, bp, volume.mask, centroid=centroid, plane=postprocess.voxel_plane(plane, volume),
      nms_cfg=cfg.nms, mst_cfg=cfg.mst, mirror_tolerance=cfg.mirror_tolerance)
  sk = pred.skeleton
  assert len(joints) > 1
  np.testing.assert_array_equal(volume.index_to_input(joints), sk.joints)
  np.testing.assert_array_equal(parents, sk.parents)
  np.testing.assert_array_equal(scores, sk.confidence)
  assert sk.names[root] == "root"
  # tune, at the same grid point, scores exactly this skeleton.
  seen = []
  evaluate = metrics.evaluate
  monkeypatch.setattr(metrics, "evaluate", lambda s, *a, **k: seen.append(s) or evaluate(
      s, *a, **k))
  grid = tune.TuneGrid(sigmas=(cfg.nms.sigma,), thresholds=(cfg.nms.threshold,),
                       controls=(control,))
  tune.tune([("h", mesh, ref)], model=tiny_model, grid=grid,
            base=dataclasses.replace(cfg, nms=dataclasses.replace(cfg.nms, sigma=9.0)))
  assert len(seen) == 1
  np.testing.assert_array_equal(seen[0].joints, sk.joints)
  np.testing.assert_array_equal(seen[0].parents, sk.parents)
  assert seen[0].names == sk.names


def test_depth_map_is_the_distance_to_the_surface_in_voxels():
  """On a sphere of radius 0.5 (normalised: longest side 1) the depth of the voxel nearest its
  centre is 0.5 / voxel size, up to the voxel's offset; zero outside; and skeleton_from_maps
  with a depth scale emits the joints the NMS gives with that depth map."""
  import trimesh

  from jaxskel import features

  sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
  volume = features.extract(np.asarray(sphere.vertices), np.asarray(sphere.faces),
                            cfg=features.FeatureConfig(resolution=GRID))
  depth = postprocess.depth_map(volume)
  centre = volume.normalised_to_index(np.array([[0.0, 0.5, 0.0]]))[0]
  c = np.round(centre).astype(int)
  expected = (0.5 - np.linalg.norm(volume.index_to_normalised(c[None])[0] - [0, 0.5, 0])
              ) / volume.voxel_size
  assert depth[tuple(c)] == pytest.approx(expected, abs=0.15)
  assert depth.min() == 0.0 and np.all(depth[~volume.interior] == 0)
  idx = np.argwhere(volume.interior)
  r = np.linalg.norm(volume.index_to_normalised(idx) - [0, 0.5, 0], axis=1)
  np.testing.assert_allclose(depth[tuple(idx.T)], (0.5 - r) / volume.voxel_size, atol=0.3)
  # A joint map falling slowly from the centre: the joints soft-NMS takes with that depth map,
  # fewer than with a constant σ.
  grid_idx = np.stack(np.meshgrid(*[np.arange(GRID)] * 3, indexing="ij"), -1)
  jp = np.where(volume.mask, 0.6 - 0.005 * np.linalg.norm(grid_idx - centre, axis=-1),
                0.0).astype(np.float32)
  bp = np.full_like(jp, 0.5)
  cfg = inference.PredictConfig(nms=NMSConfig(sigma=1.5, threshold=0.15, max_joints=64,
                                              depth_scale=0.5))
  sk = postprocess.skeleton_from_maps(jp, bp, volume, centroid_input=sphere.vertices.mean(0),
                                      plane=None, cfg=cfg)
  ref, _ = nms.soft_nms_numpy(jp * volume.mask, cfg=cfg.nms, depth=depth)
  np.testing.assert_allclose(sk.joints, volume.index_to_input(ref.astype(float)))
  flat, _ = nms.soft_nms_numpy(jp * volume.mask, cfg=NMSConfig(sigma=1.5, threshold=0.15,
                                                               max_joints=256))
  assert len(ref) < len(flat) < 256


def test_skeleton_from_maps_fallback_is_at_the_input_centroid(tiny_model):
  mesh, _ = capsule_humanoid(sections=8)
  pred = inference.predict(mesh, model=tiny_model, cfg=inference.PredictConfig(
      nms=NMSConfig(max_joints=4)))
  zeros = np.zeros((GRID,) * 3, np.float32)
  centroid = mesh.vertices.mean(0)
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    sk = postprocess.skeleton_from_maps(zeros, zeros, pred.volume, centroid_input=centroid,
                                        plane=pred.plane)
  assert [w.category for w in caught] == [postprocess.PredictionWarning]
  assert caught[0].filename == __file__  # attributed to the caller of skeleton_from_maps
  np.testing.assert_array_equal(sk.joints, centroid[None])
  assert sk.names == ("root",) and sk.parents.tolist() == [-1]
  assert nms.NMSConfig().threshold == 0.013
