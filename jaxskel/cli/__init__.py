"""The ``jaxskel`` command line.

Every user error ends in one line on stderr (``jaxskel: error: FILE: problem``) and exit code 2;
outputs are written to a temporary name and renamed, so a failure never leaves a half-written
file.  Set ``JAXSKEL_DEBUG=1`` to see tracebacks.

This module holds what every command shares: the parser (assembled from the command groups'
``PARSERS``: `mesh`, `predict`, `data`, `evaluate`, `train`), the process settings made before a
command runs (`jaxskel.runtime`), the protection of its inputs, Python warnings as one line each
and the one-line error handling.  The commands only parse their arguments and call the library.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

import jaxskel
from jaxskel import runtime
from jaxskel.cli.common import (OUT_OF_MEMORY, EXIT_USAGE,  # noqa: F401  (EXIT_USAGE: public)
                                Parser, WarningLines, fail, internal_error, out_of_memory)
from jaxskel.errors import JaxskelError

# The commands in the order `jaxskel --help` lists them.
COMMANDS = ("info", "convert", "bind", "features", "show", "predict", "data", "evaluate", "train",
            "sweep", "render", "export-model", "tune")

# Commands that never start jax (no CPU or compilation-cache settings needed).
_NO_JAX = ("info", "convert", "bind")

# Commands the `jaxskel` program runs without Python's cyclic garbage collector and after which
# it ends without Python's finalisation (`_end_now`): a short process whose objects (jax's
# modules, traced programs) mostly live to its end, where the collector's full passes took 0.8
# of 10 s under load (758 young, 68 middle and 6 full collections per `jaxskel predict`).
# Reference counting still frees every array; `predict` collects between meshes.
_END_NOW = ("predict",)


def build_parser() -> argparse.ArgumentParser:
  # The command groups (and numpy, which they import) load here, after `main` re-executed the
  # process with the tuned malloc, not twice.
  from jaxskel.cli import data, evaluate, mesh, predict, train

  parser = Parser(prog="jaxskel", description=(
      "Predict and handle animation skeletons for 3D character meshes. "
      "Errors print one line and exit with code 2."))
  parser.add_argument("--version", action="version", version=f"jaxskel {jaxskel.__version__}")
  common = argparse.ArgumentParser(add_help=False)
  common.add_argument("--max-faces", type=int, default=2_000_000,
                      help="refuse meshes with more faces or vertices (default 2,000,000)")
  common.add_argument("--max-bytes", type=float, default=1024,
                      help="refuse files larger than this many MiB (default 1024)")
  sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
  sub.required = True
  adders = {**mesh.PARSERS, **predict.PARSERS, **data.PARSERS, **evaluate.PARSERS,
            **train.PARSERS}
  for name in COMMANDS:
    adders[name](sub, common)
  return parser


_INPUT_ARGS = ("mesh", "meshes", "input", "skeleton", "volume", "card", "config", "model",
               "sweep", "checkpoint", "data", "dir", "pred")


def _input_files(args) -> list[str]:
  """Every file the parsed command reads directly (for `jaxskel.io.atomic.protect`): the
  positional inputs, config files (FILE[:ARG]) and the model.json of a model folder."""
  out = []
  for name in _INPUT_ARGS:
    value = getattr(args, name, None)
    for v in value if isinstance(value, (list, tuple)) else [value]:
      if not isinstance(v, str) or not v:
        continue
      if os.path.isdir(v):
        out.append(os.path.join(v, "model.json"))
      elif os.path.isfile(v):
        out.append(v)
      elif ":" in v:
        out.append(v.rsplit(":", 1)[0].split("@")[0])
  return [p for p in out if os.path.isfile(p)]


def _primary_input(args) -> str | None:
  for name in _INPUT_ARGS:
    value = getattr(args, name, None)
    if isinstance(value, (list, tuple)):
      value = value[0] if value else None
    if isinstance(value, str) and value:
      return value
  return None


def _where(args) -> str | None:
  """The file the command was working on (`common.working_on`), else its first input."""
  if args is None:
    return None
  return getattr(args, "working_on", None) or _primary_input(args)


def main(argv: Sequence[str] | None = None) -> int:
  if argv is None:  # the `jaxskel` program itself (not a call from Python): tune malloc first
    cmd = runtime.reexec_command()
    if cmd is not None:
      try:
        os.execve(*cmd)
      except OSError:
        pass  # run with the system settings
  from jaxskel.io import atomic

  parser = build_parser()
  args = None
  caught = WarningLines()
  try:
    args, unknown = parser.parse_known_args(argv)
    if unknown and not getattr(args, "allow_unknown", False):
      parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.unknown = unknown
    args.working_on = None
    runtime.quiet_absl()
    if getattr(args, "host_devices", None):
      runtime.set_host_devices(args.host_devices)  # before jax creates its CPU client
    if args.command not in _NO_JAX:
      runtime.configure_cpu()  # before jax starts its CPU client
      runtime.enable_compilation_cache()
    if argv is None and args.command in _END_NOW:
      import gc

      gc.disable()
    with caught, atomic.protected_inputs(_input_files(args)):
      rc = int(args.run(args) or 0)
    caught.print(_where(args))
    if argv is None and args.command in _END_NOW:
      _end_now(rc)
    return rc
  except SystemExit as e:
    return int(e.code or 0) if not isinstance(e.code, str) else fail(e.code)
  except JaxskelError as e:
    return fail(str(e))
  except KeyboardInterrupt:
    print("jaxskel: interrupted", file=sys.stderr)
    return 130
  except Exception as e:  # the last line of defence: no traceback unless asked for
    # (MemoryError is an Exception too)
    if out_of_memory(e):
      where = _where(args)
      return fail(f"{where + ': ' if where else ''}{OUT_OF_MEMORY}")
    if os.environ.get("JAXSKEL_DEBUG"):
      raise
    print(f"jaxskel: {internal_error(e)}", file=sys.stderr)
    return 1


def _end_now(rc: int) -> None:
  """Ends the process with `rc` once its outputs are written: the atexit handlers run and the
  streams are flushed, but Python's finalisation (freeing every module, XLA's and LLVM's C++
  destructors) is skipped: 0.7-1.0 s after `jaxskel predict` had written its GLB (2-core CPU,
  under load).  Only the program itself (never a `main([...])` call from Python) and only after
  commands whose every file is written and closed by then."""
  import atexit

  atexit._run_exitfuncs()
  for stream in (sys.stdout, sys.stderr):
    try:
      stream.flush()
    except (OSError, ValueError):  # a closed or broken pipe: nothing more can be said
      pass
  os._exit(rc)


def entry() -> None:
  sys.exit(main())
