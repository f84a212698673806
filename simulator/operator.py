"""The operator of a simulated drive (pure, clock-free): the same script in `driftgate sim` and in
`up --sim --clock sim` (where the supervisor runs it as a participant of the lockstep protocol).

The arming key is a held key (the key table: stale = released): from `arm_at_ns` the operator
sends ARM once, then ACTIVATE on every timer tick (10 Hz), which the gateway's arming machine
accepts as soon as the command stream is fresh and then keeps ACTIVE; if the gateway has gone to
SAFE_STOP the requests are refused (the stop is latched), as they would be for a real operator.

Its timer runs at `PHASE_NS` into each 10 ms period, at the ECU's feedback instant, away from
the gateway's own timer at the period's start: the gateway never has to order an operator request
against its own timer of the same instant.
"""

from __future__ import annotations

from driftgate.bus import messages as m

PERIOD_NS = 100_000_000  # 10 Hz, the key table's rate of operator/arm
PHASE_NS = 5_000_000


class OperatorScript:
    def __init__(self, arm_at_ns: int, name: str = "up"):
        self.arm_at_ns = int(arm_at_ns)
        self.name = name
        self.seq = 0

    def on_timer(self, t_ns: int) -> m.OperatorArm | None:
        if t_ns < self.arm_at_ns:
            return None
        self.seq += 1
        request = m.MODE_ARMED if self.seq == 1 else m.MODE_ACTIVE
        return m.OperatorArm(t_ns=t_ns, request=request, operator=self.name, seq=self.seq)
