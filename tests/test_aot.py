"""`jaxskel.aot`: traced programs kept on disk across processes (jax.export), with plain
`jax.jit` as the reference: the same numbers, a second process that never traces, new programs
for new shapes, static values and sources, and plain jit wherever a program cannot be kept."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxskel import aot

ROOT = Path(__file__).resolve().parents[1]

# A child process: enables the caches under $JAXSKEL_CACHE, calls an aot function and prints
# JSON: the result, and whether jax.export.export ran (tracing) in this process.
CHILD = textwrap.dedent("""
    import json, sys
    import numpy as np
    from jaxskel import runtime
    runtime.enable_compilation_cache()
    import jax, jax.numpy as jnp
    from jax import export
    from jaxskel import aot

    traced = []
    real_export = export.export
    def counting_export(*a, **k):
        traced.append(1)
        return real_export(*a, **k)
    export.export = counting_export

    @aot.jit(static_argnames=("power",))
    def poly(x, w, *, power):
        return jnp.sum(w * x ** power, axis=-1)

    n, power = int(sys.argv[1]), int(sys.argv[2])
    x = np.linspace(0.5, 2.0, 3 * n, dtype=np.float32).reshape(n, 3)
    out = np.asarray(poly(x, jnp.asarray([1.0, -2.0, 0.5], jnp.float32), power=power))
    print(json.dumps({"out": out.tolist(), "traced": len(traced),
                      "store": str(aot.store_dir())}))
""")


def _child(tmp_path, n=4, power=3, **env):
  script = tmp_path / "child.py"
  script.write_text(CHILD)
  e = {**os.environ, "JAXSKEL_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT), **env}
  e.pop("JAX_COMPILATION_CACHE_DIR", None)
  proc = subprocess.run([sys.executable, str(script), str(n), str(power)], env=e,
                        capture_output=True, text=True, timeout=120)
  assert proc.returncode == 0, proc.stderr[-2000:]
  return json.loads(proc.stdout.strip().splitlines()[-1])


def _reference(n, power):
  x = np.linspace(0.5, 2.0, 3 * n, dtype=np.float32).reshape(n, 3)
  w = jnp.asarray([1.0, -2.0, 0.5], jnp.float32)
  return np.asarray(jax.jit(lambda x, w: jnp.sum(w * x ** power, axis=-1))(x, w)).tolist()


def _programs(tmp_path):
  return sorted(p.name for p in (tmp_path / "cache" / "exported").rglob("*.bin"))


def test_second_process_reads_the_program_instead_of_tracing(tmp_path):
  first = _child(tmp_path)
  assert first["traced"] == 1 and first["out"] == _reference(4, 3)
  assert len(_programs(tmp_path)) == 1
  second = _child(tmp_path)
  assert second["traced"] == 0, "the second process traced again"
  assert second["out"] == first["out"]
  assert len(_programs(tmp_path)) == 1


def test_new_shapes_and_static_values_are_new_programs(tmp_path):
  _child(tmp_path, n=4, power=3)
  other_shape = _child(tmp_path, n=5, power=3)
  other_static = _child(tmp_path, n=4, power=2)
  assert other_shape["traced"] == 1 and other_static["traced"] == 1
  assert other_shape["out"] == _reference(5, 3) and other_static["out"] == _reference(4, 2)
  assert len(_programs(tmp_path)) == 3


def test_a_corrupt_program_is_exported_again(tmp_path):
  _child(tmp_path)
  (path,) = (tmp_path / "cache" / "exported").rglob("*.bin")
  path.write_bytes(b"not a flatbuffer")
  again = _child(tmp_path)
  assert again["traced"] == 1 and again["out"] == _reference(4, 3)
  assert path.read_bytes() != b"not a flatbuffer"


def test_switched_off_or_without_the_compilation_cache_nothing_is_kept(tmp_path):
  off = _child(tmp_path, JAXSKEL_EXPORT_CACHE="0")
  assert off["store"] == "None" and off["out"] == _reference(4, 3)
  assert _programs(tmp_path) == []


def test_store_is_keyed_by_the_package_source(tmp_path):
  got = _child(tmp_path)
  assert Path(got["store"]).name == aot.source_hash()
  assert len(aot.source_hash()) == 16


def test_the_key_holds_shapes_statics_and_tracing_options():
  def f(x, *, k):
    return x * k

  x = np.ones((2, 3), np.float32)
  base = aot.program_key(f, (x,), {"k": 2})
  assert aot.program_key(f, (x,), {"k": 2}) == base
  assert aot.program_key(f, (np.ones((3, 2), np.float32),), {"k": 2}) != base
  assert aot.program_key(f, (x.astype(np.int32),), {"k": 2}) != base
  assert aot.program_key(f, (x,), {"k": 3}) != base
  assert aot.program_key(f, (x, x), {"k": 2}) != base
  assert aot.program_key(f, (1.0,), {"k": 2}) is None  # a Python scalar: not keyed
  with jax.default_matmul_precision("highest"):
    assert aot.program_key(f, (x,), {"k": 2}) != base


def test_prune_keeps_the_newest_source_versions(tmp_path):
  versions = tmp_path / "exported"
  for i in range(6):
    d = versions / f"v{i}"
    d.mkdir(parents=True)
    os.utime(d, (1000 + i, 1000 + i))
  aot._prune(versions, 4)
  assert sorted(d.name for d in versions.iterdir()) == ["v2", "v3", "v4", "v5"]


@pytest.fixture
def store(tmp_path, monkeypatch):
  """This process keeps programs under tmp_path (as if the compilation cache were on)."""
  monkeypatch.setattr(aot, "store_dir", lambda: tmp_path / "programs")
  return tmp_path / "programs"


def test_in_process_same_numbers_as_jit_and_one_file_per_program(store):
  @aot.jit(static_argnames=("k",))
  def f(x, y, *, k):
    return jnp.tanh(x @ y) * k, jnp.cumsum(x, axis=0)

  x = np.random.default_rng(0).normal(size=(8, 5)).astype(np.float32)
  y = np.random.default_rng(1).normal(size=(5, 3)).astype(np.float32)
  got = f(x, y, k=2.0)
  want = f.jitted(x, y, k=2.0)
  for g, w in zip(got, want):
    np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
  f(x, y, k=2.0)
  assert len(list(store.glob("*.bin"))) == 1


def test_inside_another_trace_it_is_plain_jit(store):
  @aot.jit
  def f(x):
    return jnp.sin(x) * 2

  xs = np.linspace(0, 1, 12, dtype=np.float32).reshape(4, 3)
  np.testing.assert_allclose(np.asarray(jax.vmap(f)(xs)), np.sin(xs) * 2, rtol=1e-6)
  g = jax.grad(lambda x: f(x).sum())(xs)
  np.testing.assert_allclose(np.asarray(g), 2 * np.cos(xs), rtol=1e-6)
  assert list(store.glob("*.bin")) == []  # tracers: nothing to key a program by


def test_python_scalars_are_not_keyed(store):
  @aot.jit
  def f(x, s):
    return x * s

  np.testing.assert_allclose(np.asarray(f(np.ones(3, np.float32), 3.0)), [3.0, 3.0, 3.0])
  assert list(store.glob("*.bin")) == []


def test_a_program_export_refuses_runs_as_plain_jit(store):
  def host(x):
    return np.asarray(x) * 3

  @aot.jit
  def f(x):
    return jax.pure_callback(host, jax.ShapeDtypeStruct(x.shape, x.dtype), x) + 1

  np.testing.assert_array_equal(np.asarray(f(np.ones(4, np.float32))), [4.0] * 4)
  assert list(store.glob("*.bin")) == []


def test_errors_are_those_of_jit(store):
  @aot.jit
  def f(x, y):
    return x @ y

  with pytest.raises(TypeError, match="dot_general requires contracting dimensions"):
    f(np.ones((2, 3), np.float32), np.ones((4, 2), np.float32))


def test_the_feature_and_network_programs_give_the_same_prediction(tmp_path):
  """The README mesh's prediction with programs read back from disk against plain jit: the
  same joints, parents and probability maps, bit for bit."""
  script = tmp_path / "pred.py"
  script.write_text(textwrap.dedent("""
      import sys, numpy as np
      from jaxskel import runtime
      runtime.enable_compilation_cache()
      import jaxskel as jsk
      mesh = jsk.load_mesh(sys.argv[1])
      model = jsk.load_model(jsk.default_model_path())
      p = jsk.predict(mesh, model=model, welded=True)
      np.savez(sys.argv[2], joints=p.skeleton.joints, parents=p.skeleton.parents,
               jp=p.joint_prob, bp=p.bone_prob, channels=p.volume.channels)
  """))
  mesh = ROOT / "examples" / "makehuman_body.obj"
  env = {**os.environ, "JAXSKEL_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
  env.pop("JAX_COMPILATION_CACHE_DIR", None)
  outs = []
  for i, extra in enumerate(({"JAXSKEL_EXPORT_CACHE": "0"}, {}, {})):
    out = tmp_path / f"p{i}.npz"
    proc = subprocess.run([sys.executable, str(script), str(mesh), str(out)],
                          env={**env, **extra}, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    outs.append(np.load(out))
  names = {p.name.split("-")[0] for p in (tmp_path / "cache" / "exported").rglob("*.bin")}
  assert {"_encode", "_decode", "_soft_nms", "_band_chunk", "_fit_curvatures"} <= names
  for other in outs[1:]:
    for key in ("joints", "parents", "jp", "bp", "channels"):
      np.testing.assert_array_equal(other[key], outs[0][key], err_msg=key)


def test_an_unwritable_store_still_computes(tmp_path, monkeypatch):
  """A cache folder that cannot be created (its parent is a file): the program runs, nothing is
  written, no error."""
  blocker = tmp_path / "not-a-folder"
  blocker.write_text("x")
  monkeypatch.setattr(aot, "store_dir", lambda: blocker / "programs")

  @aot.jit
  def f(x):
    return x + 1

  np.testing.assert_array_equal(np.asarray(f(np.zeros(3, np.float32))), [1.0, 1.0, 1.0])
  np.testing.assert_array_equal(np.asarray(f(np.ones(3, np.float32))), [2.0, 2.0, 2.0])
  assert blocker.read_text() == "x"


def test_a_cache_root_that_is_a_file_runs_without_caches(tmp_path):
  blocker = tmp_path / "cache"
  blocker.write_text("x")
  got = _child(tmp_path)  # JAXSKEL_CACHE=tmp_path/cache: a file, not a folder
  assert got["out"] == _reference(4, 3) and got["store"] == "None"
