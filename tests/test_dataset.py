"""Dataset building: records, identity splits, resume, bad items skipped, the grain source."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from jaxskel.data import dataset
from tests.train_fixtures import RESOLUTION, _loader


def items(n, extra=()):
  out = [dataset.Item(f"h{k}", f"body{k // 2}", "humanoid", "test", _loader(k)) for k in range(n)]
  return out + list(extra)


def test_split_by_identity_is_deterministic_and_balanced():
  ids = [f"character_{i}" for i in range(3000)]
  splits = [dataset.split_of(i, seed=0) for i in ids]
  assert splits == [dataset.split_of(i, seed=0) for i in ids]
  frac = {s: splits.count(s) / len(ids) for s in dataset.SPLITS}
  assert abs(frac["train"] - 0.8) < 0.03 and abs(frac["val"] - 0.1) < 0.02
  assert splits != [dataset.split_of(i, seed=1) for i in ids]


def test_build_resume_and_skip(tmp_path, monkeypatch):
  def corrupt():
    raise ValueError("corrupt mesh for testing")

  def unrigged():
    from jaxskel.errors import InputError
    raise InputError("x.obj", "no rig file x_rig.txt beside it (unrigged)")

  bad = [dataset.Item("bad", "bad", "humanoid", "test", corrupt),
         dataset.Item("norig", "norig", "humanoid", "test", unrigged)]
  cfg = dataset.BuildConfig(resolution=RESOLUTION, augment=2, split_fractions=(0.5, 0.25, 0.25))
  out = tmp_path / "ds"
  manifest = dataset.build(items(4, bad), out, cfg=cfg, log=lambda m: None)
  assert manifest["last_build"]["skipped"] == 2
  skipped = [json.loads(l) for l in open(out / "skipped.jsonl")]
  assert {s["name"] for s in skipped} == {"bad", "norig"}
  assert "unrigged" in [s for s in skipped if s["name"] == "norig"][0]["reason"]
  # Characters that share an identity share a split; only training characters have variants.
  rows = {s: [json.loads(l) for l in open(out / "index" / f"{s}.jsonl")] for s in dataset.SPLITS}
  split_of = {r["name"]: s for s, rs in rows.items() for r in rs}
  assert split_of["h0"] == split_of["h1"] and split_of["h2"] == split_of["h3"]
  for s, rs in rows.items():
    variants = {r["name"]: sum(1 for x in rs if x["name"] == r["name"]) for r in rs}
    for name, count in variants.items():
      assert count == (3 if s == "train" else 1), (s, name, count)
  # Resume: a rerun with more characters processes only the new ones.
  calls = []
  real = dataset.process_item

  def spy(item, **kw):
    calls.append(item.name)
    return real(item, **kw)

  monkeypatch.setattr(dataset, "process_item", spy)
  dataset.build(items(5, bad), out, cfg=cfg, log=lambda m: None)
  assert sorted(calls) == ["bad", "h4", "norig"]
  st = dataset.stats(out)
  assert sum(v["characters"] for v in st["splits"].values()) == 5
  assert len(st["skipped"]) >= 2
  dataset.joint_histogram_png(st, tmp_path / "hist.png")
  assert (tmp_path / "hist.png").stat().st_size > 1000


def test_source_records_and_mirror(tmp_path):
  cfg = dataset.BuildConfig(resolution=RESOLUTION, augment=0, split_fractions=(1, 0, 0))
  dataset.build(items(2), tmp_path / "ds", cfg=cfg, log=lambda m: None)
  src = dataset.SkeletonSource(tmp_path / "ds", "train", max_joints=32)
  assert len(src) == 2
  ex = src[0]
  assert ex["volume"].shape == (RESOLUTION,) * 3 + (5,) and ex["mask"].any()
  n = int(ex["joint_valid"].sum())
  assert n == 17 and np.all(ex["parents"][n:] == -1)
  # Joints lie inside the shape: the SDF at their voxels is negative (or on the surface).
  idx = np.rint(ex["joints"][:n]).astype(int)
  sdf = ex["volume"][..., 0]
  assert np.mean(sdf[tuple(idx.T)] <= 0.5 / (RESOLUTION - 6)) >= 0.95
  assert 0 < float(ex["granularity"]) < 0.5
  m = dataset.mirror_example(ex)
  np.testing.assert_array_equal(m["volume"], ex["volume"][::-1])
  np.testing.assert_allclose(m["joints"][:n, 0], RESOLUTION - 1 - ex["joints"][:n, 0])
  np.testing.assert_allclose(dataset.mirror_example(m)["joints"], ex["joints"], atol=1e-5)


def test_existing_layouts_rignet_and_gltf(real_dev, tmp_path):
  """RigNet's ModelsResource-RigNetv1 layout (obj/, rig_info/, split lists) and a folder of
  skinned GLBs, both read through the same items the builder takes."""
  import shutil

  root = tmp_path / "rignet"
  (root / "obj").mkdir(parents=True)
  (root / "rig_info").mkdir()
  for i, name in enumerate(["Cat", "Orc"]):
    shutil.copy(real_dev / "converted" / f"quaternius_{name}.obj", root / "obj" / f"{i}.obj")
    shutil.copy(real_dev / "converted" / f"quaternius_{name}_rig.txt",
                root / "rig_info" / f"{i}.txt")
  (root / "train_final.txt").write_text("0\n")
  (root / "test_final.txt").write_text("1\n")
  rn = dataset.rignet_items(root)
  assert [it.name for it in rn] == ["rignet_0", "rignet_1"]
  assert [it.meta.get("split") for it in rn] == ["train", "test"]
  mesh, rig = rn[0].load()[:2]
  assert rig.skeleton.num_joints == 4 and rig.weights.shape == (len(mesh.vertices), 4)
  glbs = tmp_path / "glb"
  glbs.mkdir()
  shutil.copy(real_dev / "originals" / "Stag.glb", glbs / "Stag.glb")
  (gl,) = dataset.gltf_items(glbs)
  mesh, rig = gl.load()[:2]
  assert rig.skeleton.num_joints == 34  # cleaned, as the real-dev conversion
  cfg = dataset.BuildConfig(resolution=RESOLUTION, augment=0)
  manifest = dataset.build(rn + [gl], tmp_path / "ds", cfg=cfg, log=lambda m: None)
  assert manifest["splits"]["train"]["characters"] >= 1
  assert manifest["splits"]["test"]["characters"] >= 1
