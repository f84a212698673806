"""The numba cache folder is keyed on the numba sources (a stale cross-module cache cannot be used)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import driftgate

PROBE = "import os, driftgate; print(os.environ.get('NUMBA_CACHE_DIR', ''))"


def _probe(env: dict) -> str:
    res = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.strip()


def test_cache_folder_is_named_after_the_numba_sources(tmp_path):
    names = {p.name for p in driftgate._numba_sources()}
    assert {"tire.py", "two_track.py", "plant.py", "integrators.py", "predictor.py", "nmi.py"} <= names
    assert "runner.py" not in names and "cli.py" not in names  # no numba there: edits keep the cache
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    folder = _probe(env)
    assert re.fullmatch(re.escape(str(tmp_path / "driftgate" / "numba")) + r"/[0-9a-f]{16}", folder), folder
    assert _probe(env) == folder  # same sources, same folder


def test_explicit_cache_dir_is_honoured(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "mine"))
    assert _probe(env) == str(tmp_path / "mine")


def test_editing_a_numba_source_moves_the_cache(tmp_path, monkeypatch):
    from numba.core import config

    src = tmp_path / "tire.py"
    src.write_text("from numba import njit\n")
    monkeypatch.setattr(driftgate, "_numba_sources", lambda: [src])
    monkeypatch.setattr(config, "CACHE_DIR", config.CACHE_DIR)  # restored after the test
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    folders = []
    for text in ("from numba import njit\n", "from numba import njit\n", "from numba import njit  # edited\n"):
        src.write_text(text)
        monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
        driftgate._use_source_keyed_numba_cache()
        folders.append(os.environ["NUMBA_CACHE_DIR"])
        assert config.CACHE_DIR == folders[-1]
    assert folders[0] == folders[1] != folders[2]


def test_one_blas_thread_unless_the_environment_says_otherwise():
    code = ("import os, driftgate, numpy; print(os.environ['OPENBLAS_NUM_THREADS'], "
            "len(os.listdir('/proc/self/task')) if os.path.isdir('/proc/self/task') else 1)")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert out == ["1", "1"]  # numpy's and scipy's OpenBLAS started no worker thread
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "2"
