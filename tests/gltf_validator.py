"""The Khronos glTF validator, for tests: ``validate(path_or_bytes) -> report dict``.

On first use the npm package ``gltf-validator`` is installed into a cache folder
(``$JAXSKEL_NODE_CACHE``, default ``~/.cache/jaxskel/node``) with
``npm install --no-audit --no-fund --prefix DIR gltf-validator`` and reused afterwards;
``tests/validate_gltf.mjs`` runs it with node.  When ``node`` or ``npm`` is not on PATH the
helpers call ``pytest.skip`` with the reason; any other failure (npm cannot install, node
crashes) is an error, not a skip.

Use from a test module::

    from tests.gltf_validator import validate, assert_valid, gltf_validator  # noqa: F401

    def test_something(gltf_validator, tmp_path):        # the fixture skips without node/npm
      report = gltf_validator(path)                      # == validate(path)
      assert_valid(report)                               # 0 errors and 0 warnings

A report is the validator's JSON: ``report["issues"]`` has ``numErrors``, ``numWarnings``,
``numInfos``, ``numHints`` and ``messages`` (``code``, ``message``, ``severity`` 0 error,
1 warning, 2 info, 3 hint, ``pointer``).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Iterable, Sequence

import pytest

SCRIPT = Path(__file__).resolve().parent / "validate_gltf.mjs"
PACKAGE = "gltf-validator"
SEVERITY = {0: "error", 1: "warning", 2: "info", 3: "hint"}


def node_cache_dir() -> Path:
  return Path(os.environ.get("JAXSKEL_NODE_CACHE",
                             Path.home() / ".cache" / "jaxskel" / "node")).expanduser()


def require_node() -> tuple[str, str]:
  """Paths of node and npm; `pytest.skip` (with the reason) when either is not on PATH."""
  node, npm = shutil.which("node"), shutil.which("npm")
  missing = [name for name, found in (("node", node), ("npm", npm)) if not found]
  if missing:
    pytest.skip(f"the Khronos glTF validator needs Node.js: {' and '.join(missing)} "
                f"not found on PATH")
  return node, npm


@contextlib.contextmanager
def _lock(directory: Path):
  """An exclusive lock on DIR/.install.lock, so parallel test runs do not install twice."""
  directory.mkdir(parents=True, exist_ok=True)
  with open(directory / ".install.lock", "w") as f:
    try:
      import fcntl

      fcntl.flock(f, fcntl.LOCK_EX)
    except ImportError:  # not POSIX: no lock
      pass
    yield


def ensure_validator() -> Path:
  """The npm prefix holding gltf-validator, installing it there on first use."""
  _, npm = require_node()
  prefix = node_cache_dir()
  marker = prefix / "node_modules" / PACKAGE / "package.json"
  if marker.is_file():
    return prefix
  with _lock(prefix):
    if not marker.is_file():
      proc = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--prefix", str(prefix),
                             PACKAGE], capture_output=True, text=True, timeout=600)
      if proc.returncode != 0 or not marker.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise RuntimeError(f"npm could not install {PACKAGE} into {prefix} (exit "
                           f"{proc.returncode}): {' | '.join(tail)}")
  return prefix


def validate_many(items: Sequence[str | os.PathLike | bytes]) -> list[dict]:
  """Reports for several assets with one node process (paths, or bytes of a GLB/glTF).

  Bytes go through stdin, so at most one item may be bytes.
  """
  node, _ = require_node()
  prefix = ensure_validator()
  args, stdin = [], None
  for item in items:
    if isinstance(item, (bytes, bytearray, memoryview)):
      if stdin is not None:
        raise ValueError("validate_many takes at most one bytes item (it is sent on stdin)")
      stdin = bytes(item)
      args.append("-")
    else:
      args.append(os.fspath(item))
  if not args:
    return []
  proc = subprocess.run([node, str(SCRIPT), "--modules", str(prefix), *args], input=stdin,
                        capture_output=True, timeout=600)
  if proc.returncode != 0:
    raise RuntimeError(f"{SCRIPT.name} failed (exit {proc.returncode}): "
                       f"{proc.stderr.decode(errors='replace').strip()}")
  reports = json.loads(proc.stdout)
  assert len(reports) == len(args)
  return reports


def validate(path_or_bytes: str | os.PathLike | bytes) -> dict:
  """The Khronos validator's report for one glTF/GLB file (a path, or its bytes)."""
  return validate_many([path_or_bytes])[0]


def messages(report: dict, max_severity: int = 3) -> list[dict]:
  """The report's messages with severity ≤ `max_severity` (0 errors, 1 +warnings, ...)."""
  return [m for m in report.get("issues", {}).get("messages", [])
          if m.get("severity", 0) <= max_severity]


def describe(report: dict, max_severity: int = 3, limit: int = 20) -> str:
  """One line per message, for assertion failures."""
  lines = [f"{SEVERITY.get(m.get('severity'), '?')} {m.get('code')} at {m.get('pointer', '')}: "
           f"{m.get('message')}" for m in messages(report, max_severity)]
  more = f"\n... and {len(lines) - limit} more" if len(lines) > limit else ""
  return "\n".join(lines[:limit]) + more


def assert_valid(report: dict, *, allow_warnings: bool = False,
                 allowed: Iterable[str] = ()) -> None:
  """Asserts 0 errors (and, unless `allow_warnings`, 0 warnings), ignoring codes in `allowed`."""
  allowed = set(allowed)
  worst = 0 if allow_warnings else 1
  bad = [m for m in messages(report, worst) if m.get("code") not in allowed]
  assert not bad, f"glTF validator on {report.get('uri')}:\n" + describe(
      {"issues": {"messages": bad}})


@pytest.fixture
def gltf_validator():
  """The `validate` function; skips the test when node/npm are not on PATH."""
  require_node()
  ensure_validator()
  return validate
