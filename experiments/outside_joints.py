"""Joints outside the shape in built datasets: how many, how far, and the CD-joint floor of a
prediction that can only place joints inside the mask (the snapped reference against the
reference), for the `targets.outside` decision (BUILD_NOTES.md, issue 14).

    python experiments/outside_joints.py data/artist-48 data/mh-48 data/proc-48

Original (not augmented) records only; distances in voxels, CD-joint in % of the grid side.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from jaxskel import targets
from jaxskel.data import dataset


def summary(directory: str, split: str) -> dict | None:
  src = dataset.SkeletonSource(directory, split)
  if not len(src):
    return None
  outside = total = characters = with_outside = 0
  floors, distances = [], []
  for i, row in enumerate(src.index):
    if row["kind"] != "original":
      continue
    ex = src[i]
    joints = ex["joints"][ex["joint_valid"]]
    out = targets.outside_mask(joints, ex["mask"])
    snapped = targets.snap_to_mask(joints, ex["mask"])
    outside += int(out.sum())
    total += len(joints)
    characters += 1
    with_outside += bool(out.any())
    distances += list(np.linalg.norm(snapped - joints, axis=1)[out])
    cd = cKDTree(snapped).query(joints)[0].mean() + cKDTree(joints).query(snapped)[0].mean()
    floors.append(50.0 * cd / ex["mask"].shape[0])
  return {"outside": outside, "joints": total, "characters": characters,
          "with_outside": with_outside,
          "median_voxels": float(np.median(distances)) if distances else 0.0,
          "max_voxels": float(np.max(distances)) if distances else 0.0,
          "floor_mean": float(np.mean(floors)), "floor_max": float(np.max(floors))}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("datasets", nargs="+")
  args = p.parse_args(argv)
  print("| dataset | split | joints outside | characters with one | distance median / max "
        "(voxels) | CD-joint floor mean / max |")
  print("|---|---|---|---|---|---|")
  for d in args.datasets:
    for split in ("train", "val"):
      s = summary(d, split)
      if s:
        print(f"| {d} | {split} | {s['outside']} / {s['joints']} "
              f"({100 * s['outside'] / max(s['joints'], 1):.1f} %) | {s['with_outside']} / "
              f"{s['characters']} | {s['median_voxels']:.2f} / {s['max_voxels']:.2f} | "
              f"{s['floor_mean']:.3f} % / {s['floor_max']:.2f} % |")


if __name__ == "__main__":
  main()
