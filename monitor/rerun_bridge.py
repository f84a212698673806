"""Rerun bridge: logs driftgate's state, commands and controller debug to one Rerun entity tree.

Used by the monitor service (live, from `control/debug`, `ins/state`, `control/command`,
`vehicle/feedback`, `gateway/status`: `log_control_debug`, `log_ins_state`, `log_command`, ...)
and by `driftgate sim --rrd FILE`, which feeds the same wire messages from the in-process chain
through the same `MonitorCore` (monitor/service.py). It reads the wire and nothing else: it imports
nothing from the controller. Never in the control path: the bridge only reads what it is given.

Entity tree (DESIGN.md "Rerun"; constants in blueprint.py)::

    world/track                 static reference path (drift segments highlighted)
    world/car                   oriented car outline with its wheels, the front ones steered
                                (+ world/car/velocity: course-angle arrow; world/car/frame: the
                                car's frame, heading up, which the car view looks from)
    world/trail                 recent CG path, decimated
    world/prediction            the predictor's horizon (x, y); world/prediction/car: the car's
                                outline where the predictor puts it at the horizon's end
    tangent_space/boundary      achievable (r_dot, phi_dot) set, closed polyline
    tangent_space/fold          fold line of the NMI map (NaN-split)
    tangent_space/demand        (r_dot_des, phi_dot_des)
    tangent_space/projected     (r_dot, phi_dot) achieved after the projection
    plots/<panel>/<series>      scalars, every step (see blueprint.PLOTS)
    status/mode                 controller mode and NMI status (markdown, on change)
    status/gateway              gateway state and counters (markdown; live, monitor service)
    status/health               the services' heartbeats: state, stage latency, misses, errors
    status/events               the timeline: controller mode, gateway state, path segment

Time: one timeline, "sim_time" (a duration in seconds, from the step / message time). Rerun's
automatic wall-clock `log_time` and `log_tick` timelines are switched off.

Decimation: scalars every `log_step`; world and tangent space on every `decimation`-th call
(`due` tells the caller whether the next call is such a step, so the costly tangent-space
boundary is computed only then). Scalars are buffered and sent as columns (`send_columns`) every
`scalar_batch` steps and on `flush()`/`close()`: one `rr.log` per scalar costs ~0.1 ms, which
would make a 100 Hz run with 14 series spend most of its time in Rerun.

Sinks: `save_path` (an .rrd file sink), `grpc_addr` (host a gRPC server on a loopback address
"127.0.0.1:PORT", or connect to an existing one with a "rerun+http://…/proxy" URL), `spawn`
(start a native viewer bound to 127.0.0.1 and stream to it). No sink: an in-memory recording
(`bridge.memory`). Rerun's own `serve_grpc` binds 0.0.0.0, so the bridge builds the
`GrpcServerSink` itself with an explicit loopback bind address.
"""

from __future__ import annotations

import ipaddress
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import rerun as rr

from driftgate.bus.messages import MODE_NAMES, ControlCommand, ControlDebug, GatewayStatus, InsState, VehicleFeedback
from driftgate.bus.messages import ControllerMode as Mode

from . import blueprint as bp

# Display transform: Rerun's 2-D view is y-down; mirror y so that the ISO track frame (y left of
# x, i.e. "north" when x is "east") and phi_dot point up on screen. Data keep their true values.
Y_UP = rr.Transform3D(scale=[1.0, -1.0, 1.0])

CAR_LENGTH_M = 5.05  # AMG GT 63 S 4-door outline (drawing only)
CAR_WIDTH_M = 1.95
# wheels (drawing only): axle positions from the CG [m], half track [m], tire length and width [m]
WHEEL_X_M = (1.55, -1.50)
WHEEL_Y_M = 0.83
WHEEL_SIZE_M = (0.72, 0.30)
VELOCITY_ARROW_S = 0.5  # the course arrow is V * this long [m] (beyond the predicted car)
TICK_LABEL_Y = -0.09  # the tangent space's r_dot tick labels, just below its axis (scaled units)
NOTE_Y = 0.25  # the tangent space's note (log_note), scaled units
STATUS_PERIOD_S = 0.5  # the text panels are redrawn at most this often (and at every change of state)

_COL_TRACK = (150, 150, 150)
_COL_TRACK_DRIFT = (230, 140, 40)
_COL_CAR = {"grip": (60, 140, 230), "drift": (240, 120, 30), "recovery": (240, 210, 40), "abort": (220, 40, 40),
            "idle": (160, 160, 160)}
_COL_TRAIL = (60, 200, 120)
_COL_PRED = (220, 60, 200)
_COL_BOUNDARY = (90, 160, 255)
_COL_FOLD = (170, 100, 230)
_COL_DEMAND = (230, 50, 50)
_COL_PROJECTED = (40, 200, 80)

# panel/series colours (reference dashed-looking grey, commands orange)
_SERIES_COLOURS = {
    "beta": (60, 140, 230), "beta_ref": (150, 150, 150),
    "r": (60, 140, 230), "r_ref": (150, 150, 150),
    "V": (60, 140, 230), "V_ref": (150, 150, 150), "V_eq": (230, 140, 40),
    "e_lat": (220, 60, 60),
    "delta": (60, 140, 230), "delta_cmd": (230, 140, 40),
    "tau": (60, 140, 230), "tau_cmd": (230, 140, 40), "brake": (220, 40, 40), "brake_cmd": (240, 150, 150),
    "omega": (60, 140, 230), "omega_des": (230, 140, 40), "gamma_des": (230, 140, 40), "fxr_des": (230, 140, 40),
    "mu_est": (230, 140, 40), "mu_true": (150, 150, 150),
}
_SERIES_WIDTH = {"V_eq": 3.0}  # V_eq runs on V_ref for long stretches: wider, so it shows beside it

_LOOPBACK_NAMES = {"localhost": "127.0.0.1"}


def _mode_name(mode: int) -> str:
    try:
        return Mode(int(mode)).name
    except ValueError:
        return f"mode {int(mode)}"


_DRIFT_MODES = frozenset(int(m) for m in (Mode.DRIFT_ENTRY, Mode.DRIFT, Mode.EXIT))
_GRIP_MODES = frozenset(int(m) for m in (Mode.LAUNCH, Mode.RETURN))


def _mode_kind(mode: int) -> str:
    m = int(mode)
    if m in _DRIFT_MODES:
        return "drift"
    if m == Mode.ABORT:
        return "abort"
    if m == Mode.RECOVERY:
        return "recovery"
    if m in _GRIP_MODES:
        return "grip"
    return "idle"


def _drift_mode(mode: int) -> bool:
    return int(mode) in _DRIFT_MODES


# the NMI's solution kinds (controller/nmi.py STATUS_*): exact inversion inside the region, the
# YSPP projection onto its boundary, the closest achievable r_dot, none
_TS_STATUS_NAMES = {0: "inside", 1: "YSPP", 2: "closest r_dot", 3: "none", 4: "collapsed thrust range"}


def parse_grpc_addr(addr: str) -> tuple[str, Any]:
    """("client", url) for a rerun+http(s):// or rerun:// URL, ("server", (ip, port)) for
    "HOST:PORT" / "PORT". A hosted server must bind a loopback address (ValueError otherwise)."""
    addr = addr.strip()
    if addr.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        return "client", addr
    host, sep, port_s = addr.rpartition(":")
    if not sep:
        host, port_s = "127.0.0.1", addr
    host = host.strip("[]") or "127.0.0.1"
    host = _LOOPBACK_NAMES.get(host, host)
    try:
        port = int(port_s)
        ip = ipaddress.ip_address(host)
    except ValueError as exc:
        raise ValueError(f"gRPC address {addr!r}: expected HOST:PORT with a loopback IP or a rerun+http:// URL") from exc
    if not (0 < port < 65536):
        raise ValueError(f"gRPC address {addr!r}: port out of range")
    if not ip.is_loopback:
        raise ValueError(f"gRPC address {addr!r}: the gRPC server must listen on a loopback address (127.0.0.1)")
    return "server", (str(ip), port)


def _wait_port(host: str, port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def _rerun_cli() -> str:
    cand = Path(sys.executable).with_name("rerun")
    if cand.exists():
        return str(cand)
    found = shutil.which("rerun")
    if found is None:
        raise RuntimeError("the `rerun` CLI (rerun-sdk) is not on PATH")
    return found


def spawn_viewer(port: int = 9876, timeout_s: float = 10.0) -> str:
    """Start a native Rerun viewer listening on 127.0.0.1:port (analytics disabled first) and
    return its proxy URL. Not used by tests (no screen)."""
    exe = _rerun_cli()
    subprocess.run([exe, "analytics", "disable"], check=False, capture_output=True)
    env = dict(os.environ, RERUN_APP_ONLY="true")
    subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(port)], env=env,
                     stdin=subprocess.DEVNULL, start_new_session=True)
    if not _wait_port("127.0.0.1", port, timeout_s):
        raise RuntimeError(f"Rerun viewer did not come up on 127.0.0.1:{port}")
    return f"rerun+http://127.0.0.1:{port}/proxy"


def _car_outline(x: float, y: float, psi: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    hl, hw = 0.5 * length, 0.5 * width
    # body-frame outline (closed), the nose pointed so that the heading reads at a glance
    body = np.array([[-hl, -hw], [hl - 0.6, -hw], [hl, 0.0], [hl - 0.6, hw], [-hl, hw], [-hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return body @ rot.T + np.array([x, y])


def _car_drawing(x: float, y: float, psi: float, delta: float) -> list[np.ndarray]:
    """The car outline and its four wheels (the front ones turned by the road-wheel angle delta),
    closed polylines in the track frame."""
    c, s = math.cos(psi), math.sin(psi)
    rot_t = np.array([[c, s], [-s, c]])  # row vectors @ rot_t = rotation by psi
    hl, hw = 0.5 * WHEEL_SIZE_M[0], 0.5 * WHEEL_SIZE_M[1]
    tire = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    cd, sd = math.cos(delta), math.sin(delta)
    steered = tire @ np.array([[cd, sd], [-sd, cd]])
    strips = [_car_outline(x, y, psi, CAR_LENGTH_M, CAR_WIDTH_M)]
    for ax, shape in ((WHEEL_X_M[0], steered), (WHEEL_X_M[1], tire)):
        for side in (WHEEL_Y_M, -WHEEL_Y_M):
            strips.append((shape + np.array([ax, side])) @ rot_t + np.array([x, y]))
    return strips


def car_frame_transform(x: float, y: float, psi: float) -> rr.Transform3D:
    """world_from_frame of the car view's frame (bp.CAR_FRAME): origin at the CG; on screen (x
    right, y down) the car's heading points up and its left to the left, i.e. the frame's (u, v)
    is the car's (x, y) = (-v, -u): a rotation by psi after a reflection, so that the picture is
    not mirrored (the world is drawn under the Y_UP mirror)."""
    c, s = math.cos(psi), math.sin(psi)
    m = np.eye(3)
    m[:2, :2] = np.array([[c, -s], [s, c]]) @ np.array([[0.0, -1.0], [-1.0, 0.0]])
    return rr.Transform3D(translation=[x, y, 0.0], mat3x3=m)


_LAT_RE = re.compile(r"lat_ms p50/p99/max=([0-9.]+)/([0-9.]+)/([0-9.]+)")


def _health_latency(note: str) -> str:
    """"p50 / p99" of the stage latency a service reports in its heartbeat's note, or "-"."""
    mt = _LAT_RE.search(note or "")
    return f"{float(mt.group(1)):.2f} / {float(mt.group(2)):.2f}" if mt else "-"


def _md_lines(lines: list[str]) -> str:
    """Markdown lines with hard line breaks (no paragraph gaps: the text panels are short)."""
    return "  \n".join(lines)


class _Segments:
    """The reference path's segments (reference.parquet's `segment` column, in order along s)
    and which one a path progress s lies in, with 0.5 m of hysteresis at each boundary so that
    path-matching jitter at a boundary does not log the same change twice."""

    HYSTERESIS_M = 0.5

    def __init__(self, s: np.ndarray, names: np.ndarray, drift: np.ndarray):
        change = np.flatnonzero(names[1:] != names[:-1]) + 1
        first = np.concatenate([[0], change]).astype(int)
        self.start = np.asarray(s, float)[first]
        self.names = [str(names[i]) for i in first]
        self.drift = [bool(drift[i]) for i in first]
        self.current: int | None = None

    def __len__(self) -> int:
        return len(self.names)

    def update(self, s_m: float) -> int | None:
        """The segment index now, if it changed (else None)."""
        i = int(np.searchsorted(self.start, s_m, side="right")) - 1
        i = min(max(i, 0), len(self.names) - 1)
        if i == self.current:
            return None
        if self.current is not None:  # inside the new segment by the hysteresis, or stay
            lo = self.start[i] + (self.HYSTERESIS_M if i > 0 else -math.inf)
            hi = self.start[i + 1] - self.HYSTERESIS_M if i + 1 < len(self.start) else math.inf
            if not lo <= s_m <= hi:
                return None
        self.current = i
        return i

    def label(self, i: int) -> str:
        return f"segment {i + 1}/{len(self.names)} {self.names[i]}" + (" (drift)" if self.drift[i] else "")


def _nan_split(points: np.ndarray) -> list[np.ndarray]:
    """Runs of >= 2 finite rows of an (n, 2) array."""
    ok = np.all(np.isfinite(points), axis=1)
    strips: list[np.ndarray] = []
    start = None
    for i, good in enumerate(ok):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if i - start >= 2:
                strips.append(points[start:i])
            start = None
    if start is not None and len(points) - start >= 2:
        strips.append(points[start:])
    return strips


class RerunBridge:
    """One Rerun recording of one run (or one live session)."""

    def __init__(
        self,
        recording_id: str,
        spawn: bool = False,
        save_path: str | os.PathLike | None = None,
        grpc_addr: str | None = None,
        *,
        application_id: str = "driftgate",
        decimation: int = 5,
        trail_points: int = 300,
        scalar_batch: int = 10,
        blueprint: Any | None = None,
        viewer_port: int = 9876,
        rebase_time: bool = False,
    ):
        self.rebase_time = bool(rebase_time)
        if decimation < 1:
            raise ValueError("decimation must be >= 1")
        self.decimation = int(decimation)
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self.rec.set_log_time_enabled(False)  # never the wall clock
        self.rec.set_log_tick_enabled(False)
        sinks: list[Any] = []
        self.save_path = Path(save_path) if save_path is not None else None
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save_path)))
        self.grpc_uri: str | None = None
        if grpc_addr:
            kind, val = parse_grpc_addr(grpc_addr)
            if kind == "client":
                sinks.append(rr.GrpcSink(val))
                self.grpc_uri = val
            else:
                server = rr.GrpcServerSink(bind_ip=val[0], port=val[1])
                sinks.append(server)
                self.grpc_uri = server.uri
        if spawn:
            url = spawn_viewer(viewer_port)
            sinks.append(rr.GrpcSink(url))
        self.blueprint = blueprint if blueprint is not None else bp.default_blueprint()
        self.memory = None
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=self.blueprint)
        else:
            self.memory = self.rec.memory_recording()
            self.rec.send_blueprint(self.blueprint)
        self._calls = 0
        self.scalar_batch = max(1, int(scalar_batch))
        self._scalars: dict[str, tuple[list[float], list[float]]] = {}
        self._pending = 0
        self._t_s = 0.0
        self._time_sent = False
        self._trail: deque[tuple[float, float]] = deque(maxlen=int(trail_points))
        self._status_key: tuple | None = None
        self._status_next = -1e18
        self._status_mode: int | None = None
        self._ts_recent: deque[int] = deque(maxlen=20)  # the NMI's last second (control/debug at 20 Hz)
        self._health: dict[str, Any] = {}
        self._health_next = -1e18
        self._gw_next = -1e18
        self._gw_state: int | None = None
        self._t0: float | None = None  # time origin (rebase_time): the first message's time
        self._ts_shown = False
        self._car_kind: str | None = None
        self._mode: int | None = None  # the last commanded mode (the car's colour)
        self._delta = 0.0  # the last measured road-wheel angle (feedback), for the car's front wheels
        self._segments: _Segments | None = None
        self._segment_line = ""
        self._monitor_counts: tuple[int, int] | None = None
        self._closed = False
        self._log_static_styles()

    # -- setup -------------------------------------------------------------------------
    def _log_static_styles(self) -> None:
        log = self.rec.log
        log(bp.WORLD, Y_UP, static=True)
        log(bp.TANGENT_SPACE, Y_UP, static=True)
        # Styles once, static; the per-step logs carry geometry only (each extra component costs).
        log(bp.CAR, rr.LineStrips2D.from_fields(draw_order=10.0, radii=rr.Radius.ui_points(2.0)), static=True)
        log(f"{bp.CAR}/velocity", rr.Arrows2D.from_fields(draw_order=13.0, radii=rr.Radius.ui_points(1.5)),
            static=True)
        log(bp.TRAIL, rr.LineStrips2D.from_fields(colors=[_COL_TRAIL], draw_order=5.0), static=True)
        # the predicted horizon above the car (it starts under it) and wider than the trail
        log(bp.PREDICTION, rr.LineStrips2D.from_fields(colors=[_COL_PRED], draw_order=12.0,
                                                       radii=rr.Radius.ui_points(2.5)), static=True)
        log(bp.PREDICTED_CAR, rr.LineStrips2D.from_fields(colors=[_COL_PRED], draw_order=9.0,
                                                          radii=rr.Radius.ui_points(1.0)), static=True)
        self._log_tangent_axes()
        log(bp.TS_SEGMENT, rr.LineStrips2D.from_fields(colors=[_COL_DEMAND], draw_order=19.0,
                                                       radii=rr.Radius.ui_points(1.5)), static=True)
        log(bp.TS_BOUNDARY, rr.LineStrips2D.from_fields(colors=[_COL_BOUNDARY], draw_order=1.0), static=True)
        log(bp.TS_FOLD, rr.LineStrips2D.from_fields(colors=[_COL_FOLD], draw_order=2.0), static=True)
        for path, colour, label, order in ((bp.TS_DEMAND, _COL_DEMAND, "demand", 20.0),
                                           (bp.TS_PROJECTED, _COL_PROJECTED, "projected", 21.0)):
            log(path, rr.Points2D.from_fields(colors=[colour], labels=[label], radii=rr.Radius.ui_points(5.0),
                                              draw_order=order), static=True)
        for panel, (_title, series) in bp.PLOTS.items():
            for name in series:
                log(f"{panel}/{name}", rr.SeriesLines(names=name, colors=[_SERIES_COLOURS.get(name, (200, 200, 200))],
                                                      widths=[_SERIES_WIDTH.get(name, 1.5)]), static=True)
        self.log_note()

    def _log_tangent_axes(self) -> None:
        """Axes of the scaled tangent space with ticks in the true units (static)."""
        sx, sy = bp.TS_SCALE
        e = 1.15
        lines = [[[-e, 0.0], [e, 0.0]], [[0.0, -e], [0.0, e]]]
        pts, labels = [], []
        for v in (-6.0, -4.0, -2.0, 2.0, 4.0, 6.0):  # r_dot [rad/s^2]
            x = v / sx
            lines.append([[x, -0.03], [x, 0.03]])
            pts.append([x, TICK_LABEL_Y])
            labels.append(f"{v:g}")
        for v in (-0.8, -0.4, 0.4, 0.8):  # phi_dot [rad/s]
            y = v / sy
            lines.append([[-0.03, y], [0.03, y]])
            pts.append([-0.13, y])
            labels.append(f"{v:g}")
        pts += [[0.95, -0.25], [0.42, 1.12]]
        labels += ["r_dot [rad/s²]", "phi_dot [rad/s]"]
        self.rec.log(bp.TS_AXES, rr.LineStrips2D(lines, colors=[(110, 110, 110)], draw_order=0.0), static=True)
        self.rec.log(f"{bp.TS_AXES}/ticks", rr.Points2D(pts, labels=labels, radii=rr.Radius.ui_points(0.5),
                                                        colors=[(110, 110, 110)], show_labels=True, draw_order=0.5),
                     static=True)

    def log_note(self, text: str = "shown in the drift modes (entry, drift, exit)") -> None:
        """The tangent space's note while it has nothing to show: between the r_dot axis and the phi_dot
        tick 0.4 (at 0.5 scaled), where its label covers no tick label (at 0.55 it hid the 0.4)."""
        self._log(bp.TS_NOTE, rr.Points2D([[0.0, NOTE_Y]], labels=[text], radii=rr.Radius.ui_points(0.1),
                                          colors=[(170, 170, 170)], show_labels=True))

    def _set_time(self, t_s: float) -> None:
        """Current sim_time; pushed to the stream lazily, before the next rr.log (scalars carry
        their own time column). With `rebase_time` the time counts from the first message (a live
        drive's messages carry CLOCK_MONOTONIC: the machine's uptime, not the drive's time)."""
        if self.rebase_time:
            if self._t0 is None:
                self._t0 = float(t_s)
            t_s = float(t_s) - self._t0
        self._t_s = float(t_s)
        self._time_sent = False

    def _log(self, path: str, entity: Any) -> None:
        if not self._time_sent:
            self.rec.set_time("sim_time", duration=self._t_s)
            self._time_sent = True
        self.rec.log(path, entity)

    def _scalar(self, path: str, value: float) -> None:
        """Buffer one sample of a scalar series at the current time (see flush)."""
        buf = self._scalars.get(path)
        if buf is None:
            buf = self._scalars[path] = ([], [])
        buf[0].append(self._t_s)
        buf[1].append(float(value))

    def _tick(self) -> None:
        self._pending += 1
        if self._pending >= self.scalar_batch:
            self.flush_scalars()

    def flush_scalars(self) -> None:
        """Send the buffered scalar samples (one send_columns per series)."""
        for path, (ts, vs) in self._scalars.items():
            if ts:
                self.rec.send_columns(path, indexes=[rr.TimeColumn("sim_time", duration=ts)],
                                      columns=rr.Scalars.columns(scalars=vs))
                ts.clear()
                vs.clear()
        self._pending = 0

    @property
    def due(self) -> bool:
        """True if the next `log_step` call logs the world and tangent space (decimated step)."""
        return self._calls % self.decimation == 0

    # -- logging -----------------------------------------------------------------------
    def log_track(self, reference: Mapping[str, np.ndarray]) -> None:
        """The reference path (reference.parquet columns x, y and optionally in_drift), static."""
        xy = np.column_stack([np.asarray(reference["x"], float), np.asarray(reference["y"], float)])
        drift = np.asarray(reference.get("in_drift", np.zeros(len(xy), bool)), bool)
        strips, colours = [], []
        edges = np.flatnonzero(np.diff(drift.astype(np.int8))) + 1
        bounds = [0, *edges.tolist(), len(xy)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            seg = xy[a:min(b + 1, len(xy))]  # overlap one point: continuous line
            if len(seg) >= 2:
                strips.append(seg)
                colours.append(_COL_TRACK_DRIFT if drift[a] else _COL_TRACK)
        self.rec.log(bp.TRACK, rr.LineStrips2D(strips, colors=colours, draw_order=1.0), static=True)
        if "segment" in reference and "s" in reference and len(xy):
            self._segments = _Segments(np.asarray(reference["s"], float), np.asarray(reference["segment"]), drift)

    def log_step(self, t_s: float, state: Mapping[str, float], cmd: ControlCommand | None = None,
                 debug: ControlDebug | None = None) -> None:
        """One controller step. state: log.parquet-style values (x, y, psi, beta, r, V, delta, tau,
        brake, e_lat, beta_ref, r_ref, V_ref, mode; missing keys are skipped). Scalars every call;
        the car, trail, prediction and tangent space (from `debug`) on decimated calls."""
        full = self.due
        self._calls += 1
        self._set_time(t_s)
        g = state.get
        for panel, (_title, series) in bp.PLOTS.items():
            for name in series:
                v = g(name)
                if v is not None:
                    self._scalar(f"{panel}/{name}", v)
        if cmd is not None:
            self._log_command_scalars(cmd)
        mode = cmd.mode if cmd is not None else g("mode")
        if g("delta") is not None:
            self._delta = float(g("delta"))
        if debug is not None:
            self._segment(debug.s_m)
        if full:
            self._log_car(float(g("x", 0.0)), float(g("y", 0.0)), float(g("psi", 0.0)), float(g("beta", 0.0)),
                          float(g("V", 0.0)), mode)
            if debug is not None:
                self._log_debug_geometry(debug)
                if _drift_mode(debug.mode) and "V_eq" not in state:
                    self._scalar("plots/speed/V_eq", debug.v_eq_mps)
                self._inner_loop(debug)
        self._log_status(mode, debug.ts_status if debug is not None else None)
        self._tick()

    def log_control_debug(self, msg: ControlDebug) -> None:
        """The live path: one `control/debug` message (time from msg.t_ns). Logs the prediction, the
        tangent space (cleared outside the drift modes), the controller's references and the status."""
        self._set_time(msg.t_ns * 1e-9)
        self._log_debug_geometry(msg)
        sc = self._scalar
        sc("plots/sideslip/beta_ref", msg.beta_ref_rad)
        sc("plots/yaw_rate/r_ref", msg.r_ref_radps)
        sc("plots/speed/V_ref", msg.v_ref_mps)
        if _drift_mode(msg.mode):
            sc("plots/speed/V_eq", msg.v_eq_mps)
        sc("plots/lateral_error/e_lat", msg.e_lat_m)
        self._segment(msg.s_m)
        self._inner_loop(msg)
        self._log_status(msg.mode, msg.ts_status)
        self._tick()

    def log_ins_state(self, msg: InsState) -> None:
        """The live path: one `ins/state` message — sideslip, yaw rate, speed and the car pose.
        The pose is logged on every `decimation`-th message."""
        full = self.due
        self._calls += 1
        self._set_time(msg.t_ns * 1e-9)
        self._scalar("plots/sideslip/beta", msg.beta_rad)
        self._scalar("plots/yaw_rate/r", msg.yaw_rate_radps)
        self._scalar("plots/speed/V", msg.speed_mps)
        if full:
            self._log_car(msg.x_m, msg.y_m, msg.psi_rad, msg.beta_rad, msg.speed_mps, self._mode)
        self._tick()

    def log_command(self, cmd: ControlCommand) -> None:
        """The live path: one `control/command` message."""
        self._set_time(cmd.t_ns * 1e-9)
        self._mode = int(cmd.mode)
        self._log_command_scalars(cmd)
        self._log_status(cmd.mode, None)
        self._tick()

    def log_feedback(self, msg: VehicleFeedback) -> None:
        """The live path: one `vehicle/feedback` message — the measured actuator values beside the
        commands (steering, engine torque, brake)."""
        self._set_time(msg.t_ns * 1e-9)
        self._scalar("plots/steering/delta", msg.steer_angle_rad)
        self._delta = float(msg.steer_angle_rad)
        self._scalar("plots/torque/tau", msg.engine_torque_nm)
        self._scalar("plots/brake/brake", msg.brake_torque_nm)
        self._scalar("plots/wheel_speed/omega", msg.wheel_speed_rear_radps)
        self._tick()

    def log_gateway_status(self, msg: GatewayStatus) -> None:
        """The gateway panel: its arming state and counters as markdown on `status/gateway`, redrawn
        at every change of state and at most every STATUS_PERIOD_S otherwise (the counters live).
        Commands the gateway took while not ACTIVE (before the hand-over) are "ignored", not
        rejections."""
        self._set_time(msg.t_ns * 1e-9)
        if self._t_s < self._gw_next and int(msg.state) == self._gw_state:
            return
        self._gw_next = self._t_s + STATUS_PERIOD_S
        self._gw_state = int(msg.state)
        state = MODE_NAMES.get(int(msg.state), str(msg.state))
        lines = [f"**gateway {state}**"]
        if msg.safe_stop_reason:
            lines.append(f"safe stop: **{msg.safe_stop_reason}**")
        lines += [
            f"commands {msg.commands_rx} · rejected {msg.commands_rejected} · ignored while not ACTIVE "
            f"{msg.commands_ignored}",
            f"watchdog trips {msg.watchdog_trips} · saturations {msg.saturations} · frames tx {msg.frames_tx} "
            f"rx {msg.frames_rx}",
            f"CRC errors {msg.crc_errors} · counter errors {msg.counter_errors} · frame timeouts "
            f"{msg.frame_timeouts} · decode errors {msg.decode_errors}",
        ]
        self._log(bp.STATUS_GATEWAY, rr.TextDocument(_md_lines(lines), media_type=rr.MediaType.MARKDOWN))

    # -- pieces ------------------------------------------------------------------------
    def _segment(self, s_m: float) -> None:
        """The path segment the controller is in (from its path progress s): an event at each
        change and a line of the controller panel."""
        if self._segments is None or not math.isfinite(s_m):
            return
        i = self._segments.update(s_m)
        if i is not None:
            self._log(bp.STATUS_EVENTS, rr.TextLog(f"{self._segments.label(i)} at s = {s_m:.0f} m", level="INFO"))
        if self._segments.current is not None:
            self._segment_line = f"{self._segments.label(self._segments.current)}, s = {s_m:.0f} m"

    def _inner_loop(self, msg: ControlDebug) -> None:
        """The drift controller's inner loop (drift modes only): the rear slip angle and force it
        asks of the tire model and the wheel speed the slip mapping turns them into."""
        if msg.mu_est > 0.0:
            self._scalar("plots/friction/mu_est", msg.mu_est)
        if _drift_mode(msg.mode):
            self._scalar("plots/wheel_speed/omega_des", msg.omega_des_radps)
            self._scalar("plots/slip/gamma_des", msg.gamma_des_rad)
            self._scalar("plots/rear_force/fxr_des", msg.fxr_des_n)

    def _log_command_scalars(self, cmd: ControlCommand) -> None:
        self._scalar("plots/steering/delta_cmd", cmd.steer_angle_rad)
        self._scalar("plots/torque/tau_cmd", cmd.engine_torque_nm)
        self._scalar("plots/brake/brake_cmd", cmd.brake_torque_nm)

    def _log_car(self, x: float, y: float, psi: float, beta: float, V: float, mode: int | None) -> None:
        log = self._log
        kind = "idle" if mode is None else _mode_kind(mode)
        if kind != self._car_kind:  # colour by mode, logged on change (latest-at applies it onwards)
            self._car_kind = kind
            log(bp.CAR, rr.LineStrips2D.from_fields(colors=[_COL_CAR[kind]]))
            log(f"{bp.CAR}/velocity", rr.Arrows2D.from_fields(colors=[_COL_CAR[kind]]))
        log(bp.CAR, rr.LineStrips2D.from_fields(strips=_car_drawing(x, y, psi, self._delta)))
        log(bp.CAR_FRAME, car_frame_transform(x, y, psi))
        course = psi + beta
        L = V * VELOCITY_ARROW_S
        log(f"{bp.CAR}/velocity", rr.Arrows2D.from_fields(origins=[[x, y]],
                                                           vectors=[[L * math.cos(course), L * math.sin(course)]]))
        self._trail.append((x, y))
        if len(self._trail) >= 2:
            log(bp.TRAIL, rr.LineStrips2D.from_fields(strips=[np.asarray(self._trail)]))

    def _log_debug_geometry(self, msg: ControlDebug) -> None:
        log = self._log
        if msg.pred_x_m:
            pred = np.column_stack([msg.pred_x_m, msg.pred_y_m])
            log(bp.PREDICTION, rr.LineStrips2D.from_fields(strips=[pred]))
            if msg.pred_psi_rad:
                log(bp.PREDICTED_CAR, rr.LineStrips2D.from_fields(strips=[_car_outline(
                    msg.pred_x_m[-1], msg.pred_y_m[-1], msg.pred_psi_rad[-1], CAR_LENGTH_M, CAR_WIDTH_M)]))
        has_ts = bool(msg.ts_boundary_rdot_radps2) or bool(msg.ts_demand)
        if not has_ts:
            if self._ts_shown:  # left the drift modes: do not leave a stale tangent space on screen
                for path in (bp.TS_BOUNDARY, bp.TS_FOLD, bp.TS_DEMAND, bp.TS_PROJECTED, bp.TS_SEGMENT):
                    log(path, rr.Clear(recursive=False))
                self._ts_shown = False
                self.log_note()
            return
        if not self._ts_shown:
            log(bp.TS_NOTE, rr.Clear(recursive=False))
        self._ts_shown = True
        k = np.array([1.0 / bp.TS_SCALE[0], 1.0 / bp.TS_SCALE[1]])  # display scale (blueprint.py)
        if msg.ts_boundary_rdot_radps2:
            pts = np.column_stack([msg.ts_boundary_rdot_radps2, msg.ts_boundary_phidot_radps]) * k
            strips = _nan_split(np.vstack([pts, pts[:1]]))  # closed polyline
            log(bp.TS_BOUNDARY, rr.LineStrips2D.from_fields(strips=strips))
        if msg.ts_fold_rdot_radps2:
            fold = _nan_split(np.column_stack([msg.ts_fold_rdot_radps2, msg.ts_fold_phidot_radps]) * k)
            log(bp.TS_FOLD, rr.LineStrips2D.from_fields(strips=fold))
        if msg.ts_demand:
            log(bp.TS_DEMAND, rr.Points2D.from_fields(positions=[np.asarray(msg.ts_demand) * k]))
        if msg.ts_projected:
            log(bp.TS_PROJECTED, rr.Points2D.from_fields(positions=[np.asarray(msg.ts_projected) * k]))
        if msg.ts_demand and msg.ts_projected:
            log(bp.TS_SEGMENT, rr.LineStrips2D.from_fields(strips=[np.vstack([np.asarray(msg.ts_demand) * k,
                                                                               np.asarray(msg.ts_projected) * k])]))

    def _log_status(self, mode: int | None, ts_status: int | None) -> None:
        """The controller panel: its mode and, in the drift modes, how the NMI solved the last second
        of steps (shares of exact inversion / YSPP projection / ...: one step's status flickered)."""
        if ts_status is not None and mode is not None and _drift_mode(mode):
            self._ts_recent.append(int(ts_status))
        if mode is None:
            return
        m = int(mode)
        if not _drift_mode(m):
            self._ts_recent.clear()
        due = self._t_s >= self._status_next or m != self._status_mode
        if not due:
            return
        self._status_next = self._t_s + STATUS_PERIOD_S
        lines = [f"**{_mode_name(m)}**"]
        if self._segment_line:
            lines.append(self._segment_line)
        if self._ts_recent:
            n = len(self._ts_recent)
            counts = {k: sum(1 for x in self._ts_recent if x == k) for k in sorted(set(self._ts_recent))}
            share = " · ".join(f"{_TS_STATUS_NAMES.get(k, str(k))} {100.0 * c / n:.0f} %" for k, c in counts.items())
            lines.append(f"NMI (last {n} steps): {share}")
        key = (m, tuple(lines))
        if key != self._status_key:
            self._status_key = key
            self._status_mode = m
            self._log(bp.STATUS_MODE, rr.TextDocument(_md_lines(lines), media_type=rr.MediaType.MARKDOWN))

    def log_truth(self, msg: Any) -> None:
        """Simulation only (`sim/truth`): the true friction under the rear wheels beside the estimate."""
        self._set_time(msg.t_ns * 1e-9)
        self._scalar("plots/friction/mu_true", msg.mu)
        self._tick()

    def log_event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """One line of the mode timeline (`status/events`, a TextLog: the viewer lists them with their
        time, and a click moves the time cursor there)."""
        self._set_time(t_s)
        self._log(bp.STATUS_EVENTS, rr.TextLog(text, level=level))

    def log_health(self, hb: Any) -> None:
        """The health panel: every service's last heartbeat (state, deadline misses, decode errors),
        redrawn at most every STATUS_PERIOD_S of message time; a service silent for
        more than 0.5 s (its key's staleness limit) reads STALE."""
        self._health[hb.service] = hb
        self._set_time(hb.t_ns * 1e-9)
        if self._t_s < self._health_next:
            return
        self._health_next = self._t_s + STATUS_PERIOD_S
        self._draw_health()

    def set_monitor_counts(self, received: int, dropped: int) -> None:
        """The monitor's own counts (messages drawn, messages dropped because the view could not
        keep up), shown under the health table at its next redraw."""
        self._monitor_counts = (int(received), int(dropped))

    def _draw_health(self) -> None:
        rows = ["| service | state | latency p50 / p99 [ms] | deadline misses | decode errors |",
                "|---|---|---|---|---|"]
        newest = max(x.t_ns for x in self._health.values())
        notes = []
        for name in sorted(self._health):
            x = self._health[name]
            state = {0: "OK", 1: "DEGRADED", 2: "FAULT"}.get(int(x.status), str(x.status))
            if newest - x.t_ns > 500_000_000:
                state = f"**STALE** ({(newest - x.t_ns) * 1e-9:.1f} s)"
            elif int(x.status) != 0:
                state = f"**{state}**"
            rows.append(f"| {name} | {state} | {_health_latency(x.note)} | {x.deadline_misses} | {x.decode_errors} |")
            if x.note:
                notes.append(f"- {name}: `{x.note}`")
        text = "\n".join(rows)
        if self._monitor_counts is not None:
            text += f"\n\nmonitor: drawn {self._monitor_counts[0]}, dropped {self._monitor_counts[1]} (view behind)"
        if notes:
            text += "\n\n" + "\n".join(notes)
        self._log(bp.STATUS_HEALTH, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    # -- lifetime ------------------------------------------------------------------------
    def close(self, timeout_s: float = 30.0) -> None:
        """Flush every sink (the .rrd is complete on return) and disconnect."""
        if self._closed:
            return
        self._closed = True
        self.flush(timeout_s)
        if self.memory is None:
            self.rec.disconnect()

    def flush(self, timeout_s: float = 30.0) -> None:
        """Send the buffered scalars and wait until every sink has them."""
        self.flush_scalars()
        self.rec.flush(timeout_sec=timeout_s)

    def __enter__(self) -> "RerunBridge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
