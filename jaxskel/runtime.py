"""Process-level settings, in one place: XLA flags, glibc malloc tunables (and re-executing the
process to apply them), host device count, jax's persistent compilation cache, absl's logging.

No jax import at module level: the `jaxskel` command consults these before jax starts (XLA reads
XLA_FLAGS once, when its first backend starts; glibc reads GLIBC_TUNABLES only when a process
starts).  BUILD_NOTES.md, "CPU speed of the hourglass", records what each setting that was tried
gained.
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

from jaxskel.errors import JaxskelError

# The one place where jaxskel sets XLA CPU options (see BUILD_NOTES.md, "CPU speed", for what
# each flag that was tried gained).  Only flags that measurably helped are listed.
CPU_XLA_FLAGS: tuple[str, ...] = ()


def configure_cpu(flags: Sequence[str] | None = None) -> bool:
  """Process settings for jax on the CPU; call it before the first jax computation (the CLI and
  the benchmarks do, a notebook can).

  1. Adds `flags` (default `CPU_XLA_FLAGS`) to the XLA_FLAGS environment variable unless it
     already names them (XLA reads XLA_FLAGS once, when the first backend starts; a flag the
     user set wins).
  2. When this process runs with the tuned malloc (`cpu_malloc_tuned`), turns off the CPU
     client's asynchronous dispatch (`CPU_SYNC_DISPATCH`), unless JAXSKEL_ASYNC_DISPATCH=1.
  Returns False (and changes nothing) when a backend is already running.
  """
  flags = CPU_XLA_FLAGS if flags is None else tuple(flags)
  if backend_running():
    return False
  current = os.environ.get("XLA_FLAGS", "")
  extra = _missing(current.split(), flags)
  if extra:
    os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
  if CPU_SYNC_DISPATCH and cpu_malloc_tuned() and os.environ.get("JAXSKEL_ASYNC_DISPATCH") != "1":
    import jax
    jax.config.update("jax_cpu_enable_async_dispatch", False)
  return True


# Run each jitted call on the thread that makes it (jax's `jax_cpu_enable_async_dispatch`
# off).  Why: XLA allocates an execution's buffers on the thread that runs it.  With async
# dispatch that is a worker thread, and with `arena_max=2` (below) a worker thread may get the
# second malloc arena, whose heaps hold at most 64 MB: glibc serves larger blocks from it with
# mmap whatever `mmap_max` says, and unmaps them on free.  Which arena the worker got changed
# between builds of the same network: one 88³ training step took 2.28 million page faults and
# 19–25 s of system time (22–25 s a step against 8.8 s), the same step dispatched from the
# main thread (main arena, never unmapped) 0 faults and 9.3 s.  jaxskel's callers block on
# every step's result anyway (training logs each step's loss).
CPU_SYNC_DISPATCH = True


# glibc malloc settings for CPU runs (the other half of the "one place"; BUILD_NOTES.md, "CPU
# speed").  XLA's CPU runtime mallocs every buffer of an execution and frees it at the end;
# glibc serves blocks this large with fresh mmaps, so every call page-faults its whole working
# set again: 2.3 million faults (9 GB) per 88³ training step, ~0.1 million per forward.  No
# mmap and no trimming keep the pages mapped (the process's RSS then stays at its peak); two
# arenas, because a thread arena serves what it cannot fit with mmap anyway (2 arenas: 0.23
# million faults per 88³ step in session 4, 0 with `CPU_SYNC_DISPATCH`; unlimited: no change),
# while a single one made the cpu preset's training step 20 % slower (contention).  glibc reads
# them only when a process starts:
# `cpu_process_env` is the environment to start one with; the `jaxskel` command re-executes
# itself with it (JAXSKEL_MALLOC=system to opt out), and benchmarks start their workers with it.
CPU_GLIBC_TUNABLES: tuple[str, ...] = (
    "glibc.malloc.arena_max=2",
    "glibc.malloc.mmap_max=0",
    "glibc.malloc.trim_threshold=1000000000000",
)


def backend_running() -> bool:
  """Whether jax has started a backend in this process (after which XLA_FLAGS, the device count
  and the CPU client's settings no longer change anything).

  Public API only: jax refuses to change ``jax_num_cpu_devices`` once a backend runs (its
  validator raises RuntimeError), so this sets it to another value and back; before any backend
  the round trip changes nothing.  Without jax imported no backend can be running; a jax
  without that option counts as not running (the settings are then applied, as before)."""
  if "jax" not in sys.modules:
    return False
  import jax

  name = "jax_num_cpu_devices"
  try:
    current = jax.config.values[name]
  except (AttributeError, KeyError):
    return False
  try:
    jax.config.update(name, current + 1)
  except RuntimeError:
    return True
  jax.config.update(name, current)
  return False


def _missing(current: Sequence[str], wanted: Sequence[str]) -> list[str]:
  """The `NAME=value` settings of `wanted` whose NAME `current` does not set (the user's wins)."""
  names = {c.split("=")[0] for c in current}
  return [w for w in wanted if w.split("=")[0] not in names]


def _tunables(env) -> list[str]:
  return [t for t in env.get("GLIBC_TUNABLES", "").split(":") if t]


def cpu_process_env(env=None) -> dict:
  """A copy of `env` (default os.environ) whose GLIBC_TUNABLES also holds `CPU_GLIBC_TUNABLES`;
  a tunable the environment already sets keeps its value."""
  env = dict(os.environ if env is None else env)
  current = _tunables(env)
  extra = _missing(current, CPU_GLIBC_TUNABLES)
  if extra:
    env["GLIBC_TUNABLES"] = ":".join(current + extra)
  return env


def cpu_malloc_tuned(env=None) -> bool:
  """Whether `env` (default os.environ, which a process inherits at its start) sets every
  tunable of `CPU_GLIBC_TUNABLES` (to any value)."""
  return not _missing(_tunables(os.environ if env is None else env), CPU_GLIBC_TUNABLES)


def reexec_command(environ=None, orig_argv=None, executable=None, platform=None, libc=None):
  """(executable, argv, env) to re-execute this `jaxskel` process with the glibc malloc settings
  of `CPU_GLIBC_TUNABLES` (they only take effect at process start), or None when they are
  already set, JAXSKEL_MALLOC=system opts out, or this is not Linux with glibc."""
  import platform as _platform

  environ = os.environ if environ is None else environ
  orig_argv = getattr(sys, "orig_argv", None) if orig_argv is None else orig_argv
  platform = sys.platform if platform is None else platform
  libc = _platform.libc_ver()[0] if libc is None else libc
  if (platform != "linux" or libc != "glibc" or not orig_argv
      or environ.get("JAXSKEL_MALLOC", "tuned") == "system" or cpu_malloc_tuned(environ)):
    return None
  return (executable or sys.executable), list(orig_argv), cpu_process_env(environ)


def set_host_devices(n: int) -> None:
  """Split the CPU into `n` XLA devices (data parallel over them).  Since the convolutions use
  both cores of one device (YNNPACK), 2 devices on 2 cores are slower: the cpu preset's step at
  0.69x of one device's (BUILD_NOTES.md, session 10; the first shipped run, with another
  formulation, trained 1.1-1.3x faster on 2).  Must run before jax initialises its backend."""
  if n < 1:
    raise JaxskelError(f"--host-devices {n}: must be at least 1")
  flag = f"--xla_force_host_platform_device_count={n}"
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
           if not f.startswith("--xla_force_host_platform_device_count")]
  os.environ["XLA_FLAGS"] = " ".join(flags + [flag])
  if "jax" in sys.modules:
    import jax

    if jax.device_count() != n and jax.devices()[0].platform == "cpu":
      raise JaxskelError("--host-devices must be given before jax starts (use the CLI, or set "
                         f"XLA_FLAGS={flag})")


def cache_base() -> str:
  """jaxskel's cache folder: ``$JAXSKEL_CACHE``, default ``~/.cache/jaxskel`` (compiled XLA
  programs in ``jax/``, exported traced ones in ``exported/``, `jaxskel.aot`)."""
  return os.environ.get("JAXSKEL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache",
                                                         "jaxskel")


def enable_compilation_cache() -> None:
  """XLA programs (the feature kernels, the network) are compiled once per machine, not once per
  process: a persistent cache under ``$JAXSKEL_CACHE/jax`` (default ``~/.cache/jaxskel/jax``),
  unless JAX_COMPILATION_CACHE_DIR names one."""
  import jax

  if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    return
  base = cache_base()
  try:
    os.makedirs(os.path.join(base, "jax"), exist_ok=True)
  except OSError:
    return  # a read-only home: run without the cache
  for key, value in zip(_CACHE_OPTIONS, (os.path.join(base, "jax"), 0, 0)):
    jax.config.update(key, value)


# The jax options `enable_compilation_cache` sets (and what a worker process must inherit).
_CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                  "jax_persistent_cache_min_entry_size_bytes")


def compilation_cache_settings() -> dict:
  """This process's persistent-cache options if it has a cache ({} otherwise), to hand to a
  spawned worker (`apply_jax_settings`): a worker starts with jax's defaults, so without them
  every worker of every build compiled its programs again.  No jax import: a process without
  jax has no cache to hand on."""
  jax = sys.modules.get("jax")
  if jax is None or not jax.config.jax_compilation_cache_dir:
    return {}
  return {k: getattr(jax.config, k) for k in _CACHE_OPTIONS}


def apply_jax_settings(settings: dict) -> None:
  """`jax.config.update` of each option of `settings` (from `compilation_cache_settings`)."""
  if settings:
    import jax

    for key, value in settings.items():
      jax.config.update(key, value)


def quiet_absl() -> None:
  """absl (orbax's logging) prints nothing below ERROR on stderr, for the whole process."""
  import logging

  logging.getLogger("absl").setLevel(logging.ERROR)
  try:
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.ERROR)
    absl_logging.set_stderrthreshold("error")
  except ImportError:
    pass
