"""The progress bar of long commands (train, data build, predict/evaluate/tune over many files).

`Progress(total, label, *, unit, stream, start)`: on a terminal (or in Jupyter, as its own
widget) a `rich.progress` bar with the count, rate, ETA and a free-text `extra`, redrawn at
every `update`; anywhere else (CI logs, ``2> file``) one plain line every few seconds and at the
end, without a control character.  The rate counts only the steps done since construction
(`start=` offsets the count of a resumed run, not its rate).
"""

from __future__ import annotations

import math
import sys
import time
import weakref

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn
from rich.progress import Progress as _RichProgress
from rich.table import Column

# A log (non-terminal stream) gets a line at most this often, and at the end.
LOG_INTERVAL_S = 5.0


class Progress:
  """total: steps in all; label: what is done ("training"); unit: what a step is ("steps");
  stream: a text stream (default: sys.stderr at construction) or a `rich.console.Console`;
  start: steps already done (a resumed run).  `update(n, extra)` after each n steps
  (`force`: a log line now), `close()` at the end (idempotent).  Attributes `total`, `done`,
  `start`, `label`, `unit`, `tty` (True when the rich bar is drawn)."""

  def __init__(self, total: int, label: str, *, unit: str = "it", stream=None, start: int = 0):
    self.total, self.label, self.unit = int(total), label, unit
    if isinstance(stream, Console):
      self.console = stream
    else:
      # The stream's own isatty decides (rich alone would also take FORCE_COLOR and friends
      # from the environment, and fill a CI log with control characters).
      stream = stream or sys.stderr
      isatty = getattr(stream, "isatty", None)
      self.console = Console(file=stream, force_terminal=bool(isatty and isatty()))
    self.stream = self.console.file
    self.start_time = time.perf_counter()
    self.start = self.done = int(start)
    self.tty = ((self.console.is_terminal and not self.console.is_dumb_terminal)
                or self.console.is_jupyter)
    self._last = 0.0
    self._pending, self._extra = False, ""  # a log line held back by the interval
    self._closed = False
    self._bar = self._task = self._stop = None

  def update(self, n: int = 1, extra: str = "", *, force: bool = False):
    if self._closed:
      return
    self.done += n
    now = time.perf_counter()
    if self.tty:
      self._draw(now, extra)
      return
    if not force and now - self._last < LOG_INTERVAL_S and self.done < self.total:
      self._pending, self._extra = True, extra
      return  # logs get a line every few seconds
    self._last, self._pending = now, False
    self._write_line(now, extra)

  def close(self):
    if self._closed:
      return
    self._closed = True
    if self._stop is not None:
      self._stop()  # the weakref finaliser: runs once, also at exit if close is never called
    elif self._pending:
      self._write_line(time.perf_counter(), self._extra)  # the last count, even if early

  def _rate_eta(self, now: float) -> tuple[float, float]:
    elapsed = now - self.start_time
    rate = (self.done - self.start) / elapsed if elapsed > 0 else 0.0
    eta = (self.total - self.done) / rate if rate > 0 else math.inf
    return rate, eta

  def _write_line(self, now: float, extra: str):
    rate, eta = self._rate_eta(now)
    width = 24
    filled = int(width * self.done / max(self.total, 1))
    bar = "#" * filled + "-" * (width - filled)
    self.stream.write(f"{self.label} [{bar}] {self.done}/{self.total} {rate:.2f} {self.unit}/s "
                      f"ETA {_fmt_time(eta)} {extra}\n")
    self.stream.flush()

  def _draw(self, now: float, extra: str):
    rate, eta = self._rate_eta(now)
    fields = dict(rate=f"{rate:.2f} {self.unit}/s", eta=f"ETA {_fmt_time(eta)}", extra=extra)
    if self._bar is None:  # started at the first update: a bar closed unused draws nothing
      text = lambda fmt, **kw: TextColumn(fmt, markup=False, **kw)
      self._bar = _RichProgress(
          text("{task.description}"), BarColumn(bar_width=24), MofNCompleteColumn(),
          text("{task.fields[rate]}"), text("{task.fields[eta]}"),
          text("{task.fields[extra]}", table_column=Column(no_wrap=True, overflow="ellipsis")),
          console=self.console, auto_refresh=False, redirect_stdout=False,
          redirect_stderr=False)
      self._task = self._bar.add_task(self.label, total=self.total, completed=self.done,
                                      **fields)
      self._bar.start()
      self._stop = weakref.finalize(self, self._bar.stop)
    self._bar.update(self._task, completed=self.done, refresh=True, **fields)


def _fmt_time(seconds: float) -> str:
  if not math.isfinite(seconds):
    return "?"
  seconds = int(seconds)
  if seconds >= 3600:
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
  if seconds >= 60:
    return f"{seconds // 60}m{seconds % 60:02d}s"
  return f"{seconds}s"
