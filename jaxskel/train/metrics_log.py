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
    keep = []
    with open(self.path) as f:
      for line in f:
        try:
          if json.loads(line)["step"] <= step:
            keep.append(line)
        except (json.JSONDecodeError, KeyError):
          continue
    from jaxskel.io import atomic

    atomic.write_text(self.path, "".join(keep))

  def close(self):
    if self.tb is not None:
      self.tb.close()


def read_metrics(workdir: str) -> list[dict]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(l) for l in f if l.strip()]
