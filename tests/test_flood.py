"""Garbage at ten times the normal rates while drifting (issue 10): over the real processes of
`driftgate up --sim`, for 30 s of wall time from the drift's start, a stranger sends

- random datagrams to the estimator's NCOM port (1000/s, half of them starting with NCOM's
  sync byte, a quarter of them real packets with one byte changed), from another port than the
  INS's;
- undecodable payloads through the router on the keys the services read (ins/state,
  vehicle/feedback, control/command at 1000/s each; operator/arm, the one key the router's relay
  carries into the car, at 100/s);
- the same, straight into the services' mesh (a peer linked to the gateway's and the
  controller's own endpoints: the open `up --sim` lets it; the car's mesh refuses it, tests/
  test_acl.py).

What must hold: the estimator keeps publishing valid states (every one valid, no sequence number
missing), the controller's deadline misses stay below 1 % of its steps, the services' memory
stays flat, and the run writes the same log as `driftgate sim` (the garbage changed nothing): up
is stopped a second after the flood, and its log up to there is the lockstep's first rows.

"Flat" is a leak's test: the RSS of each process is sampled every 0.5 s, and in at least one of
the flood's two halves (14 s each) it grows by less than 4 MiB — a leak of 290 kB/s (50 B per
garbage message) fails in both. A single step of the allocator's high-water mark (a numba function
loaded at its first call, a thread's first malloc arena, a transient queue) lands in one half
only; the whole window is still held to 32 MiB."""

from __future__ import annotations

import json
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib

import msgspec
import pytest

from _procs import stop_all
from test_services_up import assert_same_log
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.simulator.up import free_udp_port

pytestmark = pytest.mark.integration

FLOOD_S = 30.0
HALF_GROWTH_KIB = 4 * 1024  # per half of the flood, in at least one of them
WINDOW_GROWTH_KIB = 32 * 1024
LAPS = ["--set", "track.laps=8"]  # ~175 s simulated (60-90 s of wall time): the drift outlasts the flood


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


class _RssSampler:
    """RSS (KiB) of each named process every `period_s`, from a thread of its own."""

    def __init__(self, pids: dict[str, int], period_s: float = 0.5):
        self.pids, self.period_s = pids, period_s
        self.t: list[float] = []
        self.kib: dict[str, list[int]] = {n: [] for n in pids}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            row = {n: _rss_kib(p) for n, p in self.pids.items()}
            self.t.append(time.monotonic())
            for n, v in row.items():
                self.kib[n].append(v)
            self._stop.wait(self.period_s)

    def start(self):
        self._thread.start()

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)

    def at(self, name: str, t: float) -> int:
        """The last sample at or before `t`."""
        i = max(k for k, tk in enumerate(self.t) if tk <= t)
        return self.kib[name][i]

    def series(self, name: str, t0: float) -> list[tuple[float, int]]:
        return [(round(tk - t0, 1), v) for tk, v in zip(self.t, self.kib[name])]


def _garbage_pool(rng: random.Random, real: bytes) -> list[bytes]:
    pool = []
    for k in range(2000):
        kind = k % 4
        if kind == 0:  # random, with the sync byte
            pool.append(b"\xe7" + rng.randbytes(71))
        elif kind == 1:  # random, any first byte
            pool.append(rng.randbytes(72))
        elif kind == 2:  # random length
            pool.append(rng.randbytes(rng.randint(0, 200)))
        else:  # a real packet with one byte changed
            b = bytearray(real)
            i = rng.randrange(1, 72)
            b[i] ^= rng.randrange(1, 256)
            pool.append(bytes(b))
    return pool


class _Flood:
    def __init__(self, port: int, ncom_port: int, mesh_endpoints: list[str]):
        self.stop = threading.Event()
        self.sent = {"udp": 0, "router": 0, "mesh": 0}
        self.rng = random.Random(7)
        from driftgate.estimator.ncom import NcomPacket, encode_ncom

        real = encode_ncom(NcomPacket(time_ms=1000, nav_status=4))
        self.udp_pool = _garbage_pool(self.rng, real)
        self.zenoh_pool = [self.rng.randbytes(self.rng.randint(0, 120)) for _ in range(500)]
        self.ncom = ("127.0.0.1", ncom_port)
        self.router = zs.join_router([f"tcp/127.0.0.1:{port}"])
        self.mesh = zs.open_session("peer", connect=mesh_endpoints, lowlatency=True)
        self.threads = [threading.Thread(target=self._udp, daemon=True),
                        threading.Thread(target=self._zenoh, args=(self.router, "router"), daemon=True),
                        threading.Thread(target=self._zenoh, args=(self.mesh, "mesh"), daemon=True)]

    def start(self):
        for t in self.threads:
            t.start()

    def _paced(self, rate_hz: float, fn):
        # a thread that lost the CPU catches up at most 3 periods (30 ms of bursts): ten times the
        # rates, not a hundred times them in the moment after a stall
        period = 1.0 / rate_hz
        nxt = time.monotonic()
        while not self.stop.is_set():
            fn()
            nxt += period
            now = time.monotonic()
            nxt = max(nxt, now - 3 * period)
            if nxt > now:
                time.sleep(nxt - now)

    def _udp(self):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k = [0]

        def one():
            s.sendto(self.udp_pool[k[0] % len(self.udp_pool)], self.ncom)
            k[0] += 1
            self.sent["udp"] += 1
        try:
            # in bursts of 10 per 10 ms: 1000 datagrams/s
            self._paced(100.0, lambda: [one() for _ in range(10)])
        finally:
            s.close()

    def _zenoh(self, session, where: str):
        pubs = {k: session.declare_publisher(f"drift/amg/{k}")
                for k in ("ins/state", "vehicle/feedback", "control/command", "operator/arm")}
        k = [0]

        def burst():  # per 10 ms: 10 each of the 100 Hz keys (1000/s), one operator/arm (100/s)
            pool = self.zenoh_pool
            for _ in range(10):
                for key in ("ins/state", "vehicle/feedback", "control/command"):
                    pubs[key].put(pool[k[0] % len(pool)])
                    k[0] += 1
            pubs["operator/arm"].put(pool[k[0] % len(pool)])
            self.sent[where] += 31
        self._paced(100.0, burst)

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join(timeout=10)
        self.router.close()
        self.mesh.close()


@pytest.mark.slow
def test_garbage_at_ten_times_the_rates_for_30_s_while_drifting(tmp_path):
    ref = tmp_path / "lockstep"
    r = subprocess.run([sys.executable, "-m", "driftgate", "sim", "--out", str(ref), *LAPS],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    port, ncom_port = zs.free_tcp_port(), free_udp_port()
    out = tmp_path / "up"
    log = open(tmp_path / "up.txt", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "driftgate", "up", "--sim", "--out", str(out), "--endpoint",
                             f"tcp/127.0.0.1:{port}", "--ncom-port", str(ncom_port), *LAPS],
                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    log.close()
    text = lambda: (tmp_path / "up.txt").read_text(errors="replace")  # noqa: E731
    states: list[tuple[float, int, bool]] = []  # (wall, seq, valid) of every ins/state
    beats: dict[str, m.Heartbeat] = {}
    observer = flood = sampler = None
    pids: dict[str, int] = {}
    window = [0.0, 0.0]
    rss: dict[str, list[int]] = {}
    try:
        deadline = time.monotonic() + 600
        while "controller mode DRIFT\n" not in text():
            assert proc.poll() is None and time.monotonic() < deadline, text()
            time.sleep(0.1)
        pids = {n: int(p) for n, p in re.findall(r"started (\w+) pid (\d+)", text())}
        mesh = []
        for name in ("gateway", "controller"):
            mesh += tomllib.loads((out / f"{name}.toml").read_text())["zenoh"]["listen"]
        observer = zs.join_router([f"tcp/127.0.0.1:{port}"])
        dec_ins, dec_hb = msgspec.msgpack.Decoder(m.InsState), msgspec.msgpack.Decoder(m.Heartbeat)

        def on_ins(s):  # the flood's own garbage reaches this router client too: skipped
            try:
                st = dec_ins.decode(s.payload.to_bytes())
            except msgspec.DecodeError:
                return
            states.append((time.monotonic(), st.seq, st.valid))

        def on_hb(s):
            try:
                hb = dec_hb.decode(s.payload.to_bytes())
            except msgspec.DecodeError:
                return
            beats[hb.service] = hb
        observer.declare_subscriber("drift/amg/ins/state", on_ins)
        observer.declare_subscriber("drift/amg/health/*", on_hb)
        flood = _Flood(port, ncom_port, mesh)
        window[0] = time.monotonic()
        flood.start()
        sampler = _RssSampler({n: pids[n] for n in ("estimator", "controller", "gateway", "router")})
        sampler.start()
        time.sleep(2.0)  # buffers and caches settle under the load
        t_mem = [time.monotonic()]
        misses0 = {n: beats[n].deadline_misses for n in ("controller",) if n in beats}
        while time.monotonic() - window[0] < FLOOD_S:
            assert proc.poll() is None, text()
            time.sleep(0.5)
        window[1] = time.monotonic()
        sampler.close()
        t_mem += [(t_mem[0] + window[1]) / 2, window[1]]
        rss = {n: [sampler.at(n, t) for t in t_mem] for n in sampler.pids}
        flood.close()
        flood_sent = dict(flood.sent)
        flood = None
        time.sleep(1.0)
        hb_flood_end = dict(beats)
        # the drive's rest (~100 s of wall time) adds nothing: up is stopped, and writes the log so far
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=120)
    finally:
        if sampler is not None:
            sampler.close()
        if flood is not None:
            flood.close()
        stop_all(proc, list(pids.values()) or [])
        if observer is not None:
            observer.close()
    assert rc == 143, text()  # stopped by the SIGTERM above, nothing else
    assert "SAFE_STOP" not in text() and "stopping: SIGTERM" in text(), text()
    # ten times the normal rates, for the whole window
    secs = window[1] - window[0]
    assert secs >= FLOOD_S and flood_sent["udp"] >= 900 * secs and flood_sent["router"] >= 2800 * secs, flood_sent
    # the estimator kept publishing valid states: none invalid, none missing, during the flood
    during = [(seq, ok) for t, seq, ok in states if window[0] <= t <= window[1]]
    seqs = sorted(s for s, _ in during)
    assert len(during) > 1000 and all(ok for _, ok in during)
    assert seqs[-1] - seqs[0] + 1 == len(set(seqs)), "a state went missing"
    # the estimator counted the garbage: dropped as another sender's (the INS's address and port are fixed)
    est = hb_flood_end["estimator"]
    foreign = int(re.search(r"foreign=(\d+)", est.note).group(1))
    assert foreign >= flood_sent["udp"] * 0.99, est.note
    # the controller's deadline misses: below 1 % of its steps during the flood
    ctl = hb_flood_end["controller"]
    steps = int(re.search(r"steps=(\d+)", ctl.note).group(1))
    misses = ctl.deadline_misses - misses0.get("controller", 0)
    assert misses < 0.01 * len(during), (misses, steps, ctl.note)
    # the services decoded the garbage that reached them and dropped it, counted
    assert hb_flood_end["gateway"].decode_errors > 1000 and hb_flood_end["controller"].decode_errors > 1000
    # memory flat (the module's docstring): no growth that a leak would give in both halves
    for n, (a, mid, b) in rss.items():
        why = (n, a, mid, b, sampler.series(n, window[0]))
        assert min(mid - a, b - mid) < HALF_GROWTH_KIB and b - a < WINDOW_GROWTH_KIB, why
    # and nothing of it changed the drive: the log up to the stop is `driftgate sim`'s (its first
    # 1500 rows at least: the launch, the entry and the drift under the flood; the stop's own last
    # second aside: measured, its last row's steering command was the stop's)
    assert_same_log(ref, out, min_rows=1500, stopped_tail_s=1.0)
    summary = {"flood_s": round(secs, 1), "sent": flood_sent, "states_during": len(during),
               "controller_deadline_misses": misses, "estimator_foreign": foreign,
               "decode_errors": {n: hb_flood_end[n].decode_errors for n in ("gateway", "controller", "estimator")},
               "rss_kib": rss, "rss_series_kib": {n: sampler.series(n, window[0]) for n in rss}}
    (tmp_path / "flood.json").write_text(json.dumps(summary, indent=2))
    print("flood:", json.dumps(summary))
