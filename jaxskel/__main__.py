"""``python -m jaxskel``: the same as the ``jaxskel`` command."""

from jaxskel.cli import entry

entry()
