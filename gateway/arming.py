"""Arming state machine: OFF -> ARMED -> ACTIVE by the operator key, SAFE_STOP latched.

States and operator requests are the bus's MODE_* values (bus/messages.py,
identical to the DBC `Mode` table); `OperatorArm.request` is OFF (disarm),
ARMED (arm), ACTIVE (activate) or SAFE_STOP (the e-stop). The whole machine is
the table below:

=========  ===========  ===========  =====================================  ===================
state      request OFF  request ARM  request ACTIVE                         request E-STOP
=========  ===========  ===========  =====================================  ===================
OFF        OFF          ARMED        rejected (arm first)                   OFF, latched
ARMED      OFF          ARMED        ACTIVE if the command stream is        OFF, latched
                                     fresh, else rejected
ACTIVE     SAFE_STOP    SAFE_STOP    ACTIVE                                 SAFE_STOP
SAFE_STOP  OFF          rejected     rejected                               SAFE_STOP
=========  ===========  ===========  =====================================  ===================

SAFE_STOP is latched: only a disarm leaves it (to OFF), then the operator arms
again. A disarm (or step back to ARMED) while ACTIVE goes through SAFE_STOP: the
car is never dropped from autonomous control to nothing while moving; a second
disarm returns to OFF. Faults (watchdog) move ACTIVE to SAFE_STOP; in the other
states they change nothing (there is nothing to stop). An e-stop in OFF or
ARMED (nothing commanded: nothing to brake) latches OFF the same way: every
request but a disarm is refused until the operator disarms.

The driver wins over everything (`driver`): a driver input (override, braking,
steering torque) while the software commands the car (ACTIVE or SAFE_STOP) goes
to OFF at once, not through SAFE_STOP (its brake would fight the driver), and
latches OFF. So a key still held from before never re-arms the car by itself.
"""

from __future__ import annotations

from driftgate.bus.messages import MODE_ACTIVE, MODE_ARMED, MODE_NAMES, MODE_OFF, MODE_SAFE_STOP

OFF, ARMED, ACTIVE, SAFE_STOP = MODE_OFF, MODE_ARMED, MODE_ACTIVE, MODE_SAFE_STOP
ESTOP = MODE_SAFE_STOP  # the operator's e-stop request
REQUESTS = (MODE_OFF, MODE_ARMED, MODE_ACTIVE, ESTOP)

# (state, request) -> next state; None = rejected (state unchanged). ACTIVATE_IF_FRESH is the
# one guarded transition; LATCH_OFF: OFF, and nothing but a disarm is accepted until one comes.
ACTIVATE_IF_FRESH = "activate_if_fresh"
LATCH_OFF = "latch_off"
TRANSITIONS: dict[tuple[int, int], int | str | None] = {
    (OFF, MODE_OFF): OFF,
    (OFF, MODE_ARMED): ARMED,
    (OFF, MODE_ACTIVE): None,
    (OFF, ESTOP): LATCH_OFF,
    (ARMED, MODE_OFF): OFF,
    (ARMED, MODE_ARMED): ARMED,
    (ARMED, MODE_ACTIVE): ACTIVATE_IF_FRESH,
    (ARMED, ESTOP): LATCH_OFF,
    (ACTIVE, MODE_OFF): SAFE_STOP,
    (ACTIVE, MODE_ARMED): SAFE_STOP,
    (ACTIVE, MODE_ACTIVE): ACTIVE,
    (ACTIVE, ESTOP): SAFE_STOP,
    (SAFE_STOP, MODE_OFF): OFF,
    (SAFE_STOP, MODE_ARMED): None,
    (SAFE_STOP, MODE_ACTIVE): None,
    (SAFE_STOP, ESTOP): SAFE_STOP,
}

DRIVER_REASONS = ("driver_override", "driver_braking", "driver_steering")
_REQUEST_REASON = {MODE_OFF: "operator_disarm", MODE_ARMED: "operator_deactivate", ESTOP: "operator_estop"}


class ArmingMachine:
    def __init__(self) -> None:
        self.state = OFF
        self.safe_stop_reason = ""  # why the car left ACTIVE (or was latched), until the next disarm
        self.rejected_requests = 0
        self.latch = ""  # OFF latched by this reason (driver, e-stop): only a disarm is accepted
        self.driver_releases = 0

    @property
    def name(self) -> str:
        return MODE_NAMES[self.state]

    @property
    def latched(self) -> bool:
        return bool(self.latch)

    def request(self, req: int, command_stream_fresh: bool) -> bool:
        """Apply an operator request; returns True if accepted. Unknown requests are rejected."""
        if self.latch and req != MODE_OFF:
            if req == ESTOP:
                return True  # already stopped: nothing to do, nothing refused
            self.rejected_requests += 1
            return False
        nxt = TRANSITIONS.get((self.state, req))
        if nxt == ACTIVATE_IF_FRESH:
            nxt = ACTIVE if command_stream_fresh else None
        if nxt is None:
            self.rejected_requests += 1
            return False
        if nxt == LATCH_OFF:
            self._latch_off(_REQUEST_REASON[ESTOP])
            return True
        if nxt == SAFE_STOP and self.state != SAFE_STOP:
            self.safe_stop_reason = _REQUEST_REASON[req]
        if nxt == OFF:  # a disarm: clears every latch
            self.safe_stop_reason = ""
            self.latch = ""
        self.state = nxt
        return True

    def fault(self, reason: str) -> bool:
        """A safety fault: ACTIVE -> SAFE_STOP (returns True if it caused the transition)."""
        if self.state != ACTIVE:
            return False
        self.state = SAFE_STOP
        self.safe_stop_reason = reason
        return True

    def driver(self, reason: str) -> bool:
        """The driver took over (`reason` one of DRIVER_REASONS): ACTIVE or SAFE_STOP -> OFF,
        latched. Returns True if it released the car; in OFF and ARMED nothing is commanded, so
        nothing changes."""
        if reason not in DRIVER_REASONS:
            raise ValueError(f"unknown driver input {reason!r}")
        if self.state not in (ACTIVE, SAFE_STOP):
            return False
        self._latch_off(reason)
        self.driver_releases += 1
        return True

    def _latch_off(self, reason: str) -> None:
        self.state = OFF
        self.safe_stop_reason = reason
        self.latch = reason
