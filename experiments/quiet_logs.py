"""Quieter absl logs for the command lines: INFO lines of checkpointing internals hidden."""

from __future__ import annotations

import logging as py_logging

from absl import logging

_CHATTY = ("/orbax/", "/mjx/_src/io.py")  # INFO logs that drown the progress lines.


class _DropChattyInfo(py_logging.Filter):
    def filter(self, record: py_logging.LogRecord) -> bool:
        chatty = any(p in record.pathname for p in _CHATTY)
        return record.levelno >= py_logging.WARNING or not chatty


def quiet_library_logs() -> None:
    """Hides INFO logs of checkpointing internals (warnings and errors still show)."""
    handler = logging.get_absl_handler()
    if not any(isinstance(f, _DropChattyInfo) for f in handler.filters):
        handler.addFilter(_DropChattyInfo())
