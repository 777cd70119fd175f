"""The package's shape, read from its source: imports run one way (a stage never imports one
above it), no import circle (function-level imports included), no file over the size limit.

The layers (BUILD_NOTES.md, "Package layout"): a module may import its own layer and those
below it.  The top-level ``jaxskel/__init__.py`` (the lazy public API) and ``__main__`` stand
above all and are not checked.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxskel"

LAYERS: dict[str, int] = {
    # 0: no computation, no jax
    "errors": 0, "config": 0, "runtime": 0, "progress": 0, "experiment": 0,
    # 1: files in and out (checkpoint: the only importer of orbax), programs kept on disk (aot)
    "io": 1, "checkpoint": 1, "aot": 1,
    # 2: geometry on arrays
    "features": 2, "symmetry": 2, "ops": 2,
    # 3: the stages
    "model": 3, "losses": 3, "targets": 3, "nms": 3, "mst": 3, "augment": 3, "binding": 3,
    "metrics": 3, "baselines": 3,
    # 4: maps → skeleton, the one copy
    "postprocess": 4,
    # 5: what uses a model or makes data
    "inference": 5, "rigging": 5, "render": 5, "plotting": 5, "examples": 5, "data": 5,
    # 6: loops over the stages
    "train": 6, "tune": 6, "sweep": 6,
    # 7: the command line
    "cli": 7,
}
MAX_LINES = 800


def _modules() -> dict[str, Path]:
  out = {}
  for path in PACKAGE.rglob("*.py"):
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
      parts = parts[:-1]
    out[".".join(parts)] = path
  return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
  """The module a dotted import name refers to (the longest known prefix)."""
  parts = name.split(".")
  while parts:
    candidate = ".".join(parts)
    if candidate in MODULES:
      return candidate
    parts.pop()
  return None


def _imports(module: str) -> set[str]:
  """Every jaxskel module `module` imports, at any depth of its source."""
  path = MODULES[module]
  tree = ast.parse(path.read_text(), filename=str(path))
  is_pkg = path.name == "__init__.py"
  out = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        anchor = module.split(".") if is_pkg else module.split(".")[:-1]
        anchor = anchor[:len(anchor) - (node.level - 1)]
        base = ".".join(anchor + ([base] if base else []))
      # `from pkg import sub` names a submodule when one exists, else an attribute of pkg.
      names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base
               for a in node.names]
    else:
      continue
    for n in names:
      if n == "jaxskel" or not n.startswith("jaxskel."):
        continue
      target = _resolve(n)
      if target and target != module:
        out.add(target)
  return out


def _layer(module: str) -> int | None:
  parts = module.split(".")
  return LAYERS.get(parts[1]) if len(parts) > 1 else None


CHECKED = sorted(m for m in MODULES if m not in ("jaxskel", "jaxskel.__main__"))
GRAPH = {m: _imports(m) for m in CHECKED}


def test_every_module_has_a_layer():
  missing = [m for m in CHECKED if _layer(m) is None]
  assert not missing, f"modules without a layer in tests/test_architecture.py: {missing}"


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
  bad = []
  for m, targets in graph.items():
    for t in targets:
      if t in ("jaxskel", "jaxskel.__main__"):
        bad.append(f"{m} → {t} (the public façade)")
      elif _layer(t) is not None and _layer(m) is not None and _layer(t) > _layer(m):
        bad.append(f"{m} (layer {_layer(m)}) → {t} (layer {_layer(t)})")
  return sorted(bad)


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
  """The strongly connected components of more than one module (Tarjan)."""
  index, low, stack, on, comps = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on.add(v)
    for w in graph.get(v, ()):
      if w not in graph:
        continue
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      comp = []
      while True:
        w = stack.pop()
        on.discard(w)
        comp.append(w)
        if w == v:
          break
      if len(comp) > 1:
        comps.append(sorted(comp))

  for v in sorted(graph):
    if v not in index:
      visit(v)
  return comps


def test_imports_run_downwards():
  bad = upward_imports(GRAPH)
  assert not bad, "imports from a lower layer to a higher one:\n" + "\n".join(bad)


def test_no_import_circle():
  assert not circles(GRAPH), f"import circles: {circles(GRAPH)}"


@pytest.mark.parametrize("module", CHECKED)
def test_file_size(module):
  lines = MODULES[module].read_text().count("\n")
  assert lines <= MAX_LINES, f"{MODULES[module]}: {lines} lines (limit {MAX_LINES})"


def test_the_checks_can_fail(tmp_path, monkeypatch):
  """A planted circle (a lazy import back) and an upward import are found."""
  a, b = "jaxskel.io.fake_a", "jaxskel.io.fake_b"
  fa, fb = tmp_path / "a.py", tmp_path / "b.py"
  fa.write_text("from jaxskel.io import fake_b\ndef f():\n  from jaxskel import inference\n")
  fb.write_text("def g():\n  import jaxskel.io.fake_a\n")
  monkeypatch.setitem(MODULES, a, fa)
  monkeypatch.setitem(MODULES, b, fb)
  graph = {a: _imports(a), b: _imports(b)}
  assert graph == {a: {b, "jaxskel.inference"}, b: {a}}
  assert circles(graph) == [[a, b]]
  assert upward_imports(graph) == [f"{a} (layer 1) → jaxskel.inference (layer 5)"]
