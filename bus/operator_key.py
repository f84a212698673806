"""`driftgate operator arm|disarm|estop`: the operator's arming key, as a client of the car's router.

The key is a held key (the key table's `operator/arm`: 10 Hz while held, stale after 0.5 s =
released): the car is armed only while the operator holds it.

- `arm` holds the key for as long as the command runs (until Ctrl-C, SIGTERM or `--hold S`):
  ARM, then, with `--activate`, ACTIVATE once the gateway reports ARMED (the gateway refuses
  it until the controller's command stream is fresh, and keeps asking). Letting go of an ARMED
  or ACTIVE car sends a disarm at once (the gateway's dead-man would do it 0.5 s later): ACTIVE
  -> SAFE_STOP. A latched gateway (SAFE_STOP, an e-stop, the driver's take-over) refuses the
  arm, and letting go then sends nothing: only `disarm` clears a latch. One press arms once: a
  gateway that leaves ARMED / ACTIVE while the key is held (a safe stop, a restart that brought
  it back OFF) is not armed again; the tool says so and exits 1. One key holder at a time:
  an ARM request while ACTIVE is a step back, i.e. a safe stop.
- `disarm` sends OFF for `--hold` seconds (default 0.5): SAFE_STOP -> OFF, ACTIVE -> SAFE_STOP,
  and it clears a latch (e-stop, the driver's take-over).
- `estop` sends the e-stop (request SAFE_STOP) for `--hold` seconds (default 0.5), and on until
  the gateway reports it (SAFE_STOP or OFF), for up to 5 s more (CONFIRM_S): ACTIVE -> SAFE_STOP,
  OFF / ARMED -> OFF, latched until a disarm and a new arm.

Its messages carry t_ns 0: a tool off the car has none of the car's clocks (the gateway stamps
what it receives with its own; on the simulated clock a wall-clock stamp would read as a jump of
simulated time).

Every form shows the gateway's state live (`gateway/status`: each change, with its reason) and
exits 0 when the gateway reached what was asked (ARMED or ACTIVE for `arm`, OFF for `disarm`,
SAFE_STOP or OFF for `estop`), 1 when it did not (no gateway heard from, a refused request), 2
on bad arguments. It joins with Zenoh's default transport, as any outside tool does; the router
passes the operator's keys, and only those, into the car. On the car's secure router (bus/acl.py)
`--secrets DIR` authenticates as the operator identity with `DIR/operator.key` (the only file of
the directory it reads): the only identity whose `operator/arm` the router accepts.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus import session as zs

PERIOD_S = 1.0 / keys.spec("operator/arm").rate_hz  # the key table's rate
ACTIONS = ("arm", "disarm", "estop")
_GOAL = {"arm": (m.MODE_ARMED, m.MODE_ACTIVE), "disarm": (m.MODE_OFF,), "estop": (m.MODE_SAFE_STOP, m.MODE_OFF)}
CONFIRM_S = 5.0  # an e-stop is sent on after its hold until the gateway reports it, this long at most


class GatewayView:
    """The newest gateway/status, and its changes as lines for the operator (thread-safe)."""

    def __init__(self, say) -> None:
        self.lock = threading.Lock()
        self.status: m.GatewayStatus | None = None
        self.say = say
        self.decode_errors = 0

    def on_sample(self, sample) -> None:
        try:
            st = m.decode(sample.payload.to_bytes(), m.GatewayStatus)
        except m.MessageError:
            self.decode_errors += 1
            return
        with self.lock:
            old, self.status = self.status, st
        if old is None or (old.state, old.safe_stop_reason) != (st.state, st.safe_stop_reason):
            why = f" ({st.safe_stop_reason})" if st.safe_stop_reason else ""
            self.say(f"gateway {m.MODE_NAMES.get(st.state, st.state)}{why}; watchdog trips {st.watchdog_trips}")

    def state(self) -> int | None:
        with self.lock:
            return None if self.status is None else self.status.state


def run(action: str, endpoint: str, vehicle: str = keys.DEFAULT_VEHICLE, *, activate: bool = False,
        hold_s: float | None = None, name: str = "operator", allow_non_loopback: bool = False,
        connect_timeout_s: float = 10.0, say=None, secrets: str = "") -> int:
    """The key for `action` (see the module docstring); returns the exit status."""
    say = say or (lambda line: print(f"operator: {line}", flush=True))
    if action not in ACTIONS:
        raise ValueError(f"action {action!r}: expected one of {ACTIONS}")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    hold = hold_s if hold_s is not None else (None if action == "arm" else 0.5)
    from driftgate.bus import acl

    try:
        security = acl.client_security(secrets, "operator")
    except acl.SecretsError as exc:
        say(f"error: --secrets: {exc}")
        return 2
    view = GatewayView(say)
    try:
        session = zs.join_router(endpoint, wait_s=connect_timeout_s, stop=stop, allow_non_loopback=allow_non_loopback,
                                 lowlatency=False, **security)
    except zs.JoinError as exc:  # the router is not there (yet), or it refused the credentials
        hint = ("it refused the operator's credentials, or is not running" if secrets else
                "not running, or a secure router that wants credentials (--secrets)")
        say(f"{exc}: {hint}")
        return 1
    try:
        session.declare_subscriber(keys.key(vehicle, "gateway/status"), view.on_sample)
        pub = session.declare_publisher(keys.key(vehicle, "operator/arm"))
        seq = 0
        t_end = None if hold is None else time.monotonic() + hold
        say(f"{action} on {endpoint} ({'held until Ctrl-C' if hold is None else f'for {hold:.1f} s'})")
        engaged = False  # the gateway was ARMED / ACTIVE on this press of the key

        def pressed() -> bool:
            now = time.monotonic()
            if t_end is None or now < t_end:
                return True
            # an e-stop is repeated until the gateway reports it (the status may come late
            # through a busy router; the request is latched, so repeating it changes nothing)
            return action == "estop" and now < t_end + CONFIRM_S and view.state() not in _GOAL["estop"]

        while not stop.is_set() and pressed():
            state = view.state()
            if action == "arm":
                if state in (m.MODE_ARMED, m.MODE_ACTIVE):
                    engaged = True
                elif engaged:
                    # the gateway left ARMED / ACTIVE under the held key (a safe stop, a restarted
                    # gateway that came back OFF): one press arms once; a restart never re-arms
                    say(f"gateway {m.MODE_NAMES.get(state, state)} while the key was held: not re-arming "
                        "(release the key and arm again)")
                    return 1
                request = m.MODE_ACTIVE if activate and state in (m.MODE_ARMED, m.MODE_ACTIVE) else m.MODE_ARMED
            else:
                request = m.MODE_OFF if action == "disarm" else m.MODE_SAFE_STOP
            seq += 1
            pub.put(m.encode(m.OperatorArm(t_ns=0, request=request, operator=name, seq=seq)))
            stop.wait(PERIOD_S)
        final = view.state()
        if action == "arm" and final in (m.MODE_ARMED, m.MODE_ACTIVE):
            # the key is let go: what the gateway's dead-man does 0.5 s later, now (and only then: a
            # disarm would also clear a latched e-stop or safe stop, which only `disarm` may do)
            seq += 1
            pub.put(m.encode(m.OperatorArm(t_ns=0, request=m.MODE_OFF, operator=name, seq=seq)))
            say("key released: disarm sent")
        else:
            time.sleep(2 * PERIOD_S)  # the last status after the last request
            final = view.state()
        if final is None:
            say(f"no gateway/status heard from vehicle {vehicle!r}")
            return 1
        ok = final in _GOAL[action]
        say(f"gateway {m.MODE_NAMES.get(final, final)}: {'done' if ok else 'NOT reached'} ({action})")
        return 0 if ok else 1
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="driftgate operator", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=ACTIONS)
    p.add_argument("--endpoint", default=zs.DEFAULT_ENDPOINT, help=f"the car's router (default {zs.DEFAULT_ENDPOINT})")
    p.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="the key prefix's vehicle name")
    p.add_argument("--activate", action="store_true", help="arm: then request ACTIVE once the gateway is ARMED")
    p.add_argument("--hold", type=float, default=None, metavar="S",
                   help="seconds to hold the key (arm: until Ctrl-C; disarm, estop: 0.5; an e-stop goes on "
                        f"until the gateway reports it, {CONFIRM_S:g} s more at most)")
    p.add_argument("--name", default="operator", help="who holds the key (gateway/status armed_by)")
    p.add_argument("--allow-non-loopback", action="store_true", help="permit a router off 127.0.0.1 (the car)")
    p.add_argument("--secrets", default="", metavar="DIR",
                   help="authenticate as the operator with DIR/operator.key (the car's secure router; "
                        "`up --sim --secure` writes OUT/secrets)")
    args = p.parse_args(argv)
    if args.hold is not None and not 0 < args.hold <= 3600:
        p.error(f"--hold {args.hold}: expected seconds in (0, 3600]")
    try:
        zs.check_endpoint(args.endpoint, allow_non_loopback=args.allow_non_loopback)
        keys.key(args.vehicle, "operator/arm")
    except (ValueError, zs.ConfigError) as exc:
        p.error(str(exc))
    return run(args.action, args.endpoint, args.vehicle, activate=args.activate, hold_s=args.hold, name=args.name,
               allow_non_loopback=args.allow_non_loopback, secrets=args.secrets)


if __name__ == "__main__":
    sys.exit(main())
