"""What the whole suite shares.

Hypothesis: under CI (`CI` set to true, as `.ci/run` runs) every property test draws the same
examples on every run — a gate gives the same answer for the same code, and a failure it reports
is one anybody reproduces by running the suite with CI=true. Elsewhere (a developer's run) each run
draws new examples and keeps the failing ones in .hypothesis/, so the search goes on between runs;
what it finds is pinned with @example.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def lockstep_ref(tmp_path_factory) -> Path:
    """`driftgate sim --out DIR` of the default figure-eight, run once per test session: the log
    every default `up --sim` drive must equal to the last bit (`assert_same_log`). Read only."""
    ref = tmp_path_factory.mktemp("lockstep")
    r = subprocess.run([sys.executable, "-m", "driftgate", "sim", "--out", str(ref)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    return ref


@pytest.fixture(scope="session")
def killed_clients_drive(tmp_path_factory, lockstep_ref):
    """One `up --sim --record` drive of the default figure-eight whose recorder and monitor are
    killed mid-drift (tests/_shared_drives.py), run once per test session for the two tests that
    read it (every process it started stopped before it returns). Read only."""
    from _shared_drives import run_killed_clients_drive

    return run_killed_clients_drive(tmp_path_factory.mktemp("killed-clients"))
