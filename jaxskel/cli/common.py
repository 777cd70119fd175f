"""What every command of the ``jaxskel`` command line shares: the one-line error convention,
output checks made before any work, mesh loading with the command's limits, warnings of one
category turned into ``jaxskel: warning:`` lines, and small argument parsers."""

from __future__ import annotations

import argparse
import os
import sys

from jaxskel.errors import InputError, JaxskelError

EXIT_USAGE = 2

IMAGE_FORMATS = (".png", ".jpg", ".jpeg", ".pdf", ".svg")
MESH_OUTPUT_FORMATS = (".obj", ".off", ".ply", ".stl")


def fail(message: str) -> int:
  """Prints ``jaxskel: error: MESSAGE`` as one line on stderr; returns the exit code (2)."""
  print(f"jaxskel: error: {' '.join(str(message).split())}", file=sys.stderr)
  return EXIT_USAGE


class Parser(argparse.ArgumentParser):
  """argparse, but usage errors follow the same one-line convention and exit code."""

  def error(self, message):  # noqa: D401 - argparse API
    self.print_usage(sys.stderr)
    raise SystemExit(fail(f"{self.prog}: {message}"))


def working_on(args, path: str | None) -> None:
  """Records the file the command is working on (named by an out-of-memory line and by the
  warnings printed at the end)."""
  args.working_on = path


def check_out(path: str, formats=None, what: str = "output") -> str:
  """Refuses a bad output file before any work: an input of the command, a folder, an unknown
  extension, an unwritable place (`jaxskel.io.atomic.check_output`)."""
  from jaxskel.io import atomic

  return atomic.check_output(path, formats=formats, what=what)


def distinct_outputs(*paths: str | None) -> None:
  """Refuses two outputs of one command that are the same file."""
  given = [p for p in paths if p]
  for i, a in enumerate(given):
    for b in given[:i]:
      if os.path.abspath(a) == os.path.abspath(b) or (
          os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)):
        raise InputError(a, "given as two different outputs of this command")


def load_cfg(args):
  """The `LoadConfig` of the command's --max-faces and --max-bytes."""
  from jaxskel.io.meshes import LoadConfig

  return LoadConfig(max_faces=args.max_faces, max_vertices=args.max_faces,
                    max_bytes=int(args.max_bytes * 2**20))


def load_mesh(path: str, args):
  """`jaxskel.io.meshes.load_mesh` with the command's limits, refusing coordinates whose span
  overflows (1e308 and -1e308 in one mesh) as one line instead of numpy warnings."""
  import numpy as np

  from jaxskel.io import meshes

  with np.errstate(over="ignore", invalid="ignore"):
    mesh = meshes.load_mesh(path, cfg=load_cfg(args))
    span = np.ptp(mesh.vertices, axis=0) if len(mesh.vertices) else np.zeros(3)
  if not np.all(np.isfinite(span)):
    raise InputError(path, "the vertex coordinates span more than the floating-point range")
  return mesh


def warning_text(message, category) -> str:
  """A warning as the one line the command prints: whitespace folded, numpy's "encountered"
  warnings said as a numerical problem, foreign categories named."""
  text = " ".join(str(message).split())
  if issubclass(category, RuntimeWarning) and "encountered" in text:
    return f"numerical problem: {text} (extreme or degenerate input values)"
  if not (category.__module__ or "").startswith("jaxskel"):
    return f"{category.__name__}: {text}"
  return text


class WarningLines:
  """Collects Python warnings during a command (or one mesh of a batch) instead of letting Python
  print them with file names and source lines: each distinct one becomes a single line
  (`warning_text`, "(N times)" when repeated).  The filters stay as they are (libraries' own
  too), except that the `always` categories show every time."""

  def __init__(self, always: tuple = ()):
    self.always = always
    self.seen: dict[tuple[str, str], int] = {}

  def __enter__(self):
    import warnings

    self._ctx = warnings.catch_warnings()
    self._ctx.__enter__()
    for category in self.always:
      warnings.simplefilter("always", category)
    warnings.showwarning = self._show
    return self

  def _show(self, message, category, filename, lineno, file=None, line=None):
    key = (category.__name__, warning_text(message, category))
    self.seen[key] = self.seen.get(key, 0) + 1

  def __exit__(self, *exc):
    self._ctx.__exit__(*exc)
    return False

  def lines(self) -> list[str]:
    return [text + (f" ({n} times)" if n > 1 else "") for (_, text), n in self.seen.items()]

  def print(self, where: str | None) -> None:
    """Each line as ``jaxskel: warning: WHERE: ...`` on stderr."""
    prefix = f"{where}: " if where else ""
    for text in self.lines():
      print(f"jaxskel: warning: {prefix}{text}", file=sys.stderr)


def out_of_memory(e: BaseException) -> bool:
  """A MemoryError, or XLA running out of memory."""
  return isinstance(e, MemoryError) or (
      type(e).__name__ in ("XlaRuntimeError", "JaxRuntimeError") and "RESOURCE_EXHAUSTED" in
      str(e))


OUT_OF_MEMORY = ("out of memory (try a lower --resolution, a smaller mesh or a smaller "
                 "--max-faces)")


def internal_error(e: BaseException) -> str:
  """The one line an unexpected exception becomes (no traceback unless JAXSKEL_DEBUG is set)."""
  first = str(e).splitlines()[0] if str(e) else ""
  return (f"internal error: {type(e).__name__}: {first} "
          "(set JAXSKEL_DEBUG=1 for the traceback; please report it)")


def warn_as_lines(fn, category, prefix: str = "", *, keep_others: bool = False):
  """Runs fn() turning warnings of `category` into 'jaxskel: warning: PREFIXmessage' lines,
  printed when fn() returns.  Other warnings are dropped, or with `keep_others` passed on as
  they come (to the command's collector, which prints them at its end)."""
  import warnings

  with warnings.catch_warnings(record=not keep_others) as caught:
    warnings.simplefilter("always", category)
    if keep_others:
      caught, outer = [], warnings.showwarning

      def show(message, cat, filename, lineno, file=None, line=None):
        if issubclass(cat, category):
          caught.append(warnings.WarningMessage(message, cat, filename, lineno, file, line))
        else:
          outer(message, cat, filename, lineno, file, line)

      warnings.showwarning = show
    out = fn()
  for w in caught:
    if issubclass(w.category, category):
      print(f"jaxskel: warning: {prefix}{w.message}", file=sys.stderr)
  return out


def warn_features(fn, prefix: str = "", *, keep_others: bool = False):
  """`warn_as_lines` for `jaxskel.features.FeatureWarning`."""
  from jaxskel.features import FeatureWarning

  return warn_as_lines(fn, FeatureWarning, prefix, keep_others=keep_others)


def overrides(args) -> list[str]:
  """The command's ``--cfg.KEY=VALUE`` config overrides; any other unknown argument is refused."""
  bad = [a for a in args.unknown if not a.startswith("--cfg.")]
  if bad:
    raise JaxskelError(f"unrecognized arguments: {' '.join(bad)} (config overrides look like "
                       "--cfg.optim.lr=3e-4)")
  return list(args.unknown)


def floats(text: str) -> tuple[float, ...]:
  """argparse type: comma-separated numbers."""
  try:
    return tuple(float(v) for v in text.split(",") if v.strip())
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")


def model_path(value: str | None, *, command: str, unwritten: str = "") -> str:
  """`--checkpoint` as every command takes it: a workdir or model folder, or None / "default"
  for the shipped model (a one-line error where this installation ships none; `unwritten`
  says what the command therefore did not write)."""
  from jaxskel import inference

  if value is not None and value != "default":
    return value
  path = inference.default_model_path()
  if path is None:
    raise JaxskelError(f"{command}: no model: this installation has no default model "
                       f"(jaxskel/assets/default_model is missing){unwritten}; pass --checkpoint "
                       "WORKDIR to use a model you trained with `jaxskel train`")
  return path


def bools(text: str) -> tuple[bool, ...]:
  """argparse type: comma-separated on/off values (0/1, no/yes, false/true, off/on)."""
  table = {"0": False, "no": False, "false": False, "off": False,
           "1": True, "yes": True, "true": True, "on": True}
  try:
    return tuple(table[v.strip().lower()] for v in text.split(",") if v.strip())
  except KeyError:
    raise argparse.ArgumentTypeError(f"expected comma-separated 0/1 (or no/yes), got {text!r}"
                                     ) from None


def control(text: str) -> float | str:
  """argparse type: a granularity, a number or ``auto`` (the library checks the range)."""
  if text.strip().lower() == "auto":
    return "auto"
  try:
    return float(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected a number in [0, 1] or 'auto', got {text!r}")


def controls(text: str) -> tuple[float | str, ...]:
  """argparse type: comma-separated granularities (numbers or ``auto``)."""
  return tuple(control(v) for v in text.split(",") if v.strip())


def fractions(text: str) -> tuple[float, float, float]:
  """argparse type: three non-negative fractions TRAIN,VAL,TEST with a positive sum."""
  try:
    parts = tuple(float(x) for x in text.split(","))
  except ValueError:
    parts = ()
  if len(parts) != 3 or any(not (p >= 0) for p in parts) or sum(parts) <= 0:
    raise argparse.ArgumentTypeError(f"{text!r}: expected three fractions TRAIN,VAL,TEST")
  return parts
