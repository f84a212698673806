"""Command watchdog on the caller's (simulated or real) clock.

Trips when no fresh command arrived for `timeout_ns` (30 ms: a command is fresh for less than
that, so at the 100 Hz timer tick 30 ms after the last good command the gateway is already in
SAFE_STOP), or when a command's sequence number stalls (equal to the last) or goes back. A command
whose payload was rejected (NaN/inf) still advances the sequence check but does
not count as fresh, so a controller that keeps sending garbage trips it too.
After a trip the sequence baseline follows the newest number, so a restarted
controller can be re-armed (the SAFE_STOP itself is latched by the arming
machine, not here).
"""

from __future__ import annotations

TRIP_TIMEOUT = "timeout"
TRIP_SEQ_STALL = "seq_stall"
TRIP_SEQ_BACK = "seq_back"


class CommandWatchdog:
    def __init__(self, timeout_ns: int = 30_000_000):
        if timeout_ns <= 0:
            raise ValueError("watchdog timeout must be positive")
        self.timeout_ns = timeout_ns
        self.last_seq: int | None = None
        self.last_fresh_ns: int | None = None

    def fresh(self, t_ns: int) -> bool:
        """A good command arrived less than `timeout_ns` ago."""
        return self.last_fresh_ns is not None and 0 <= t_ns - self.last_fresh_ns < self.timeout_ns

    def on_command(self, seq: int, t_ns: int, payload_ok: bool = True) -> str | None:
        """Register a command; returns a trip reason or None.

        Order: sequence first (a stalled / old command is never fresh), then the
        gap since the last good command (a command arriving late is a timeout
        even if no timer tick noticed it).
        """
        last = self.last_seq
        self.last_seq = seq
        if last is not None and seq == last:
            return TRIP_SEQ_STALL
        if last is not None and seq < last:
            return TRIP_SEQ_BACK
        late = self.last_fresh_ns is not None and not self.fresh(t_ns)
        if payload_ok:
            self.last_fresh_ns = t_ns
        return TRIP_TIMEOUT if late else None

    def check(self, t_ns: int) -> str | None:
        """Timer: a trip reason when the last good command is older than the timeout."""
        return None if self.fresh(t_ns) else TRIP_TIMEOUT
