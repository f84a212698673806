"""`driftgate simulator --config FILE`: the car, for the real processes.

The service runs the car's side of a drive (simulator/drive.py: the loop `driftgate sim` runs,
with the same `SimCar`: plant, INS + OxTS emulation, drift-mode ECU) and moves the bytes as the
car would: NCOM packets over UDP to `ncom_host:ncom_port` (127.0.0.1 unless allow_non_loopback),
command and feedback frames on the CAN bus (python-can, `can.Bus(interface="zenoh",
channel="vehicle")` in simulation), and the ground truth on `sim/truth`.

How time passes is the clock's business (`[clock] mode`):

- "sim" (the default of `up --sim`): the simulator is the time master. For each event it
  publishes the simulated time on `sim/clock` (phase 0; phase 1 when a participant has a timer
  due), delivers the event, and waits until every participant has handled everything sent so far
  (bus/clock.py's `Conductor`: the chain has answered) before the plant integrates on. A
  participant that died is no longer waited for; one that stays silent longer than `grace_s`
  (wall clock) is reported and no longer waited for until it catches up, so simulated time
  always runs and the watchdogs trip on it, exactly as on the car. Start-up: `hello` clock
  messages until every participant in `participants` is linked.
- "wall": the plant is paced to CLOCK_MONOTONIC in `substep_ticks` ticks per wake-up, the ECU
  applies the newest frames at every wake-up; falling behind by more than `max_lag_s` re-bases
  the pacing (counted as an overrun).
"""

from __future__ import annotations

import os
import socket
import threading
import time

import can
import msgspec

from driftgate.bus import keys
from driftgate.bus import log as _log
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.bus.service import (
    DEFAULT_ORIGIN_ALT_M,
    DEFAULT_ORIGIN_LAT_DEG,
    DEFAULT_ORIGIN_LON_DEG,
    ConfigFileError,
    ServiceConfig,
    Shell,
    check_config,
    service_main,
    sleep_until_ns,
)

SERVICE = "simulator"
log = _log.get(SERVICE)
DEFAULT_PARTICIPANTS = ("gateway", "estimator", "controller")


class SimulatorConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    scenario: str = "figure8"  # built-in name or a .toml scenario file
    overrides: list[str] = msgspec.field(default_factory=list)  # "key=value", as `--set`
    ncom_host: str = "127.0.0.1"
    ncom_port: int = 3000
    # the port the emulated INS sends from (0: any free one); `up --sim` fixes it and gives the
    # estimator `ncom_source = "127.0.0.1:PORT"`, as the car's INS has its own address and port
    ncom_source_port: int = 0
    can_interface: str = "zenoh"
    can_channel: str = "vehicle"
    command_timeout_s: float = 0.05
    driver_brake_nm: float = 1500.0
    substep_ticks: int = 2  # wall clock: plant ticks (1 ms) per wake-up (2: 500 wake-ups/s)
    max_lag_s: float = 0.2  # wall clock
    # niceness added to this process (0..19, no privileges needed). 0 by default: measured, a
    # niced simulator is starved instead of the gateway (it is the NCOM source: a 60 ms simulator
    # stall stops the whole chain and trips the watchdog just the same)
    nice: int = 0
    participants: list[str] = msgspec.field(default_factory=lambda: list(DEFAULT_PARTICIPANTS))  # sim clock
    grace_s: float = 0.25  # sim clock: wall-clock wait for a silent participant
    # sim clock: a participant's own grace. up's supervisor (the operator, its arm key) is the one
    # participant on the normal scheduler: outside router clients starved it past 250 ms (bus/clock.py)
    grace_by_participant: dict[str, float] = msgspec.field(default_factory=lambda: {"operator": 5.0})
    startup_timeout_s: float = 180.0  # sim clock: every participant linked within this
    origin_lat_deg: float = DEFAULT_ORIGIN_LAT_DEG
    origin_lon_deg: float = DEFAULT_ORIGIN_LON_DEG
    origin_alt_m: float = DEFAULT_ORIGIN_ALT_M


def check_simulator_config(cfg: SimulatorConfig, where: str = "config") -> None:
    from driftgate.simulator.scenario import ScenarioError, apply_overrides, load_scenario

    check_config(cfg, where)
    try:
        zs.check_endpoint(f"udp/{cfg.ncom_host}:{cfg.ncom_port}", allow_non_loopback=cfg.zenoh.allow_non_loopback)
    except zs.ConfigError as exc:
        raise ConfigFileError(f"{where}: ncom_host: {exc}") from None
    if not 1 <= cfg.ncom_port <= 65535:
        raise ConfigFileError(f"{where}: ncom_port={cfg.ncom_port}: expected 1..65535")
    if not 0 <= cfg.ncom_source_port <= 65535:
        raise ConfigFileError(f"{where}: ncom_source_port={cfg.ncom_source_port}: expected 0 (any) or 1..65535")
    if not 0 < cfg.command_timeout_s <= 1.0:
        raise ConfigFileError(f"{where}: command_timeout_s={cfg.command_timeout_s}: expected (0, 1]")
    if not 0 <= cfg.nice <= 19:
        raise ConfigFileError(f"{where}: nice={cfg.nice}: expected 0..19")
    if not 1 <= cfg.substep_ticks <= 10:
        raise ConfigFileError(f"{where}: substep_ticks={cfg.substep_ticks}: expected 1..10")
    if not 0.01 <= cfg.grace_s <= 10.0:
        raise ConfigFileError(f"{where}: grace_s={cfg.grace_s}: expected 0.01..10")
    for p in cfg.participants:
        try:
            keys.health_key(cfg.vehicle, p)
        except ValueError as exc:
            raise ConfigFileError(f"{where}: participants: {exc}") from None
    for p, g in cfg.grace_by_participant.items():
        try:
            keys.health_key(cfg.vehicle, p)
        except ValueError as exc:
            raise ConfigFileError(f"{where}: grace_by_participant: {exc}") from None
        if not 0.01 <= g <= 60.0:
            raise ConfigFileError(f"{where}: grace_by_participant.{p}={g}: expected 0.01..60")
    try:
        sc = apply_overrides(load_scenario(cfg.scenario), list(cfg.overrides))
    except ScenarioError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None
    if sc.sim.start != "standstill":
        raise ConfigFileError(f"{where}: sim.start must be 'standstill' (the emulated ECU hands over from rest)")


class _Port:
    """What both clock modes share: how the car's bytes travel."""

    def __init__(self, shell: Shell, car, udp: socket.socket, addr: tuple[str, int], bus, truth_pub, can_key: str):
        self.shell, self.car, self.udp, self.addr, self.bus, self.truth_pub = shell, car, udp, addr, bus, truth_pub
        self.can_key = can_key
        self.send_errors = 0
        self.t_last = 0

    def ncom(self, packet: bytes, t: int) -> None:
        from driftgate.bus.clock import NCOM_KEY

        try:
            self.udp.sendto(packet, self.addr)
            self.shell.counts.publish(NCOM_KEY)
        except OSError:
            self.send_errors += 1

    def idle(self, t: int) -> None:
        pass

    def feedback(self, frames, t: int) -> None:
        from driftgate.gateway.codec import send_frames

        sent, failed = send_frames(self.bus, frames, self.shell.now())
        self.shell.counts.publish(self.can_key, sent)
        self.send_errors += failed

    def truth(self, msg: m.SimTruth) -> None:
        self.truth_pub.put(m.encode(msg))
        self.t_last = msg.t_ns

    def done(self) -> bool:
        return self.shell.stop.is_set()


class SimClockPort(_Port):
    """The time master: simulated time moves on once the chain has answered (bus/clock.py)."""

    def __init__(self, *a, conductor, clock_pub, **kw):
        super().__init__(*a, **kw)
        self.cond = conductor
        self.clock_pub = clock_pub
        self.step = 0
        self.logged = 0
        self.wait_ns = 0  # wall time spent waiting for the chain (the lockstep protocol's cost)
        self.waits = 0

    def _wait(self) -> None:
        w0 = time.monotonic_ns()
        self.cond.wait_quiescent(self.step, self.shell.stop)
        self.wait_ns += time.monotonic_ns() - w0
        self.waits += 1
        while self.logged < len(self.cond.log):
            log.warning("%s", self.cond.log[self.logged])  # a participant late, gone or caught up
            self.logged += 1

    def instant(self, t: int) -> None:
        sh = self.shell
        self.step += 1
        with sh.lock:
            sh.clock.set(t, self.step)
        self.clock_pub.put(m.encode(m.SimClock(t_ns=t, step=self.step)))  # counted by the publisher
        if self.cond.ordered_timers_due(t):
            self._wait()  # an ordered timer's output (the operator's key) settles before the event

    def ncom(self, packet: bytes, t: int) -> None:
        from driftgate.bus.clock import NCOM_KEY

        # a datagram carries no stamp of ours: its reader must have taken this instant's clock
        self.cond.wait_clock(self.step, NCOM_KEY, self.shell.stop)
        super().ncom(packet, t)
        self._wait()

    def feedback(self, frames, t: int) -> None:
        super().feedback(frames, t)  # stamped frames, on the clock's own link to the gateway
        self._wait()

    def idle(self, t: int) -> None:
        # no event at this instant (the INS silent): still let what the instant's timers caused
        # (the estimator's stale state, the controller's INS watch, their commands) settle before
        # the next event, as the lockstep runner handles it within the instant
        self._wait()

    def ecu_time(self, t: int) -> int:
        return t

    def advance(self, car, n_ticks: int, t: int, outputs: bool = True) -> None:
        with self.shell.lock:
            car.advance(n_ticks, outputs)


class WallClockPort(_Port):
    """Real time: the plant paced to CLOCK_MONOTONIC, the ECU applying the newest frames at every
    wake-up (`substep` ticks). A step of its own that takes longer than 10 ms is logged with what
    it was (the diagnosis of a late plant: its work, or a write that waited)."""

    SLOW_NS = 10_000_000

    def _timed(self, what: str, fn, *a) -> None:
        w0 = time.monotonic_ns()
        fn(*a)
        dt = time.monotonic_ns() - w0
        if dt > self.SLOW_NS and self.slow_logged < 50:
            self.slow_logged += 1
            log.warning("%s took %.1f ms at monotonic %.3f s", what, dt * 1e-6, w0 * 1e-9)

    def ncom(self, packet: bytes, t: int) -> None:
        self._timed("sending the NCOM packet", super().ncom, packet, t)

    def feedback(self, frames, t: int) -> None:
        self._timed("sending the feedback frames", super().feedback, frames, t)

    def truth(self, msg) -> None:
        self._timed("publishing sim/truth", super().truth, msg)

    def __init__(self, *a, substep: int, max_lag_ns: int, **kw):
        super().__init__(*a, **kw)
        self.substep = substep
        self.max_lag_ns = max_lag_ns
        self.wall0: int | None = None
        self.t0 = 0
        self.overruns = 0
        self.late_logged = 0
        self.slow_logged = 0
        self.last_late_ns = 0

    def _pace(self, t: int) -> None:
        sh = self.shell
        if self.wall0 is None:
            self.wall0, self.t0 = sh.now(), t
        target = self.wall0 + (t - self.t0)
        lag = sh.now() - target
        if lag > 10_000_000 and self.late_logged < 50:
            self.late_logged += 1
            log.warning("%.1f ms behind real time at t=%.3f s", lag * 1e-6, t * 1e-9)
        if lag > self.max_lag_ns:
            self.overruns += 1
            sh.deadline_misses = self.overruns
            self.wall0 += lag  # re-base: the plant cannot catch up, keep real time from here
            return
        sleep_until_ns(target, sh.stop)
        late = sh.now() - target
        if late > self.SLOW_NS and self.slow_logged < 50 and target - self.last_late_ns > 100_000_000:
            self.slow_logged += 1  # the first late wake-up of a burst (the next ones catch up)
            self.last_late_ns = target
            log.warning("woke %.1f ms late at monotonic %.3f s", late * 1e-6, target * 1e-9)

    def instant(self, t: int) -> None:
        self._pace(t)

    def ecu_time(self, t: int) -> int:
        return self.shell.now()

    def advance(self, car, n_ticks: int, t: int, outputs: bool = True) -> None:
        sh = self.shell
        done = 0
        while done < n_ticks and not sh.stop.is_set():
            n = min(self.substep, n_ticks - done)
            w0 = time.monotonic_ns()
            with sh.lock:
                w1 = time.monotonic_ns()
                car.apply(sh.now(), t + done * 1_000_000)
                car.advance(n, outputs or done + n < n_ticks)
            w2 = time.monotonic_ns()
            if w2 - w0 > self.SLOW_NS and self.slow_logged < 50:
                self.slow_logged += 1
                log.warning("a plant step took %.1f ms (waiting for the lock %.1f ms) at monotonic %.3f s",
                            (w2 - w0) * 1e-6, (w1 - w0) * 1e-6, w0 * 1e-9)
            done += n
            if done < n_ticks:
                self._pace(t + done * 1_000_000)


def run(cfg: SimulatorConfig, shell: Shell | None = None) -> int:
    from driftgate.bus.clock import CLOCK_KEY, Conductor
    from driftgate.estimator.frames import GeodeticOrigin
    from driftgate.gateway.codec import Codec
    from driftgate.simulator.car import SimCar
    from driftgate.simulator.drive import drive
    from driftgate.simulator.scenario import apply_overrides, load_scenario
    from driftgate.simulator.world import build_world

    if cfg.nice:
        try:
            os.nice(cfg.nice)
        except OSError:
            pass
    sc = apply_overrides(load_scenario(cfg.scenario), list(cfg.overrides))
    world = build_world(sc)
    car = SimCar(world, codec=Codec(), origin=GeodeticOrigin(cfg.origin_lat_deg, cfg.origin_lon_deg, cfg.origin_alt_m),
                 command_timeout_ns=int(cfg.command_timeout_s * 1e9), driver_brake_nm=cfg.driver_brake_nm)
    car.plant.advance(*car.set_points, 0)  # compile / load the numba cache before going live

    own = shell is None
    shell = shell or Shell(SERVICE, cfg, role="master")
    simulated = cfg.clock.mode == "sim"
    bus = None
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    can_key = f"can/{cfg.can_channel}"
    try:
        if cfg.ncom_source_port:
            try:
                udp.bind((cfg.ncom_host if cfg.ncom_host != "0.0.0.0" else "", cfg.ncom_source_port))
            except OSError as exc:
                log.error("cannot bind the INS's source port %s: %s", cfg.ncom_source_port, exc.strerror or exc)
                return 1
        if cfg.can_interface == "zenoh":
            bus = can.Bus(interface="zenoh", channel=cfg.can_channel, vehicle=cfg.vehicle, session=shell.session,
                          preserve_timestamps=True)  # frames carry the injected clock
        else:
            bus = can.Bus(interface=cfg.can_interface, channel=cfg.can_channel)
        truth_pub = shell.publisher("sim/truth")
        cond = Conductor(tuple(cfg.participants), name=SERVICE, grace_s=cfg.grace_s,
                         grace_by_participant=dict(cfg.grace_by_participant), own=shell.counts) if simulated else None
        can_in = shell.input(can_key)

        def can_rx() -> None:
            while not shell.stop.is_set():
                try:
                    msg = bus.recv(timeout=0.1)
                except can.CanOperationError:
                    return
                if msg is None:
                    continue
                with can_in as t:
                    car.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, t)
                if cond is not None:
                    cond.notify()

        threading.Thread(target=can_rx, name="ecu-can-rx", daemon=True).start()
        common = dict(can_key=can_key)
        args = (shell, car, udp, (cfg.ncom_host, cfg.ncom_port), bus, truth_pub)
        if simulated:
            clock_pub = shell.publisher(CLOCK_KEY)

            def on_ack(sample) -> None:
                try:
                    cond.on_ack(m.decode(sample.payload.to_bytes(), m.ClockAck))
                except m.MessageError:
                    shell.errors.count("decode/sim/ack")

            def on_token(sample) -> None:
                import zenoh

                name = str(sample.key_expr).rsplit("/", 1)[-1]
                cond.on_liveliness(name, sample.kind != zenoh.SampleKind.DELETE)

            shell._entities.append(shell.session.declare_subscriber(keys.wildcard(cfg.vehicle, "sim/ack/*"), on_ack))
            shell._entities.append(shell.session.liveliness().declare_subscriber(
                keys.wildcard(cfg.vehicle, "health/*"), on_token, history=True))
            port = SimClockPort(*args, conductor=cond, clock_pub=clock_pub, **common)
        else:
            port = WallClockPort(*args, substep=cfg.substep_ticks, max_lag_ns=int(cfg.max_lag_s * 1e9), **common)
        said = (f"scenario {sc.name}, NCOM -> udp {cfg.ncom_host}:{cfg.ncom_port}, "
                f"CAN {cfg.can_interface}/{cfg.can_channel}, {cfg.clock.mode} clock")
        shell.ready(f"simulator: {said}")
        log.info("%s", said)
        if simulated and not _start(cfg, shell, cond, clock_pub):
            return 1
        hb = {"n": 0}

        class _Beating:  # the heartbeat rides on the port's instants (either clock)
            def __getattr__(self, name):
                return getattr(port, name)

            def instant(self, t: int) -> None:
                port.instant(t)
                hb["n"] += 1
                shell.beat(shell.now(), note=lambda: _note(port, car, cond))
                shell.keepalive_tick()  # systemd's watchdog, from the drive loop itself

        drive(car, _Beating(), period_ns=int(round(1e9 / sc.sim.control_rate_hz)),
              feedback_offset_ns=sc.sim.feedback_offset_ms * 1_000_000)
        return 1 if shell.failed else 0
    except FloatingPointError as exc:
        log.error("%s; stopping", exc)
        return 1
    finally:
        shell.stop.set()
        with shell.lock:
            if bus is not None:
                bus.shutdown()
        udp.close()
        if own:
            shell.close()


def _note(port, car, cond) -> str:
    t = port.t_last * 1e-9
    extra = (f" grace_expiries={cond.grace_expiries} dead={cond.dead()} waits={port.waits} "
             f"wait_ms_per_wait={port.wait_ns / max(port.waits, 1) * 1e-6:.2f} "
             f"longest_wait_ms={cond.longest_wait_s * 1e3:.1f}({cond.longest_wait_for or '-'})") if cond is not None else \
        f" overruns={getattr(port, 'overruns', 0)}"
    return (f"t={t:.2f}s ecu={m.MODE_NAMES[car.ecu.mode]} rejected={car.ecu.frames_rejected} "
            f"send_errors={port.send_errors}{extra}")


def _start(cfg: SimulatorConfig, shell: Shell, cond, clock_pub) -> bool:
    """Announce the time master until every participant is linked (their subscriptions known on
    every link that will carry data); False on the start-up timeout or a stop."""
    deadline = time.monotonic() + cfg.startup_timeout_s
    hello = m.encode(m.SimClock(t_ns=0, step=0, hello=True, participants=list(cfg.participants)))
    while not shell.stop.is_set():
        clock_pub._pub.put(hello)  # not counted: hellos are the protocol's, not data
        shell.keepalive_tick()
        linked = set(cond.linked())
        if linked >= set(cfg.participants):
            log.info("participants linked: %s; simulated time starts", ", ".join(cfg.participants))
            return True
        if time.monotonic() > deadline:
            missing = sorted(set(cfg.participants) - linked)
            log.error("start-up timeout: not linked after %.0f s: %s", cfg.startup_timeout_s, missing)
            return False
        shell.stop.wait(0.05)
    return False


def main(config_path: str) -> int:
    return service_main(config_path, SimulatorConfig, check_simulator_config, run)
