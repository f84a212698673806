"""What every service shell shares: strict TOML config loading, the Zenoh session, heartbeats,
signal handling and the decode-count-drop subscription helper.

A service is `driftgate <service> --config FILE` (what systemd calls). Its config is a msgspec
struct loaded strictly from TOML: an unknown key, a wrong type or a non-loopback endpoint (unless
`allow_non_loopback`) is a `ConfigFileError` with one line naming the file and the key; the CLI
prints it and exits 2.

Common keys (every service)::

    vehicle = "amg"                       # drift/<vehicle>/... keys
    [zenoh]
    mode = "client"                       # client | peer
    connect = ["tcp/127.0.0.1:7447"]      # the router (in-car, or `driftgate up --sim`'s)
    listen = []
    allow_non_loopback = false            # true only in the in-car configuration
    lowlatency = false                    # true in the services' mesh (see bus/session.py, bus/router.py)
    [realtime]                            # optional: how the OS schedules the service
    sched_priority = 0                    # 1..49: SCHED_FIFO (needs CAP_SYS_NICE)
    cpus = []                             # CPU affinity, e.g. [3]
    [clock]
    mode = "wall"                         # wall: CLOCK_MONOTONIC (the car); sim: the plant's time

Shell pattern: one lock per service; every input (a Zenoh sample, a UDP datagram, a CAN frame)
and every timer runs its handler under it, so the node (the pure core of the service) sees one
event at a time. Zenoh callbacks decode (counting and dropping malformed payloads) and, on the
latency path, run the service's step right there instead of handing the message to another
thread, which cost a thread wake-up per stage (0.07-0.1 ms each, measured on the 2-core machine).
Timestamps come from the injected clock (`shell.now()`, bus/clock.py): CLOCK_MONOTONIC with
`mode = "wall"`, the simulated time with `mode = "sim"`, where the shell also answers the time
master's lockstep protocol (counts per key, `sim/ack/<service>` after every input). The cores
never read a clock.
"""

from __future__ import annotations

import ctypes
import os
import signal
import threading
import time
import tomllib
from pathlib import Path
from typing import Any, Callable, Literal, TypeVar

import msgspec

from driftgate.bus import acl, keys
from driftgate.bus import log as _log
from driftgate.bus import messages as m
from driftgate.bus import sdnotify
from driftgate.bus import session as zs
from driftgate.bus.clock import CLOCK_KEY, Counts, MonotonicClock, PeriodicTimer, SimClock
from driftgate.bus.health import ErrorCounters, HeartbeatPublisher, decode_counted

# Track-frame origin shared by the simulator's OxTS emulation and the estimator (any fixed point
# will do for the simulation; on the car the estimator's config gives the real one).
DEFAULT_ORIGIN_LAT_DEG = 48.1351
DEFAULT_ORIGIN_LON_DEG = 11.5820
DEFAULT_ORIGIN_ALT_M = 520.0

ENV_PARENT_PID = "DRIFTGATE_PARENT_PID"  # set by `driftgate up`: die with the supervisor

C = TypeVar("C", bound=msgspec.Struct)


class ConfigFileError(ValueError):
    """A service config file that cannot be used (one line: file and key)."""


class ZenohSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    mode: Literal["client", "peer"] = "client"
    connect: list[str] = msgspec.field(default_factory=lambda: [zs.DEFAULT_ENDPOINT])
    listen: list[str] = msgspec.field(default_factory=list)
    allow_non_loopback: bool = False
    # Zenoh's low-latency unicast transport (bus/session.py): on for the services' mesh, off
    # (Zenoh's default) for anything that connects to the router
    lowlatency: bool = False
    # authentication and access control (bus/acl.py): the identity this session proves (a mesh
    # identity for a peer, a router identity for a client) and the credentials directory; both
    # empty: an open session (simulation tools only; the deploy configurations set them)
    identity: str = ""
    secrets: str = ""


class RealtimeSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """How the OS schedules the service (applied before its Zenoh session opens, so Zenoh's
    threads, where the latency path runs, inherit it). Needs CAP_SYS_NICE (root, or systemd's
    AmbientCapabilities=CAP_SYS_NICE); without it the service says so and runs normally."""

    sched_priority: int = 0  # 0: the normal scheduler; 1..49: SCHED_FIFO at that priority
    cpus: list[int] = msgspec.field(default_factory=list)  # CPU affinity; empty: any CPU


class ClockSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Which clock the service reads: "wall" = CLOCK_MONOTONIC (the car, `up --sim --clock wall`),
    "sim" = the plant's simulated time from `sim/clock` (`up --sim`, the default there)."""

    mode: Literal["wall", "sim"] = "wall"


class ServiceConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    vehicle: str = keys.DEFAULT_VEHICLE
    zenoh: ZenohSection = ZenohSection()
    realtime: RealtimeSection = RealtimeSection()
    clock: ClockSection = ClockSection()


def zenoh_security(z: ZenohSection, vehicle: str) -> dict[str, Any]:
    """`session.open_session` keywords (zid, auth, access_control) for a secure section; {} for an
    open one. A peer is a mesh member (its links are checked against `mesh.users`, its ACL is the
    mesh's), a client a router identity (the router checks it; it accepts no links)."""
    if not z.identity and not z.secrets:
        return {}
    _check_identity(z)
    if z.mode == "client":
        return acl.client_security(z.secrets, z.identity)
    return {"zid": acl.zid(z.identity), "auth": acl.auth_section(acl.Secrets(z.secrets), z.identity, "mesh"),
            "access_control": acl.mesh_access_control(z.identity, vehicle)}


def _check_identity(z: ZenohSection) -> None:
    if not z.identity or not z.secrets:
        raise ValueError("set both (the identity to prove and the credentials directory), or neither")
    if z.mode == "client" and z.identity not in acl.ROUTER:
        raise ValueError(f"a client's identity {z.identity!r}: expected one of {acl.ROUTER}")
    if z.mode != "client" and z.identity not in acl.MESH:
        raise ValueError(f"a peer's identity {z.identity!r}: expected one of {acl.MESH}")


def load_config(path: str | Path, typ: type[C]) -> C:
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigFileError(f"config {p}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(f"config {p}: not valid TOML: {exc}") from None
    try:
        cfg = msgspec.convert(raw, typ)
    except msgspec.ValidationError as exc:
        raise ConfigFileError(f"config {p}: {exc}") from None
    check_config(cfg, f"config {p}")
    return cfg


def check_config(cfg: ServiceConfig, where: str | Path = "config") -> None:
    try:
        keys.key(cfg.vehicle, "ins/state")
    except ValueError as exc:
        raise ConfigFileError(f"{where}: vehicle: {exc}") from None
    z = cfg.zenoh
    for field in ("connect", "listen"):
        for e in getattr(z, field):
            try:
                zs.check_endpoint(e, allow_non_loopback=z.allow_non_loopback)
            except zs.ConfigError as exc:
                raise ConfigFileError(f"{where}: zenoh.{field}: {exc}") from None
    if z.mode == "client" and not z.connect:
        raise ConfigFileError(f"{where}: zenoh.connect: a client needs at least one endpoint")
    if z.identity or z.secrets:
        try:
            _check_identity(z)
        except ValueError as exc:
            raise ConfigFileError(f"{where}: zenoh.identity/secrets: {exc}") from None
    rt = cfg.realtime
    if not 0 <= rt.sched_priority <= MAX_SCHED_PRIORITY:
        raise ConfigFileError(f"{where}: realtime.sched_priority={rt.sched_priority}: expected 0 (normal) or "
                              f"1..{MAX_SCHED_PRIORITY} (SCHED_FIFO; the kernel's IRQ threads run at 50)")
    n_cpu = os.cpu_count() or 1
    if len(set(rt.cpus)) != len(rt.cpus) or any(not 0 <= c < n_cpu for c in rt.cpus):
        raise ConfigFileError(f"{where}: realtime.cpus={rt.cpus}: expected distinct CPU numbers 0..{n_cpu - 1}")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def to_toml(cfg: msgspec.Struct | dict) -> str:
    """A config struct as TOML (scalars and lists first, then one [table] per nested struct)."""
    data = msgspec.to_builtins(cfg) if isinstance(cfg, msgspec.Struct) else cfg
    lines: list[str] = []

    def emit(d: dict, prefix: str) -> None:
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        for k, v in d.items():
            if k not in tables:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, v in tables.items():
            name = f"{prefix}{k}"
            lines.append("")
            lines.append(f"[{name}]")
            emit(v, name + ".")

    emit(data, "")
    return "\n".join(lines) + "\n"


def write_config(cfg: msgspec.Struct, path: str | Path) -> Path:
    """Write a config struct as TOML that `load_config` reads back to the same struct."""
    p = Path(path)
    p.write_text(to_toml(cfg))
    return p


def service_main(config_path: str, typ: type[C], check: Callable[[C, str], None], run: Callable[[C], int]) -> int:
    """What `driftgate <service> --config FILE` runs: load and check the config strictly (one line
    `driftgate: error: ...` on standard error and exit status 2 on any problem: the units'
    RestartPreventExitStatus=2, a broken config is not restarted in a loop), then `run(cfg)`. A
    client that never joins its router (`session.join_router`) says so in one line and exits 1,
    which systemd restarts; stopped while it waited, it exits 0."""
    try:
        cfg = load_config(config_path, typ)
        check(cfg, f"config {config_path}")
        try:  # the credentials are read when the session opens: check them now, as config errors
            zenoh_security(cfg.zenoh, cfg.vehicle)
        except acl.SecretsError as exc:
            raise ConfigFileError(f"config {config_path}: zenoh.secrets: {exc}") from None
    except ConfigFileError as exc:
        _log.error_line(str(exc))
        return 2
    try:
        return run(cfg)
    except zs.JoinError as exc:  # a client that never reached its router: one line, not a traceback
        if exc.stopped:
            return 0
        _log.error_line(str(exc))
        return 1


MAX_SCHED_PRIORITY = 49


def realtime_refused(said: str) -> bool:
    """`apply_realtime`'s line says something was refused (logged as a warning)."""
    return "refused" in said


def apply_realtime(rt: RealtimeSection) -> str:
    """Set this thread's (and so every thread it starts later: Zenoh's) CPU affinity and
    scheduling policy; returns what was done, or why not, as one line for the log."""
    done = []
    if rt.cpus:
        try:
            os.sched_setaffinity(0, set(rt.cpus))
            done.append(f"CPUs {sorted(rt.cpus)}")
        except OSError as exc:
            done.append(f"CPUs {sorted(rt.cpus)} refused ({exc.strerror})")
    if rt.sched_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.sched_priority))
            done.append(f"SCHED_FIFO {rt.sched_priority}")
        except OSError as exc:  # no CAP_SYS_NICE: run, but say so
            done.append(f"SCHED_FIFO {rt.sched_priority} refused ({exc.strerror}): normal scheduling")
    return ", ".join(done) or "normal scheduling, any CPU"


def now_ns() -> int:
    return time.monotonic_ns()


def die_with_parent() -> None:
    """Under `driftgate up`: SIGTERM this process when the supervisor dies (no orphans even if the
    supervisor is SIGKILLed), and exit at once if it is already gone."""
    ppid = os.environ.get(ENV_PARENT_PID)
    if not ppid:
        return
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if os.getppid() != int(ppid):
        raise SystemExit(0)


# Keys a participant of the lockstep protocol does not count (protocol and observation only).
UNCOUNTED_FAMILIES = ("health", "sim/ack")


def _counted(name: str) -> bool:
    return not any(name == f or name.startswith(f + "/") for f in UNCOUNTED_FAMILIES)


class CountedPublisher:
    """A Zenoh publisher of one key of the table that counts what it puts (lockstep protocol)."""

    __slots__ = ("_pub", "_counts", "_key", "name", "_slow", "service", "slow_puts")

    SLOW_NS = 5_000_000

    def __init__(self, pub, counts: Counts | None, name: str, service: str = "", watch_slow: bool = False):
        self._pub = pub
        self._counts = counts if _counted(name) else None
        self._key = name
        self.name = name
        self.service = service
        self._slow = watch_slow  # wall clock: log a put that held the caller (a link that did not take it)
        self.slow_puts = 0

    def put(self, payload: bytes) -> None:
        if self._slow:
            w0 = time.monotonic_ns()
            self._pub.put(payload)
            dt = time.monotonic_ns() - w0
            if dt > self.SLOW_NS:
                self.slow_puts += 1
                if self.slow_puts <= 50:
                    _log.get(self.service).warning("a put of %s held the caller %.1f ms at monotonic %.3f s",
                                                   self._key, dt * 1e-6, w0 * 1e-9)
        else:
            self._pub.put(payload)
        if self._counts is not None:
            self._counts.publish(self._key)

    def undeclare(self) -> None:
        self._pub.undeclare()


class _Timer:
    __slots__ = ("timer", "fn", "counted", "ordered")

    def __init__(self, timer: PeriodicTimer, fn: Callable[[int], None], counted: bool, ordered: bool):
        self.timer, self.fn, self.counted, self.ordered = timer, fn, counted, ordered


class Shell:
    """Session, clock, lock, timers, heartbeat, error counters and the stop event of one service.

    `role`: "participant" (a service or tool on the control path; in sim-clock mode it follows
    the time master's clock and answers its protocol) or "master" (the simulator: it sets the time
    itself). In wall-clock mode the role does not matter.

    systemd (bus/sdnotify.py; a no-op unless started by a `Type=notify` unit): `ready()` sends
    READY=1 — the service calls it once its session is open, its subscriptions are declared and
    its own I/O is set up; from then on the service loop sends WATCHDOG=1 at half of WatchdogSec
    (`run_timers` on a timer of its own, under the service's lock, so a hung handler or a hung
    loop stops it; services with a loop of their own call `keepalive_tick`); threads handed to
    `watch_thread` must be alive for it. SIGTERM/SIGINT and `close` send STOPPING=1. A shell made
    with `install_signals=False` (a tool inside another process, a test) never notifies."""

    def __init__(self, name: str, cfg: ServiceConfig, *, install_signals: bool = True, role: str = "participant",
                 notifier: sdnotify.Notifier | None = None):
        self.name = name
        self.cfg = cfg
        self.vehicle = cfg.vehicle
        self.stop = threading.Event()
        self.errors = ErrorCounters()
        self.deadline_misses = 0
        self.failed: BaseException | None = None
        self.lock = threading.RLock()  # every handler and timer of the service, one at a time
        self.simulated = cfg.clock.mode == "sim"
        self.clock = SimClock() if self.simulated else MonotonicClock()
        self.role = role
        self.counts = Counts()
        self._timers: list[_Timer] = []
        self._lockstep = self.simulated and role == "participant"
        self._ack_seq = 0
        self._ready = False
        self._linked = False
        self._participants: tuple[str, ...] = ()
        self._seen_ready: set[str] = set()
        self._closed = False
        self.log = _log.get(name)
        if notifier is None:
            notifier = sdnotify.process_notifier() if install_signals else sdnotify.Notifier({})
        self.notifier = notifier
        self.keepalive = sdnotify.Keepalive(self.notifier)
        self._status_next = 0
        if install_signals:
            log_long_gc(name)
        if install_signals and threading.current_thread() is threading.main_thread():
            die_with_parent()
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, self._on_signal)
            if cfg.realtime != RealtimeSection():
                said = apply_realtime(cfg.realtime)
                (self.log.warning if realtime_refused(said) else self.log.info)("%s", said)
        z = cfg.zenoh
        zkw = dict(allow_non_loopback=z.allow_non_loopback, lowlatency=z.lowlatency, **zenoh_security(z, cfg.vehicle))
        if z.mode == "client":  # a router's client tries again until it joins (bus/session.py: join_router)
            t0 = time.monotonic()

            def waiting(attempt: int, exc: BaseException) -> None:
                if attempt == 1 or attempt % 25 == 0:  # the first failure, then every ~5 s
                    self.log.warning("no session with the Zenoh router yet (attempt %d, %.0f s of %g: %s); trying "
                                     "again", attempt, time.monotonic() - t0, zs.JOIN_WAIT_S, zs.zenoh_reason(exc))

            self.session = zs.join_router(z.connect or None, stop=self.stop, on_retry=waiting, **zkw)
        else:  # a peer links up in the background
            self.session = zs.open_session(z.mode, listen=z.listen, connect=z.connect or None, **zkw)
        self._entities: list[Any] = []
        self.heartbeat = HeartbeatPublisher(self.session, cfg.vehicle, name)
        self._hb_next = 0
        self._hb_period_ns = int(1e9 / keys.spec(f"health/{name}").rate_hz)
        self._ack_pub = None
        self._peer_ack_sub = None
        if self._lockstep:
            self._ack_pub = self.session.declare_publisher(keys.key(self.vehicle, f"sim/ack/{name}"), express=True)
            self._entities.append(self._ack_pub)
            self._entities.append(self.session.declare_subscriber(keys.key(self.vehicle, CLOCK_KEY), self._on_clock))
            # the others' acks matter only until this participant is linked (then undeclared)
            self._peer_ack_sub = self.session.declare_subscriber(keys.wildcard(self.vehicle, "sim/ack/*"),
                                                                 self._on_peer_ack)
            self.counts.reads(CLOCK_KEY)

    # --- time -----------------------------------------------------------------------------------
    def now(self) -> int:
        return self.clock.now_ns()

    def every(self, period_ns: int, fn: Callable[[int], None], phase_ns: int = 0, *, counted: bool = True,
              ordered: bool = False) -> None:
        """Run `fn(t_ns)` under the lock on the clock's grid k * period + phase (wall clock: from
        `run_timers`; simulated clock: when the time master's clock reaches a grid point).
        `counted=False` for timers that publish nothing on the control path (heartbeats);
        `ordered=True` for a timer whose output another participant must handle before the
        instant's event (the operator's arming key): the time master then lets it settle first."""
        self._timers.append(_Timer(PeriodicTimer(period_ns, phase_ns), fn, counted, ordered))

    def _fire_timers(self, t: int) -> None:
        for tm in self._timers:
            if tm.timer.due(t):
                tm.fn(t)

    def next_timer_ns(self, t: int, ordered_only: bool = False) -> int:
        due = [tm.timer.next_due(t) for tm in self._timers if tm.counted and (tm.ordered or not ordered_only)]
        return min(due) if due else 1 << 62

    def _advance_to(self, t_ns: int) -> None:
        """Simulated clock: an input stamped later than this participant's clock proves the time
        master has announced that time (every participant's stamp is its clock, and the master's is
        ahead of all): set the clock and run the timers due up to it, as the clock message itself
        (which may come later, on another link) would, so own timers still precede the inputs of
        the same instant, as in the lockstep runner. Never used on the wall clock (a sender's stamp
        is never trusted there)."""
        if self.simulated and self._lockstep and t_ns > self.clock.t_ns:
            self.clock.set(t_ns, self.clock.step)
            self._fire_timers(t_ns)

    def run_timers(self) -> None:
        """The service's main loop until `stop`: fire the timers on the wall clock (a simulated
        clock fires them from its own callback; then this only waits, and keeps systemd's watchdog
        fed while it can take the service's lock)."""
        if self.simulated:
            while not self.stop.wait(0.2):
                if self.keepalive.enabled and self.lock.acquire(timeout=0.5):
                    try:
                        self.keepalive_tick()
                    finally:
                        self.lock.release()
            return
        while not self.stop.is_set():
            t = self.now()
            nxt = min((tm.timer.next_due(t) for tm in self._timers), default=t + 100_000_000)
            sleep_until_ns(nxt, self.stop)
            if self.stop.is_set():
                return
            with self.lock:
                t = self.now()
                if t >= nxt:
                    self._fire_timers(t)

    def _on_clock(self, sample) -> None:
        if self._closed:
            return
        try:
            msg = m.decode(sample.payload.to_bytes(), m.SimClock)
        except m.MessageError:
            self.errors.count(f"decode/{CLOCK_KEY}")
            msg = None
        with self.lock:
            if msg is None:
                self.counts.consume(CLOCK_KEY)
                self._ack()
                return
            if msg.hello:
                self._participants = tuple(msg.participants)
                self._update_linked()
                if self._ready:
                    self._ack()
                return
            try:
                self.clock.set(msg.t_ns, msg.step)
                self._fire_timers(msg.t_ns)
            except Exception as exc:
                self.fail(exc)
            self.counts.consume(CLOCK_KEY)
            self._ack()

    def _on_peer_ack(self, sample) -> None:
        try:
            ack = m.decode(sample.payload.to_bytes(), m.ClockAck)
        except m.MessageError:
            return
        if ack.ready and ack.service not in self._seen_ready:
            with self.lock:
                self._seen_ready.add(ack.service)
                was = self._linked
                self._update_linked()
                if self._linked and not was:
                    self._ack()

    def _update_linked(self) -> None:
        self._linked = bool(self._participants) and self._ready and set(self._participants) <= (
            self._seen_ready | {self.name})
        if self._linked and self._peer_ack_sub is not None:
            sub, self._peer_ack_sub = self._peer_ack_sub, None
            threading.Thread(target=sub.undeclare, daemon=True).start()  # not from inside its own callback

    def _ack(self) -> None:
        """After every handled input (lockstep participants only; caller holds the lock)."""
        if self._ack_pub is None or not self._ready or self._closed:
            return
        self._ack_seq += 1
        c = self.counts
        self._ack_pub.put(m.encode(m.ClockAck(
            t_ns=self.clock.now_ns(), service=self.name, seq=self._ack_seq, step=self.clock.step, ready=True,
            linked=self._linked, consumed=dict(c.consumed), published=dict(c.published),
            next_timer_ns=self.next_timer_ns(self.clock.now_ns()),
            next_ordered_timer_ns=self.next_timer_ns(self.clock.now_ns(), ordered_only=True))))

    # --- inputs ---------------------------------------------------------------------------------
    def input(self, key: str, more: Callable[[], bool] | None = None) -> "_Input":
        """`with shell.input("can/vehicle").at(stamp_ns) as t:` around the handling of one input
        that does not come through `subscribe` (a CAN frame, a UDP datagram): the lock, then the
        count and the ack. `at`: the input's own stamp, if it carries the sender's clock (a CAN
        frame does; an NCOM datagram does not). `more()`: True when another input from the same
        source is already waiting; the ack is then left to the last one of the burst (the time
        master only needs the final counts)."""
        self.counts.reads(key)
        return _Input(self, key, more)

    def _on_signal(self, signum, frame) -> None:  # noqa: ARG002
        self.stop.set()
        self.notifier.stopping(f"{self.name}: stopping ({signal.Signals(signum).name})")

    # --- systemd --------------------------------------------------------------------------------
    def keepalive_tick(self) -> None:
        """From the service's own loop: WATCHDOG=1 when half of WatchdogSec has passed since the
        last one (and every watched thread is alive). Never raises."""
        self.keepalive.tick(time.monotonic_ns())

    def _keepalive_timer(self, _t: int) -> None:
        # on the run_timers grid at the keep-alive period: every firing sends (not rate-limited
        # again: a timer that fires a little early must not skip a beat)
        self.keepalive.next_ns = 0
        self.keepalive_tick()

    def watch_thread(self, thread: threading.Thread) -> None:
        """systemd's watchdog is fed only while `thread` (a receive loop) is alive."""
        self.keepalive.checks.append(thread.is_alive)

    def fail(self, exc: BaseException) -> None:
        """A fatal error in a callback (e.g. the core raised): print it, remember it, stop. The
        service's main thread then returns 1 (`driftgate up` reports the dead service)."""
        import traceback

        if self.failed is None:
            self.failed = exc
            self.log.error("fatal error in a callback: %r\n%s", exc,
                           "".join(traceback.format_exception(exc)).rstrip("\n"))
        self.stop.set()

    def ready(self, status: str = "") -> None:
        """Call once set-up (imports, numba warm-up, world, subscriptions, the service's own I/O:
        a CAN bus, a UDP socket, a Rerun sink) is done, right before the service loop: see
        `freeze_heap`. In the lockstep protocol: from now on this participant answers (its
        subscriptions are declared). Under systemd: READY=1 (with `status` as STATUS=), and the
        watchdog's keep-alives start (wall clock: a timer of the service loop)."""
        freeze_heap()
        with self.lock:
            self._ready = True
            self._seen_ready.add(self.name)
            self._update_linked()
            self._ack()
        self.notifier.ready(status or f"{self.name}: running")
        if self.keepalive.enabled:
            self.keepalive_tick()
            if not self.simulated:
                self.every(self.keepalive.period_ns, self._keepalive_timer, counted=False)

    def key(self, name: str) -> str:
        return keys.key(self.vehicle, name)

    def publisher(self, name: str, express: bool = True) -> CountedPublisher:
        """A publisher of key suffix `name`; only the key's owner in the table may publish it
        (keys.NotOwner otherwise)."""
        keys.check_owner(self.name, name)
        pub = self.session.declare_publisher(self.key(name), express=express)
        self._entities.append(pub)
        return CountedPublisher(pub, self.counts, name, self.name, watch_slow=not self.simulated)

    def subscribe(self, name: str, on_msg: Callable[[Any, int], None]):
        """Subscribe to key suffix `name`; `on_msg(msg, t_rx_ns)` gets each valid message under the
        service's lock (in the Zenoh thread: keep it short), `t_rx_ns` from the injected clock.
        Malformed payloads are counted under decode/<name> and dropped."""
        counted = _counted(name)
        if counted:
            self.counts.reads(name)

        def cb(sample) -> None:
            payload = sample.payload.to_bytes()
            with self.lock:
                try:
                    msg = decode_counted(name, payload, self.errors)
                    if msg is not None:
                        self._advance_to(msg.t_ns)
                    t = self.now()
                    if msg is not None and not self.stop.is_set():
                        on_msg(msg, t)
                except Exception as exc:  # never let a callback raise into zenoh's thread
                    if self.errors.count(f"callback/{name}") == 1:
                        self.log.error("callback on %s raised (counted as callback/%s): %r", name, name, exc)
                # a payload that does not decode is no participant's message (garbage from outside,
                # counted under decode/<name>): not consumed, so it cannot unbalance the lockstep
                if counted and msg is not None:
                    self.counts.consume(name)
                    self._ack()

        sub = self.session.declare_subscriber(self.key(name), cb)
        self._entities.append(sub)
        return sub

    def beat(self, t_ns: int, status: int = 0, note: str | Callable[[], str] = "") -> None:
        """Heartbeat at the key table's rate (call often; it publishes when due). `note` may be a
        callable: it is then only evaluated when a heartbeat is due."""
        if t_ns < self._hb_next:
            return
        self._hb_next = t_ns + self._hb_period_ns
        text = note() if callable(note) else note
        self.heartbeat.beat(t_ns, status, decode_errors=self.errors.total,
                            deadline_misses=self.deadline_misses, note=text)
        if self.notifier.enabled:  # `systemctl status` shows the heartbeat's note (1 Hz at most)
            w = time.monotonic_ns()
            if w >= self._status_next:
                self._status_next = w + 1_000_000_000
                self.notifier.status(f"{_HEALTH_WORD.get(status, status)} {text}")

    def close(self) -> None:
        self.stop.set()
        self.notifier.stopping(f"{self.name}: stopping")
        with self.lock:
            self._closed = True
        self.log.info("garbage collections while running: %s", gc_summary())
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:
                pass
        self._entities.clear()
        try:
            self.heartbeat.close()
        except Exception:
            pass
        try:
            self.session.close()
        except Exception:
            pass


_HEALTH_WORD = {m.HEALTH_OK: "ok", m.HEALTH_DEGRADED: "degraded", m.HEALTH_FAULT: "fault"}


class _Input:
    __slots__ = ("shell", "key", "stamp", "more")

    def __init__(self, shell: Shell, key: str, more: Callable[[], bool] | None = None):
        self.shell, self.key, self.stamp, self.more = shell, key, None, more

    def at(self, stamp_ns: int | None) -> "_Input":
        """The input carries its sender's clock (see Shell._advance_to)."""
        inp = _Input(self.shell, self.key, self.more)
        inp.stamp = stamp_ns
        return inp

    def __enter__(self) -> int:
        sh = self.shell
        sh.lock.acquire()
        if self.stamp is not None:
            try:
                sh._advance_to(self.stamp)
            except BaseException:
                sh.lock.release()
                raise
        return sh.now()

    def __exit__(self, *exc) -> None:
        sh = self.shell
        try:
            sh.counts.consume(self.key)
            if self.more is None or not self.more():  # a burst (an ECU cycle's frames) is answered once
                sh._ack()
        finally:
            sh.lock.release()


def freeze_heap() -> None:
    """Collect once, then move every object alive now into the permanent generation (gc.freeze).

    A service's start-up (numpy, scipy, numba, cantools, the world and its trajectory) leaves a few
    hundred thousand long-lived container objects; the first full (generation 2) collection of the
    running loop then walks all of them — 35-370 ms measured on this 2-core machine (controller and
    simulator ~250-370 ms), far over the gateway's 30 ms command watchdog and the ECU's 50 ms
    timeout, and it lands a few seconds after start, i.e. around arming. Frozen objects are never
    scanned again, so later full collections only see what the loop itself allocated (a few ms at
    most). Nothing is leaked: the frozen objects are the ones the process keeps anyway."""
    import gc

    _GC_STATE["startup"] = True
    try:
        gc.collect()
    finally:
        _GC_STATE["startup"] = False
    gc.freeze()


_GC_STATE = {"startup": False}


def log_long_gc(service: str, threshold_ms: float = 5.0) -> None:
    """Print every garbage collection longer than `threshold_ms` (a pause in the service loop)."""
    import gc

    start = {"t": 0}

    def cb(phase: str, info: dict) -> None:
        if phase == "start":
            start["t"] = time.monotonic_ns()
            return
        dt_ms = (time.monotonic_ns() - start["t"]) * 1e-6
        if _GC_STATE["startup"]:
            return
        gen = int(info.get("generation", 0))
        n, total, worst = GC_STATS.get(gen, (0, 0.0, 0.0))
        GC_STATS[gen] = (n + 1, total + dt_ms, max(worst, dt_ms))
        if dt_ms > threshold_ms:
            _log.get(service).warning("gc generation %d took %.1f ms (collected %s)", gen, dt_ms,
                                      info.get("collected"))

    gc.callbacks.append(cb)


GC_STATS: dict[int, tuple[int, float, float]] = {}  # generation -> (collections, total ms, longest ms)


def gc_summary() -> str:
    return ", ".join(f"gen{g} {n}x {tot:.1f} ms (longest {w:.1f})" for g, (n, tot, w) in sorted(GC_STATS.items())) \
        or "no collections"


class InputGapLog:
    """Wall clock: log when a 100 Hz input stream falls silent for longer than `limit_ns` (where a
    late chain was late: the estimator's NCOM, the controller's ins/state, the gateway's commands
    tell a stall of the source from one in between). On the simulated clock it stays quiet (time
    does not pass between inputs there)."""

    def __init__(self, service: str, what: str, enabled: bool, limit_ns: int = 20_000_000, max_lines: int = 50):
        self.service, self.what, self.enabled = service, what, enabled
        self.limit_ns, self.left = limit_ns, max_lines
        self.last = 0

    def arrived(self, now_ns: int, detail: str = "") -> None:
        gap = now_ns - self.last
        if self.enabled and self.last and gap > self.limit_ns and self.left > 0:
            self.left -= 1
            _log.get(self.service).warning("no %s for %.1f ms before t=%.3f s%s", self.what, gap * 1e-6,
                                           now_ns * 1e-9, detail)
        self.last = now_ns


class LatencyWindow:
    """The last `n` latencies of one processing stage (receive -> publish, ns) for the heartbeat
    note: `add` is O(1) and allocation-free; percentiles only when asked (a heartbeat)."""

    def __init__(self, n: int = 1000):
        import numpy as np

        self._buf = np.zeros(int(n), dtype=np.int64)
        self._k = 0

    def add(self, dt_ns: int) -> None:
        self._buf[self._k % self._buf.size] = dt_ns
        self._k += 1

    def text(self, label: str = "lat_ms") -> str:
        """"lat_ms p50/p99/max=a/b/c (n=N)" over the window (`label` names it), "" before the first sample."""
        import numpy as np

        n = min(self._k, self._buf.size)
        if n == 0:
            return ""
        a = self._buf[:n] * 1e-6
        p50, p99 = np.percentile(a, (50, 99))
        return f"{label} p50/p99/max={p50:.3f}/{p99:.3f}/{a.max():.3f} (n={n})"


def sleep_until_ns(t_ns: int, stop: threading.Event | None = None) -> None:
    """Sleep until monotonic time `t_ns` (returns early when `stop` is set)."""
    dt = (t_ns - time.monotonic_ns()) * 1e-9
    if dt <= 0:
        return
    if stop is not None and dt > 0.02:
        stop.wait(dt)
    else:
        time.sleep(dt)
