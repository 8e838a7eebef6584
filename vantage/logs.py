"""Logging for the command line: the standard library's ``logging`` to stderr, set up once
by :func:`configure` (``vantage --log-level``).

Friendly to journald: on a terminal each line starts with a short time; otherwise
(systemd, a pipe, a file) it does not, since journald stamps every line itself; when
stderr is the journal's own stream (``JOURNAL_STREAM``, set by systemd) each line also
starts with its syslog priority (``<4>`` for a warning), so ``journalctl -p warning``
works. Never colours.
"""

from __future__ import annotations

import logging
import os
import sys

__all__ = ["LEVELS", "configure", "unconfigure", "version"]

LEVELS = ("debug", "info", "warning", "error")

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class _JournalFormatter(logging.Formatter):
    def format(self, record) -> str:
        prio = _PRIORITY.get(record.levelno, 6)
        return "\n".join(f"<{prio}>{line}" for line in super().format(record).splitlines())


def _is_journal_stream(stream) -> bool:
    """stderr is the journal stream systemd connected (``JOURNAL_STREAM=DEV:INODE``)."""
    dev, sep, ino = os.environ.get("JOURNAL_STREAM", "").partition(":")
    if not sep:
        return False
    try:
        st = os.fstat(stream.fileno())
        return st.st_dev == int(dev) and st.st_ino == int(ino)
    except (OSError, ValueError, AttributeError):
        return False


class _Stderr(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when it writes (as logging's own last
    resort), not the one it was made with."""

    def __init__(self):
        logging.Handler.__init__(self)

    @property
    def stream(self):
        return sys.stderr


def configure(level: str = "warning", stream=None) -> logging.Handler:
    """Send every logger's records at ``level`` and above to ``stream`` (default: stderr)
    as one line each: ``LEVEL logger: message`` (with ``HH:MM:SS`` first on a terminal).
    Returns the handler; :func:`unconfigure` removes it."""
    handler = _Stderr() if stream is None else logging.StreamHandler(stream)
    stream = sys.stderr if stream is None else stream
    fmt = "%(levelname)s %(name)s: %(message)s"
    if _is_journal_stream(stream):
        handler.setFormatter(_JournalFormatter(fmt))
    elif getattr(stream, "isatty", lambda: False)():
        handler.setFormatter(logging.Formatter("%(asctime)s " + fmt, datefmt="%H:%M:%S"))
    else:
        handler.setFormatter(logging.Formatter(fmt))
    global _installed
    root = logging.getLogger()
    if _installed is not None:  # called again (main() in a test): replace ours, leave others' alone
        root.removeHandler(_installed)
    _installed = handler
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper()))
    return handler


_installed: logging.Handler | None = None


def unconfigure() -> None:
    """Remove the handler :func:`configure` installed (``main()`` called in a process
    that goes on, such as a test)."""
    global _installed
    if _installed is not None:
        logging.getLogger().removeHandler(_installed)
        _installed = None


def version() -> str:
    """The installed distribution ``vantage``'s version (``unknown`` when not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("vantage")
    except PackageNotFoundError:
        return "unknown (not installed)"
