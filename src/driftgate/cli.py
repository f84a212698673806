"""`driftgate` command line (DESIGN.md's CLI contract).

    driftgate sim [--scenario NAME|FILE] [--set key=value]... [--out DIR] [--rrd FILE] [--plot]
    driftgate sweep --grid key=v1,v2,... | --mc key=lo:hi ... [--seeds N] [--jobs N] [--out DIR]
    driftgate compare [--scenario ...] --b key=value [--b ...] [--out DIR]
    driftgate scenarios [--keys]
    driftgate bench plant|controller
    driftgate bench latency [--duration S] [--runs N] [--softirq-priority P] [--out DIR] [--endpoint tcp/127.0.0.1:PORT] [--ncom-port N]
    driftgate equilibrium [--radius R] [--beta B] [--mu MU]
    driftgate up --sim [--clock sim|wall] [--duration S] [--out DIR] [--endpoint tcp/127.0.0.1:PORT] [--ncom-port N]
    driftgate router --listen ENDPOINT [--mesh ENDPOINT]
    driftgate operator arm [--activate]|disarm|estop [--endpoint tcp/127.0.0.1:7447] [--hold S]
    driftgate gateway|estimator|controller|simulator|monitor --config FILE

Errors in user input print one line naming the offending key or value and exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import msgspec
from pathlib import Path

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one clear line, exit 2
        self.exit(EXIT_USAGE, f"driftgate: error: {message}\n")


def _fail(msg: str) -> int:
    print(f"driftgate: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _load(args) -> "Scenario":  # noqa: F821
    from driftgate.simulator.scenario import apply_overrides, load_scenario

    sc = load_scenario(args.scenario)
    return apply_overrides(sc, args.set or [])


def cmd_sim(args) -> int:
    # the output files' writer first: its process loads pyarrow (and matplotlib for --plot) on the
    # other core while this one imports the simulator and runs (simulator/outputs.py)
    from driftgate.simulator.outputs import OutputWriter

    writer = OutputWriter(plot=bool(args.plot))
    try:
        return _sim(args, writer)
    finally:
        writer.close()


def _sim(args, writer) -> int:
    from driftgate.simulator.runner import run
    from driftgate.simulator.scenario import ScenarioError

    try:
        sc = _load(args)
    except ScenarioError as exc:
        return _fail(str(exc))
    out = Path(args.out)
    try:  # before the run, not after it
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"--out {args.out}: {exc.strerror or exc}")
    bridge = None
    if args.rrd:
        import uuid

        from driftgate.monitor.rerun_bridge import RerunBridge
        from driftgate.monitor.service import MonitorCore
        from driftgate.simulator.world import build_world

        bridge = RerunBridge(f"sim-{sc.name}-seed{sc.sim.seed}-{uuid.uuid4().hex[:8]}", save_path=args.rrd,
                             scalar_batch=100)
        bridge.rec.send_recording_name(f"driftgate sim {sc.name}")
        world = build_world(sc)
        bridge.log_track(world.traj.to_table())
        monitor = MonitorCore(bridge)  # what the live monitor draws, from the same wire messages
        try:
            res = run(sc, world=world, observer=monitor.on_message, debug_every=5)
        finally:
            bridge.close()  # the .rrd is complete when this returns
    else:
        res = run(sc)
    paths = writer.write(res, out, out / "report.png" if args.plot else None)
    if writer.error:
        print(f"driftgate: note: {writer.error}; the files were written by this process", file=sys.stderr)
    if bridge is not None:
        paths["rrd"] = Path(args.rrd)
    m = res.metrics
    print(f"scenario {sc.name}: sim {m['sim_time_s']:.1f} s in {m['wall_time_s']:.2f} s wall")
    for key, val in m.items():
        if key in ("sim_time_s", "wall_time_s"):
            continue
        print(f"  {key:28s} {val:.3f}" if isinstance(val, float) else f"  {key:28s} {val}")
    for name, p in paths.items():
        print(f"  wrote {name}: {p}")
    return 0


def cmd_compare(args) -> int:
    from driftgate.simulator.compare import compare
    from driftgate.simulator.scenario import ScenarioError

    try:
        sc = _load(args)
        res_a, res_b, path = compare(sc, args.b, Path(args.out), "as given", " ".join(args.b))
    except ScenarioError as exc:
        return _fail(str(exc))
    keys = ("max_sideslip_rad", "max_lateral_error_m", "max_heading_error_rad", "max_speed_mps",
            "max_speed_overshoot_mps", "sideslip_error_rms_rad", "spun_out", "completed")
    print(f"{'metric':28s} {'as given':>12s} {' '.join(args.b):>30s}")
    for k in keys:
        va, vb = res_a.metrics[k], res_b.metrics[k]
        fa = f"{va:.3f}" if isinstance(va, float) else str(va)
        fb = f"{vb:.3f}" if isinstance(vb, float) else str(vb)
        print(f"{k:28s} {fa:>12s} {fb:>30s}")
    print(f"  wrote {path}")
    return 0


def cmd_scenarios(args) -> int:
    from driftgate.simulator.scenario import BUILTINS, override_keys

    if args.keys:
        for key, typ in override_keys().items():
            print(f"{key:40s} {getattr(typ, '__name__', str(typ))}")
        return 0
    for name, sc in BUILTINS.items():
        print(f"{name:14s} {sc.description}")
    return 0


def cmd_faults(args) -> int:
    import json

    from driftgate.simulator import faults as fl

    names = [n.strip() for n in (args.only or "").split(",") if n.strip()]
    unknown = [n for n in names if n not in {f.name for f in fl.FAULTS}]
    if unknown:
        print(f"driftgate: error: faults: --only {', '.join(unknown)}: expected fault names from: "
              + ", ".join(f.name for f in fl.FAULTS), file=sys.stderr)
        return 2
    if not 5.0 <= args.at <= 40.0:
        print(f"driftgate: error: faults: --at {args.at}: expected 5..40 s (mid-drift on the figure-eight)",
              file=sys.stderr)
        return 2
    run = fl.run_all(names or None, at_s=args.at,
                     progress=lambda r: print(f"faults: {r.fault}: {r.outcome}", file=sys.stderr, flush=True))
    text = fl.table(run.results)
    print(text, end="")
    failed = [r.fault for r in run.results if not r.ok]
    print(f"\n{len(run.results)} faults injected at t={args.at:g} s (mid-drift) in {run.wall_s:.1f} s; "
          + (f"FAILED: {', '.join(failed)}" if failed else "every one ended in its defined state"))
    if args.out:
        from pathlib import Path

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "faults.md").write_text(text)
        (out / "faults.json").write_text(json.dumps([msgspec.to_builtins(r) for r in run.results], indent=2))
    return 1 if failed else 0


def cmd_record(args) -> int:
    from driftgate.bus import session as zs
    from driftgate.monitor.recorder import run

    try:
        zs.check_endpoint(args.endpoint, allow_non_loopback=args.allow_non_loopback)
    except zs.ConfigError as exc:
        print(f"driftgate: error: record: {exc}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.duration) and args.duration >= 0):
        print(f"driftgate: error: record: --duration {args.duration}: expected seconds >= 0", file=sys.stderr)
        return 2
    return run(args.out, args.endpoint, vehicle=args.vehicle, secrets=args.secrets,
               allow_non_loopback=args.allow_non_loopback, duration_s=args.duration)


def cmd_replay(args) -> int:
    from driftgate.simulator.replay import replay, report

    try:
        results = replay(args.dir)
    except (FileNotFoundError, ValueError) as exc:
        print(f"driftgate: error: replay: {exc}", file=sys.stderr)
        return 2
    text, ok = report(results)
    print(text)
    print("replay: zero divergence" if ok else "replay: DIVERGED")
    if args.rrd:
        from driftgate.simulator.replay import to_rrd

        n = to_rrd(args.dir, args.rrd)
        print(f"replay: wrote rrd {args.rrd} ({n} messages drawn, the default trackside blueprint)")
    return 0 if ok else 1


def cmd_report(args) -> int:
    from driftgate.mission.config import SettingsError
    from driftgate.simulator.score import score, table, write

    try:
        res = score(args.dir, args.mission or None, list(args.set or []))
    except (FileNotFoundError, ValueError, SettingsError) as exc:
        print(f"driftgate: error: report: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.dir) / "report"
    paths = write(res, out, Path(args.dir).resolve().name)
    print(f"report: {len(res.log['t'])} rows scored from {res.states} INS states ({res.invalid_states} invalid, "
          f"{res.unpaired_states} without their command); "
          + (f"the drive ended: {res.reason}" if res.reason else "the recording ended first"))
    print(table(res))
    for name, p in paths.items():
        print(f"  wrote {name}: {p}")
    return 0


def _map_axes(text: str | None) -> tuple[str, str] | None:
    from driftgate.simulator.sweep import SweepError

    if not text:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise SweepError(f"--map {text}: expected two sweep keys X,Y (e.g. plant.mu,plant.mass_kg)")
    return parts[0], parts[1]


def cmd_sweep(args) -> int:
    from driftgate.simulator.scenario import ScenarioError
    from driftgate.simulator.sweep import SweepError, run_sweep

    try:
        sc = _load(args)
        run_sweep(sc, grid=args.grid or [], mc=args.mc or [], n_mc=args.samples, seeds=args.seeds,
                  jobs=args.jobs, out_dir=Path(args.out), progress=not args.no_progress,
                  plot_x=args.plot_x, plot_y=args.plot_y, keep_logs=args.keep_logs, mc_seed=args.mc_seed,
                  map_xy=_map_axes(args.map))
    except (ScenarioError, SweepError) as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        print(f"driftgate: sweep interrupted; partial results in {args.out}", file=sys.stderr)
        return 130
    return 0


_LATENCY_FLAGS = {"duration": "--duration", "out": "--out", "endpoint": "--endpoint", "ncom_port": "--ncom-port",
                  "realtime": "--no-realtime", "baseline": "--baseline", "runs": "--runs",
                  "softirq_priority": "--softirq-priority"}
# which benchmark each of the other flags belongs to
_BENCH_FLAGS = {"plant": {"seconds": "--seconds", "baseline_seconds": "--baseline-seconds"},
                "controller": {"baseline_steps": "--baseline-steps"}, "latency": _LATENCY_FLAGS}
BENCH_MAX_SECONDS = 3600.0  # bench plant: simulated seconds
BENCH_MAX_BASELINE_STEPS = 100_000  # bench controller: drift steps replayed as pure Python


def cmd_bench(args) -> int:
    for what, flags in _BENCH_FLAGS.items():
        given = [flag for dest, flag in flags.items() if getattr(args, dest) is not None]
        if what != args.what and given:
            return _fail(f"bench {args.what}: {', '.join(given)} only appl{'ies' if len(given) == 1 else 'y'} "
                         f"to `bench {what}`")
    if args.what == "latency":
        from driftgate.simulator.bench_latency import bench_latency
        from driftgate.simulator.up import link_args_error

        duration = 60.0 if args.duration is None else args.duration
        if not (math.isfinite(duration) and duration > 0):
            return _fail(f"bench latency: --duration {duration}: expected seconds > 0")
        err = link_args_error(args.endpoint, args.ncom_port)
        if err is not None:
            return _fail(f"bench latency: {err}")
        runs = 1 if args.runs is None else args.runs
        if not 1 <= runs <= 100:
            return _fail(f"bench latency: --runs {runs}: expected 1..100")
        if args.softirq_priority is not None and not 1 <= args.softirq_priority <= 99:
            return _fail(f"bench latency: --softirq-priority {args.softirq_priority}: expected 1..99")
        return bench_latency(duration, args.out or "out/bench-latency", args.endpoint, args.ncom_port or 0,
                             realtime=args.realtime is not False, baseline=bool(args.baseline), runs=runs,
                             softirq_priority=args.softirq_priority)
    if args.what == "plant":
        from driftgate.simulator import bench

        seconds = 20.0 if args.seconds is None else args.seconds
        baseline_seconds = 0.5 if args.baseline_seconds is None else args.baseline_seconds
        for flag, v in (("--seconds", seconds), ("--baseline-seconds", baseline_seconds)):
            if not (math.isfinite(v) and 0.0 < v <= BENCH_MAX_SECONDS):
                return _fail(f"bench plant: {flag} {v}: expected simulated seconds in (0, {BENCH_MAX_SECONDS:.0f}]")
        try:
            bench.bench_plant(seconds=seconds, baseline_seconds=baseline_seconds)
        except ValueError as exc:
            return _fail(str(exc))
        return 0
    if args.what == "controller":
        from driftgate.simulator.bench_controller import bench_controller

        steps = 300 if args.baseline_steps is None else args.baseline_steps
        if not 1 <= steps <= BENCH_MAX_BASELINE_STEPS:
            return _fail(f"bench controller: --baseline-steps {steps}: expected 1..{BENCH_MAX_BASELINE_STEPS}")
        bench_controller(baseline_steps=steps)
        return 0
    return _fail(f"bench: unknown target {args.what!r} (choose: plant, controller, latency)")


def cmd_equilibrium(args) -> int:
    import msgspec

    from driftgate.vehicle.equilibrium import NoEquilibrium, drift_equilibrium, two_track_steady_state

    try:
        eq = drift_equilibrium(args.radius, -abs(args.beta) if args.radius > 0 else abs(args.beta), args.mu)
        eq2, _ = two_track_steady_state(eq)
    except (NoEquilibrium, ValueError) as exc:
        return _fail(str(exc))
    print(json.dumps({"single_track": msgspec.to_builtins(eq), "two_track": msgspec.to_builtins(eq2)}, indent=2))
    return 0


def cmd_service(args) -> int:
    """One service process (what systemd calls): `driftgate <service> --config FILE`."""
    import importlib

    mod = importlib.import_module(SERVICE_MODULES[args.command])
    return mod.main(args.config)


def cmd_router(args) -> int:
    from driftgate.bus.router import main as router_main

    argv = [a for ep in args.listen for a in ("--listen", ep)] + [a for ep in args.mesh or [] for a in ("--mesh", ep)]
    if args.allow_non_loopback:
        argv.append("--allow-non-loopback")
    if args.secrets:
        argv += ["--secrets", args.secrets]
    if args.vehicle:
        argv += ["--vehicle", args.vehicle]
    return router_main(argv)


def cmd_secrets(args) -> int:
    from driftgate.bus import acl

    try:
        sec = acl.Secrets.create(args.dir, overwrite=args.force)
    except (acl.SecretsError, OSError) as exc:
        print(f"driftgate: error: secrets: {exc}", file=sys.stderr)
        return 2
    print(f"secrets: credentials of {', '.join(acl.IDENTITIES)} in {sec.dir} (mesh: {', '.join(acl.MESH)}; "
          f"router: {', '.join(acl.ROUTER)})")
    return 0


def cmd_operator(args) -> int:
    from driftgate.bus.operator_key import main as operator_main

    return operator_main(args.rest)


def cmd_up(args) -> int:
    from driftgate.simulator.up import main as up_main

    return up_main(args)


SERVICE_MODULES = {
    "gateway": "driftgate.gateway.service",
    "estimator": "driftgate.estimator.service",
    "controller": "driftgate.controller.service",
    "simulator": "driftgate.simulator.service",
    "monitor": "driftgate.monitor.service",
}


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="driftgate", description="Autonomous drifting for a high-latency production car: simulator and services")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def scenario_args(sp):
        sp.add_argument("--scenario", default="figure8", help="built-in name (see `driftgate scenarios`) or a .toml file")
        sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scenario key (repeatable)")

    sp = sub.add_parser("sim", help="run one lockstep simulation")
    scenario_args(sp)
    sp.add_argument("--out", default="out/sim", help="output folder (default out/sim)")
    sp.add_argument("--plot", action="store_true", help="write report.png")
    sp.add_argument("--rrd", default=None, metavar="FILE",
                    help="also write a Rerun recording (.rrd) with the default trackside blueprint")
    sp.set_defaults(func=cmd_sim)

    sp = sub.add_parser("compare", help="run a scenario as given and with --b overrides; overlay plot")
    scenario_args(sp)
    sp.add_argument("--b", action="append", required=True, metavar="KEY=VALUE",
                    help="override for the second run (repeatable), e.g. --b controller.brake=false")
    sp.add_argument("--out", default="out/compare", help="output folder (default out/compare)")
    sp.set_defaults(func=cmd_compare)

    sp = sub.add_parser("scenarios", help="list the built-in scenarios")
    sp.add_argument("--keys", action="store_true", help="list every --set key and its type")
    sp.set_defaults(func=cmd_scenarios)

    sp = sub.add_parser("faults", help="inject every fault mid-drift into the one chain; print fault -> detected "
                                       "after -> reaction -> outcome (simulator/faults.py)")
    sp.add_argument("--at", type=float, default=20.0, help="injection time, simulated s (default 20: mid-drift)")
    sp.add_argument("--only", default="", help="comma-separated fault names (default: all)")
    sp.add_argument("--out", default="out/faults", help="writes faults.md and faults.json here ('' = nowhere)")
    sp.set_defaults(func=cmd_faults)

    sp = sub.add_parser("record", help="record a drive: every key (MCAP), the CAN bus (ASC), the raw NCOM "
                                       "(monitor/recorder.py); read-only")
    sp.add_argument("--out", required=True, metavar="DIR", help="folder for drive.mcap, can.asc, ncom.bin")
    sp.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="the car's router (default tcp/127.0.0.1:7447)")
    sp.add_argument("--vehicle", default="amg", help="the key prefix's vehicle name")
    sp.add_argument("--secrets", default="", metavar="DIR", help="authenticate as the recorder (DIR/recorder.key)")
    sp.add_argument("--duration", type=float, default=0.0, help="seconds to record (default: until Ctrl-C / SIGTERM)")
    sp.add_argument("--allow-non-loopback", action="store_true", help="permit a router off 127.0.0.1 (the car)")
    sp.set_defaults(func=cmd_record)

    sp = sub.add_parser("replay", help="process replay of a recording through the estimator, controller and "
                                       "gateway cores; the first divergence (exit 0 = none)")
    sp.add_argument("dir", metavar="DIR", help="a folder written by `driftgate record` or `up --sim --record`")
    sp.add_argument("--rrd", default="", metavar="FILE", help="also write the recording as a Rerun recording (.rrd) "
                                                              "with the default trackside blueprint")
    sp.set_defaults(func=cmd_replay)

    sp = sub.add_parser("report", help="score a recorded drive from the INS (no simulator truth): metrics.json, "
                                       "log.parquet, report.png")
    sp.add_argument("dir", metavar="DIR", help="a folder written by `driftgate record` or `up --sim --record`")
    sp.add_argument("--out", default="", metavar="OUT", help="output folder (default DIR/report)")
    sp.add_argument("--mission", default="", metavar="NAME|FILE",
                    help="the mission that was driven (default: DIR/mission.toml, which `up --sim --record` writes)")
    sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="mission override (repeatable)")
    sp.set_defaults(func=cmd_report)

    sp = sub.add_parser("sweep", help="grid or Monte Carlo over scenario keys, in parallel")
    scenario_args(sp)
    sp.add_argument("--grid", action="append", metavar="KEY=V1,V2,...", help="grid axis (repeatable; full factorial)")
    sp.add_argument("--mc", action="append", metavar="KEY=LO:HI", help="Monte Carlo axis, uniform (repeatable)")
    sp.add_argument("--samples", type=int, default=16, help="Monte Carlo samples (default 16)")
    sp.add_argument("--seeds", type=int, default=1, help="seeds per grid point (default 1)")
    sp.add_argument("--jobs", type=int, default=0, help="worker processes (default: cores)")
    sp.add_argument("--out", default="out/sweep", help="output folder (default out/sweep)")
    sp.add_argument("--plot-x", default=None, help="key for the summary plot's x axis (default: the first axis, or seed)")
    sp.add_argument("--keep-logs", action="store_true", help="also keep each run's log under OUT/runs/NNNN/")
    sp.add_argument("--mc-seed", type=int, default=0, help="seed of the Monte Carlo sampler (default 0)")
    sp.add_argument("--plot-y", default="max_lateral_error_m", help="metric for the summary plot's y axis")
    sp.add_argument("--map", default=None, metavar="X,Y", help="robustness map over two numeric axes (map.png: "
                    "spin-outs and lateral error; map.md: the runs binned along X)")
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_sweep)

    sp = sub.add_parser("bench", help="benchmarks (ratios against a baseline run in the same process)")
    sp.add_argument("what", choices=["plant", "controller", "latency"])
    sp.add_argument("--seconds", type=float, default=None, help="plant: simulated seconds (default 20)")
    sp.add_argument("--baseline-seconds", type=float, default=None,
                    help="plant: simulated seconds for the solve_ivp baseline (default 0.5)")
    sp.add_argument("--baseline-steps", type=int, default=None,
                    help="controller: drift steps replayed with numba disabled (default 300)")
    sp.add_argument("--duration", type=float, default=None,
                    help="latency: seconds measured after the gateway is ACTIVE (default 60)")
    sp.add_argument("--out", default=None, help="latency: output folder for latency.json, configs, logs "
                                                "(default out/bench-latency)")
    sp.add_argument("--endpoint", default=None, help="latency: Zenoh router endpoint (default: a free tcp/127.0.0.1 port)")
    sp.add_argument("--ncom-port", type=int, default=None, help="latency: NCOM UDP port (default: a free port)")
    sp.add_argument("--no-realtime", dest="realtime", action="store_const", const=False, default=None,
                    help="latency: the services on the normal scheduler (as `up --no-realtime`)")
    sp.add_argument("--runs", type=int, default=None,
                    help="latency: consecutive runs, every one reported (tripped ones too) with the machine's stalls; "
                         "the targets are judged over them (default 1)")
    sp.add_argument("--softirq-priority", type=int, default=None, metavar="P",
                    help="latency: run the kernel's softirq threads (ksoftirqd/N, the loopback's packet delivery) at "
                         "SCHED_FIFO P during the runs, above the services (32), and put them back afterwards")
    sp.add_argument("--baseline", action="store_const", const=True, default=None,
                    help="latency: then the same run on the normal scheduler, and the ratio (twice the time)")
    sp.set_defaults(func=cmd_bench)

    sp = sub.add_parser("equilibrium", help="drift equilibrium for a radius, sideslip and friction")
    sp.add_argument("--radius", type=float, default=22.0)
    sp.add_argument("--beta", type=float, default=0.6)
    sp.add_argument("--mu", type=float, default=1.0)
    sp.set_defaults(func=cmd_equilibrium)

    sp = sub.add_parser("up", help="every service as its own process over Zenoh (with --sim: the simulator as the car)")
    scenario_args(sp)
    sp.add_argument("--sim", action="store_true", help="simulation: the simulator service plays the car (required for now)")
    sp.add_argument("--duration", type=float, default=0.0,
                    help="simulated seconds to drive (default: until the scenario completes, capped at its expected "
                         "duration)")
    sp.add_argument("--out", default="out/up", help="output folder: configs, service logs, metrics.json (default out/up)")
    sp.add_argument("--endpoint", default=None, help="Zenoh router endpoint to listen on (default: a free tcp/127.0.0.1 port)")
    sp.add_argument("--ncom-port", type=int, default=0, help="UDP port of the NCOM stream (default: a free port)")
    sp.add_argument("--clock", choices=["sim", "wall"], default="sim",
                    help="sim (default): the plant's simulated time, in lockstep with the services (the same log as "
                         "`driftgate sim`); wall: real time (live demos, `bench latency`)")
    sp.add_argument("--startup-timeout", type=float, default=180.0, help="seconds to wait for every service to be up")
    sp.add_argument("--no-realtime", dest="realtime", action="store_false",
                    help="run every service on the normal scheduler (default: SCHED_FIFO and a CPU of its own for "
                         "the estimator -> controller -> gateway path, where permitted)")
    sp.add_argument("--record", default="", metavar="DIR",
                    help="record the drive into DIR (`driftgate record`, started before the services; with the "
                         "services' configs and the mission, for `driftgate replay DIR`)")
    sp.add_argument("--secure", action="store_true",
                    help="authentication and access control as on the car (bus/acl.py): fresh credentials in "
                         "OUT/secrets; outside clients then need one (e.g. trackside: OUT/secrets/trackside.key)")
    sp.set_defaults(func=cmd_up)

    sp = sub.add_parser("router", help="the car's Zenoh router and the relay to the services' mesh (bus/router.py)")
    sp.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                    help="endpoint for clients (Zenoh's default transport), e.g. tcp/127.0.0.1:7447 (repeatable)")
    sp.add_argument("--mesh", action="append", metavar="ENDPOINT",
                    help="endpoint the services' low-latency mesh links to, e.g. tcp/127.0.0.1:7449 (repeatable)")
    sp.add_argument("--allow-non-loopback", action="store_true", help="permit endpoints off 127.0.0.1 (the car)")
    sp.add_argument("--secrets", default="", metavar="DIR",
                    help="credentials directory (`driftgate secrets`): authentication and access control on both "
                         "sessions (the car); without it the router is open")
    sp.add_argument("--vehicle", default=None, help="vehicle key chunk the access control is written for (default amg)")
    sp.set_defaults(func=cmd_router)

    sp = sub.add_parser("secrets", help="create the credentials of every Zenoh identity (bus/acl.py)")
    sp.add_argument("dir", metavar="DIR", help="directory to create (0700; one 0600 password file per identity and "
                                               "the mesh's and the router's dictionaries)")
    sp.add_argument("--force", action="store_true", help="replace existing credentials")
    sp.set_defaults(func=cmd_secrets)

    # listed for --help; `main` hands its arguments to bus/operator_key.py's own parser
    sub.add_parser("operator", help="the operator's arming key: arm (held), disarm, estop (bus/operator_key.py)")

    for name in SERVICE_MODULES:
        sp = sub.add_parser(name, help=f"run the {name} service (see deploy/{name}.toml)")
        sp.add_argument("--config", required=True, metavar="FILE", help="service config (TOML)")
        sp.set_defaults(func=cmd_service)
    return p


# Commands whose process holds Zenoh sessions: zenoh-python's callback threads are not daemon
# threads, so a session left open anywhere (a library's, an error path's) would keep the
# interpreter from exiting after main returned: a service that has stopped must also end, for
# systemd and for `driftgate up`. These commands leave through os._exit once main has returned
# and everything was flushed (their own sessions are closed in their `finally` blocks).
_ZENOH_COMMANDS = frozenset(SERVICE_MODULES) | {"up", "router", "bench", "operator", "record"}
# The simulation commands leave the same way once their files are written and closed: the
# interpreter's own teardown (numba's compiled code, llvmlite, pyarrow) took 0.2-0.3 s of a 2 s
# `driftgate sim` (measured; every output is complete when the command returns).
_FAST_EXIT_COMMANDS = _ZENOH_COMMANDS | {"sim", "sweep", "compare", "faults", "report", "replay", "scenarios",
                                         "equilibrium"}


def main(argv: list[str] | None = None) -> int:
    raw = sys.argv[1:] if argv is None else list(argv)
    if raw[:1] == ["operator"]:  # its own parser (bus/operator_key.py), --help included
        args = argparse.Namespace(command="operator", rest=raw[1:], func=cmd_operator)
    else:
        args = build_parser().parse_args(argv)
    rc = int(args.func(args) or 0)
    if argv is None and args.command in _FAST_EXIT_COMMANDS:
        import logging

        logging.shutdown()  # what atexit would have flushed
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc


if __name__ == "__main__":
    sys.exit(main())
