"""Error types.  Every error a user can cause is a `JaxskelError` whose message is one line.

The CLI turns these into ``jaxskel: error: <message>`` and exit code 2; library users catch them
like any other exception.  Messages name the file (when there is one) and the problem.
"""

from __future__ import annotations

import os


class JaxskelError(Exception):
  """Base class of user-facing errors: the message is a single line that says what is wrong."""

  def __init__(self, message: str):
    super().__init__(" ".join(str(message).split()))


class InputError(JaxskelError):
  """A file or array given to jaxskel is unusable (empty, corrupt, NaN, wrong format, too big...)."""

  def __init__(self, path: str | os.PathLike | None, problem: str):
    self.path = None if path is None else os.fspath(path)
    self.problem = problem
    super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)
