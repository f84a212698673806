"""`driftgate replay DIR`: process replay of a recording (monitor/recorder.py), as openpilot's
process replay does it: each core of the car gets the inputs its service took during the drive,
through the same code, and its outputs are compared with the outputs the service published.

- estimator: the INS's datagrams (`ncom.bin`, with their arrival times) and `vehicle/feedback`
  -> `ins/state` (compared by seq);
- controller: `ins/state` and `vehicle/feedback` -> `control/command` (by seq);
- gateway: `control/command`, `operator/arm` and the car's feedback frames (`can.asc`'s frames
  from the car; in the MCAP too) -> `vehicle/feedback`, `gateway/status` (by seq) and its own
  command frames (in order).

Each core runs alone on the recorded inputs, so a divergence is that core's: the report names
the first one (key, seq, field, recorded and replayed values). Time is the services' own clock,
as recorded: every message carries its sender's `t_ns`; the services' timers (the gateway's
watchdog and feedback timeouts, the estimator's staleness, the controller's INS watch) fire on
the 10 ms grid at the instants of the recording (`sim/clock` on the simulated clock; the inputs'
stamps otherwise), before the inputs of the same instant, as a service's shell runs them. On the
simulated clock the replay is exact; a wall-clock recording (the car) replays the same inputs,
but its timers fired at wall-clock moments the recording does not hold exactly, so timer-made
outputs (safe-stop frames, feedback timeouts) may diverge in their stamps.

The cores' configurations come from the recording's folder when `up --sim --record` copied
them there (`gateway.toml`, `estimator.toml`, `controller.toml`, `mission.toml`), else the
defaults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from driftgate.bus import keys
from driftgate.bus import messages as m

PERIODIC_HZ = 100.0  # the keys of every control period (where a cut recording ends: Recording.end_ns)

TIMER_NS = 10_000_000  # every service's timer period on the control path


@dataclass
class Divergence:
    core: str
    key: str
    seq: int
    field: str
    recorded: Any
    replayed: Any

    def line(self) -> str:
        return (f"{self.core}: first divergence on {self.key} seq {self.seq}: {self.field} recorded "
                f"{self.recorded!r}, replayed {self.replayed!r}")


@dataclass
class CoreResult:
    core: str
    compared: dict[str, int] = field(default_factory=dict)
    divergence: Divergence | None = None


@dataclass
class Recording:
    """The decoded messages of a recording: key suffix -> [message] in recorded order."""

    vehicle: str
    msgs: dict[str, list[Any]]
    ncom: list[tuple[int, bytes]]
    dir: Path

    def get(self, name: str) -> list[Any]:
        return self.msgs.get(name, [])

    @property
    def complete(self) -> bool:
        """The recorder closed its files (it wrote its summary): every file runs to the end."""
        from driftgate.monitor.recorder import SUMMARY_FILE

        return (self.dir / SUMMARY_FILE).exists()

    def end_ns(self, uses_ncom: bool) -> int:
        """Where a replay stops: the last message. A recording cut off (the recorder killed, a
        power loss: no summary) ends its files at slightly different moments, so a core fed from
        two of them replays up to the earlier end."""
        ends = [max((x.t_ns for xs in self.msgs.values() for x in xs), default=0)]
        if not self.complete:
            # every stream of the control period still running: a frame whose command the
            # recorder did not get before it died cannot be replayed (the router delivers the keys
            # of one instant in no fixed order)
            for name, xs in self.msgs.items():
                try:
                    periodic = keys.spec(name).rate_hz >= PERIODIC_HZ
                except KeyError:
                    periodic = False
                if periodic and xs:
                    ends.append(max(x.t_ns for x in xs))
            if uses_ncom and self.ncom:
                ends.append(self.ncom[-1][0])
        return min(ends)


def load(directory: str | Path) -> Recording:
    from driftgate.monitor.recorder import MCAP_FILE, NCOM_FILE, read_mcap, read_ncom

    d = Path(directory)
    if not (d / MCAP_FILE).exists():
        raise FileNotFoundError(f"{d}: no {MCAP_FILE} (not a recording of `driftgate record`)")
    msgs: dict[str, list[Any]] = {}
    vehicle = None
    for topic, _schema, _log, _pub, data in read_mcap(d / MCAP_FILE):
        v, name = keys.split_key(topic)
        vehicle = vehicle or v
        try:
            msgs.setdefault(name, []).append(m.decode(data, keys.spec(name).type))
        except (KeyError, m.MessageError):
            continue
    ncom = read_ncom(d / NCOM_FILE) if (d / NCOM_FILE).exists() else \
        [(x.t_ns, bytes(x.data)) for x in msgs.get("ins/ncom", [])]
    return Recording(vehicle or keys.DEFAULT_VEHICLE, msgs, ncom, d)


def _instants(rec: Recording, times: list[int]) -> list[int]:
    clock = [c.t_ns for c in rec.get("sim/clock") if not c.hello]
    return sorted(set(clock) | set(times))


def _compare(core: str, key: str, recorded: list, replayed: list, res: CoreResult, skip: tuple[str, ...] = ()) -> None:
    """By seq: every recorded message of `key` within the replayed range must be replayed equal."""
    res.compared[key] = 0
    if res.divergence is not None:
        return
    mine = {x.seq: x for x in replayed}
    for rx in recorded:
        px = mine.get(rx.seq)
        if px is None:
            if replayed and rx.seq > max(mine):
                break  # recorded after the replay's inputs ended
            res.divergence = Divergence(core, key, rx.seq, "(message)", "present", "missing")
            return
        for f in rx.__struct_fields__:
            if f in skip:
                continue
            a, b = getattr(rx, f), getattr(px, f)
            if a != b and not (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
                res.divergence = Divergence(core, key, rx.seq, f, a, b)
                return
        res.compared[key] += 1


def _load_cfg(rec: Recording, name: str, typ):
    """The service's config as recorded, without what belongs to the machine it ran on (its
    Zenoh endpoints, CPUs, clock): the cores' settings only."""
    import tomllib

    p = rec.dir / f"{name}.toml"
    if not p.exists():
        return typ()
    raw = tomllib.loads(p.read_text())
    for machine in ("zenoh", "realtime", "clock"):
        raw.pop(machine, None)
    try:
        return msgspec.convert(raw, typ)
    except msgspec.ValidationError as exc:
        raise ValueError(f"{p}: {exc}") from None


def replay_estimator(rec: Recording) -> CoreResult:
    from driftgate.estimator.core import EstimatorCore
    from driftgate.estimator.frames import GeodeticOrigin
    from driftgate.estimator.service import EstimatorServiceConfig, estimator_config

    cfg = _load_cfg(rec, "estimator", EstimatorServiceConfig)
    core = EstimatorCore(GeodeticOrigin(cfg.origin_lat_deg, cfg.origin_lon_deg, cfg.origin_alt_m), estimator_config(cfg))
    events: list[tuple[int, int, int, str, Any]] = []
    for i, fb in enumerate(rec.get("vehicle/feedback")):
        events.append((fb.t_ns, 0, i, "fb", fb))
    for i, (t, data) in enumerate(rec.ncom):
        events.append((t, 2, i, "ncom", data))
    tick_ns = int(cfg.stale_republish_s * 1e9)
    out: list[m.InsState] = []
    _drive(rec, events, [(tick_ns, lambda t: out.append(s) if (s := core.tick(t)) is not None else None)],
           {"fb": lambda x, t: core.on_feedback(x),
            "ncom": lambda x, t: out.append(s) if (s := core.on_ncom(x, t)) is not None else None}, uses_ncom=True)
    res = CoreResult("estimator")
    _compare("estimator", "ins/state", rec.get("ins/state"), out, res)
    return res


def replay_controller(rec: Recording) -> CoreResult:
    from driftgate.controller.base import make_controller
    from driftgate.controller.node import TIMER_PERIOD_NS, ControllerNode
    from driftgate.controller.service import ControllerServiceConfig
    from driftgate.mission.build import build_mission
    from driftgate.mission.config import mission_with_overrides

    cfg = _load_cfg(rec, "controller", ControllerServiceConfig)
    mission_src = str(rec.dir / "mission.toml") if (rec.dir / "mission.toml").exists() else cfg.mission
    mission = build_mission(mission_with_overrides(mission_src, list(cfg.overrides)))
    node = ControllerNode(make_controller(mission), reset_on_activate=cfg.reset_on_activate,
                          debug_every=cfg.debug_every, debug_tangent_space=cfg.debug_tangent_space)
    events = [(fb.t_ns, 0, i, "fb", fb) for i, fb in enumerate(rec.get("vehicle/feedback"))]
    events += [(s.t_ns, 2, s.seq, "ins", s) for s in rec.get("ins/state")]
    out: list[m.ControlCommand] = []
    _drive(rec, events, [(TIMER_PERIOD_NS, lambda t: out.append(c) if (c := node.on_timer(t)) is not None else None)],
           {"fb": lambda x, t: node.on_feedback(x), "ins": lambda x, t: out.append(node.on_ins(x)[0])})
    res = CoreResult("controller")
    _compare("controller", "control/command", rec.get("control/command"), out, res)
    return res


def replay_gateway(rec: Recording) -> CoreResult:
    from driftgate.gateway.codec import Codec
    from driftgate.gateway.node import TIMER_PERIOD_NS, GatewayNode
    from driftgate.gateway.service import GatewayServiceConfig, node_config

    cfg = _load_cfg(rec, "gateway", GatewayServiceConfig)
    codec = Codec(cfg.dbc) if cfg.dbc else Codec()
    node = GatewayNode(node_config(cfg), codec)
    bus = f"can/{cfg.can_channel}"
    cmd_ids = {codec.frame_id(n) for n in ("DRIFT_MODE_CMD", "DRIFT_STEER_CMD", "DRIFT_TORQUE_CMD", "DRIFT_BRAKE_CMD")}
    frames_rec = rec.get(bus)
    events = [(a.t_ns, 1, a.seq, "op", a) for a in rec.get("operator/arm")]
    events += [(c.t_ns, 2, c.seq, "cmd", c) for c in rec.get("control/command")]
    events += [(f.t_ns, 2, i, "frame", f) for i, f in enumerate(frames_rec) if f.arbitration_id not in cmd_ids]
    fbs: list[m.VehicleFeedback] = []
    stats: list[m.GatewayStatus] = []
    sent: list[tuple[int, bytes]] = []

    def frames(fr) -> None:
        sent.extend((fid, bytes(data)) for fid, data in fr)

    def timer(t: int) -> None:
        o = node.on_timer(t)
        frames(o.frames)
        if o.feedback is not None:
            fbs.append(o.feedback)
        if o.status is not None:
            stats.append(o.status)

    def on_frame(f, t: int) -> None:
        o = node.on_frame(f.arbitration_id, f.data, f.is_extended, t)
        frames(o.frames)
        if o.feedback is not None:
            fbs.append(o.feedback)

    t_end = _drive(rec, events, [(TIMER_PERIOD_NS, timer)],
           {"op": lambda x, t: node.on_operator(x, t), "cmd": lambda x, t: frames(node.on_command(x, t)),
            "frame": on_frame})
    res = CoreResult("gateway")
    _compare("gateway", "vehicle/feedback", rec.get("vehicle/feedback"), fbs, res)
    _compare("gateway", "gateway/status", rec.get("gateway/status"), stats, res)
    if res.divergence is None:  # its command frames, in order
        recorded = [(f.arbitration_id, bytes(f.data), f.t_ns) for f in frames_rec
                    if f.arbitration_id in cmd_ids and f.t_ns <= t_end]
        res.compared[bus] = 0
        for k, (fid, data, _t) in enumerate(recorded):
            if k >= len(sent):
                break
            if (fid, data) != sent[k]:
                res.divergence = Divergence("gateway", bus, k, "frame (id, data)", (fid, data.hex()),
                                            (sent[k][0], sent[k][1].hex()))
                break
            res.compared[bus] += 1
        if res.divergence is None and len(sent) < len(recorded):
            res.divergence = Divergence("gateway", bus, len(sent), "(frame)", "present", "missing")
    return res


def _drive(rec: Recording, events: list, timers: list, handlers: dict, uses_ncom: bool = False) -> int:
    """Feed `events` (t_ns, order, tiebreak, kind, payload) to `handlers` in time order, the
    timers (period_ns, fn) first at every instant of the recording where they are due."""
    from driftgate.bus.clock import PeriodicTimer

    events.sort(key=lambda e: e[:3])
    t_end = rec.end_ns(uses_ncom)
    events = [e for e in events if e[0] <= t_end]
    instants = [t for t in _instants(rec, [e[0] for e in events]) if t <= t_end]
    pts = [(PeriodicTimer(p), fn) for p, fn in timers]
    k = 0
    n = len(events)
    for t in instants:
        # a feedback stamped at this instant came from the gateway's own timer, which a shell
        # runs before the other participants' timers of the instant (order 0)
        while k < n and events[k][0] == t and events[k][1] == 0:
            handlers[events[k][3]](events[k][4], t)
            k += 1
        for timer, fn in pts:
            if timer.due(t):
                fn(t)
        while k < n and events[k][0] <= t:
            handlers[events[k][3]](events[k][4], events[k][0])
            k += 1
    return t_end


def to_rrd(directory: str | Path, path: str | Path) -> int:
    """A Rerun recording of a recording, with the default trackside blueprint: every recorded
    message, in the order it was recorded, through what the live monitor draws (MonitorCore);
    the track from the recording's mission. Returns the number of messages drawn."""
    import uuid

    from driftgate.monitor.recorder import MCAP_FILE, read_mcap
    from driftgate.monitor.rerun_bridge import RerunBridge
    from driftgate.monitor.service import MonitorCore

    d = Path(directory)
    # time since the recording's first message (a drive on the car carries the machine's monotonic clock)
    bridge = RerunBridge(f"replay-{d.name}-{uuid.uuid4().hex[:8]}", save_path=str(path), scalar_batch=100,
                         rebase_time=True)
    n = 0
    try:
        bridge.rec.send_recording_name(f"driftgate recording {d.name}")
        if (d / "mission.toml").exists():
            from driftgate.mission.build import build_mission
            from driftgate.mission.config import mission_with_overrides

            bridge.log_track(build_mission(mission_with_overrides(str(d / "mission.toml"), [])).traj.to_table())
        monitor = MonitorCore(bridge)
        for topic, _schema, _log, _pub, data in read_mcap(d / MCAP_FILE):
            _v, name = keys.split_key(topic)
            if name in ("ins/state", "control/command", "control/debug", "vehicle/feedback", "gateway/status",
                        "sim/truth") or name.startswith("health/"):
                try:
                    monitor.on_message(name, m.decode(data, keys.spec(name).type))
                    n += 1
                except m.MessageError:
                    continue
    finally:
        bridge.close()
    return n


def replay(directory: str | Path) -> list[CoreResult]:
    rec = load(directory)
    return [replay_estimator(rec), replay_controller(rec), replay_gateway(rec)]


def report(results: list[CoreResult]) -> tuple[str, bool]:
    lines, ok = [], True
    for r in results:
        counts = ", ".join(f"{k} {n}" for k, n in r.compared.items())
        if r.divergence is None:
            lines.append(f"{r.core}: no divergence ({counts} compared)")
        else:
            ok = False
            lines.append(r.divergence.line() + f" (after {counts} equal)")
    return "\n".join(lines), ok

