"""driftgate: autonomous path-following drifting for a high-latency production car."""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import time
from pathlib import Path

__version__ = "0.1.0"

# Packages whose modules hold numba code (njit(cache=True)).
_NUMBA_PACKAGES = ("vehicle", "controller", "simulator", "estimator")
_CACHE_KEEP_S = 14 * 86400


def _numba_sources() -> list[Path]:
    files: list[Path] = []
    for sub in _NUMBA_PACKAGES:
        spec = importlib.util.find_spec(f"{__name__}.{sub}")
        for loc in (spec.submodule_search_locations or []) if spec is not None else []:
            files += sorted(p for p in Path(loc).glob("*.py") if b"njit" in p.read_bytes())
    return files


def _use_source_keyed_numba_cache() -> None:
    """Point numba's on-disk cache at a folder named after a hash of every numba source file.

    numba keys a cached function on its own file's timestamp only: a function that calls (and
    so compiles in) code from another module keeps its stale machine code when only that other
    module changes (e.g. an edited tyre model inside the cached plant loop). A reference
    implementation cannot give numbers from stale code, so any change to any numba source gets a
    fresh cache. Honoured as-is when NUMBA_CACHE_DIR is set (and exported to child processes, which
    compute the same folder anyway). Old folders are pruned after two weeks without use.
    """
    if os.environ.get("NUMBA_CACHE_DIR") or os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
        return
    try:
        h = hashlib.sha256(sys.version.encode())
        for p in _numba_sources():
            h.update(p.name.encode())
            h.update(p.read_bytes())
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "driftgate" / "numba"
        folder = base / h.hexdigest()[:16]
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)
        now = time.time()
        for old in base.iterdir():
            if old != folder and old.is_dir() and now - old.stat().st_mtime > _CACHE_KEEP_S:
                import shutil

                shutil.rmtree(old, ignore_errors=True)
    except OSError:  # read-only home or the like: numba's default (next to the sources)
        return
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    if "numba" in sys.modules:  # imported first: numba read its config already
        from numba.core import config

        config.CACHE_DIR = str(folder)


def _preload_scipy_blas_capsules() -> None:
    """Load scipy's `cython_blas` extension module by itself, ahead of numba.

    numba's first compile or cache load (its CPU target's registries) checks for a BLAS with
    `import scipy.linalg.cython_blas`, which runs all of `scipy.linalg/__init__` (and through it
    scipy's array-API layer and numpy.f2py): ~0.2 s of every process start (each service, each
    sweep worker, every `driftgate sim`), for a package none of the in-car code or the lockstep
    simulator uses. With the extension module already in sys.modules numba finds what it needs
    (the same capsules: np.dot and friends keep working inside njit code), and a later
    `import scipy.linalg` (scipy.optimize for a new mission) imports the package as usual.
    Anything unexpected (no scipy, another layout): nothing is done."""
    if "scipy.linalg" in sys.modules or "scipy.linalg.cython_blas" in sys.modules:
        return
    try:
        spec = importlib.util.find_spec("scipy")
        if spec is None or not spec.submodule_search_locations:
            return
        found = [p for loc in spec.submodule_search_locations for p in Path(loc, "linalg").glob("cython_blas.*")
                 if p.suffix in (".so", ".pyd")]
        if len(found) != 1:
            return
        blas = importlib.util.spec_from_file_location("scipy.linalg.cython_blas", found[0])
        if blas is None or blas.loader is None:
            return
        mod = importlib.util.module_from_spec(blas)
        sys.modules[blas.name] = mod
        try:
            blas.loader.exec_module(mod)
        except BaseException:
            del sys.modules[blas.name]
            raise
    except Exception:  # never let a start-up shortcut stop the program
        return


# One BLAS thread: OpenBLAS (numpy's and scipy's) otherwise starts a worker thread per core at
# load time (~25 ms of every start-up on this 2-core machine, measured), threads that spin after
# use beside the services' real-time threads; nothing here multiplies matrices large enough to gain
# from them. Set before numpy is first imported (driftgate's own start-up imports it below), and
# inherited by the processes it starts; an explicit setting is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
_use_source_keyed_numba_cache()
if os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0"):
    _preload_scipy_blas_capsules()
