"""Experiment configs: frozen dataclasses loaded from Python files, with dotted overrides.

A config file (``experiments/configs/NAME.py``) defines ``get_config(arg: str | None)`` returning
a frozen dataclass tree (usually `jaxskel.experiment.ExperimentConfig`); ``FILE:ARG`` passes ``ARG``
(e.g. ``cpu.py:runlocal``).  Sweeps are generators beside it: ``def sweep_NAME(): yield
{"optim.lr": 3e-4, ...}`` (or ``SWEEPS = {"name": fn}``).

Overrides are ``--cfg.a.b=VALUE`` (or ``a.b=VALUE``).  VALUE is parsed as a Python literal when it
is one (``3e-4``, ``True``, ``(16, 24, 36)``, ``'adam'``) and kept as a string otherwise; it must
fit the field's declared type.  An unknown key is refused with the list of valid keys.  The
overrides of one command are applied together (each dataclass is rebuilt once), so fields that
a dataclass checks against each other (``model.in_channels`` and ``data.channels``) change in
one go.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import os
import types
import typing
from typing import Any, Iterable, Iterator

from jaxskel.errors import JaxskelError


class ConfigError(JaxskelError):
  pass


def load_module(path: str) -> types.ModuleType:
  if not os.path.isfile(path):
    raise ConfigError(f"config file {path!r} not found")
  name = "jaxskel_config_" + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  try:
    spec.loader.exec_module(module)
  except Exception as e:  # a broken config file is a user error: one line
    raise ConfigError(f"{path}: cannot load the config: {type(e).__name__}: {e}") from None
  return module


def split_spec(spec: str) -> tuple[str, str | None]:
  """'path/to/cfg.py:arg' → ('path/to/cfg.py', 'arg')."""
  if ":" in spec and not os.path.isfile(spec):
    path, arg = spec.rsplit(":", 1)
    return path, arg or None
  return spec, None


def load_config(spec: str, overrides: Iterable[str] = ()) -> Any:
  path, arg = split_spec(spec)
  module = load_module(path)
  if not hasattr(module, "get_config"):
    raise ConfigError(f"{path}: defines no get_config(arg)")
  try:
    cfg = module.get_config(arg)
  except JaxskelError as e:
    raise ConfigError(f"{path}: get_config({arg!r}) failed: {e}") from None
  except Exception as e:  # e.g. TypeError: a dataclass given an unknown field
    raise ConfigError(f"{path}: get_config({arg!r}) failed: {type(e).__name__}: "
                      f"{str(e).splitlines()[0] if str(e) else ''}") from None
  if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
    raise ConfigError(f"{path}: get_config({arg!r}) returned {type(cfg).__name__}, not a "
                      "config dataclass")
  cfg = check_types(cfg, where=path)
  return apply_overrides(cfg, overrides)


def check_types(cfg: Any, *, where: str = "config", _prefix: str = "") -> Any:
  """`cfg` with every leaf field checked (and converted, e.g. int → float) against its declared
  type, as overrides are: a config file that sets ``batch_size="four"`` is a one-line
  `ConfigError` naming the file and the field, not a crash deep in training."""
  hints = typing.get_type_hints(type(cfg))
  changes = {}
  for f in dataclasses.fields(cfg):
    value = getattr(cfg, f.name)
    hint = hints.get(f.name, Any)
    key = _prefix + f.name
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
      if not isinstance(value, hint):
        raise ConfigError(f"{where}: field {key!r} is {type(value).__name__}, expected a "
                          f"{hint.__name__}")
      new = check_types(value, where=where, _prefix=key + ".")
      if new is not value:
        changes[f.name] = new
      continue
    else:
      try:
        new = _coerce(value, hint, key)
      except ConfigError:
        raise ConfigError(f"{where}: field {key!r} = {value!r}: expected "
                          f"{_type_name(hint)}") from None
    if new is not value and (type(new) is not type(value) or new != value):
      changes[f.name] = new
  if not changes:
    return cfg
  try:
    return dataclasses.replace(cfg, **changes)
  except (TypeError, ValueError) as e:
    raise ConfigError(f"{where}: {e}") from None


def load_sweep(spec: str) -> tuple[str, str | None, list[dict]]:
  """'cfg.py:SWEEP' or 'cfg.py:SWEEP@ARG' → (config path, config arg, list of override dicts).

  A sweep is a generator function ``sweep_SWEEP(arg)`` (or ``sweep_SWEEP()``) yielding dicts of
  dotted keys, or a dict ``SWEEPS`` mapping names to such functions.  The config arg defaults to
  the sweep's ``CONFIG_ARG`` attribute when it has one.
  """
  path, rest = split_spec(spec)
  if rest is None:
    raise ConfigError(f"sweep spec {spec!r}: expected FILE:SWEEP")
  name, _, arg = rest.partition("@")
  module = load_module(path)
  fn = getattr(module, f"sweep_{name}", None) or getattr(module, "SWEEPS", {}).get(name)
  if fn is None:
    names = sorted([n[6:] for n in dir(module) if n.startswith("sweep_")] +
                   list(getattr(module, "SWEEPS", {})))
    raise ConfigError(f"{path}: no sweep {name!r}; sweeps defined: {', '.join(names) or 'none'}")
  try:
    points = list(fn(arg or None) if fn.__code__.co_argcount else fn())
  except TypeError:
    points = list(fn())
  config_arg = arg or getattr(fn, "CONFIG_ARG", None) or getattr(module, "SWEEP_CONFIG_ARG",
                                                                 None)
  return path, config_arg, points


def flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
  """Dotted key → value for every leaf field of a dataclass tree."""
  out = {}
  for f in dataclasses.fields(cfg):
    value = getattr(cfg, f.name)
    key = f"{prefix}{f.name}"
    if dataclasses.is_dataclass(value):
      out.update(flatten(value, key + "."))
    else:
      out[key] = value
  return out


def to_dict(cfg: Any) -> dict:
  return dataclasses.asdict(cfg)


def from_dict(cls, data: dict):
  """Rebuilds a dataclass tree from `to_dict` output (tuples restored from lists).  Values are
  checked against the field types (`ConfigError`); unknown keys are ignored."""
  if not isinstance(data, dict):
    raise ConfigError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
  hints = typing.get_type_hints(cls)
  kwargs = {}
  for f in dataclasses.fields(cls):
    if f.name not in data:
      continue
    value, hint = data[f.name], hints[f.name]
    if dataclasses.is_dataclass(hint):
      value = from_dict(hint, value)
    else:
      try:
        value = _coerce(value, hint, f.name)
      except ConfigError:
        raise ConfigError(f"{cls.__name__}.{f.name} = {value!r}: expected "
                          f"{_type_name(hint)}") from None
    kwargs[f.name] = value
  try:
    return cls(**kwargs)
  except (TypeError, ValueError) as e:  # the dataclass's own checks
    raise ConfigError(f"{cls.__name__}: {e}") from None


def _parse_value(text: str) -> Any:
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def _coerce(value: Any, hint: Any, key: str) -> Any:
  """Checks/converts an override value against a field's type annotation."""
  origin = typing.get_origin(hint)
  args = typing.get_args(hint)
  if hint is Any:
    return value
  if origin in (typing.Union, types.UnionType):
    if value is None and type(None) in args:
      return None
    for a in args:
      if a is type(None):
        continue
      try:
        return _coerce(value, a, key)
      except ConfigError:
        continue
    raise ConfigError(f"--cfg.{key}={value!r}: expected {_type_name(hint)}")
  if origin is tuple or hint is tuple:
    if isinstance(value, (int, float, str)) and not isinstance(value, bool) and args and (
        len(args) == 2 and args[1] is Ellipsis):
      value = (value,)
    if not isinstance(value, (tuple, list)):
      raise ConfigError(f"--cfg.{key}={value!r}: expected a tuple ({_type_name(hint)})")
    if args and not (len(args) == 2 and args[1] is Ellipsis):
      if len(args) != len(value):
        raise ConfigError(f"--cfg.{key}={value!r}: expected {len(args)} values")
      return tuple(_coerce(v, a, key) for v, a in zip(value, args))
    inner = args[0] if args else Any
    return tuple(_coerce(v, inner, key) for v in value)
  if origin is typing.Literal:
    if value not in args:
      raise ConfigError(f"--cfg.{key}={value!r}: expected one of {args}")
    return value
  if hint is bool:
    if isinstance(value, bool):
      return value
    raise ConfigError(f"--cfg.{key}={value!r}: expected True or False")
  if hint is int:
    if isinstance(value, int) and not isinstance(value, bool):
      return value
    if isinstance(value, float) and value.is_integer():
      return int(value)
    raise ConfigError(f"--cfg.{key}={value!r}: expected an integer")
  if hint is float:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
      return float(value)
    raise ConfigError(f"--cfg.{key}={value!r}: expected a number")
  if hint is str:
    if isinstance(value, str):
      return value
    return str(value)
  return value


def _type_name(hint) -> str:
  return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def apply_overrides(cfg: Any, overrides: Iterable[str] | dict) -> Any:
  """Returns `cfg` with dotted overrides applied (strings 'a.b=v' / '--cfg.a.b=v', or a dict),
  all together: each dataclass on the way is rebuilt once, with every change below it, so its
  checks see the new values at once (a later override of the same key wins)."""
  items = list(overrides.items()) if isinstance(overrides, dict) else [
      _split_override(o) for o in overrides]
  try:
    return _replace(cfg, dict(items), "")
  except _UnknownKey as e:
    raise ConfigError(f"{e}; valid keys: {', '.join(sorted(valid_keys(cfg)))}") from None


class _UnknownKey(ConfigError):
  pass


def _split_override(text: str) -> tuple[str, Any]:
  t = text[2:] if text.startswith("--") else text
  t = t[4:] if t.startswith("cfg.") else t
  if "=" not in t:
    raise ConfigError(f"override {text!r}: expected --cfg.KEY=VALUE")
  key, raw = t.split("=", 1)
  return key.strip(), _parse_value(raw.strip())


def _replace(node: Any, changes: dict[str, Any], prefix: str) -> Any:
  """`node` with `changes` (dotted keys relative to it → values) applied, one
  `dataclasses.replace` per dataclass."""
  if not changes:
    return node
  fields = {f.name for f in dataclasses.fields(node)}
  leaves, sections = {}, {}
  for key, value in changes.items():
    head, _, rest = key.partition(".")
    full = prefix + key
    if head not in fields:
      raise _UnknownKey(f"unknown config key {full!r}")
    current = getattr(node, head)
    if rest:
      if not dataclasses.is_dataclass(current):
        raise _UnknownKey(f"unknown config key {full!r}: {head!r} is a value, not a section")
      sections.setdefault(head, {})[rest] = value
    elif dataclasses.is_dataclass(current):
      raise ConfigError(f"config key {full!r} is a section; set one of its fields, e.g. "
                        f"{full}.{dataclasses.fields(current)[0].name}")
    else:
      leaves[head] = value
  hints = typing.get_type_hints(type(node)) if leaves else {}
  new = {head: _coerce(value, hints[head], prefix + head) for head, value in leaves.items()}
  for head, sub in sections.items():
    new[head] = _replace(getattr(node, head), sub, f"{prefix}{head}.")
  try:
    return dataclasses.replace(node, **new)
  except (ValueError, TypeError) as e:  # a dataclass's own __post_init__ check
    named = " ".join(f"--cfg.{prefix}{k}={v!r}" for k, v in changes.items())
    raise ConfigError(f"{named}: {e}") from None


def valid_keys(cfg: Any) -> list[str]:
  return list(flatten(cfg))


