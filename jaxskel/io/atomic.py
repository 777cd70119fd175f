"""Write files so that a failure never leaves a half-written output: temporary name, then rename.

Every output jaxskel writes goes through `atomic_path` (or `write_bytes` / `write_text`), which
also refuses, as a one-line `InputError` and before anything is written:

* an output that is the same file as one of the command's inputs (same path, a symbolic link to
  it or a hard link of it): the inputs are the ones passed as ``inputs=`` and those registered
  with `protect` / `protected_inputs` (the CLI registers every file a command reads);
* an output that names an existing folder, or whose folder cannot be created or written.

`check_output` and `check_output_dir` run the same checks up front, so a command can refuse a bad
``-o`` before any expensive work.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from typing import Iterable, Iterator, Sequence

from jaxskel.errors import InputError

_PROTECTED: list[str] = []  # input files of the running command (see `protect`)


def protect(paths: Iterable[str | os.PathLike | None]) -> None:
  """Registers input files that no output may overwrite (until `unprotect_all`)."""
  for p in paths:
    if p is None:
      continue
    p = os.fspath(p)
    if p and os.path.isfile(p) and p not in _PROTECTED:
      _PROTECTED.append(p)


def unprotect_all() -> None:
  del _PROTECTED[:]


def protected() -> tuple[str, ...]:
  return tuple(_PROTECTED)


@contextlib.contextmanager
def protected_inputs(paths: Iterable[str | os.PathLike | None]) -> Iterator[None]:
  """Within the block, outputs may not be the same file as any of `paths` (or any file
  registered later with `protect`); the registry is emptied on exit."""
  saved = list(_PROTECTED)
  protect(paths)
  try:
    yield
  finally:
    _PROTECTED[:] = saved


def _same_file(a: str, b: str) -> bool:
  try:
    return os.path.samefile(a, b)  # follows symbolic links; equal inodes catch hard links
  except OSError:
    return os.path.realpath(a) == os.path.realpath(b)


def _nearest_existing(directory: str) -> str:
  d = os.path.abspath(directory)
  while not os.path.lexists(d):
    parent = os.path.dirname(d)
    if parent == d:
      break
    d = parent
  return d


def _check_folder(path: str, directory: str, probe: bool) -> None:
  """`directory` (to hold `path`) exists or can be created, and can be written (`probe`: by
  creating and removing a temporary file in its nearest existing folder)."""
  base = _nearest_existing(directory)
  if not os.path.isdir(base):
    raise InputError(path, f"cannot write here: {base} is not a folder")
  if not os.access(base, os.W_OK | os.X_OK):
    raise InputError(path, f"cannot write here: no permission to write in {base}")
  if probe:
    try:
      fd, tmp = tempfile.mkstemp(prefix=".jaxskel-probe.", dir=base)
    except OSError as e:
      raise InputError(path, f"cannot write here ({base}): {e.strerror or e}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
      os.remove(tmp)


def check_output(path: str | os.PathLike, *, inputs: Sequence[str | os.PathLike | None] = (),
                 formats: Sequence[str] | None = None, what: str = "output",
                 probe: bool = True) -> str:
  """Refuses (one-line `InputError`) an output file that would destroy an input, names a
  folder, has an extension outside `formats` (e.g. ``(".png", ".pdf")``), or cannot be written
  where it is.  Returns the path."""
  path = os.fspath(path)
  if not path:
    raise InputError(None, f"empty {what} file name")
  if os.path.isdir(path) or path.endswith(os.sep):
    raise InputError(path, f"is a folder; give a file name for the {what}")
  if formats is not None:
    ext = os.path.splitext(path)[1].lower()
    if ext not in formats:
      raise InputError(path, f"unsupported {what} format {ext or '(none)'!r}; supported: "
                       f"{', '.join(formats)}")
  if os.path.lexists(path):
    for src in list(inputs) + list(_PROTECTED):
      if src is not None and _same_file(path, os.fspath(src)):
        same = "" if os.path.abspath(path) == os.path.abspath(os.fspath(src)) else \
            f" ({os.fspath(src)})"
        raise InputError(path, f"is an input of this command{same}; refusing to overwrite "
                         "it (choose another output name)")
  _check_folder(path, os.path.dirname(os.path.abspath(path)), probe)
  return path


def check_output_dir(path: str | os.PathLike, *, what: str = "output folder") -> str:
  """Refuses (one-line `InputError`) an output folder that exists as a file or cannot be
  created or written.  Creates nothing; returns the path."""
  path = os.fspath(path)
  if not path:
    raise InputError(None, f"empty {what} name")
  if os.path.lexists(path) and not os.path.isdir(path):
    raise InputError(path, f"exists and is not a folder (the {what})")
  _check_folder(path, path, True)
  return path


def make_output_dir(path: str | os.PathLike, *, what: str = "output folder") -> str:
  """`check_output_dir`, then creates the folder."""
  path = check_output_dir(path, what=what)
  try:
    os.makedirs(path, exist_ok=True)
  except OSError as e:
    raise InputError(path, f"cannot create the {what}: {e.strerror or e}") from None
  return path


def _ours(e: OSError, *names: str) -> bool:
  """Whether an OSError raised while writing is about the output (not about an input read in
  the same block)."""
  return e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS) or any(
      n is not None and os.path.abspath(os.fspath(n)) == os.path.abspath(str(getattr(e, a)))
      for n in names for a in ("filename", "filename2") if getattr(e, a, None) is not None)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, inputs: Sequence[str | os.PathLike | None] = ()
                ) -> Iterator[str]:
  """Yields a temporary path beside `path`; renames it onto `path` only if the block succeeds.

  The temporary file keeps `path`'s extension (some writers choose the format from it).  On any
  exception the temporary file is removed and `path` is left as it was.  `path` must not be one
  of `inputs` or of the registered inputs (`protect`), nor a folder (`check_output`).
  """
  path = check_output(path, inputs=inputs, probe=False)
  directory = os.path.dirname(os.path.abspath(path))
  base = os.path.basename(path)
  stem, ext = os.path.splitext(base)
  try:
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=f".partial{ext}", dir=directory)
  except OSError as e:
    raise InputError(path, f"cannot write: {e.strerror or e}") from None
  os.close(fd)
  try:
    yield tmp
    os.chmod(tmp, _target_mode(path))
    os.replace(tmp, path)
  except OSError as e:
    with contextlib.suppress(FileNotFoundError):
      os.remove(tmp)
    if _ours(e, tmp, path):
      raise InputError(path, f"cannot write: {e.strerror or e}") from None
    raise
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.remove(tmp)
    raise


def _target_mode(path: str) -> int:
  """An existing file's mode, else the mode a plain open() would give (0o666 less the umask)."""
  try:
    return os.stat(path).st_mode & 0o7777
  except FileNotFoundError:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_bytes(path: str | os.PathLike, data: bytes, *,
                inputs: Sequence[str | os.PathLike | None] = ()) -> None:
  with atomic_path(path, inputs=inputs) as tmp:
    with open(tmp, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())


def write_text(path: str | os.PathLike, text: str, *,
               inputs: Sequence[str | os.PathLike | None] = ()) -> None:
  write_bytes(path, text.encode("utf-8"), inputs=inputs)
