"""The training log: ``WORKDIR/metrics.jsonl`` (one JSON object per line with ``step``,
``split``, ``time`` and the metrics) and TensorBoard event files (when tensorboardX is
installed), written by process 0; `read_metrics` reads the log back."""

from __future__ import annotations

import json
import os
import time

import jax


class MetricsWriter:
  """metrics.jsonl (one object per line: step, split, loss, ...) and TensorBoard events."""

  def __init__(self, workdir: str):
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.tb = None
    if jax.process_index() == 0:
      try:
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(os.path.join(workdir, "tensorboard"))
      except ImportError:  # optional: metrics.jsonl is always written
        self.tb = None

  def write(self, step: int, split: str, metrics: dict):
    if jax.process_index() != 0:
      return
    row = {"step": int(step), "split": split, "time": time.time(),
           **{k: float(v) for k, v in metrics.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(row) + "\n")
    if self.tb is not None:
      for k, v in metrics.items():
        self.tb.add_scalar(f"{split}/{k}", float(v), int(step))
      self.tb.flush()

  def truncate_after(self, step: int):
    """Drops lines past `step` (a resumed run rewrites what the killed one logged after its
    last checkpoint)."""
    if not os.path.exists(self.path) or jax.process_index() != 0:
      return
    from jaxskel.io import atomic

    atomic.write_text(self.path, "".join(_lines_up_to(self.path, step)))

  def close(self):
    if self.tb is not None:
      self.tb.close()


def _lines_up_to(path: str, step: int) -> list[str]:
  """The log's lines of steps up to `step`; a line cut by a killed run is dropped."""
  keep = []
  with open(path) as f:
    for line in f:
      try:
        if json.loads(line)["step"] <= step:
          keep.append(line)
      except (json.JSONDecodeError, KeyError, TypeError):
        continue
  return keep


def carry_log(workdir: str, out_dir: str, step: int) -> int:
  """Copies a workdir's log, up to `step`, into `out_dir` (beside a carried train state, so
  that the run's curve travels with the state committed to a repository).  Returns the number
  of lines copied (0 where the workdir has no log)."""
  src = os.path.join(workdir, "metrics.jsonl")
  if not os.path.isfile(src):
    return 0
  from jaxskel.io import atomic

  keep = _lines_up_to(src, step)
  atomic.write_text(os.path.join(out_dir, "metrics.jsonl"), "".join(keep))
  return len(keep)


def read_metrics(workdir: str) -> list[dict]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(l) for l in f if l.strip()]
