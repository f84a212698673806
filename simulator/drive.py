"""The car's side of one simulated drive, event by event: the one loop that `driftgate sim` and the
simulator service both run (only the `Port` differs: direct calls into the in-car nodes, or
Zenoh/UDP/CAN to the real processes).

Each control period (10 ms) has two events, in the order of their offsets:

    INS       t_k                   an NCOM packet of the INS sample (then the truth of the period)
    FEEDBACK  t_k + feedback offset the ECU's feedback cycle (five CAN frames)

For every event the port first makes it the current instant (`Port.instant`: the clock's phases,
timers), then delivers the event and returns once the chain has answered (lockstep: the calls
returned; simulated clock: every participant has handled it; wall clock: at once). Then the ECU
decides the set-points (`SimCar.apply`) and the plant integrates to the next event.
With a feedback offset of 0 the feedback cycle goes out just before the packet.

`hold_until_ns`: the plant stands still (not integrated) before this time: a start in the drift
hands the car over during a pre-roll in negative time (sim.start = "drift").
"""

from __future__ import annotations

from typing import Protocol

from driftgate.bus.messages import SimTruth

from .car import SimCar

INS = 0
FEEDBACK = 1
TICK_NS = 1_000_000


class Port(Protocol):
    def instant(self, t_ns: int) -> None: ...

    def ncom(self, packet: bytes, t_ns: int) -> None: ...

    def idle(self, t_ns: int) -> None: ...  # an instant whose event did not happen (the INS silent)

    def feedback(self, frames: list[tuple[int, bytes]], t_ns: int) -> None: ...

    def truth(self, msg: SimTruth) -> None: ...

    def ecu_time(self, t_ns: int) -> int: ...

    def advance(self, car: SimCar, n_ticks: int, t_ns: int, outputs: bool = True) -> None: ...

    def done(self) -> bool: ...


def schedule(period_ns: int, feedback_offset_ns: int) -> list[tuple[int, int]]:
    """(offset, kind) of a period's events, in order (a feedback at offset 0 precedes the INS)."""
    if not 0 <= feedback_offset_ns < period_ns:
        raise ValueError(f"feedback offset {feedback_offset_ns} ns outside the {period_ns} ns period")
    return sorted([(0, INS), (feedback_offset_ns, FEEDBACK)], key=lambda e: (e[0], -e[1]))


def drive(car: SimCar, port: Port, *, period_ns: int = 10_000_000, feedback_offset_ns: int = 5_000_000,
          t0_ns: int = 0, hold_until_ns: int = 0) -> None:
    events = schedule(period_ns, feedback_offset_ns)
    # each event with the plant's ticks to the next one (the last: to the first of the next period)
    ticks = [((events[i + 1][0] if i + 1 < len(events) else period_ns + events[0][0]) - off) // TICK_NS
             for i, (off, _) in enumerate(events)]
    # and whether an INS event (which reads the plant's loads and forces: `outputs`) comes before the
    # plant's next advance
    n_ev = len(events)

    def ins_before_next_advance(i: int) -> bool:
        for k in range(1, n_ev + 1):
            j = (i + k) % n_ev
            if events[j][1] == INS:
                return True
            if ticks[j] > 0:
                return False
        return True

    plan = [(off, kind, ticks[i], ins_before_next_advance(i)) for i, (off, kind) in enumerate(events)]
    k = 0
    last_instant: int | None = None
    if port.done():
        return
    while True:
        base = t0_ns + k * period_ns
        for off, kind, n, outputs in plan:
            t = base + off
            if t != last_instant:
                port.instant(t)
                last_instant = t
            if kind == FEEDBACK:
                port.feedback(car.feedback_frames(t), t)
            else:
                pkt = car.ncom_packet(t)
                if pkt:  # b"": the INS is silent (fault injection)
                    port.ncom(pkt, t)
                else:
                    port.idle(t)
            car.apply(port.ecu_time(t), t)
            if kind == INS:
                port.truth(car.truth(t))
            if port.done():
                return
            if n > 0 and t >= hold_until_ns:
                port.advance(car, n, t, outputs)
                if not car.finite():
                    raise FloatingPointError(f"plant state became non-finite at t={t * 1e-9:.2f} s")
        k += 1
