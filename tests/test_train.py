"""Training end to end on a tiny dataset: loss goes down, kill/resume is bit-identical,
2 devices match 1, NaN stops cleanly, sweeps run and tabulate."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxskel import config, train
from jaxskel.checkpoint import Checkpointer
from jaxskel.errors import JaxskelError
from tests.train_fixtures import RESOLUTION, build_tiny

ROOT = Path(__file__).resolve().parents[1]
CPU = str(ROOT / "experiments" / "configs" / "cpu.py")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  return build_tiny(tmp_path_factory.mktemp("data") / "tiny")


def overrides(data_dir, **extra):
  base = {"data.dir": data_dir, "model.grid": RESOLUTION, "model.encoder_features": (4, 6, 8),
          "model.stem_features": 4, "data.batch_size": 2, "data.num_threads": 1,
          "train.log_every": 1, "optim.warmup_steps": 0, "optim.schedule": "constant",
          "data.build_procedural": 0}
  base.update(extra)
  return [f"--cfg.{k}={v!r}" for k, v in base.items()]


def final_params(workdir, cfg):
  with Checkpointer(os.path.join(workdir, "checkpoints")) as c:
    state, meta, step = c.restore(train.abstract_state(cfg=cfg))
  return state, step


def test_training_lowers_validation_loss(tiny, tmp_path):
  cfg = config.load_config(f"{CPU}:runlocal", overrides(
      tiny, **{"train.steps": 30, "train.eval_every": 10, "train.checkpoint_every": 10,
               "optim.lr": 3e-3}))
  summary = train.fit(cfg, str(tmp_path), progress=False, log=lambda m: None)
  rows = train.read_metrics(str(tmp_path))
  val = [r for r in rows if r["split"] == "val"]
  assert [r["step"] for r in val] == [10, 20, 30]
  assert val[-1]["loss"] < val[0]["loss"]
  assert all({"step", "split", "loss"} <= set(r) for r in rows)
  # skeleton metrics of the validation records, from soft-NMS + MST on the predicted maps
  assert all({"cd_joint", "cd_joint2bone", "pred_joints", "ref_joints"} <= set(r) for r in val)
  assert all(0 <= r["cd_joint2bone"] and np.isfinite(r["cd_joint"]) for r in val)
  assert summary["best_val_loss"] == min(r["loss"] for r in val)
  assert list((tmp_path / "tensorboard").iterdir())


def test_kill_and_resume_is_bit_identical(tiny, tmp_path):
  args = overrides(tiny, **{"train.steps": 6, "train.eval_every": 100,
                            "train.checkpoint_every": 2, "model.dropout": 0.2})
  cfg = config.load_config(f"{CPU}:runlocal", args)
  whole = tmp_path / "whole"
  train.fit(cfg, str(whole), progress=False, log=lambda m: None)
  # The same run, killed with SIGKILL once a checkpoint exists, then rerun to the end.
  killed = tmp_path / "killed"
  cmd = [sys.executable, "-m", "jaxskel", "train", "--config", f"{CPU}:runlocal", "--workdir",
         str(killed), *args]
  proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
  deadline = time.time() + 600
  ckdir = killed / "checkpoints"
  while time.time() < deadline and proc.poll() is None:
    steps = [p.name for p in ckdir.iterdir() if p.name.isdigit()] if ckdir.exists() else []
    if steps:
      break
    time.sleep(0.2)
  assert proc.poll() is None, "training ended before it could be killed"
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  train.fit(cfg, str(killed), progress=False, log=lambda m: None)
  a, sa = final_params(str(whole), cfg)
  b, sb = final_params(str(killed), cfg)
  assert sa == sb == 6
  for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # The resumed run's log has each step once.
  steps = [r["step"] for r in train.read_metrics(str(killed)) if r["split"] == "train"]
  assert steps == sorted(set(steps)) and steps[-1] == 6


def test_two_devices_match_one(tiny, tmp_path):
  script = (
      "import sys, json, numpy as np, jax\n"
      "from jaxskel import config, train\n"
      f"cfg = config.load_config({CPU + ':runlocal'!r}, {overrides(tiny, **{'train.steps': 3, 'train.eval_every': 100, 'train.checkpoint_every': 100, 'model.dropout': 0.0})!r})\n"
      "s = train.fit(cfg, sys.argv[1], progress=False, log=lambda m: None)\n"
      "leaves = [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(jax.device_get(s['state'].params))]\n"
      "json.dump({'devices': jax.device_count(), 'params': leaves}, open(sys.argv[2], 'w'))\n")
  results = []
  for n in (1, 2):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
    out = tmp_path / f"p{n}.json"
    subprocess.run([sys.executable, "-c", script, str(tmp_path / f"w{n}"), str(out)], check=True,
                   env=env, cwd=ROOT, timeout=900)
    results.append(json.loads(out.read_text()))
  assert results[0]["devices"] == 1 and results[1]["devices"] == 2
  # Adam normalises each update, so a parameter whose gradient is ~0 can move by a different
  # fraction of lr (3e-3) when the all-reduce sums in another order (worst entry 1.5e-4 once the
  # CPU convolutions changed their summation order, session 5); a missing all-reduce or
  # per-device batch statistics would differ by O(lr) everywhere, which the second check sees.
  diffs = [np.abs(np.asarray(y) - np.asarray(x)) for x, y in
           zip(results[0]["params"], results[1]["params"])]
  assert max(float(d.max()) for d in diffs) < 1e-3
  assert np.mean(np.concatenate([d.ravel() for d in diffs]) < 1e-5) > 0.99


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny, tmp_path):
  cfg = config.load_config(f"{CPU}:runlocal", overrides(
      tiny, **{"train.steps": 8, "train.eval_every": 100, "train.checkpoint_every": 1,
               "optim.lr": 1e30, "optim.grad_clip_norm": None}))
  with pytest.raises(JaxskelError, match="loss became nan|loss became inf") as err:
    train.fit(cfg, str(tmp_path), progress=False, log=lambda m: None)
  assert "last good checkpoint" in str(err.value)
  with Checkpointer(tmp_path / "checkpoints") as c:
    restored = c.restore(train.abstract_state(cfg=cfg))
  assert restored is not None
  for leaf in jax.tree_util.tree_leaves(restored[0]):
    assert np.all(np.isfinite(np.asarray(leaf)))


@pytest.mark.parametrize("sweep", [
    "control",
    # 4 and 5 more compilations of the network: run with `pytest -m slow`.
    pytest.param("modules", marks=pytest.mark.slow),
    pytest.param("channels", marks=pytest.mark.slow)])
def test_ablation_sweeps_run_in_runlocal_form(tiny, tmp_path, sweep):
  """Every point of the paper's supplementary ablations trains (2 steps) and is tabulated."""
  from jaxskel import sweep as sweep_lib

  spec = f"{ROOT / 'experiments' / 'configs' / 'ablations.py'}:{sweep}@runlocal"
  # One step per point, no validation pass: XLA compilation dominates on a 2-core machine.
  extra = overrides(tiny, **{"train.steps": 1, "train.eval_every": 1,
                             "train.checkpoint_every": 1, "data.val_split": "none"})
  table = sweep_lib.run_sweep(spec, str(tmp_path), extra_overrides=extra, log=lambda m: None)
  _, _, points = config.load_sweep(spec)
  lines = [l for l in table.splitlines() if l.startswith("| 0")]
  assert len(lines) == len(points)
  assert (tmp_path / "results.csv").exists()
  for i, p in enumerate(points):
    rows = train.read_metrics(str(tmp_path / sweep_lib.point_name(i, p)))
    assert [r["step"] for r in rows if r["split"] == "train"] == [1]
    assert np.isfinite(rows[0]["loss"])
  # Rerunning finds every point done and only rewrites the table.
  again = sweep_lib.run_sweep(spec, str(tmp_path), extra_overrides=extra, log=lambda m: None)
  assert again == table


def test_several_datasets_read_as_one(tiny, tmp_path):
  """data.dir=A,B: the train split is A's records then B's; resolutions must agree."""
  from jaxskel.data.dataset import ConcatSource, SkeletonSource

  other = build_tiny(tmp_path / "other", n=3, augment=0)
  cfg = config.load_config(f"{CPU}:runlocal", overrides(f"{tiny},{other}"))
  ds, source = train.train_dataset(cfg)
  a, b = SkeletonSource(tiny, "train"), SkeletonSource(other, "train")
  assert isinstance(source, ConcatSource) and len(source) == len(a) + len(b)
  np.testing.assert_array_equal(source[len(a)]["volume"], b[0]["volume"])
  np.testing.assert_array_equal(source[len(a) - 1]["joints"], a[len(a) - 1]["joints"])
  with pytest.raises(IndexError):
    source[len(source)]
  assert ds[0]["volume"].shape[0] == cfg.data.batch_size
  bad = config.load_config(f"{CPU}:runlocal", overrides(f"{tiny},{tmp_path / 'missing'}"))
  with pytest.raises(JaxskelError, match="no dataset at"):
    train.train_dataset(bad)


def test_skeleton_metrics_of_exact_and_shifted_maps():
  """Maps drawn from the reference skeleton give it back (CD ≈ 0); maps shifted by 2 voxels
  along the chain give CD-joint = the shift, as a fraction of the shape's extent."""
  from jaxskel import nms, targets

  g = 32
  joints = np.array([[8.0, 16, 16], [16, 16, 16], [24, 16, 16]], np.float32)
  parents = np.array([-1, 0, 1])
  mask = np.zeros((g, g, g), bool)
  mask[4:28, 12:20, 12:20] = True  # extent 24 voxels
  pad = np.zeros((8, 3), np.float32)
  pad[:3] = joints
  valid = np.arange(8) < 3
  par = np.full(8, -1)
  par[:3] = parents
  example = {"mask": mask, "joints": pad, "joint_valid": valid, "parents": par}

  def maps(j):
    sk = {"joints": j, "joint_valid": np.ones(3, bool), "bone_heads": j[[0, 0, 1]],
          "bone_tails": j, "bone_valid": parents >= 0}
    jt, bt = targets.heatmaps(sk, grid=g, cfg=targets.TargetConfig())
    return np.asarray(jt), np.asarray(bt)

  # Unit-variance target peaks leave ~0.015 next to each emitted joint after the σ = 4.5 decay,
  # just above the paper's 0.013: stop at 0.05 here.
  strict = nms.NMSConfig(threshold=0.05)
  m = train.skeleton_metrics(*maps(joints), example, nms_cfg=strict)
  assert m["pred_joints"] == 3 and m["ref_joints"] == 3
  assert m["cd_joint"] < 1e-6 and m["cd_joint2bone"] < 1e-6
  shifted = joints + np.array([2.0, 0, 0], np.float32)
  m = train.skeleton_metrics(*maps(shifted), example, nms_cfg=strict)
  assert m["cd_joint"] == pytest.approx(100 * 2 / 24, rel=1e-6)
  # only the last joint leaves the reference chain, by 2 voxels: (2/3 + 0) / 2 ... both ways
  assert m["cd_joint2bone"] == pytest.approx(100 * 0.5 * (2 / 3 + 2 / 3) / 24, rel=1e-6)
  empty = train.skeleton_metrics(np.zeros((g, g, g), np.float32), np.zeros((g, g, g)), example)
  assert empty["pred_joints"] == 1


def test_skeleton_metrics_is_the_one_post_processing(tiny):
  """skeleton_metrics scores the skeleton of `postprocess.voxel_skeleton` on the same maps (no
  symmetry plane, rooted at the mask's centroid)."""
  from jaxskel import metrics, nms, postprocess
  from jaxskel.io.rig import Skeleton

  rng = np.random.default_rng(0)
  cfg = config.load_config(f"{CPU}:runlocal", overrides(tiny))
  ex = train.split_source(cfg, "train")[0]
  g = ex["mask"].shape[0]
  jp = (rng.uniform(size=(g, g, g)) ** 8).astype(np.float32)
  bp = rng.uniform(size=(g, g, g)).astype(np.float32)
  cfg_nms = nms.NMSConfig(threshold=0.2)
  m = train.skeleton_metrics(jp, bp, ex, nms_cfg=cfg_nms)
  mask = np.asarray(ex["mask"], bool)
  joints, parents, _, _ = postprocess.voxel_skeleton(
      jp, bp, mask, centroid=np.argwhere(mask).mean(0), nms_cfg=cfg_nms)
  assert m["pred_joints"] == len(joints) > 1
  valid = np.asarray(ex["joint_valid"], bool)
  ref = Skeleton(np.asarray(ex["joints"])[valid], np.asarray(ex["parents"])[valid], ())
  idx = np.argwhere(mask)
  extent = float((idx.max(0) - idx.min(0) + 1).max())
  assert m["cd_joint2bone"] == 100 * metrics.cd_joint2bone(Skeleton(joints, parents, ()),
                                                           ref) / extent


def test_prepare_data_builds_the_runlocal_dataset_and_reading_never_does(tmp_path):
  """data.build_procedural: reading a missing dataset refuses and creates nothing;
  train.prepare_data builds it (here 3 characters at 16³), once."""
  target = tmp_path / "auto"
  cfg = config.load_config(f"{CPU}:runlocal", overrides(str(target), **{
      "data.build_procedural": 3, "data.batch_size": 1}))
  with pytest.raises(JaxskelError, match="no dataset at .*prepare_data"):
    train.train_dataset(cfg)
  with pytest.raises(JaxskelError, match="no dataset at"):
    train.fit(cfg, str(tmp_path / "w"), progress=False, log=lambda m: None)
  assert not target.exists() and not (tmp_path / "w").exists()
  logged = []
  assert train.prepare_data(cfg, log=logged.append) == [str(target)]
  assert len(logged) == 1 and "building 3 procedural characters" in logged[0]
  _, source = train.train_dataset(cfg)
  manifest = json.loads((target / "manifest.json").read_text())
  assert manifest["resolution"] == RESOLUTION and len(source) >= 1
  assert sum(manifest["splits"][s]["records"] for s in manifest["splits"]) >= 3
  assert train.prepare_data(cfg, log=logged.append) == [] and len(logged) == 1
