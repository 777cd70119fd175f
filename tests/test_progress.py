"""The progress bar: plain log lines off a terminal, rich's bar on one, counts and rates."""

from __future__ import annotations

import io
import types

import pytest
from rich.console import Console

from jaxskel import progress
from jaxskel.progress import Progress


class FakeClock:

  def __init__(self):
    self.t = 1000.0

  def perf_counter(self):
    return self.t


@pytest.fixture
def clock(monkeypatch):
  c = FakeClock()
  monkeypatch.setattr(progress, "time", types.SimpleNamespace(perf_counter=c.perf_counter))
  return c


class FakeTTY(io.StringIO):

  def isatty(self):
    return True


def test_log_output_is_plain_lines_ending_with_the_final_count(clock, monkeypatch):
  monkeypatch.setenv("FORCE_COLOR", "1")  # the stream decides, not the environment
  log = io.StringIO()
  bar = Progress(50, "building", unit="characters", stream=log)
  assert not bar.tty
  for i in range(50):
    clock.t += 0.5  # a line at the first update, then every LOG_INTERVAL_S, then at the end
    bar.update(extra=f"char{i} [not markup]")
  bar.close()
  text = log.getvalue()
  assert "\x1b" not in text and "\r" not in text
  lines = text.splitlines()
  assert len(lines) == 1 + int(49 * 0.5 // progress.LOG_INTERVAL_S) + 1
  assert lines[-1].startswith("building [########################] 50/50 2.00 characters/s ETA 0s")
  assert lines[-1].endswith("char49 [not markup]")


def test_close_writes_the_count_an_interval_held_back(clock):
  log = io.StringIO()
  bar = Progress(100, "training", unit="steps", stream=log)
  for _ in range(3):
    clock.t += 1.0
    bar.update(extra="loss 0.5")
  assert len(log.getvalue().splitlines()) == 1  # 2/100 and 3/100 held back
  bar.close()
  assert log.getvalue().splitlines()[-1].startswith("training [")
  assert " 3/100 1.00 steps/s ETA 1m37s loss 0.5" in log.getvalue().splitlines()[-1]
  bar.update(force=True)  # after close: nothing more
  bar.close()
  assert len(log.getvalue().splitlines()) == 2


def test_start_offsets_count_and_rate(clock):
  log = io.StringIO()
  bar = Progress(100, "training", unit="steps", stream=log, start=40)
  assert bar.done == 40
  clock.t += 10.0
  bar.update(10)
  # 10 steps in 10 s (the 40 resumed steps are not this run's rate), 50 to go
  assert "] 50/100 1.00 steps/s ETA 50s" in log.getvalue()
  assert log.getvalue().startswith("training [############------------] 50/100")
  bar.update(bar.total - bar.done, force=True)
  bar.close()
  assert "100/100" in log.getvalue().splitlines()[-1]


def test_a_terminal_gets_the_rich_bar(clock):
  console = Console(file=io.StringIO(), force_terminal=True, width=120)
  bar = Progress(10, "training", unit="steps", stream=console, start=4)
  assert bar.tty
  for _ in range(3):
    clock.t += 2.0
    bar.update(2, extra="loss 0.25 [b]")
  bar.close()
  out = console.file.getvalue()
  assert "━" in out and "\r" in out and "\x1b[" in out  # redrawn in place
  assert "10/10" in out and "1.00 steps/s" in out and "loss 0.25 [b]" in out
  assert out.endswith("\x1b[?25h")  # the cursor is shown again
  bar.close()  # idempotent
  assert console.file.getvalue() == out


def test_a_tty_stream_gets_the_bar_and_an_unused_bar_draws_nothing(clock):
  tty = FakeTTY()
  bar = Progress(3, "predicting", unit="meshes", stream=tty)
  assert bar.tty
  bar.close()
  assert tty.getvalue() == ""
  bar = Progress(3, "predicting", unit="meshes", stream=tty)
  clock.t += 1.0
  bar.update(extra="a.obj")
  bar.close()
  assert "1/3" in tty.getvalue() and "a.obj" in tty.getvalue() and "━" in tty.getvalue()


def test_default_stream_is_stderr_at_construction(capsys):
  bar = Progress(1, "evaluating", unit="characters")
  bar.update(extra="x")
  bar.close()
  captured = capsys.readouterr()
  assert captured.out == "" and "evaluating [" in captured.err and "1/1" in captured.err
