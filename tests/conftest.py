"""Shared fixtures.  Real-data tests read ../shared (beside the checkout) and skip, with a reason,
only when that folder is absent."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(os.environ.get("JAXSKEL_SHARED", Path(__file__).resolve().parents[2] / "shared"))
REAL_DEV = SHARED / "data" / "real-dev"
REAL_DEV_NAMES = sorted(p.stem for p in (REAL_DEV / "originals").glob("*.glb")) if (
    REAL_DEV / "originals").is_dir() else []


@pytest.fixture
def real_dev() -> Path:
  if not (REAL_DEV / "originals").is_dir():
    pytest.skip(f"real-dev data not found at {REAL_DEV} (the ../shared folder is absent)")
  return REAL_DEV


def real_dev_params():
  """Parametrisation over the real-dev characters; one skipping case when the data is absent."""
  return REAL_DEV_NAMES or ["<real-dev absent>"]


TRAIN_ARTIST = SHARED / "data" / "train-artist"


def _train_artist_table() -> dict[str, str]:
  """name -> original (path under originals/), from the README's "Characters" table."""
  import re

  readme = TRAIN_ARTIST / "README.md"
  if not readme.is_file():
    return {}
  rows = {}
  for line in readme.read_text(encoding="utf-8").splitlines():
    m = re.match(r"\| \d+ \| (\S+) \|.*`([^`]+\.(?:glb|gltf))`", line)
    if m:
      rows[m.group(1)] = m.group(2)
  return rows


TRAIN_ARTIST_ORIGINALS = _train_artist_table()


@pytest.fixture
def train_artist() -> Path:
  if not (TRAIN_ARTIST / "originals").is_dir() or not TRAIN_ARTIST_ORIGINALS:
    pytest.skip(f"train-artist data not found at {TRAIN_ARTIST} (the ../shared folder is absent)")
  return TRAIN_ARTIST


@pytest.fixture
def train_artist_or_none() -> Path | None:
  """The train-artist folder, or None where ../shared is absent (tests that use it when it is
  there and run on generated data alone otherwise)."""
  return TRAIN_ARTIST if (TRAIN_ARTIST / "converted").is_dir() else None


def train_artist_params():
  """Parametrisation over the train-artist characters; one skipping case when the data is absent."""
  return sorted(TRAIN_ARTIST_ORIGINALS) or ["<train-artist absent>"]


@pytest.fixture
def rng() -> np.random.Generator:
  return np.random.default_rng(0)


# Compile each distinct XLA program once per machine: the training tests start several
# processes that jit the same train step (a persistent cache, not a behaviour change).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path.home() / ".cache" / "jaxskel" / "jax-test-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
