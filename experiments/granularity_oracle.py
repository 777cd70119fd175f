"""Would the granularity input fix a character set's skeletons if it were known?  For each
character of a folder (OBJ + rig_info), the shipped model at its tuned granularity against the
model at the character's own rig granularity (the paper's training-time value: the 5th
percentile of the shape diameter near the reference bones, `data.records.granularity`, the value
its training records would carry), and a fixed ladder of values.  A diagnostic that reads the
reference rig: no setting is chosen from it.

    python experiments/granularity_oracle.py ../shared/data/real-dev/converted [--out CSV]
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

LADDER = (0.02, 0.05, 0.1, 0.2, 0.4, 0.7, 1.0)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("folder", type=Path)
  p.add_argument("--checkpoint", default=None, help="a model folder (default: the shipped one)")
  p.add_argument("--out", type=Path, default=None)
  args = p.parse_args(argv)

  from jaxskel import runtime

  runtime.configure_cpu()
  runtime.enable_compilation_cache()
  import jaxskel as jsk
  from jaxskel.data.records import granularity
  from jaxskel.io import read_rig_info

  model = jsk.load_model(args.checkpoint or jsk.default_model_path())
  rows = []
  for obj in sorted(args.folder.glob("*.obj")):
    rig_path = obj.with_name(obj.stem + "_rig.txt")
    if not rig_path.is_file():
      continue
    mesh = jsk.load_mesh(obj)
    ref = read_rig_info(rig_path).skeleton
    base = jsk.predict(mesh, model=model, welded=True)
    own = max(granularity(base.volume, ref), 1e-4)
    row = {"name": obj.stem, "ref_joints": ref.num_joints, "g_own": own}
    for label, g in [("tuned", None), ("own", own)] + [(f"{v:g}", v) for v in LADDER]:
      pred = base if g is None else jsk.predict(mesh, model=model, control=min(g, 1.0),
                                                reuse=base)
      m = jsk.evaluate(pred.skeleton, ref, mesh)
      row[f"cd_{label}"] = m["cd_joint"]
      row[f"n_{label}"] = pred.skeleton.num_joints
    rows.append(row)
    print(f"{row['name']:34s} ref {ref.num_joints:2d}  g_own {own:.3f}  "
          f"tuned {row['cd_tuned']:5.2f}% ({row['n_tuned']})  own {row['cd_own']:5.2f}% "
          f"({row['n_own']})  " + "  ".join(f"{v:g}:{row[f'cd_{v:g}']:.1f}({row[f'n_{v:g}']})"
                                           for v in LADDER), flush=True)
  for key in ("tuned", "own"):
    print(f"mean CD-joint at the {key} granularity: "
          f"{np.mean([r[f'cd_{key}'] for r in rows]):.2f}%")
  if args.out:
    with open(args.out, "w", newline="") as f:
      w = csv.DictWriter(f, fieldnames=list(rows[0]))
      w.writeheader()
      w.writerows(rows)
  return 0


if __name__ == "__main__":
  sys.exit(main())
