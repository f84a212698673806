"""`driftgate estimator --config FILE`: OxTS NCOM over UDP -> `ins/state`.

The service is the estimator core (estimator/core.py) plus its transport: a UDP socket bound to
`ncom_host:ncom_port` (127.0.0.1:3000 by default; the in-car config binds the INS-facing
interface with allow_non_loopback), read by a receive thread. Each datagram goes to
EstimatorCore.on_ncom with its receive time (the shell's injected clock) and the resulting
InsState is published at once (100 Hz, one per packet). A timer every `stale_republish_s` runs
`tick`: once no packet arrived for the core's staleness limit it republishes the last state
flagged invalid. `vehicle/feedback` is joined (EstimatorCore.on_feedback). Heartbeat on
health/estimator with the decoder's counters.
"""

from __future__ import annotations

import ipaddress
import socket

import msgspec

from driftgate.bus import log as _log
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.bus.service import (
    DEFAULT_ORIGIN_ALT_M,
    DEFAULT_ORIGIN_LAT_DEG,
    DEFAULT_ORIGIN_LON_DEG,
    ConfigFileError,
    InputGapLog,
    LatencyWindow,
    ServiceConfig,
    Shell,
    check_config,
    service_main,
)

SERVICE = "estimator"
log = _log.get(SERVICE)


class EstimatorServiceConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    ncom_host: str = "127.0.0.1"
    ncom_port: int = 3000
    stale_after_s: float = 0.05
    stale_republish_s: float = 0.01
    origin_lat_deg: float = DEFAULT_ORIGIN_LAT_DEG
    origin_lon_deg: float = DEFAULT_ORIGIN_LON_DEG
    origin_alt_m: float = DEFAULT_ORIGIN_ALT_M
    lever_arm_x_m: float = 0.0  # the INS's mount relative to the CG, ISO body axes (measured on the car)
    lever_arm_y_m: float = 0.0
    # the INS solution's quality the state needs to be valid (NCOM status channel 0)
    accepted_position_modes: list[str] = msgspec.field(default_factory=lambda: ["rtk_float", "rtk_integer"])
    min_satellites: int = 5
    # accept NCOM only from this sender: "HOST" or "HOST:PORT" (the INS's address); "" = any sender
    ncom_source: str = ""


def check_estimator_config(cfg: EstimatorServiceConfig, where: str = "config") -> None:
    check_config(cfg, where)
    if not 0 <= cfg.ncom_port <= 65535:
        raise ConfigFileError(f"{where}: ncom_port={cfg.ncom_port}: expected 0..65535")
    try:
        zs.check_endpoint(f"udp/{cfg.ncom_host}:{cfg.ncom_port}", allow_non_loopback=cfg.zenoh.allow_non_loopback)
    except zs.ConfigError as exc:
        raise ConfigFileError(f"{where}: ncom_host: {exc}") from None
    if not 0 < cfg.stale_after_s <= 1.0:
        raise ConfigFileError(f"{where}: stale_after_s={cfg.stale_after_s}: expected (0, 1]")
    try:
        estimator_config(cfg)
        ncom_source(cfg)
    except ValueError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None


def ncom_source(cfg: EstimatorServiceConfig) -> tuple[str, int | None] | None:
    """The accepted NCOM sender (host, port or None for any port), None for any sender."""
    if not cfg.ncom_source:
        return None
    host, sep, port = cfg.ncom_source.rpartition(":")
    if not sep:
        host, port = cfg.ncom_source, ""
    try:
        ipaddress.IPv4Address(host)
        p = int(port) if port else None
    except (OSError, ValueError):
        raise ValueError(f"ncom_source={cfg.ncom_source!r}: expected an IPv4 address, optionally :port") from None
    if p is not None and not 0 < p <= 65535:
        raise ValueError(f"ncom_source={cfg.ncom_source!r}: port outside 1..65535")
    return host, p


def estimator_config(cfg: EstimatorServiceConfig):
    from driftgate.estimator.core import EstimatorConfig

    return EstimatorConfig(stale_after_ns=int(cfg.stale_after_s * 1e9), lever_arm_x_m=cfg.lever_arm_x_m,
                           lever_arm_y_m=cfg.lever_arm_y_m,
                           accepted_position_modes=tuple(cfg.accepted_position_modes),
                           min_satellites=cfg.min_satellites)


def run(cfg: EstimatorServiceConfig, shell: Shell | None = None) -> int:
    import threading
    import time

    from driftgate.bus.clock import NCOM_KEY
    from driftgate.estimator.core import EstimatorCore
    from driftgate.estimator.frames import GeodeticOrigin

    from driftgate.estimator.kernels import warm_up

    core = EstimatorCore(GeodeticOrigin(cfg.origin_lat_deg, cfg.origin_lon_deg, cfg.origin_alt_m),
                         estimator_config(cfg))
    t0 = time.perf_counter()
    warm_up()  # the per-packet kernel compiled / loaded now, not on the first packet
    log.info("numba warm-up %.2f s", time.perf_counter() - t0)
    own = shell is None
    shell = shell or Shell(SERVICE, cfg)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        try:
            sock.bind((cfg.ncom_host, cfg.ncom_port))
        except OSError as exc:  # the port is taken, the INS-facing address is not (yet) configured
            log.error("cannot bind NCOM udp %s:%s: %s", cfg.ncom_host, cfg.ncom_port, exc.strerror or exc)
            return 1
        sock.settimeout(0.1)
        pub = shell.publisher("ins/state")
        raw_pub = shell.publisher("ins/ncom", express=False)
        raw_seq = [0]
        shell.subscribe("vehicle/feedback", lambda fb, _t: core.on_feedback(fb))
        said = f"NCOM on udp {cfg.ncom_host}:{sock.getsockname()[1]}, {cfg.clock.mode} clock"
        log.info("%s", said)
        rx_errors = [0]
        foreign = [0]  # datagrams from another sender than ncom_source: dropped, counted
        source = ncom_source(cfg)
        lat = LatencyWindow()
        ncom_in = shell.input(NCOM_KEY)  # declared before ready(): the count exists from the start
        gaps = InputGapLog(SERVICE, "NCOM packet", not shell.simulated)  # where a late chain was late

        def note() -> str:
            st = core.decoder.stats if hasattr(core.decoder, "stats") else None
            return (f"published={core.stats.published} stale={core.stats.stale_published} "
                    f"decoder={_stats_text(st)} estimator={_stats_text(core.stats)} rx_errors={rx_errors[0]} "
                    f"foreign={foreign[0]} {lat.text()}")

        def rx() -> None:
            while not shell.stop.is_set():
                try:
                    data, sender = sock.recvfrom(2048)
                except socket.timeout:
                    continue
                except OSError:
                    if shell.stop.is_set():
                        return
                    rx_errors[0] += 1
                    shell.stop.wait(0.01)
                    continue
                if source is not None and (sender[0] != source[0] or (source[1] is not None and sender[1] != source[1])):
                    foreign[0] += 1  # not the INS: never decoded, never a state
                    if foreign[0] in (1, 10, 100, 1000) or foreign[0] % 10000 == 0:
                        log.warning("%d datagram(s) from %s:%s, not the INS (%s): dropped", foreign[0], sender[0],
                                    sender[1], cfg.ncom_source)
                    continue
                w0 = time.monotonic_ns()
                gaps.arrived(w0, f" (packet {core.decoder.stats.received + 1})")
                with ncom_in as t:
                    out = core.on_ncom(data, t)
                    if out is not None:
                        pub.put(m.encode(out))
                        if out.valid:
                            lat.add(time.monotonic_ns() - w0)  # NCOM receive -> ins/state published
                    # the raw datagram with its arrival time, for a recorder (after the state: never
                    # in front of the latency path)
                    raw_seq[0] += 1
                    raw_pub.put(m.encode(m.NcomDatagram(t_ns=t, seq=raw_seq[0], data=data)))

        def tick(t: int) -> None:
            out = core.tick(t)
            if out is not None:
                pub.put(m.encode(out))

        def heartbeat(t: int) -> None:
            shell.beat(t, m.HEALTH_OK if (core.last is not None and core.last.valid) else m.HEALTH_DEGRADED,
                       note=note)

        shell.every(int(cfg.stale_republish_s * 1e9), tick)
        shell.every(100_000_000, heartbeat, counted=False)
        th = threading.Thread(target=rx, name="estimator-ncom-rx", daemon=True)
        th.start()
        shell.watch_thread(th)
        shell.ready(f"estimator: {said}")  # the UDP socket bound, the subscription declared
        shell.run_timers()
        return 1 if shell.failed else 0
    finally:
        shell.stop.set()
        sock.close()
        if own:
            shell.close()


def _stats_text(st) -> str:
    if st is None:
        return "-"
    d = getattr(st, "__dict__", None) or {k: getattr(st, k) for k in getattr(st, "__slots__", ())}
    return ",".join(f"{k}={v}" for k, v in d.items() if isinstance(v, int) and v)


def main(config_path: str) -> int:
    return service_main(config_path, EstimatorServiceConfig, check_estimator_config, run)
