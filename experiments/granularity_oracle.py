"""Would the granularity input fix a character set's skeletons if it were known?  For each
character of a folder (OBJ + rig_info), the shipped model at its tuned granularity against the
model at the character's own rig granularity (the paper's training-time value: the 5th
percentile of the shape diameter near the reference bones, `data.records.granularity`, the value
its training records would carry), and a fixed ladder of values.  A diagnostic that reads the
reference rig: no setting is chosen from it.

    python experiments/granularity_oracle.py ../shared/data/real-dev/converted [--out CSV]

How well does a model fit the characters it was trained on?  `--only-split` keeps the folder's
characters that a built dataset put in one split, and the summary adds a mean per skeleton
template (the hash of the reference's joint names, `data.sources.template_of`):

    python experiments/granularity_oracle.py ../shared/data/train-artist/converted \
        --only-split data/artist-48:train --ladder none
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

LADDER = (0.02, 0.05, 0.1, 0.2, 0.4, 0.7, 1.0)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("folder", type=Path)
  p.add_argument("--checkpoint", default=None, help="a model folder (default: the shipped one)")
  p.add_argument("--out", type=Path, default=None)
  p.add_argument("--only-split", metavar="DATASET:SPLIT", default=None,
                 help="only the characters that this built dataset put in SPLIT "
                      "(its index/SPLIT.jsonl), e.g. data/artist-48:train")
  p.add_argument("--ladder", default=",".join(f"{v:g}" for v in LADDER),
                 help="fixed granularities to try besides the tuned and own ones, comma "
                      "separated, or 'none' (default %(default)s)")
  args = p.parse_args(argv)
  ladder = () if args.ladder == "none" else tuple(float(v) for v in args.ladder.split(","))
  keep = None
  if args.only_split:
    dataset, _, split = args.only_split.rpartition(":")
    index = Path(dataset) / "index" / f"{split}.jsonl"
    if not dataset or not index.is_file():
      p.error(f"--only-split: no index {index} (give DATASET:SPLIT of a built dataset)")
    keep = {json.loads(line)["name"] for line in index.read_text().splitlines() if line}

  from jaxskel import runtime

  runtime.configure_cpu()
  runtime.enable_compilation_cache()
  import jaxskel as jsk
  from jaxskel.data.records import granularity
  from jaxskel.data.sources import template_of
  from jaxskel.io import read_rig_info

  model = jsk.load_model(args.checkpoint or jsk.default_model_path())
  rows = []
  for obj in sorted(args.folder.glob("*.obj")):
    rig_path = obj.with_name(obj.stem + "_rig.txt")
    if not rig_path.is_file() or (keep is not None and obj.stem not in keep):
      continue
    mesh = jsk.load_mesh(obj)
    ref = read_rig_info(rig_path).skeleton
    base = jsk.predict(mesh, model=model, welded=True)
    own = max(granularity(base.volume, ref), 1e-4)
    row = {"name": obj.stem, "template": template_of(ref.names), "ref_joints": ref.num_joints,
           "g_own": own}
    for label, g in [("tuned", None), ("own", own)] + [(f"{v:g}", v) for v in ladder]:
      pred = base if g is None else jsk.predict(mesh, model=model, control=min(g, 1.0),
                                                reuse=base)
      m = jsk.evaluate(pred.skeleton, ref, mesh)
      row[f"cd_{label}"] = m["cd_joint"]
      row[f"n_{label}"] = pred.skeleton.num_joints
    rows.append(row)
    print(f"{row['name']:34s} ref {ref.num_joints:2d}  g_own {own:.3f}  "
          f"tuned {row['cd_tuned']:5.2f}% ({row['n_tuned']})  own {row['cd_own']:5.2f}% "
          f"({row['n_own']})  " + "  ".join(f"{v:g}:{row[f'cd_{v:g}']:.1f}({row[f'n_{v:g}']})"
                                           for v in ladder), flush=True)
  if not rows:
    p.error(f"no OBJ + _rig.txt characters in {args.folder}"
            + (f" of {args.only_split}" if keep is not None else ""))
  templates = sorted({r["template"] for r in rows},
                     key=lambda t: -np.mean([r["cd_tuned"] for r in rows if r["template"] == t]))
  print(f"\n{len(rows)} characters, {len(templates)} templates; per template (worst first): "
        "characters, reference joints, predicted joints and CD-joint at the tuned and own "
        "granularity, first character")
  for t in templates:
    rs = [r for r in rows if r["template"] == t]
    mean = {k: np.mean([r[k] for r in rs]) for k in ("ref_joints", "n_tuned", "cd_tuned",
                                                     "n_own", "cd_own")}
    print(f"  {t}  {len(rs):2d}  ref {mean['ref_joints']:5.1f}  "
          f"tuned {mean['n_tuned']:5.1f} {mean['cd_tuned']:5.2f}%  "
          f"own {mean['n_own']:5.1f} {mean['cd_own']:5.2f}%  {rs[0]['name']}")
  for key in ("tuned", "own"):
    per_template = [np.mean([r[f"cd_{key}"] for r in rows if r["template"] == t])
                    for t in templates]
    print(f"mean CD-joint at the {key} granularity: "
          f"{np.mean([r[f'cd_{key}'] for r in rows]):.2f}% over characters, "
          f"{np.mean(per_template):.2f}% over templates")
  if args.out:
    with open(args.out, "w", newline="") as f:
      w = csv.DictWriter(f, fieldnames=list(rows[0]))
      w.writeheader()
      w.writerows(rows)
  return 0


if __name__ == "__main__":
  sys.exit(main())
