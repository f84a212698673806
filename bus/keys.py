"""The one table of every Zenoh key (like openpilot's cereal/services.py).

Keys live under `drift/<vehicle>/`; the table maps each key suffix to its message type, the
service that publishes it, its nominal rate, the staleness limit a subscriber applies, whether the
logger records it and the logger's decimation. Services, the monitor, the staleness checks and the
docs read this table instead of repeating key strings.

Suffixes ending in `/*` are families with one key per instance: `health/<service>` and
`can/<bus>`; `key(vehicle, "health/gateway")` fills the placeholder.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import msgspec

from driftgate.bus import messages as m

PREFIX = "drift"
DEFAULT_VEHICLE = "amg"


@dataclass(frozen=True)
class KeySpec:
    name: str  # key suffix under drift/<vehicle>/, "family/*" for per-instance keys
    type: type[msgspec.Struct]
    publisher: str  # the owner: the only service that may publish it ("*": every service its own instance)
    rate_hz: float  # nominal publication rate
    stale_s: float | None  # a subscriber treats the key as stale after this; None: event stream
    logged: bool
    decimation: int  # the logger keeps every n-th message
    subscribers: tuple[str, ...] = ()  # who reads it (services and the tools that may)
    doc: str = ""

    @property
    def is_family(self) -> bool:
        return self.name.endswith("/*")

    @property
    def family(self) -> str:
        return self.name[:-2] if self.is_family else self.name

    def may_publish(self, service: str) -> bool:
        return self.publisher in (service, "*") or (self.name == "can/*" and service in CAN_NODES)


# Nodes of the vehicle CAN bus (can/<bus>): the gateway, and the car itself (in simulation the
# simulator's ECU emulation; python-can tools may listen).
CAN_NODES = ("gateway", "simulator")

# publisher "*" = every service publishes its own instance of the family. "operator" is the arming
# key's holder: `driftgate up --sim`'s supervisor in simulation, the operator tool on the car.
_TABLE: tuple[KeySpec, ...] = (
    #        suffix              type                 publisher    Hz      stale   logged decim
    KeySpec("ins/state", m.InsState, "estimator", 100.0, 0.03, True, 1, ("controller", "monitor"),
            "vehicle state from the INS (track frame, ISO axes), one per NCOM packet"),
    KeySpec("ins/ncom", m.NcomDatagram, "estimator", 100.0, None, False, 1, ("recorder",),
            "the INS's raw NCOM datagrams as the estimator took them, with their arrival time (recording)"),
    KeySpec("vehicle/feedback", m.VehicleFeedback, "gateway", 100.0, 0.05, True, 1,
            ("estimator", "controller", "monitor"), "decoded feedback frames of one ECU cycle"),
    KeySpec("control/command", m.ControlCommand, "controller", 100.0, 0.03, True, 1, ("gateway", "monitor"),
            "the controller's set-points, one per ins/state"),
    KeySpec("control/debug", m.ControlDebug, "controller", 20.0, 0.5, True, 1, ("monitor",),
            "tangent space, prediction and references for the trackside view"),
    KeySpec("gateway/status", m.GatewayStatus, "gateway", 10.0, 0.5, True, 1, ("monitor", "operator"),
            "arming state, safe-stop reason and counters"),
    KeySpec("health/*", m.Heartbeat, "*", 10.0, 0.5, True, 10, ("operator", "monitor"),
            "heartbeat and liveliness token of each service"),
    KeySpec("sim/truth", m.SimTruth, "simulator", 100.0, 0.05, True, 1, ("operator", "monitor"),
            "simulation only: the plant's ground truth, one per control period"),
    KeySpec("sim/clock", m.SimClock, "simulator", 200.0, None, False, 1,
            ("gateway", "estimator", "controller", "operator"),
            "simulation only (--clock sim): the simulated time, from the plant"),
    KeySpec("sim/ack/*", m.ClockAck, "*", 800.0, None, False, 1, ("simulator",),
            "simulation only (--clock sim): what each participant has handled"),
    KeySpec("can/*", m.CanFrame, "gateway", 1000.0, None, False, 1, ("gateway", "simulator"),  # frames; per-frame timeouts in gateway/codec
            "frames of the Zenoh-backed CAN bus (the gateway's commands, the car's feedback)"),
    KeySpec("operator/arm", m.OperatorArm, "operator", 10.0, 0.5, True, 1, ("gateway",),  # held key: stale = released
            "the operator's arming key (held: 10 Hz while armed)"),
)

KEYS: dict[str, KeySpec] = {s.name: s for s in _TABLE}
SERVICES: tuple[str, ...] = ("gateway", "estimator", "controller", "simulator", "monitor")
# Keys whose publisher sits off the car's service mesh (the router's relay lets only these in).
INBOUND_PUBLISHERS: tuple[str, ...] = ("operator",)


class NotOwner(PermissionError):
    """A service tried to publish a key that the key table gives to another."""


def check_owner(service: str, name: str) -> KeySpec:
    """The table entry of `name` if `service` may publish it, else NotOwner."""
    s = spec(name)
    if not s.may_publish(service):
        raise NotOwner(f"{service} may not publish {name!r}: the key table gives it to {s.publisher}")
    return s


_CHUNK = re.compile(r"^[A-Za-z0-9_\-]+$")  # one key-expression chunk, no wildcards or '/'


def _check_chunk(what: str, value: str) -> str:
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r}: expected one key chunk of [A-Za-z0-9_-]")
    return value


def spec(name: str) -> KeySpec:
    """The table entry of a concrete key suffix ("ins/state", "health/gateway", "can/vehicle")
    or of a family name itself ("health/*"). KeyError if the table has none."""
    s = KEYS.get(name)
    if s is not None:
        return s
    family, sep, instance = name.rpartition("/")
    s = KEYS.get(f"{family}/*") if sep else None
    if s is None or not _CHUNK.match(instance):
        raise KeyError(name)
    return s


def key(vehicle: str, name: str) -> str:
    """Full key expression `drift/<vehicle>/<name>` of a concrete key in the table."""
    _check_chunk("vehicle", vehicle)
    s = spec(name)
    if s.is_family and name == s.name:
        raise ValueError(f"{name!r} is a family: give an instance, e.g. {s.family}/<name>")
    return f"{PREFIX}/{vehicle}/{name}"


def health_key(vehicle: str, service: str) -> str:
    return key(vehicle, f"health/{_check_chunk('service', service)}")


def can_key(vehicle: str, bus: str) -> str:
    return key(vehicle, f"can/{_check_chunk('CAN bus', bus)}")


def wildcard(vehicle: str, name: str = "**") -> str:
    """A subscription expression: everything of one vehicle, or one family (`"health/*"`)."""
    _check_chunk("vehicle", vehicle)
    if name != "**":
        spec(name)
    return f"{PREFIX}/{vehicle}/{name}"


def split_key(full: str) -> tuple[str, str]:
    """`drift/<vehicle>/<name>` -> (vehicle, name); ValueError if not under the prefix."""
    parts = str(full).split("/", 2)
    if len(parts) != 3 or parts[0] != PREFIX or not _CHUNK.match(parts[1]) or not parts[2]:
        raise ValueError(f"{full!r} is not a {PREFIX}/<vehicle>/<name> key")
    return parts[1], parts[2]


def published_by(service: str) -> list[KeySpec]:
    """Entries a service publishes (families every service publishes included)."""
    return [s for s in _TABLE if s.may_publish(service)]


def subscribed_by(service: str) -> list[KeySpec]:
    """Entries a service (or tool: "monitor", "operator") reads."""
    return [s for s in _TABLE if service in s.subscribers]


def markdown_table() -> str:
    """The key table as the markdown table in deploy/README.md (a test keeps them equal)."""
    rows = ["| key (under `drift/<vehicle>/`) | type | publisher | rate | stale after | read by | what |",
            "|---|---|---|---|---|---|---|"]
    for s in _TABLE:
        pub = "every service (its own)" if s.publisher == "*" else s.publisher
        if s.name == "can/*":
            pub = " + ".join(CAN_NODES)
        stale = f"{s.stale_s * 1e3:.0f} ms" if s.stale_s is not None else "-"
        rows.append(f"| `{s.name.replace('/*', '/<name>')}` | `{s.type.__name__}` | {pub} | {s.rate_hz:g} Hz | "
                    f"{stale} | {', '.join(s.subscribers) or '-'} | {s.doc} |")
    return "\n".join(rows) + "\n"


def staleness_limits() -> dict[str, float]:
    """Key suffix -> staleness limit (s) for the keys that have one (monitors, services)."""
    return {s.name: s.stale_s for s in _TABLE if s.stale_s is not None}
