"""Validation during training: the mean losses over the validation batches, and the skeletons
of the first records (`jaxskel.postprocess.voxel_skeleton` on the predicted maps) scored
against their references."""

from __future__ import annotations

import warnings
from typing import Callable

import jax
import numpy as np

from jaxskel import metrics, mst, nms, postprocess
from jaxskel.io.rig import Skeleton
from jaxskel.train.step import TrainState, shard_batch


def skeleton_metrics(joint_prob: np.ndarray, bone_prob: np.ndarray, example: dict, *,
                     nms_cfg: nms.NMSConfig | None = None, mst_cfg: mst.MSTConfig | None = None
                     ) -> dict[str, float]:
  """One validation example's predicted skeleton (`postprocess.voxel_skeleton`: soft-NMS on
  the masked joint map, then the MST, in voxel coordinates, no symmetry step; an empty map
  gives one joint at the mask's centroid, silently) against its reference: CD-joint and
  CD-joint2bone in % of the longest side of the shape's voxel bounding box, and the joint
  counts."""
  mask = np.asarray(example["mask"], bool)
  valid = np.asarray(example["joint_valid"], bool)
  ref = Skeleton(np.asarray(example["joints"])[valid], np.asarray(example["parents"])[valid], ())
  idx = np.argwhere(mask)
  centroid = idx.mean(0) if len(idx) else np.full(3, (mask.shape[0] - 1) / 2)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore", postprocess.PredictionWarning)
    joints, parents, _, _ = postprocess.voxel_skeleton(
        joint_prob, bone_prob, mask, centroid=centroid, nms_cfg=nms_cfg or nms.NMSConfig(),
        mst_cfg=mst_cfg or mst.MSTConfig())
  pred = Skeleton(joints, parents, ())
  extent = float((idx.max(0) - idx.min(0) + 1).max()) if len(idx) else float(mask.shape[0])
  return {"cd_joint": 100 * metrics.cd_joint(pred, ref) / extent,
          "cd_joint2bone": 100 * metrics.cd_joint2bone(pred, ref) / extent,
          "pred_joints": float(len(joints)), "ref_joints": float(valid.sum())}


def evaluate_val(state: TrainState, val: list[dict], eval_step: Callable, mesh, *,
                 skeletons: int) -> dict[str, float]:
  """Mean losses over the validation batches, and the mean skeleton metrics of the first
  `skeletons` records."""
  losses_, sk = [], []
  for b in val:
    m, maps = eval_step(state, shard_batch(b, mesh))
    losses_.append(jax.device_get(m))
    if len(sk) < skeletons:
      jp, bp = (np.asarray(jax.device_get(x)) for x in maps)
      for i in range(min(len(jp), skeletons - len(sk))):
        sk.append(skeleton_metrics(jp[i], bp[i], {k: v[i] for k, v in b.items()}))
  out = {k: float(np.mean([v[k] for v in losses_])) for k in losses_[0]}
  if sk:
    out.update({k: float(np.mean([r[k] for r in sk])) for k in sk[0]})
  return out
