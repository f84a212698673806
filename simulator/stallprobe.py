"""A machine-stall probe: how long this machine's CPUs stopped running anything at all.

`python -m driftgate.simulator.stallprobe --out FILE [--cpu N] [--threshold-ms 10]` sleeps 1 ms
in a loop on one CPU, at a real-time priority above every service when the OS permits it
(SCHED_FIFO 31; otherwise normally scheduled, and it says so), and appends one line
`start_ns duration_ns` (CLOCK_MONOTONIC) to FILE for every wake-up later than the threshold: a
stretch in which that CPU ran nothing of ours, the highest-priority task included (a VM whose
host did not schedule it, a kernel stall). Runs until SIGTERM/SIGINT, or its parent's death
under `driftgate up` / `bench latency` (PR_SET_PDEATHSIG).

`StallProbes` starts one probe per CPU beside a run and reads their stalls back; `coincides`
tells whether a safety event (a watchdog trip at time T) falls on such a stall: the watchdog
trips 30 ms after the last command, so a stall that overlaps the 30 ms before the trip (plus a
scheduling slack) explains it.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PROBE_PRIORITY = 31  # above the services' SCHED_FIFO 20..30


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m driftgate.simulator.stallprobe", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="file the stalls are appended to")
    p.add_argument("--cpu", type=int, default=None, help="pin to this CPU")
    p.add_argument("--threshold-ms", type=float, default=10.0, help="report wake-ups later than this")
    p.add_argument("--no-realtime", action="store_true", help="normal scheduling")
    args = p.parse_args(argv)
    from driftgate.bus.service import die_with_parent

    die_with_parent()
    stop = {"now": False}
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.__setitem__("now", True))
    how = []
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
            how.append(f"CPU {args.cpu}")
        except OSError as exc:
            how.append(f"CPU {args.cpu} refused ({exc.strerror})")
    if not args.no_realtime:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PROBE_PRIORITY))
            how.append(f"SCHED_FIFO {PROBE_PRIORITY}")
        except OSError as exc:
            how.append(f"SCHED_FIFO refused ({exc.strerror}): normal scheduling")
    threshold = int(args.threshold_ms * 1e6)
    with open(args.out, "a", buffering=1) as fh:
        fh.write(f"# stall probe {', '.join(how) or 'normal scheduling'}, threshold {args.threshold_ms} ms\n")
        last = time.monotonic_ns()
        while not stop["now"]:
            time.sleep(0.001)
            now = time.monotonic_ns()
            gap = now - last
            if gap > threshold:
                fh.write(f"{last} {gap}\n")
            last = now
    return 0


class StallProbes:
    """One probe process per CPU (started by pid, stopped by pid)."""

    def __init__(self, folder: str | Path, cpus: list[int] | None = None, threshold_ms: float = 10.0,
                 realtime: bool = True):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.cpus = sorted(os.sched_getaffinity(0)) if cpus is None else cpus
        self.threshold_ms = threshold_ms
        self.realtime = realtime
        self.procs: list[subprocess.Popen] = []
        self.files = [self.folder / f"stalls-cpu{c}.txt" for c in self.cpus]

    def start(self) -> "StallProbes":
        from driftgate.bus.service import ENV_PARENT_PID

        env = dict(os.environ, **{ENV_PARENT_PID: str(os.getpid())})
        for cpu, f in zip(self.cpus, self.files):
            f.write_text("")
            argv = [sys.executable, "-m", "driftgate.simulator.stallprobe", "--out", str(f), "--cpu", str(cpu),
                    "--threshold-ms", str(self.threshold_ms)] + ([] if self.realtime else ["--no-realtime"])
            self.procs.append(subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                               stderr=subprocess.DEVNULL))
        return self

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)

    def stalls(self) -> list[tuple[int, int, int]]:
        """(cpu, start_ns, duration_ns) of every stall seen, in time order."""
        out = []
        for cpu, f in zip(self.cpus, self.files):
            for line in f.read_text().splitlines() if f.exists() else []:
                if line and not line.startswith("#"):
                    a, b = line.split()
                    out.append((cpu, int(a), int(b)))
        return sorted(out, key=lambda s: s[1])

    def header(self) -> list[str]:
        return [f.read_text().splitlines()[0] for f in self.files if f.exists() and f.read_text()]

    def summary(self, t0_ns: int | None = None, t1_ns: int | None = None) -> dict:
        st = [s for s in self.stalls() if (t0_ns is None or s[1] + s[2] >= t0_ns) and (t1_ns is None or s[1] <= t1_ns)]
        ms = [s[2] * 1e-6 for s in st]
        return {"stalls_over_10ms": sum(d > 10 for d in ms), "stalls_over_20ms": sum(d > 20 for d in ms),
                "stalls_over_30ms": sum(d > 30 for d in ms), "longest_ms": round(max(ms), 1) if ms else 0.0,
                "probe": self.header()}


def softirq_threads() -> list[tuple[int, str]]:
    """(pid, name) of the kernel's per-CPU softirq threads (`ksoftirqd/N`): the loopback's packet
    delivery runs there whenever the kernel defers it, i.e. whenever a CPU is busy with real-time
    tasks, on the normal scheduler below every SCHED_FIFO service."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                comm = (d / "comm").read_text().strip()
            except OSError:
                continue
            if comm.startswith("ksoftirqd/"):
                out.append((int(d.name), comm))
    return sorted(out, key=lambda t: t[1])


def softirq_policy() -> str:
    """The softirq threads' scheduling, as one line for a report."""
    parts = []
    for pid, name in softirq_threads():
        try:
            pol, prio = os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority
        except OSError:
            continue
        parts.append(f"{name} {'SCHED_FIFO ' + str(prio) if pol == os.SCHED_FIFO else 'normal'}")
    return ", ".join(parts) or "unknown"


class SoftirqPriority:
    """`with SoftirqPriority(32):` runs the softirq threads at SCHED_FIFO 32 (above the services and
    the probes) and puts back each thread's own policy afterwards; what PREEMPT_RT deployments do
    for their network and CAN interrupt threads. Needs CAP_SYS_NICE; without it, says so and
    changes nothing."""

    def __init__(self, priority: int | None):
        self.priority = priority
        self.saved: list[tuple[int, int, int]] = []

    def __enter__(self) -> "SoftirqPriority":
        if self.priority is None:
            return self
        for pid, name in softirq_threads():
            try:
                old = (pid, os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority)
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(self.priority))
                self.saved.append(old)
            except OSError as exc:
                print(f"stall probe: cannot raise {name} to SCHED_FIFO {self.priority}: {exc}", file=sys.stderr)
        return self

    def __exit__(self, *exc) -> None:
        for pid, pol, prio in self.saved:
            try:
                os.sched_setscheduler(pid, pol, os.sched_param(prio))
            except OSError as e:
                print(f"stall probe: cannot restore the policy of pid {pid}: {e}", file=sys.stderr)
        self.saved.clear()


def coincides(trip_ns: int, stalls: list[tuple[int, int, int]], window_ns: int = 30_000_000,
              slack_ns: int = 15_000_000, min_ns: int = 10_000_000) -> bool:
    """A stall of at least `min_ns` overlapping [trip - window - slack, trip]: the 30 ms without a
    command that tripped the watchdog at `trip_ns` fell on a stretch where the machine stood still."""
    lo = trip_ns - window_ns - slack_ns
    return any(d >= min_ns and s <= trip_ns and s + d >= lo for _cpu, s, d in stalls)


if __name__ == "__main__":
    sys.exit(main())
