"""Diagnostics of the services and supervisors: Python `logging`, one line per record.

Every component logs through `get(NAME)` (the logger `driftgate.NAME`); a record is written as
`NAME: message` — the line format the services have always printed, which `driftgate up`,
`bench latency` and the tests read from the service logs — records below ERROR to standard
output, ERROR and above to standard error (the streams these lines always went to). The streams
are looked up at each record (sys.stdout / sys.stderr as they are then), and each line is
flushed at once.

Levels: INFO for the normal lines (started, listening, state changes), WARNING for diagnostics
(a put that held the caller, an input gap, a deadline miss, SCHED_FIFO refused, a safe stop),
ERROR for what stops a service (fatal errors, config errors: the one line `driftgate: error: ...`).

Under systemd the streams are journald's: systemd sets $JOURNAL_STREAM to the `device:inode` of
that stream. When the stream a record goes to is that one, each line starts with the record's
syslog priority, `<N>` (sd-daemon(3); journald's SyslogLevelPrefix=, on by default, strips it and
keeps the priority: `journalctl -p warning` then shows the diagnostics only). Otherwise (a
terminal, a file, `driftgate up`'s service logs) the lines are plain.

`DRIFTGATE_LOG_LEVEL` (DEBUG, INFO, WARNING, ERROR) sets the threshold; INFO by default.
CLI tools that print results (sim, sweep, bench, report, operator, --help) keep print().
"""

from __future__ import annotations

import logging
import os
import sys

ROOT = "driftgate"
ENV_JOURNAL_STREAM = "JOURNAL_STREAM"
ENV_LEVEL = "DRIFTGATE_LOG_LEVEL"

# syslog priorities (sd-daemon(3): SD_DEBUG 7 ... SD_CRIT 2)
_PRIORITY = ((logging.CRITICAL, 2), (logging.ERROR, 3), (logging.WARNING, 4), (logging.INFO, 6))


def priority(levelno: int) -> int:
    """The syslog priority of a logging level."""
    for lvl, prio in _PRIORITY:
        if levelno >= lvl:
            return prio
    return 7


def is_journal_stream(stream, environ=None) -> bool:
    """True when `stream` is the journald stream systemd connected ($JOURNAL_STREAM = dev:inode)."""
    val = (os.environ if environ is None else environ).get(ENV_JOURNAL_STREAM, "")
    if not val:
        return False
    try:
        dev, ino = (int(x) for x in val.split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError, TypeError):
        return False
    except Exception:  # io.UnsupportedOperation and other stand-ins for a stream (pytest's capture)
        return False
    return st.st_dev == dev and st.st_ino == ino


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        name = record.name
        short = name[len(ROOT) + 1:] if name.startswith(ROOT + ".") else name
        text = f"{short}: {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class ConsoleHandler(logging.Handler):
    """Below ERROR to sys.stdout, ERROR and above to sys.stderr, each line `<N>`-prefixed when that
    stream is journald's (see the module docstring). Never raises into the caller."""

    def __init__(self) -> None:
        super().__init__()
        self.setFormatter(_Formatter())
        self._journal: dict[int, tuple[object, str, bool]] = {}  # id(stream) -> (stream, env, result)

    def _is_journal(self, stream) -> bool:
        env = os.environ.get(ENV_JOURNAL_STREAM, "")
        hit = self._journal.get(id(stream))
        if hit is None or hit[0] is not stream or hit[1] != env:
            hit = (stream, env, is_journal_stream(stream) if env else False)
            self._journal[id(stream)] = hit
        return hit[2]

    def emit(self, record: logging.LogRecord) -> None:
        try:
            stream = sys.stderr if record.levelno >= logging.ERROR else sys.stdout
            if stream is None:
                return
            text = self.format(record)
            if self._is_journal(stream):
                prefix = f"<{priority(record.levelno)}>"
                text = "\n".join(prefix + line for line in text.split("\n"))
            stream.write(text + "\n")
            stream.flush()
        except RecursionError:
            raise
        except Exception:
            self.handleError(record)


def setup() -> logging.Logger:
    """Install the console handler on the `driftgate` logger (once; done on import)."""
    root = logging.getLogger(ROOT)
    if not any(isinstance(h, ConsoleHandler) for h in root.handlers):
        root.addHandler(ConsoleHandler())
        root.propagate = False  # a library's logging.basicConfig must not print every line twice
    level = os.environ.get(ENV_LEVEL, "").strip().upper()
    root.setLevel(getattr(logging, level, logging.INFO) if level in ("DEBUG", "INFO", "WARNING", "ERROR")
                  else logging.INFO)
    return root


def get(name: str = "") -> logging.Logger:
    """The logger of one component (`gateway`, `up`, `router`, ...): lines `NAME: message`;
    `get()` is `driftgate` itself (lines `driftgate: message`)."""
    return logging.getLogger(f"{ROOT}.{name}" if name else ROOT)


def error_line(text: str) -> None:
    """The CLI's one-line error, `driftgate: error: TEXT`, on standard error."""
    get().error("error: %s", text)


setup()
