"""Traced programs kept across processes: `jit` is `jax.jit` whose traced and lowered program is
also written to disk (`jax.export`) and read back by the next process.

Why: jax's persistent compilation cache (`runtime.enable_compilation_cache`) skips XLA's compile
in a new process, but not tracing the Python function and lowering it to StableHLO, which for the
network and the feature kernels took ~1.3-1.8 s of every `jaxskel predict` (docs/LOG.md, issue
16).  A serialized `jax.export.Exported` is the lowered program itself: deserialising it and
calling it costs a few milliseconds of tracing, and its compile hits the persistent cache.

When: only where the persistent compilation cache is on (the command line turns it on; a library
user who calls `runtime.enable_compilation_cache()` gets both), the `flatbuffers` package that
`jax.export` serialises with is importable, and JAXSKEL_EXPORT_CACHE is not "0".  Otherwise, and
inside another trace (`vmap`, `grad`, an outer `jit`), a wrapped function is exactly `jax.jit`.

What a stored program is keyed by: the function's module and name, every source file of the
package (any edit makes new programs), jax's and jaxlib's versions, the backend, the jax options
that change tracing (`TRACE_OPTIONS`: x64, the default matmul precision, ...),
the static arguments' values and the other arguments' tree, shapes and dtypes.  A file that does
not read back is exported again; a function `jax.export` cannot export runs as plain `jax.jit`.
Files go to ``$JAXSKEL_CACHE/exported/<source hash>/`` (default ``~/.cache/jaxskel``), written
atomically; only the newest `KEEP_VERSIONS` source hashes are kept.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import numpy as np

from jaxskel import runtime

KEEP_VERSIONS = 4  # source versions (checkouts, edits) whose programs stay on disk
# jax options that change what a function traces to: part of every program's key.
TRACE_OPTIONS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
                 "jax_default_prng_impl", "jax_threefry_partitionable",
                 "jax_numpy_rank_promotion")


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
  """sha256 (16 hex digits) of every ``.py`` file of the installed package, path and bytes."""
  root = Path(__file__).resolve().parent
  h = hashlib.sha256()
  for p in sorted(root.rglob("*.py")):
    h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
  return h.hexdigest()[:16]


def store_dir() -> Path | None:
  """Where this process keeps exported programs, or None when it keeps none (see the module's
  docstring for when)."""
  if os.environ.get("JAXSKEL_EXPORT_CACHE", "1") == "0":
    return None
  if not jax.config.jax_compilation_cache_dir:
    return None
  try:
    import flatbuffers  # noqa: F401  (jax.export's serialisation)
  except ImportError:
    return None
  return Path(runtime.cache_base()) / "exported" / source_hash()


def _prune(versions: Path, keep: int) -> None:
  """Removes all but the `keep` most recently written source-version folders."""
  try:
    dirs = sorted((d for d in versions.iterdir() if d.is_dir()),
                  key=lambda d: d.stat().st_mtime, reverse=True)
  except OSError:
    return
  for d in dirs[keep:]:
    shutil.rmtree(d, ignore_errors=True)


def _leaf_spec(x) -> tuple | None:
  """(shape, dtype name) of an array argument; None for anything else (a Python scalar's
  weak type, for one, is not what an exported program fixes)."""
  if isinstance(x, (np.ndarray, np.generic, jax.Array)) and not isinstance(x, jax.core.Tracer):
    return tuple(x.shape), str(x.dtype)
  return None


def program_key(fun: Callable, args: Sequence[Any], static: dict) -> str | None:
  """The stored program's file name for calling `fun` on `args` with static keywords `static`,
  or None when an argument is not a concrete array (then no program is stored)."""
  leaves, tree = jax.tree.flatten(tuple(args))
  specs = [_leaf_spec(x) for x in leaves]
  if any(s is None for s in specs):
    return None
  import jaxlib

  options = [str(getattr(jax.config, name, None)) for name in TRACE_OPTIONS]
  parts = (f"{fun.__module__}.{fun.__qualname__}", jax.__version__,
           getattr(jaxlib, "__version__", "?"), jax.default_backend(), *options,
           repr(sorted(static.items())), str(tree), repr(specs))
  digest = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:24]
  return f"{fun.__name__}-{digest}.bin"


def _write_atomic(path: Path, data: bytes) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
  try:
    with os.fdopen(fd, "wb") as f:
      f.write(data)
    os.replace(tmp, path)
  except BaseException:
    try:
      os.unlink(tmp)
    except OSError:
      pass
    raise


def _load(path: Path):
  from jax import export

  try:
    return export.deserialize(bytearray(path.read_bytes()))
  except FileNotFoundError:
    return None
  except Exception:  # a truncated or foreign file: export the program again
    try:
      path.unlink()
    except OSError:
      pass
    return None


def jit(fun: Callable | None = None, *, static_argnames: Sequence[str] = ()):
  """`jax.jit(fun, static_argnames=...)` whose lowered programs persist across processes (see the
  module's docstring).  Positional arguments must be the traced ones; static arguments are
  keywords.  Usable as ``@aot.jit`` or ``@aot.jit(static_argnames=("n",))``."""
  if fun is None:
    return functools.partial(jit, static_argnames=static_argnames)
  jitted = jax.jit(fun, static_argnames=tuple(static_argnames))
  programs: dict[tuple, Callable] = {}  # this process's calls: (dir, key) → callable

  @functools.wraps(fun)
  def call(*args, **static):
    store = store_dir()
    key = program_key(fun, args, static) if store is not None else None
    if key is None:
      return jitted(*args, **static)
    slot = (store, key)
    compiled = programs.get(slot)
    if compiled is None:
      compiled = programs[slot] = _program(jitted, store, key, args, static)
    return compiled(*args)

  call.jitted = jitted
  return call


def _program(jitted, store: Path, key: str, args, static) -> Callable:
  """The callable for one program: read from `store`, else exported there now; plain `jitted`
  where `jax.export` cannot export it."""
  path = store / key
  exported = _load(path)
  if exported is None:
    from jax import export

    try:
      exported = export.export(jitted)(*args, **static)
      data = exported.serialize()
    except Exception:
      # Not exportable (a host callback, say), or the arguments are wrong: plain jit, which
      # raises the same error as without this cache if there is one.
      return functools.partial(jitted, **static)
    try:
      _write_atomic(path, bytes(data))
      _prune(store.parent, KEEP_VERSIONS)
    except OSError:
      pass  # a read-only or full cache: this process still uses the program
  return jax.jit(exported.call)
