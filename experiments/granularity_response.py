"""Joint counts of a model's skeletons as the granularity grows, on held-out characters.

    python experiments/granularity_response.py MODEL FOLDER[,FOLDER...] [--limit N]

MODEL: a training workdir, a model folder or "default"; each FOLDER holds NAME.obj +
NAME_rig.txt.  Prints one row per character (reference joints, then predicted joints at each
granularity) and the mean row.  The network's granularity-independent part runs once per
character (`predict(..., reuse=)`).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from report import granularity_curve  # noqa: E402  (the report's curve, per character)

from jaxskel import inference, tune  # noqa: E402

GRANULARITIES = (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.3, 1.0)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("model")
  p.add_argument("folders")
  p.add_argument("--limit", type=int, default=3, help="first N characters of each folder")
  args = p.parse_args(argv)
  path = inference.default_model_path() if args.model == "default" else args.model
  model = inference.load_model(path)
  chars = [c for folder in args.folders.split(",")
           for c in tune.characters_in(folder, limit=args.limit)]
  rows = granularity_curve(chars, model, GRANULARITIES)
  print("granularities", *GRANULARITIES)
  table = []
  for name, _, ref in chars:
    table.append([r["joints"] for r in rows if r["name"] == name])
    print(name, ref.num_joints, table[-1], flush=True)
  print("mean", np.mean(table, axis=0).round(1))


if __name__ == "__main__":
  main()
