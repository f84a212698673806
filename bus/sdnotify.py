"""systemd's service notification protocol (sd_notify(3)), for `Type=notify` units.

A service tells systemd it is ready (`READY=1`), what it is doing (`STATUS=...`), that its loop is
alive (`WATCHDOG=1`, required within `WatchdogSec=` once ready) and that it is shutting down
(`STOPPING=1`). Each notification is one datagram of newline-separated `KEY=VALUE` lines to the
AF_UNIX socket named by $NOTIFY_SOCKET: a path, or a name in the abstract namespace when it starts
with `@`. Without $NOTIFY_SOCKET (not started by systemd, `driftgate up`, a terminal) every call is
a no-op. The protocol is small enough to implement here; the `sdnotify` package on PyPI is
unmaintained since 2017.

Watchdog: systemd passes the interval in $WATCHDOG_USEC (and the pid it is meant for in
$WATCHDOG_PID; another pid's interval is not ours, e.g. a child that inherited the environment).
`Notifier.watchdog_period_ns` is half of it, the interval sd_watchdog_enabled(3) recommends; the
caller sends `WATCHDOG=1` from its own loop at that period, so a hung loop stops the keep-alives
and systemd kills and restarts the service (`Restart=on-failure`).

Sending never raises and never blocks the caller: the socket is non-blocking (a notification that
does not fit the receiver's queue is dropped), every failure is counted in `errors` (the last
reason in `last_error`). The environment variables are read once and removed from os.environ
(sd_notify's `unset_environment`), so processes the service starts do not talk to systemd in its
name.
"""

from __future__ import annotations

import os
import socket
import threading
from typing import Mapping

ENV_SOCKET = "NOTIFY_SOCKET"
ENV_WATCHDOG_USEC = "WATCHDOG_USEC"
ENV_WATCHDOG_PID = "WATCHDOG_PID"


def socket_address(value: str) -> str | bytes | None:
    """$NOTIFY_SOCKET -> an AF_UNIX address: a filesystem path, or (leading `@`) the abstract name
    with its leading NUL byte. None for anything else (e.g. systemd's `vsock:` sockets of virtual
    machines, not used on the car)."""
    if not value:
        return None
    if value[0] == "@":
        return b"\0" + value[1:].encode()
    if value[0] == "/":
        return value
    return None


def watchdog_usec(environ: Mapping[str, str], pid: int | None = None) -> int | None:
    """The watchdog interval meant for this process (µs), None when there is none."""
    raw = environ.get(ENV_WATCHDOG_USEC, "")
    if not raw:
        return None
    want_pid = environ.get(ENV_WATCHDOG_PID, "")
    if want_pid:
        try:
            if int(want_pid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        usec = int(raw)
    except ValueError:
        return None
    return usec if usec > 0 else None


class Notifier:
    """One process's channel to systemd (see the module docstring). `environ`: where to read the
    variables (default os.environ, from which they are then removed)."""

    def __init__(self, environ: Mapping[str, str] | None = None, *, unset_environment: bool | None = None):
        env = os.environ if environ is None else environ
        self.socket_name = env.get(ENV_SOCKET, "")
        self.address = socket_address(self.socket_name)
        usec = watchdog_usec(env)
        self.watchdog_usec = usec if self.address is not None else None
        self.watchdog_period_ns = (usec * 1000) // 2 if self.watchdog_usec else 0
        self.errors = 0
        self.sent = 0
        self.last_error = ""
        self.stopping_sent = False
        self.ready_sent = False
        # reentrant: a signal handler (STOPPING=1 on SIGTERM) runs in the main thread, possibly
        # while that thread is inside notify() for the watchdog
        self._lock = threading.RLock()
        self._sock: socket.socket | None = None
        if unset_environment is None:
            unset_environment = environ is None
        if unset_environment:
            for k in (ENV_SOCKET, ENV_WATCHDOG_USEC, ENV_WATCHDOG_PID):
                os.environ.pop(k, None)
        if self.socket_name and self.address is None:
            self.errors += 1
            self.last_error = f"unsupported {ENV_SOCKET}={self.socket_name!r}"

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, *lines: str) -> bool:
        """Send one notification (`KEY=VALUE` lines); True when the datagram went out."""
        if self.address is None:
            return False
        data = "\n".join(lines).encode("utf-8", "replace")
        with self._lock:  # the loop, a heartbeat and a signal handler may all notify
            try:
                if self._sock is None:
                    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                    s.setblocking(False)
                    self._sock = s
                self._sock.sendto(data, self.address)
                self.sent += 1
                return True
            except Exception as exc:  # never the service's problem: count it
                self.errors += 1
                self.last_error = repr(exc)
                return False

    def ready(self, status: str = "") -> bool:
        self.ready_sent = True
        return self.notify("READY=1", *((f"STATUS={_one_line(status)}",) if status else ()))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        """Once per process (later calls are no-ops)."""
        if self.stopping_sent:
            return False
        self.stopping_sent = True
        return self.notify("STOPPING=1", *((f"STATUS={_one_line(status)}",) if status else ()))

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                try:
                    self._sock.close()
                except OSError:
                    pass
                self._sock = None


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


_PROCESS: Notifier | None = None
_PROCESS_LOCK = threading.Lock()


def process_notifier() -> Notifier:
    """This process's notifier (created from os.environ on the first call)."""
    global _PROCESS
    with _PROCESS_LOCK:
        if _PROCESS is None:
            _PROCESS = Notifier()
        return _PROCESS


class Keepalive:
    """`WATCHDOG=1` at the notifier's period, from the caller's loop: `tick(now_ns)` sends one when
    due and every `check` passes (e.g. the service's receive thread is still alive); a check that
    fails stops the keep-alives, so systemd restarts the service."""

    def __init__(self, notifier: Notifier):
        self.notifier = notifier
        self.period_ns = notifier.watchdog_period_ns
        self.next_ns = 0
        self.checks: list = []
        self.withheld = 0  # ticks that were due but a check failed

    @property
    def enabled(self) -> bool:
        return self.period_ns > 0

    def tick(self, now_ns: int) -> None:
        if self.period_ns <= 0 or now_ns < self.next_ns:
            return
        if not all(c() for c in self.checks):
            self.withheld += 1
            return
        self.next_ns = now_ns + self.period_ns
        self.notifier.watchdog()
