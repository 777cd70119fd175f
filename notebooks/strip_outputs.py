"""Strips outputs, execution counts, widget state and run metadata from notebooks, in place.

    python notebooks/strip_outputs.py                 # every notebook in this folder
    python notebooks/strip_outputs.py a.ipynb b.ipynb
    python notebooks/strip_outputs.py --check         # exit 1 if any would change (CI, tests)

The notebooks are committed stripped (tests/test_notebooks.py checks it): run this before
committing a notebook you have executed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat

# cell metadata written by Jupyter / nbclient while running, not part of the notebook
_RUN_METADATA = ("execution", "collapsed", "scrolled", "ExecuteTime")


def strip(nb) -> None:
  nb.metadata.pop("widgets", None)
  for cell in nb.cells:
    for key in _RUN_METADATA:
      cell.metadata.pop(key, None)
    if cell.cell_type == "code":
      cell.outputs = []
      cell.execution_count = None


def strip_text(text: str) -> str:
  """The stripped form of a notebook's JSON text (as `nbformat.write` writes it)."""
  nb = nbformat.reads(text, as_version=4)
  strip(nb)
  out = nbformat.writes(nb)
  return out if out.endswith("\n") else out + "\n"


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("paths", nargs="*", type=Path)
  ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if any would")
  args = ap.parse_args(argv)
  paths = args.paths or sorted(Path(__file__).resolve().parent.glob("*.ipynb"))
  dirty = []
  for p in paths:
    raw = p.read_text(encoding="utf-8")
    new = strip_text(raw)
    if new != raw:
      dirty.append(p)
      if not args.check:
        p.write_text(new, encoding="utf-8")
  for p in dirty:
    print(f"{'not stripped' if args.check else 'stripped'}: {p}")
  return 1 if args.check and dirty else 0


if __name__ == "__main__":
  sys.exit(main())
