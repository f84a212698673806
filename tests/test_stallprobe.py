"""The machine-stall probe's pure parts: which stalls explain a watchdog trip, and the softirq
threads' policy put back after a latency run."""

import os
import subprocess
import sys

import pytest

from driftgate.simulator import stallprobe
from driftgate.simulator.stallprobe import SoftirqPriority, coincides

MS = 1_000_000


def test_a_trip_is_explained_only_by_a_long_enough_stall_in_the_30_ms_before_it():
    trip = 1_000 * MS
    assert coincides(trip, [(0, trip - 25 * MS, 12 * MS)])
    # the window is 30 ms plus 15 ms of slack: a stall ending 44 ms before still counts, 46 ms not
    assert coincides(trip, [(1, trip - 56 * MS, 12 * MS)])
    assert not coincides(trip, [(1, trip - 58 * MS, 12 * MS)])
    assert not coincides(trip, [(0, trip - 20 * MS, 9 * MS)])  # shorter than 10 ms
    assert not coincides(trip, [(0, trip + 1 * MS, 40 * MS)])  # after the trip
    assert not coincides(trip, [])


def test_the_softirq_threads_are_found_on_linux():
    names = [n for _pid, n in stallprobe.softirq_threads()]
    assert names and all(n.startswith("ksoftirqd/") for n in names)
    assert "ksoftirqd/" in stallprobe.softirq_policy()


def _policy(pid):
    return os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority


def test_softirq_priority_raises_then_puts_back_each_threads_own_policy(monkeypatch):
    # stand-ins for the kernel's threads: two children of this test, one of them already FIFO 5
    kids = [subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]) for _ in range(2)]
    try:
        try:
            os.sched_setscheduler(kids[1].pid, os.SCHED_FIFO, os.sched_param(5))
        except PermissionError:
            pytest.skip("no CAP_SYS_NICE: the policy cannot be changed here")
        before = [_policy(k.pid) for k in kids]
        monkeypatch.setattr(stallprobe, "softirq_threads", lambda: [(k.pid, f"ksoftirqd/{i}") for i, k in enumerate(kids)])
        with SoftirqPriority(32):
            assert [_policy(k.pid) for k in kids] == [(os.SCHED_FIFO, 32)] * 2
            assert stallprobe.softirq_policy() == "ksoftirqd/0 SCHED_FIFO 32, ksoftirqd/1 SCHED_FIFO 32"
        assert [_policy(k.pid) for k in kids] == before
        with SoftirqPriority(None):  # off: nothing changes
            assert [_policy(k.pid) for k in kids] == before
    finally:
        for k in kids:
            k.kill()
            k.wait(timeout=10)
