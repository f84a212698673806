"""Wire messages: msgspec structs, versioned, decoded strictly.

The same structs flow between the cores in the lockstep simulator and, encoded
as msgpack, over Zenoh between the services. Every struct carries `v` (schema
version) and a timestamp `t_ns` (simulation or vehicle time — cores never read
the wall clock). Decoding is strict: unknown fields, wrong types and a wrong
version are rejected (`decode` raises `MessageError`, which services count and
drop).
"""

from __future__ import annotations

import enum
from typing import Annotated, Any, TypeVar

import msgspec

SCHEMA_VERSION = 1


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type."""


class _Msg(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    v: int = SCHEMA_VERSION
    t_ns: int = 0


class InsState(_Msg, frozen=True):
    """Vehicle state from the INS (track frame, ISO body axes)."""

    x_m: float = 0.0
    y_m: float = 0.0
    psi_rad: float = 0.0
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    yaw_rate_radps: float = 0.0
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0
    speed_mps: float = 0.0
    beta_rad: float = 0.0
    nav_status: int = 4  # NCOM: 4 = locked
    valid: bool = True
    # the solution's quality (NCOM status channel 0): position mode (6 RTK integer, 5 RTK float,
    # 3 SPS, ...) and satellites in use; -1 = not known (no channel 0 seen yet)
    position_mode: int = -1
    satellites: int = -1
    age_s: float = 0.0
    seq: int = 0
    # rear wheel speed joined by the estimator from `vehicle/feedback` (locked rear axle, as
    # measured); valid = a valid feedback no older than the estimator's feedback staleness limit
    # at this state's t_ns; age = t_ns - the feedback's t_ns (0 when none was received yet)
    wheel_speed_rear_radps: float = 0.0
    wheel_speed_valid: bool = False
    wheel_speed_age_s: float = 0.0


class VehicleFeedback(_Msg, frozen=True):
    """Actuator and wheel feedback decoded from the vehicle CAN."""

    steer_angle_rad: float = 0.0
    engine_torque_nm: float = 0.0
    brake_torque_nm: float = 0.0
    wheel_speed_rear_radps: float = 0.0  # locked rear axle, as measured (delayed)
    wheel_speed_fl_radps: float = 0.0
    wheel_speed_fr_radps: float = 0.0
    drift_mode: int = 0
    valid: bool = True
    seq: int = 0


class ControlCommand(_Msg, frozen=True):
    """Actuator set-points from the controller (before the gateway's shaping)."""

    seq: int = 0
    steer_angle_rad: float = 0.0
    engine_torque_nm: float = 0.0
    brake_torque_nm: float = 0.0
    mode: int = 0  # ControllerMode
    source_seq: int = 0  # ins/state seq this command was computed from


T = TypeVar("T", bound=msgspec.Struct)

_decoders: dict[type, msgspec.msgpack.Decoder] = {}
_encoder = msgspec.msgpack.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    return _encoder.encode(msg)


def decode(payload: bytes | bytearray | memoryview, typ: type[T]) -> T:
    dec = _decoders.get(typ)
    if dec is None:
        dec = _decoders[typ] = msgspec.msgpack.Decoder(typ)
    try:
        msg: Any = dec.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise MessageError(f"{typ.__name__}: {exc}") from exc
    if msg.v != SCHEMA_VERSION:
        raise MessageError(f"{typ.__name__}: schema version {msg.v}, expected {SCHEMA_VERSION}")
    return msg


# --------------------------------------------------------------------------------------------
# Messages of the multi-process system (issue 4). Every struct below is versioned and strict like
# the three above; the key each one travels on is in bus/keys.py (`KEYS`).
# --------------------------------------------------------------------------------------------

_U64 = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]  # msgspec bounds fit int64

# Gateway / vehicle drift-mode states (identical to the DBC's `Mode` VAL_ table).
MODE_OFF = 0
MODE_ARMED = 1
MODE_ACTIVE = 2
MODE_SAFE_STOP = 3
MODE_NAMES = {MODE_OFF: "OFF", MODE_ARMED: "ARMED", MODE_ACTIVE: "ACTIVE", MODE_SAFE_STOP: "SAFE_STOP"}



class ControllerMode(enum.IntEnum):
    """The controller's mode (ControlCommand.mode, ControlDebug.mode, the DBC's `CtrlMode`, the
    `mode` column of log.parquet); its names are part of the wire contract."""

    STANDSTILL = 0
    LAUNCH = 1  # Stanley launch / grip path tracking
    DRIFT_ENTRY = 2
    DRIFT = 3  # includes figure-eight transitions
    EXIT = 4
    RETURN = 5  # Stanley return to start
    STOP = 6
    ABORT = 7  # spin-out or stale input: safe stop requested
    RECOVERY = 8  # a drift being lost: back to grip driving, then a stop (controller/recovery.py)


def controller_mode_name(mode: int) -> str:
    try:
        return ControllerMode(int(mode)).name
    except ValueError:
        return f"mode {int(mode)}"


# Heartbeat.status
HEALTH_OK = 0
HEALTH_DEGRADED = 1
HEALTH_FAULT = 2


class ControlDebug(_Msg, frozen=True):
    """What the trackside view draws from one controller step (published decimated).

    Tangent-space points are pairs (r_dot [rad/s^2], phi_dot [rad/s]) split into two equally long
    lists each; the prediction is the predictor's horizon in the track frame.
    """

    seq: int = 0
    source_seq: int = 0
    mode: int = 0
    ts_status: int = 0  # controller/nmi.py STATUS_*
    ts_boundary_rdot_radps2: list[float] = msgspec.field(default_factory=list)
    ts_boundary_phidot_radps: list[float] = msgspec.field(default_factory=list)
    ts_fold_rdot_radps2: list[float] = msgspec.field(default_factory=list)
    ts_fold_phidot_radps: list[float] = msgspec.field(default_factory=list)
    ts_demand: list[float] = msgspec.field(default_factory=list)  # [r_dot_des, phi_dot_des]
    ts_projected: list[float] = msgspec.field(default_factory=list)  # [r_dot, phi_dot] achieved
    pred_t_s: list[float] = msgspec.field(default_factory=list)
    pred_x_m: list[float] = msgspec.field(default_factory=list)
    pred_y_m: list[float] = msgspec.field(default_factory=list)
    pred_psi_rad: list[float] = msgspec.field(default_factory=list)
    pred_beta_rad: list[float] = msgspec.field(default_factory=list)
    gamma_des_rad: float = 0.0
    omega_des_radps: float = 0.0
    fxr_des_n: float = 0.0
    r_syn_radps: float = 0.0
    r_ref_radps: float = 0.0
    beta_ref_rad: float = 0.0
    v_ref_mps: float = 0.0
    v_eq_mps: float = 0.0
    # the controller's online estimate of the surface's friction coefficient (its friction scale
    # times its model's mu); 0 when the controller has none
    mu_est: float = 0.0
    e_lat_m: float = 0.0
    dphi_rad: float = 0.0
    s_m: float = 0.0

    def __post_init__(self) -> None:
        if len(self.ts_boundary_rdot_radps2) != len(self.ts_boundary_phidot_radps):
            raise ValueError("tangent-space boundary: r_dot and phi_dot lists differ in length")
        if len(self.ts_fold_rdot_radps2) != len(self.ts_fold_phidot_radps):
            raise ValueError("tangent-space fold: r_dot and phi_dot lists differ in length")
        if len(self.ts_demand) not in (0, 2) or len(self.ts_projected) not in (0, 2):
            raise ValueError("tangent-space demand/projected: expected [r_dot, phi_dot]")
        n = len(self.pred_x_m)
        if any(len(a) != n for a in (self.pred_y_m, self.pred_psi_rad, self.pred_beta_rad)) or len(
            self.pred_t_s
        ) not in (0, n):
            raise ValueError("prediction arrays differ in length")


class GatewayStatus(_Msg, frozen=True):
    """Gateway state machine and counters (10 Hz)."""

    state: Annotated[int, msgspec.Meta(ge=0, le=3)] = MODE_OFF  # MODE_*
    safe_stop_reason: str = ""
    armed_by: str = ""
    last_command_seq: int = 0
    commands_rx: _U64 = 0
    commands_rejected: _U64 = 0  # dropped: NaN/inf, implausible, bad sequence
    commands_ignored: _U64 = 0  # valid, but the gateway was not ACTIVE (before the hand-over, after a stop)
    frames_tx: _U64 = 0
    frames_rx: _U64 = 0
    crc_errors: _U64 = 0
    counter_errors: _U64 = 0
    frame_timeouts: _U64 = 0
    decode_errors: _U64 = 0  # malformed Zenoh payloads
    watchdog_trips: _U64 = 0
    saturations: _U64 = 0
    seq: int = 0


class Heartbeat(_Msg, frozen=True):
    """A service's periodic sign of life on `health/<service>`."""

    service: str = ""
    seq: int = 0
    status: Annotated[int, msgspec.Meta(ge=0, le=2)] = HEALTH_OK  # HEALTH_*
    pid: int = 0
    decode_errors: _U64 = 0
    deadline_misses: _U64 = 0
    note: str = ""


class SimTruth(_Msg, frozen=True):
    """Plant ground truth from the simulator (track frame, ISO body axes), one per control period:
    the state at the period's INS sample (`t_ns`) and what the car's actuators were told to do
    from then on (the set-points the emulated ECU applies after the chain answered). Everything a
    log row of `driftgate sim` holds that the plant knows; the path-matching columns are computed
    from it by the recorder (simulator/truthlog.py), the same in `sim` and `up --sim`."""

    seq: int = 0
    x_m: float = 0.0
    y_m: float = 0.0
    psi_rad: float = 0.0
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    yaw_rate_radps: float = 0.0
    speed_mps: float = 0.0
    beta_rad: float = 0.0
    omega_rear_radps: float = 0.0
    omega_rear_meas_radps: float = 0.0  # the rear wheel speed the last feedback cycle reported
    steer_angle_rad: float = 0.0
    engine_torque_nm: float = 0.0
    brake_torque_nm: float = 0.0
    steer_cmd_rad: float = 0.0  # set-points the ECU applies (driver fallback included)
    engine_torque_cmd_nm: float = 0.0
    brake_cmd_nm: float = 0.0
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0
    fz_rl_n: float = 0.0
    fz_rr_n: float = 0.0
    mu: float = 1.0  # surface friction scale under the rear wheels (mean)
    ecu_mode: int = 0  # MODE_* the emulated ECU applies (OFF = driver / ESC)
    gateway_mode: int = 0  # MODE_* of the last command frames (the gateway's state)
    controller_mode: int = 0  # ControllerMode of the applied command (DBC CtrlMode)


class SimClock(_Msg, frozen=True):
    """Simulated time from the time master (the simulator) in `up --sim --clock sim`.

    Participants set their clock to `t_ns`, run their timers due at it, and answer with a ClockAck
    (bus/clock.py). `phase` is reserved (always 0).
    `hello` messages (step 0, before time starts) only announce the participants; they are not
    counted (see bus/clock.py)."""

    step: int = 0
    phase: Annotated[int, msgspec.Meta(ge=0, le=1)] = 0  # 0: the time is t_ns; 1: run the timers due at t_ns
    hello: bool = False
    participants: list[str] = msgspec.field(default_factory=list)


class ClockAck(_Msg, frozen=True):
    """A participant's answer on `sim/ack/<service>`: after each input it has handled, how many
    messages it consumed and published per key (bus/clock.py counts them to see that the chain has
    answered before simulated time moves on)."""

    service: str = ""
    seq: int = 0
    step: int = 0  # the last SimClock step it handled
    ready: bool = False  # subscriptions and publishers declared
    linked: bool = False  # has seen every participant's ready ack (its links carry data)
    consumed: dict[str, int] = msgspec.field(default_factory=dict)
    published: dict[str, int] = msgspec.field(default_factory=dict)
    next_timer_ns: int = 0  # when its next timer on the control path is due
    next_ordered_timer_ns: int = 0  # ... of those whose output must settle before the instant's event


class OperatorArm(_Msg, frozen=True):
    """The operator's arming key: request a state of the gateway's arming machine.

    `request` is MODE_OFF (disarm), MODE_ARMED, MODE_ACTIVE or MODE_SAFE_STOP (the e-stop: a safe
    stop when ACTIVE, OFF otherwise, latched by the gateway until the operator disarms and re-arms).
    """

    request: Annotated[int, msgspec.Meta(ge=0, le=3)] = MODE_OFF
    operator: str = ""
    seq: int = 0


_CAN_MAX_ID_STD = 0x7FF
_CAN_MAX_ID_EXT = 0x1FFF_FFFF


class CanFrame(_Msg, frozen=True):
    """One CAN frame on `can/<bus>` (the Zenoh-backed python-can bus).

    `t_ns` is the sender's timestamp (ns, sender's clock); `sender` a random per-bus id so a bus
    can drop its own frames (like SocketCAN's default of not receiving own messages).
    """

    arbitration_id: Annotated[int, msgspec.Meta(ge=0, le=_CAN_MAX_ID_EXT)] = 0
    data: Annotated[bytes, msgspec.Meta(max_length=64)] = b""
    is_extended: bool = False
    dlc: Annotated[int, msgspec.Meta(ge=0, le=64)] = 0
    is_remote: bool = False
    is_fd: bool = False
    sender: _U64 = 0

    @property
    def timestamp_ns(self) -> int:
        return self.t_ns

    def __post_init__(self) -> None:
        if not self.is_extended and self.arbitration_id > _CAN_MAX_ID_STD:
            raise ValueError(f"standard frame id 0x{self.arbitration_id:X} > 0x7FF")
        if not self.is_fd and (len(self.data) > 8 or self.dlc > 8):
            raise ValueError("classic CAN frame longer than 8 bytes")
        if self.is_remote:
            if self.data:
                raise ValueError("remote frame with data")
        elif self.dlc != len(self.data):
            raise ValueError(f"dlc {self.dlc} != len(data) {len(self.data)}")


class NcomDatagram(_Msg, frozen=True):
    """One datagram the estimator took from its INS (`ins/ncom`): the raw bytes as they arrived and
    `t_ns`, the estimator's clock when they did: what a recording keeps of the INS, and what
    `driftgate replay` feeds the estimator again."""

    seq: int = 0
    data: Annotated[bytes, msgspec.Meta(max_length=2048)] = b""


def decode_for_key(name: str, payload: bytes | bytearray | memoryview) -> msgspec.Struct:
    """Decode `payload` as the message type the key table gives for key suffix `name`
    (e.g. "ins/state", "health/gateway", "can/vehicle"; see bus/keys.py). Raises MessageError,
    also for a key that has no entry in the table."""
    from driftgate.bus.keys import spec  # keys imports this module

    try:
        typ = spec(name).type
    except KeyError as exc:
        raise MessageError(f"no message type for key {name!r}") from exc
    return decode(payload, typ)
