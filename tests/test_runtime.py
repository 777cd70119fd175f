"""Process-level settings (`jaxskel.runtime`): XLA device count, the malloc re-execution, and
`configure_cpu` / `backend_running` telling whether jax has started a backend (in fresh
subprocesses, since the test process's backend is long started)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxskel import runtime
from jaxskel.errors import JaxskelError

ROOT = Path(__file__).resolve().parents[1]


def test_host_devices_flag(monkeypatch):
  """--host-devices rewrites XLA_FLAGS' device count (keeping other flags) and refuses once jax
  already runs with another count."""
  import jax

  n = jax.device_count()  # the backend starts here, with the suite's flags
  monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/nonexistent "
                     "--xla_force_host_platform_device_count=7")
  runtime.set_host_devices(n)
  assert os.environ["XLA_FLAGS"].split() == ["--xla_dump_to=/nonexistent",
                                             f"--xla_force_host_platform_device_count={n}"]
  with pytest.raises(JaxskelError, match="before jax starts"):
    runtime.set_host_devices(n + 1)
  with pytest.raises(JaxskelError, match="at least 1"):
    runtime.set_host_devices(0)


def test_reexec_command_conditions():
  argv = ["/usr/bin/python3", "-m", "jaxskel", "predict", "m.obj"]
  linux = dict(orig_argv=argv, platform="linux", libc="glibc", executable="/py")
  exe, got_argv, env = runtime.reexec_command(environ={"A": "1"}, **linux)
  assert (exe, got_argv, env["A"]) == ("/py", argv, "1")
  assert runtime.cpu_malloc_tuned(env)
  assert runtime.reexec_command(environ=env, **linux) is None  # already tuned: no loop
  assert runtime.reexec_command(environ={"JAXSKEL_MALLOC": "system"}, **linux) is None
  assert runtime.reexec_command(environ={}, **{**linux, "platform": "darwin"}) is None
  assert runtime.reexec_command(environ={}, **{**linux, "libc": ""}) is None  # musl and others
  assert runtime.reexec_command(environ={}, **{**linux, "orig_argv": []}) is None


PROBE = """
import json, os, sys
from jaxskel import runtime
out = {"no_jax": runtime.backend_running(), "jax_imported": "jax" in sys.modules}
import jax
out["imported"] = runtime.backend_running()
out["before"] = runtime.configure_cpu(flags=["--xla_force_host_platform_device_count=1"])
out["flags"] = os.environ.get("XLA_FLAGS", "")
out["devices_before"] = jax.config.values["jax_num_cpu_devices"]
jax.numpy.zeros(2).block_until_ready()  # the CPU backend starts
out["running"] = runtime.backend_running()
out["after"] = runtime.configure_cpu(flags=["--xla_jaxskel_other=1"])
out["flags_after"] = os.environ.get("XLA_FLAGS", "")
out["devices_after"] = jax.config.values["jax_num_cpu_devices"]
print(json.dumps(out))
"""


def test_configure_cpu_before_and_after_the_backend_starts():
  """Before any backend: the settings are applied (True); once one runs: False and nothing
  changes.  The probe leaves jax's device-count option as it found it and imports no jax."""
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
  env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
  proc = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env,
                        timeout=300, check=True)
  got = json.loads(proc.stdout.strip().splitlines()[-1])
  assert got["no_jax"] is False and got["jax_imported"] is False
  assert got["imported"] is False and got["before"] is True
  assert got["flags"].split() == ["--xla_force_host_platform_device_count=1"]
  assert got["running"] is True and got["after"] is False
  assert "--xla_jaxskel_other=1" not in got["flags_after"]
  assert got["devices_before"] == got["devices_after"] == -1
