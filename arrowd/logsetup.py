"""Logging to stderr, as a terminal or journald reads it.

Under systemd, stderr is a stream to journald and ``$JOURNAL_STREAM`` holds that stream's
``device:inode``.  When stderr is that stream, each line starts with its syslog priority (``<3>``
error, ``<4>`` warning, ``<6>`` info, ``<7>`` debug: journald files the line under it and strips
the prefix) and carries no timestamp (journald stamps every line itself).  Otherwise (a terminal, a
file, a child whose stderr was redirected though it inherited the variable) lines are as before:
``2026-12-15 09:30:00,123 arrowd INFO name: message``.
"""

from __future__ import annotations

import logging
import os
import sys

#: logging level -> syslog priority (sd-daemon(3))
SYSLOG_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6,
                   logging.DEBUG: 7}


def stderr_is_journal(stream=None) -> bool:
    """True when ``stream`` (default stderr) is the journald stream named by ``$JOURNAL_STREAM``."""
    value = os.environ.get("JOURNAL_STREAM", "")
    dev, _, ino = value.partition(":")
    if not (dev.isdigit() and ino.isdigit()):
        return False
    stream = sys.stderr if stream is None else stream
    try:
        st = os.fstat(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return False
    return st.st_dev == int(dev) and st.st_ino == int(ino)


class JournalFormatter(logging.Formatter):
    """``<P>tag LEVEL name: message``; each line of a multi-line message (a traceback) gets the
    prefix, so journald keeps its priority."""

    def format(self, record: logging.LogRecord) -> str:
        prio = SYSLOG_PRIORITY.get(record.levelno, 3 if record.levelno > logging.WARNING else 6)
        text = super().format(record)
        return "\n".join(f"<{prio}>{line}" for line in text.split("\n"))


def configure_logging(level: int, tag: str = "arrowd", stream=None) -> logging.Handler:
    """Log records of ``level`` and above to ``stream`` (default stderr), journald style when it is
    the journal (:func:`stderr_is_journal`).  Returns the handler (installed on the root logger)."""
    stream = sys.stderr if stream is None else stream
    if stderr_is_journal(stream):
        formatter: logging.Formatter = JournalFormatter(f"{tag} %(levelname)s %(name)s: %(message)s")
    else:
        formatter = logging.Formatter(f"%(asctime)s {tag} %(levelname)s %(name)s: %(message)s")
    handler = logging.StreamHandler(stream)
    handler.setFormatter(formatter)
    logging.basicConfig(level=level, handlers=[handler])
    return handler
