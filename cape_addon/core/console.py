"""One console line per log record, for the add-on's and the scripts' loggers (stdlib only)."""
from __future__ import annotations

import logging
import sys


class Console(logging.StreamHandler):
    """``<prefix>: message`` (``<prefix>: <level>: message`` above info) on ``sys.stdout``, or
    ``sys.stderr`` with ``err``, as they are at each record (a test's capture, Blender's
    console), flushed at once so that a farm's log keeps the order."""

    def __init__(self, prefix: str, err: bool = False):
        super().__init__()
        self.prefix, self.err = prefix, err
        self.setFormatter(logging.Formatter("%(message)s"))

    @property
    def stream(self):
        return sys.stderr if self.err else sys.stdout

    @stream.setter
    def stream(self, _value):
        pass

    def format(self, record: logging.LogRecord) -> str:
        level = "" if record.levelno <= logging.INFO else record.levelname.lower() + ": "
        return f"{self.prefix}: {level}{super().format(record)}"
