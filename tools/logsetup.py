"""Logging for the ``wary`` commands: the ``--log-level`` flag and one line per record.

Every ``wary`` command sends its diagnostics through :mod:`logging` to stderr and keeps stdout for
the result it was asked for (a report table, JSON, the daemon's status lines).  A record is
written as one line, ``LEVEL logger: message``, so that journald (or any line-oriented log
collector) keeps one record per entry:

- newlines in a message or a traceback become `` | ``, and other control characters (an ANSI
  escape sent by a hostile peer included) are written as ``\\xNN``: no record spans two lines and
  none can colour or move a terminal's cursor;
- a timestamp leads the line only when stderr is a terminal and ``JOURNAL_STREAM`` is unset:
  journald and most supervisors stamp each line themselves;
- when stderr *is* the journal (``JOURNAL_STREAM`` names stderr's device and inode, as systemd
  sets it), each line also starts with the syslog priority ``<N>`` that journald reads
  (``sd-daemon(3)``), so ``journalctl -p warning`` filters by level.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import sys
from collections.abc import Mapping
from typing import IO

LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
DEFAULT_LEVEL = "INFO"
# sd-daemon(3) priorities: <7> debug, <6> info, <4> warning, <3> error, <2> critical
_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
                    logging.CRITICAL: 2}  # fmt: skip
# every C0 control but tab and newline, DEL, and the C1 controls (U+009B is a one-character CSI)
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def level_name(text: str) -> str:
    """``--log-level`` value: one of :data:`LEVELS`, in any case (argparse ``type``)."""
    name = str(text).strip().upper()
    if name not in LEVELS:
        raise ValueError(f"log level must be one of {', '.join(LEVELS)}, got {text!r}")
    return name


def add_log_level_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--log-level`` to a parser; a bad value is argparse's usage error (exit 2)."""

    def parse(text: str) -> str:
        try:
            return level_name(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parser.add_argument(
        "--log-level",
        type=parse,
        default=DEFAULT_LEVEL,
        metavar="LEVEL",
        help=f"diagnostics on stderr from this level up: {', '.join(LEVELS)} (default %(default)s)",
    )


def one_line(text: str) -> str:
    """``text`` on one line: newlines as `` | ``, other control characters as ``\\xNN``."""
    flat = text.replace("\r\n", "\n").replace("\r", "\n").rstrip("\n").replace("\n", " | ")
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", flat)


def stderr_is_journal(stream: IO[str], env: Mapping[str, str]) -> bool:
    """True when ``JOURNAL_STREAM`` (``DEVICE:INODE``) names the file ``stream`` writes to."""
    value = env.get("JOURNAL_STREAM", "")
    dev, sep, ino = value.partition(":")
    if not sep or not dev.isdigit() or not ino.isdigit():
        return False
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):  # closed, or no file behind it (a test's buffer)
        return False
    return (st.st_dev, st.st_ino) == (int(dev), int(ino))


def wants_timestamps(stream: IO[str], env: Mapping[str, str]) -> bool:
    """Stamp lines only for a person at a terminal; journald and supervisors stamp their own."""
    if env.get("JOURNAL_STREAM"):
        return False
    try:
        return bool(stream.isatty())
    except (ValueError, AttributeError):
        return False


class OneLineFormatter(logging.Formatter):
    """``[<N>][TIME ]LEVEL logger: message[ | traceback]`` on one line (module docstring)."""

    def __init__(self, timestamps: bool, journal_priority: bool) -> None:
        super().__init__(datefmt="%Y-%m-%d %H:%M:%S")
        self.timestamps = timestamps
        self.journal_priority = journal_priority

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if record.exc_info:
            text = f"{text}\n{self.formatException(record.exc_info)}"
        if record.stack_info:
            text = f"{text}\n{self.formatStack(record.stack_info)}"
        line = f"{record.levelname} {record.name}: {one_line(text)}"
        if self.timestamps:
            line = f"{self.formatTime(record, self.datefmt)}.{int(record.msecs):03d} {line}"
        if self.journal_priority:
            line = f"<{_SYSLOG_PRIORITY.get(record.levelno, 6)}>{line}"
        return line


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is when a record comes (a test may have swapped it)."""

    def __init__(self) -> None:
        logging.Handler.__init__(self)

    @property
    def stream(self) -> IO[str]:  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value: IO[str]) -> None:  # StreamHandler.setStream; stderr it stays
        pass


def unconfigure() -> None:
    """Remove :func:`configure`'s handler and put the root logger back at WARNING (Python's
    default): a test that ran ``wary`` in-process leaves no handler behind for the next one."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, _StderrHandler):
            root.removeHandler(h)
    root.setLevel(logging.WARNING)


def configure(level: str = DEFAULT_LEVEL, env: Mapping[str, str] | None = None) -> logging.Handler:
    """Send records of ``level`` and up to stderr, one line each; replaces an earlier call's
    handler (``wary`` run twice in one process, as the tests do).  Returns the handler."""
    name = level_name(level)
    env = os.environ if env is None else env
    unconfigure()
    root = logging.getLogger()
    handler = _StderrHandler()
    handler.setFormatter(
        OneLineFormatter(wants_timestamps(sys.stderr, env), stderr_is_journal(sys.stderr, env))
    )
    root.addHandler(handler)
    root.setLevel(name)
    return handler
