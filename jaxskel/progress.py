"""A dependency-free one-line progress bar with rate and ETA (stderr)."""

from __future__ import annotations

import math
import sys
import time


class Progress:

  def __init__(self, total: int, label: str, *, unit: str = "it", stream=None, start: int = 0):
    self.total, self.label, self.unit = int(total), label, unit
    self.stream = stream or sys.stderr
    self.start_time = time.perf_counter()
    self.start = self.done = int(start)
    self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
    self._last = 0.0

  def update(self, n: int = 1, extra: str = "", *, force: bool = False):
    self.done += n
    now = time.perf_counter()
    if not force and not self.tty and now - self._last < 5.0 and self.done < self.total:
      return  # logs get a line every few seconds, terminals every update
    self._last = now
    elapsed = now - self.start_time
    rate = (self.done - self.start) / elapsed if elapsed > 0 else 0.0
    eta = (self.total - self.done) / rate if rate > 0 else math.inf
    width = 24
    filled = int(width * self.done / max(self.total, 1))
    bar = "#" * filled + "-" * (width - filled)
    eta_s = _fmt_time(eta)
    line = (f"{self.label} [{bar}] {self.done}/{self.total} {rate:.2f} {self.unit}/s "
            f"ETA {eta_s} {extra}")
    if self.tty:
      self.stream.write("\r" + line[:150].ljust(110))
    else:
      self.stream.write(line + "\n")
    self.stream.flush()

  def close(self):
    if self.tty:
      self.stream.write("\n")
      self.stream.flush()


def _fmt_time(seconds: float) -> str:
  if not math.isfinite(seconds):
    return "?"
  seconds = int(seconds)
  if seconds >= 3600:
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
  if seconds >= 60:
    return f"{seconds // 60}m{seconds % 60:02d}s"
  return f"{seconds}s"
