"""`driftgate faults`: inject each fault mid-drift into the one chain (the cores every service
runs: OxTS emulation -> estimator -> controller -> gateway -> DBC frames -> ECU emulation, on the
simulated clock) and report, from the run it just made, what happened:

    fault -> detected after (ms) -> reaction -> outcome

- *detected after*: from the injection to the system's first reaction on the wire: the gateway's
  first drift-mode frame other than ACTIVE (SAFE_STOP, or OFF: the car handed back to the
  driver), the controller's first ABORT command, or the ECU's own fallback, whichever is first.
  A fault the chain rides through (one corrupt frame, one bad command) has no detection time;
  its outcome says it was rejected and the drift continued.
- *reaction*: the gateway's reason (its log line), the controller's and the ECU's part.
- *outcome*: the car at rest (after how long), the largest sideslip after the fault, and whether
  a frame ever asked for ACTIVE again after the reaction (it must not: every reaction latches).

Faults that need no hook come from the scenario's fault keys (`sim.*_at_s`, the ECU emulation's
driver); the others are hooks on the chain (`FaultChain`): a crashed process is a core whose
outputs stop, a corrupt bus is frames changed on their way. Over the real processes the same
faults are tested in tests/test_services_up.py; this table is the quick, complete view.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import msgspec

from driftgate.bus import messages as m



@dataclass(frozen=True)
class Fault:
    name: str
    what: str  # how it is injected
    overrides: tuple[str, ...] = ()  # scenario keys (with {t} for the injection time in s)
    hook: str = ""  # a FaultChain hook
    tolerated: bool = False  # the chain is expected to ride through it (no reaction)


FAULTS: tuple[Fault, ...] = (
    Fault("controller crash", "the controller's outputs stop (kill -9)", hook="controller_silent"),
    Fault("estimator crash", "no ins/state from then on (kill -9 of the estimator)", hook="estimator_silent"),
    Fault("INS dropout", "the INS stops sending NCOM (UDP)", ("sim.ins_dropout_at_s={t}",)),
    Fault("INS degraded", "position mode SPS, 4 satellites", ("sim.ins_degrade_at_s={t}",)),
    Fault("INS time jump", "NCOM packet time jumps +1 s", hook="ncom_time_jump"),
    Fault("feedback timeout", "the ECU's feedback frames stop", ("sim.feedback_dropout_at_s={t}",)),
    Fault("feedback replayed", "the same feedback cycle replayed from then on", hook="feedback_replay"),
    Fault("feedback bad CRC", "every feedback frame's CRC broken from then on", hook="feedback_crc"),
    Fault("command bad CRC", "every command frame's CRC broken on the way to the ECU", hook="command_crc"),
    Fault("command non-finite", "one command with a NaN steering angle", hook="command_nan_once", tolerated=True),
    Fault("commands non-finite", "every command's steering angle NaN from then on", hook="command_nan"),
    Fault("command out of range", "engine torque 1e6 Nm, steering 3 rad from then on", hook="command_range"),
    Fault("operator e-stop", "the operator's key sends SAFE_STOP", hook="operator_estop"),
    Fault("operator key released", "the operator's held key stops (dead-man)", hook="operator_released"),
    Fault("driver override", "the ECU reports DriverOverride", ("sim.driver_event=override", "sim.driver_event_at_s={t}")),
    Fault("driver brakes", "the ECU reports DriverBraking", ("sim.driver_event=brake", "sim.driver_event_at_s={t}")),
    Fault("driver steers", "5 Nm of driver torque on the wheel",
          ("sim.driver_event=steer", "sim.driver_event_at_s={t}")),
)


class FaultResult(msgspec.Struct, kw_only=True):
    fault: str
    what: str
    injected_at_s: float
    detected_after_ms: float | None
    first_reaction: str
    gateway: str  # the gateway's log line(s) after the injection
    controller_abort_after_ms: float | None
    ecu_fallback_after_ms: float | None
    at_rest_after_s: float | None
    max_beta_after_rad: float
    active_again: bool
    final_gateway_mode: str
    outcome: str
    ok: bool


def _chain_class(fault: Fault, t_inject_ns: int):
    from driftgate.simulator.runner import Chain

    class FaultChain(Chain):
        """The chain with one fault hook and a recorder of the reactions after `t_inject_ns`."""

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            codec = self.car.codec
            self._mode_id = codec.frame_id("DRIFT_MODE_CMD")
            self._cmd_ids = {codec.frame_id(n) for n in ("DRIFT_MODE_CMD", "DRIFT_STEER_CMD", "DRIFT_TORQUE_CMD",
                                                         "DRIFT_BRAKE_CMD")}
            self.first_non_active: tuple[int, int] | None = None  # (t, mode) of the gateway's reaction
            self.active_after_reaction = False
            self.first_abort: int | None = None
            self.ecu_fallback: int | None = None
            self.truth_rows: list[tuple[int, float, float, int]] = []  # (t, V, beta, gateway mode requested)
            self.fault_events: list[str] = []
            self._replay: list[tuple[int, bytes]] | None = None
            self._nan_sent = False
            self._fallbacks0: int | None = None

        # --- hooks
        def _command(self, cmd, t, debug=None):
            if t >= t_inject_ns:
                if fault.hook == "controller_silent":
                    return
                if fault.hook == "command_nan" or (fault.hook == "command_nan_once" and not self._nan_sent):
                    cmd = msgspec.structs.replace(cmd, steer_angle_rad=math.nan)
                    self._nan_sent = True
                elif fault.hook == "command_range":
                    cmd = msgspec.structs.replace(cmd, steer_angle_rad=3.0, engine_torque_nm=1e6)
                if cmd.mode == m.ControllerMode.ABORT and self.first_abort is None:
                    self.first_abort = t
            super()._command(cmd, t, debug)

        def _ins_state(self, ins, t):
            if fault.hook == "estimator_silent" and t >= t_inject_ns:
                return
            super()._ins_state(ins, t)

        def ncom(self, packet, t):
            if fault.hook == "ncom_time_jump" and t >= t_inject_ns:
                packet = _shift_ncom_time(packet, 1000)
            super().ncom(packet, t)

        def feedback(self, frames, t):
            if t >= t_inject_ns:
                if fault.hook == "feedback_replay":
                    if self._replay is None:
                        self._replay = list(frames)
                    frames = self._replay
                elif fault.hook == "feedback_crc":
                    frames = [(fid, _flip(data)) for fid, data in frames]
            super().feedback(frames, t)

        def _frames_to_car(self, frames, t):
            if t >= t_inject_ns:
                codec = self.car.codec
                for fid, data in frames:
                    if fid == self._mode_id:
                        mode = int(codec.decode_frame(fid, data)[1]["Mode"])
                        if mode != m.MODE_ACTIVE and self.first_non_active is None:
                            self.first_non_active = (t, mode)
                        elif mode == m.MODE_ACTIVE and self.first_non_active is not None:
                            self.active_after_reaction = True
                if fault.hook == "command_crc":
                    frames = [(fid, _flip(data)) if fid in self._cmd_ids else (fid, data) for fid, data in frames]
            super()._frames_to_car(frames, t)

        def instant(self, t):
            if t >= t_inject_ns and fault.hook in ("operator_estop", "operator_released") \
                    and not isinstance(self.op, _Operator):
                self.op = _Operator(fault.hook, self.op)
            super().instant(t)

        def truth(self, msg):
            t = msg.t_ns
            if t >= t_inject_ns:
                fb = self.car.ecu.fallbacks
                if self._fallbacks0 is None:
                    self._fallbacks0 = fb
                elif fb > self._fallbacks0 and self.ecu_fallback is None:
                    self.ecu_fallback = t
                self.truth_rows.append((t, msg.speed_mps, msg.beta_rad, msg.gateway_mode))
            super().truth(msg)

        def _gateway_events(self):
            if self.gw.events:
                self.fault_events.extend(self.gw.events)
            super()._gateway_events()

    return FaultChain


class _Operator:
    """The operator's key after the injection: an e-stop (SAFE_STOP requested at 10 Hz), or nothing
    (the key let go: the gateway's dead-man)."""

    def __init__(self, kind: str, script):
        self.kind, self.script = kind, script

    def on_timer(self, t_ns: int):
        if self.kind == "operator_released":
            return None
        self.script.seq += 1
        return m.OperatorArm(t_ns=t_ns, request=m.MODE_SAFE_STOP, operator="faults", seq=self.script.seq)


def _flip(data: bytes) -> bytes:
    b = bytearray(data)
    b[0] ^= 0x01  # one bit: a CRC-8 detects every single-bit error
    return bytes(b)


def _shift_ncom_time(packet: bytes, dt_ms: int) -> bytes:
    """The packet with its batch-A time (bytes 1-2, ms in the minute) moved by dt_ms, checksums
    recomputed: a packet-time jump, not a corrupt packet."""
    from driftgate.estimator.ncom import I_CHK1, I_CHK2, I_CHK3, checksum

    b = bytearray(packet)
    t = (int.from_bytes(b[1:3], "little") + dt_ms) % 60000
    b[1:3] = t.to_bytes(2, "little")
    for i in (I_CHK1, I_CHK2, I_CHK3):
        b[i] = checksum(b, i)
    return bytes(b)


def run_fault(fault: Fault, *, scenario: str = "figure8", at_s: float = 20.0, after_s: float = 15.0,
              overrides: tuple[str, ...] = ()) -> FaultResult:
    from driftgate.simulator.runner import run
    from driftgate.simulator.scenario import apply_overrides, load_scenario

    keys = [o.format(t=at_s) for o in fault.overrides] + [f"sim.max_time_s={at_s + after_s}"] + list(overrides)
    sc = apply_overrides(load_scenario(scenario), keys)
    t_inj = int(round(at_s * 1e9))
    holder: dict = {}
    base = _chain_class(fault, t_inj)

    def make(*a, **kw):
        holder["chain"] = c = base(*a, **kw)
        return c

    run(sc, chain_cls=make)
    c = holder["chain"]
    ms = (lambda t: None if t is None else (t - t_inj) * 1e-6)
    reacts = [(c.first_non_active[0], f"gateway {m.MODE_NAMES[c.first_non_active[1]]}")] if c.first_non_active else []
    if c.first_abort is not None:
        reacts.append((c.first_abort, "controller ABORT"))
    if c.ecu_fallback is not None:
        reacts.append((c.ecu_fallback, "ECU fallback"))
    first = min(reacts) if reacts else None
    rows = c.truth_rows
    rest = next((t for t, v, _b, _g in rows if abs(v) < 0.1), None)
    max_beta = max((abs(b) for _t, _v, b, _g in rows), default=0.0)
    final_mode = m.MODE_NAMES.get(rows[-1][3], str(rows[-1][3])) if rows else "?"
    if fault.tolerated:
        ok = first is None and not c.active_after_reaction
        outcome = ("rejected, drift continued" if ok else "NOT tolerated") + f" (peak beta {max_beta:.2f} rad)"
    else:
        ok = first is not None and rest is not None and not c.active_after_reaction and max_beta < 1.2
        outcome = (f"at rest after {(rest - t_inj) * 1e-9:.1f} s" if rest is not None else "NOT at rest") + \
            f", peak beta {max_beta:.2f} rad" + (", ACTIVE again" if c.active_after_reaction else ", latched")
    return FaultResult(
        fault=fault.name, what=fault.what, injected_at_s=at_s,
        detected_after_ms=ms(first[0]) if first else None, first_reaction=first[1] if first else "none",
        gateway="; ".join(_short(e) for e in c.fault_events[:2]) or "-",
        controller_abort_after_ms=ms(c.first_abort), ecu_fallback_after_ms=ms(c.ecu_fallback),
        at_rest_after_s=None if rest is None else (rest - t_inj) * 1e-9, max_beta_after_rad=max_beta,
        active_again=c.active_after_reaction, final_gateway_mode=final_mode, outcome=outcome, ok=ok)


def _short(line: str) -> str:
    # "SAFE_STOP (watchdog_timeout) on timer at t=20.030 s: last good ..." -> "SAFE_STOP (watchdog_timeout)"
    head = line.split(" on ", 1)[0]
    return head if len(head) < 60 else head[:57] + "..."


def table(results: list[FaultResult]) -> str:
    rows = ["| fault | injected | detected after | first reaction | gateway | outcome |",
            "|---|---|---|---|---|---|"]
    for r in results:
        det = "-" if r.detected_after_ms is None else f"{r.detected_after_ms:.0f} ms"
        extra = []
        if r.controller_abort_after_ms is not None and not r.first_reaction.startswith("controller"):
            extra.append(f"controller ABORT at {r.controller_abort_after_ms:.0f} ms")
        if r.ecu_fallback_after_ms is not None and not r.first_reaction.startswith("ECU"):
            extra.append(f"ECU fallback at {r.ecu_fallback_after_ms:.0f} ms")
        react = r.first_reaction + (f" ({', '.join(extra)})" if extra else "")
        rows.append(f"| {r.fault} | {r.what} | {det} | {react} | {r.gateway} | {r.outcome}"
                    f"{'' if r.ok else ' **FAILED**'} |")
    return "\n".join(rows) + "\n"


@dataclass
class FaultsRun:
    results: list[FaultResult] = field(default_factory=list)
    wall_s: float = 0.0


def run_all(names: list[str] | None = None, *, at_s: float = 20.0, scenario: str = "figure8",
            progress=None) -> FaultsRun:
    chosen = [f for f in FAULTS if not names or f.name in names]
    out = FaultsRun()
    t0 = time.perf_counter()
    for f in chosen:
        r = run_fault(f, scenario=scenario, at_s=at_s)
        out.results.append(r)
        if progress is not None:
            progress(r)
    out.wall_s = time.perf_counter() - t0
    return out
