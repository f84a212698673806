"""Process helpers shared by the integration tests: the pids `driftgate up` printed, and stopping
exactly the processes a test started, by pid (never a pid the OS has since given to another
program: only a live, non-zombie process whose command line is driftgate's is signalled)."""

from __future__ import annotations

import os
import re
import signal
import subprocess

START_RE = re.compile(r"started (\w+) pid (\d+)")


def pids_in(text: str) -> list[int]:
    return [int(p) for _, p in START_RE.findall(text)]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is gone for our purposes (its parent has not reaped it yet)
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _is_driftgate(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return b"driftgate" in fh.read()
    except OSError:
        return False


def terminate(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """SIGTERM a process this test started, wait, then SIGKILL it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def stop_all(proc: subprocess.Popen, pids: list[int]) -> None:
    """SIGTERM the supervisor `proc` (wait, then SIGKILL), then SIGKILL any of its children `pids`
    still running."""
    terminate(proc)
    for pid in pids:
        if alive(pid) and _is_driftgate(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
