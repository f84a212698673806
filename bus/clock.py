"""The injected clock, timers on it, and the simulated clock's lockstep protocol.

Every service reads one clock (`Clock.now_ns()`): CLOCK_MONOTONIC on the car (`MonotonicClock`),
the plant's simulated time in `driftgate up --sim --clock sim` (`SimClock`, set by the
simulator's `sim/clock` messages). Timers (`PeriodicTimer`) fire on that clock's grid, so the
gateway's 30 ms watchdog trips after 30 ms of simulated time in simulation, exactly as on the car.

The lockstep protocol (`--clock sim`): the simulator is the time master. Before it moves time on
it waits until the chain has answered, i.e. until every message sent so far has been handled:

- Every participant (the services on the control path and the operator) counts, per key, the
  messages it has consumed (every message received that decodes, after its callback returned;
  a payload that does not decode is garbage from outside, never a participant's)
  and published, and after each callback publishes a `ClockAck` with both tables on
  `sim/ack/<service>` (`Participant`).
- The time master (`Conductor`) holds the newest ack of each participant and its own counts, and
  calls the system quiescent when, for every live participant S and every key X that S reads,
  S's consumed count equals the sum of what the others published on X.

Why that suffices: each pair of processes is linked by one ordered stream (TCP, one Zenoh
transport; UDP on loopback for NCOM), a participant publishes only inside a callback on a counted
input (timers run inside the clock's callback), and its ack follows the callback. If every
pair's counts balance, every message published before its publisher's ack has been consumed
before its consumer's ack, and by induction from the time master's own (exact) counts, every
message ever caused has been consumed and its callback has returned: nothing is in flight.

Keys that outside sessions may also publish (the operator's, `keys.INBOUND_PUBLISHERS`: the
operator tool joining through the router's relay while the supervisor holds the key) can be
consumed more often than the participants published them: there the count balances once the
consumer has taken at least what the participants sent. An outside message is then handled at
the instant it arrives, as an outside human's would be; it never stalls simulated time.

A participant that died (its liveliness token is gone) is no longer waited for; one that stays
silent longer than the wall-clock grace is reported and waited for no more until it has caught
up, so a hung service still lets simulated time run (and the others' watchdogs trip on it).
A participant may have a grace of its own (`Conductor.grace_of`): `up --sim`'s supervisor, the
one participant on the normal scheduler beside the SCHED_FIFO services, is starved for longer
than 250 ms by outside router clients drawing and recording everything (measured: two stock
observers and a recorder beside one drive), and a clock moving on without it let its arm key
lapse: the gateway's safe stop, a drive the outside clients had changed.

One clock message per instant: participants set their clock and run their due timers. A counted
input stamped with a later time than a participant's clock (every message carries its sender's
clock; in simulation all senders are on the master's time) sets the clock and runs the due timers
first, as the clock message itself would (`Shell._advance_to`): a participant's own timers precede
the inputs of the same instant, whichever link was faster, as in the lockstep runner. Before the
instant's event the master waits only where the order could differ: for the NCOM consumer's clock
(a datagram carries no stamp of ours), and, when a participant's *ordered* timer is due (one whose
output another participant must handle before the event: the operator's arming key), for the
whole chain. Two waits per period in all, instead of one per message.

Start-up: participants send `ready` acks once their subscriptions are declared, and `linked`
ones once they have seen every participant's ready ack (their links carry data both ways); the
time master announces itself with uncounted `hello` clock messages until every participant is
linked, then starts time.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

from driftgate.bus import keys as _keys
from driftgate.bus import messages as m

NCOM_KEY = "ncom"  # the NCOM datagrams (UDP), counted like a key
CLOCK_KEY = "sim/clock"
# keys an outside session may publish too (through the router's relay), as counted by a consumer
OUTSIDE_KEYS = frozenset(spec.name for owner in _keys.INBOUND_PUBLISHERS for spec in _keys.published_by(owner)
                         if not spec.is_family)


class Clock(Protocol):
    def now_ns(self) -> int: ...


class MonotonicClock:
    """CLOCK_MONOTONIC: one clock for every process on the machine (the car)."""

    simulated = False

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()


class SimClock:
    """Simulated time: the last `sim/clock` time received (0 before the first)."""

    simulated = True

    def __init__(self) -> None:
        self.t_ns = 0
        self.step = 0

    def now_ns(self) -> int:
        return self.t_ns

    def set(self, t_ns: int, step: int) -> None:
        if t_ns > self.t_ns or step > self.step:
            self.t_ns = max(int(t_ns), self.t_ns)
            self.step = max(int(step), self.step)


class PeriodicTimer:
    """Fires on the grid k * period_ns + phase_ns of whatever clock the caller reads.

    `due(t_ns)` is True once per grid point reached (the first call fires at the first grid point
    at or after it); after a jump over several periods it fires once and moves to the next grid
    point after t_ns (a late timer does not fire in a burst)."""

    def __init__(self, period_ns: int, phase_ns: int = 0):
        if period_ns <= 0:
            raise ValueError("timer period must be positive")
        self.period_ns = int(period_ns)
        self.phase_ns = int(phase_ns) % self.period_ns
        self.next_ns: int | None = None

    def _grid_after(self, t_ns: int, inclusive: bool) -> int:
        k, r = divmod(t_ns - self.phase_ns, self.period_ns)
        if r == 0 and inclusive:
            return t_ns
        return (k + 1) * self.period_ns + self.phase_ns

    def due(self, t_ns: int) -> bool:
        nxt = self.next_ns
        if nxt is None:
            nxt = self.next_ns = self._grid_after(t_ns, inclusive=True)
        if t_ns < nxt:
            return False
        # on its grid point (the usual call): the next one; after a jump: the grid point after t_ns
        self.next_ns = nxt + self.period_ns if t_ns == nxt else self._grid_after(t_ns, inclusive=False)
        return True

    def next_due(self, t_ns: int) -> int:
        return self._grid_after(t_ns, inclusive=True) if self.next_ns is None else self.next_ns


# ---------------------------------------------------------------------------------------------
# Counting (participants) and quiescence (the time master)
# ---------------------------------------------------------------------------------------------
class Counts:
    """Per-key consumed / published counters of one participant."""

    def __init__(self) -> None:
        self.consumed: dict[str, int] = {}
        self.published: dict[str, int] = {}

    def reads(self, key: str) -> None:
        self.consumed.setdefault(key, 0)

    def consume(self, key: str, n: int = 1) -> None:
        self.consumed[key] = self.consumed.get(key, 0) + n

    def publish(self, key: str, n: int = 1) -> None:
        self.published[key] = self.published.get(key, 0) + n


@dataclass
class _PeerState:
    ack: m.ClockAck | None = None
    alive: bool = True
    lagging: bool = False  # silent past the grace: not waited for until it has caught up


@dataclass
class Conductor:
    """The time master's view: the newest ack of every participant, its own counts, and whether
    everything sent so far has been handled (see the module docstring). Thread-safe: acks and
    liveliness arrive on Zenoh threads; `wait_quiescent` runs in the master's loop."""

    participants: tuple[str, ...]
    name: str = "simulator"
    grace_s: float = 0.25
    grace_by_participant: dict[str, float] = field(default_factory=dict)  # a participant's own grace
    own: Counts = field(default_factory=Counts)
    peers: dict[str, _PeerState] = field(default_factory=dict)
    grace_expiries: int = 0
    longest_wait_s: float = 0.0  # the longest wait that ended with every participant's answer
    longest_wait_for: str = ""  # and whom it waited for last
    log: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.cv = threading.Condition()
        for p in self.participants:
            self.peers.setdefault(p, _PeerState())

    # --- inputs (any thread) ---------------------------------------------------------------------
    def on_ack(self, ack: m.ClockAck) -> None:
        with self.cv:
            st = self.peers.get(ack.service)
            if st is None:
                return
            if st.ack is None or ack.seq > st.ack.seq:
                st.ack = ack
            self.cv.notify_all()

    def on_liveliness(self, service: str, alive: bool) -> None:
        with self.cv:
            st = self.peers.get(service)
            if st is not None and st.ack is not None:  # only a participant that was there can die
                if st.alive and not alive:
                    self.log.append(f"{service} is gone (liveliness): not waited for any more")
                st.alive = alive
            self.cv.notify_all()

    def notify(self) -> None:
        """Own counts changed (the master's own consumers, e.g. its ECU, handled a frame)."""
        with self.cv:
            self.cv.notify_all()

    # --- queries ---------------------------------------------------------------------------------
    def linked(self) -> list[str]:
        with self.cv:
            return [p for p, st in self.peers.items() if st.ack is not None and st.ack.linked]

    def dead(self) -> list[str]:
        with self.cv:
            return [p for p, st in self.peers.items() if not st.alive]

    def ordered_timers_due(self, t_ns: int) -> bool:
        """Whether a live participant has an ordered timer due at or before t_ns."""
        with self.cv:
            return any(st.alive and not st.lagging and st.ack is not None and st.ack.next_ordered_timer_ns <= t_ns
                       for st in self.peers.values())

    def wait_clock(self, step: int, key: str, stop: threading.Event | None = None) -> bool:
        """Block until every live participant that reads `key` has handled clock step `step` (or the
        grace expired: False, reported and marked lagging as in `wait_quiescent`)."""

        def pending() -> tuple[list[str], str]:
            late = [p for p, st in self.peers.items() if st.alive and not st.lagging and st.ack is not None
                    and key in st.ack.consumed and st.ack.step < step]
            return late, "did not take the clock"

        return self._wait(step, pending, stop)

    def _published_total(self, key: str) -> tuple[int, bool]:
        """Sum published on `key` by everyone, and whether that is a lower bound only (a dead
        publisher is among them, or outside sessions may publish the key too)."""
        total = self.own.published.get(key, 0)
        uncertain = key in OUTSIDE_KEYS
        for st in self.peers.values():
            if st.ack is not None:
                n = st.ack.published.get(key, 0)
                total += n
                uncertain = uncertain or (n and not st.alive)
        return total, uncertain

    def blockers(self, step: int) -> list[tuple[str, str, int, int]]:
        """(participant, key, consumed, expected) for everything not yet handled (caller holds cv)."""
        out = []
        tables = [(self.name, self.own.consumed, self.own.published, True)]
        for p, st in self.peers.items():
            if not st.alive or st.lagging:
                continue
            if st.ack is None:
                out.append((p, "(no ack)", 0, 1))
                continue
            if st.ack.step < step:
                out.append((p, CLOCK_KEY + " step", st.ack.step, step))
            tables.append((p, st.ack.consumed, st.ack.published, False))
        for who, consumed, published, _own in tables:
            for key, n in consumed.items():
                total, uncertain = self._published_total(key)
                expected = total - published.get(key, 0)
                if n != expected and not (uncertain and n >= expected):
                    out.append((who, key, n, expected))
        return out

    def wait_quiescent(self, step: int, stop: threading.Event | None = None) -> bool:
        """Block until everything sent so far is handled (True), or a participant stayed silent
        past the grace (False: it is reported and marked lagging), or `stop` is set."""

        def pending() -> tuple[list[str], str]:
            self._recover_lagging(step)
            b = self.blockers(step)
            late = sorted({who for who, *_ in b if who != self.name}) or ([self.name] if b else [])
            return late, f"no answer ({b[:3]})"

        return self._wait(step, pending, stop)

    def grace_of(self, who: str) -> float:
        """How long [s, wall clock] the master waits for `who` before it moves on without it."""
        return self.grace_by_participant.get(who, self.grace_s)

    def _wait(self, step: int, pending, stop: threading.Event | None) -> bool:
        """Wait (on the acks' condition) until `pending()` names nobody; a named participant whose
        grace has passed is marked lagging and logged, and once only such ones were named, False."""
        t0 = time.monotonic()
        last: list[str] = []
        with self.cv:
            while True:
                late, what = pending()
                if not late:
                    waited = time.monotonic() - t0
                    if waited > self.longest_wait_s:
                        self.longest_wait_s, self.longest_wait_for = waited, ",".join(last)
                    return True
                last = late
                if stop is not None and stop.is_set():
                    return False
                waited = time.monotonic() - t0
                expired = [who for who in late if waited >= self.grace_of(who)]
                if expired:
                    self.grace_expiries += 1
                    self.log.append(f"step {step}: {', '.join(expired)}: {what} within "
                                    f"{self.grace_of(expired[0]) * 1e3:.0f} ms; moving on without waiting for them")
                    for who in expired:
                        if who in self.peers:
                            self.peers[who].lagging = True
                    if len(expired) == len(late):
                        return False
                    continue  # the others' grace goes on
                self.cv.wait(min(min(self.grace_of(who) for who in late) - waited, 0.05))

    def _recover_lagging(self, step: int) -> None:
        for p, st in self.peers.items():
            if st.lagging and st.alive and st.ack is not None:
                st.lagging = False
                mine = [b for b in self.blockers(step) if b[0] == p]
                if mine:
                    st.lagging = True
                else:
                    self.log.append(f"{p} caught up at step {step}")
