"""The layout: the car never imports the simulator (read from the import graph), the monitor reads
only the wire, the package as static tools see it, and a non-editable install that works."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = ("bus", "vehicle", "mission", "estimator", "gateway", "controller", "monitor", "simulator")
# what each block may import (besides itself, the standard library and third-party packages)
ALLOWED = {
    "bus": set(),
    "vehicle": set(),
    "mission": {"vehicle"},
    "estimator": {"bus"},
    "gateway": {"bus"},
    "controller": {"bus", "mission", "vehicle"},
    "monitor": {"bus", "mission"},  # the wire and the track to draw: never the controller
    "simulator": set(BLOCKS),
}


def import_graph() -> dict[str, dict[str, list[str]]]:
    """block -> imported block -> the files that import it (every `import` / `from` statement,
    also the ones inside functions, read with `ast`, not by importing)."""
    graph: dict[str, dict[str, list[str]]] = {b: {} for b in BLOCKS}
    for b in BLOCKS:
        for f in sorted((ROOT / b).glob("*.py")):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                mods: list[str] = []
                if isinstance(node, ast.ImportFrom):
                    if node.level:  # relative: inside the block (a block is one flat package)
                        continue
                    mods = [node.module or ""]
                elif isinstance(node, ast.Import):
                    mods = [a.name for a in node.names]
                for mod in mods:
                    parts = mod.split(".")
                    target = parts[1] if parts[0] == "driftgate" and len(parts) > 1 else None
                    if parts[0] in BLOCKS:  # a bare `import controller...` would bypass the namespace
                        target = parts[0]
                    if target and target != b:
                        graph[b].setdefault(target, []).append(f.name)
    return graph


def test_the_car_never_imports_the_simulator_and_the_monitor_reads_the_wire():
    graph = import_graph()
    assert set(graph["controller"]) >= {"mission", "bus"}  # the reader sees something at all
    bad = {b: {t: files for t, files in deps.items() if t not in ALLOWED[b]} for b, deps in graph.items()}
    bad = {b: d for b, d in bad.items() if d}
    assert not bad, bad


def test_blocks_are_linked_into_the_namespace_package_for_static_tools():
    """src/driftgate/<block> is a symlink to the top-level folder: a static tool that follows
    `driftgate.controller` finds controller/ through the file system, not through a finder that
    exists only in an installed environment."""
    pkg = ROOT / "src" / "driftgate"
    for b in (*BLOCKS, "dbc"):
        link = pkg / b
        assert link.is_symlink() and os.readlink(link) == f"../../{b}", b
        assert link.resolve() == (ROOT / b).resolve()
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert cfg["package-dir"] == {"": "src"}  # one source root, no per-block mapping
    assert {f"driftgate.{b}" for b in BLOCKS} <= set(cfg["packages"])


@pytest.mark.slow
def test_a_non_editable_install_finds_its_dbc_and_data_without_warnings(tmp_path):
    """`pip install .` (a wheel, not an editable install): the gateway's codec finds the DBC and the
    vehicle its parameter and tyre files as package data, and the build prints no warning."""
    import shutil

    src = tmp_path / "src-tree"  # a copy: the build writes build/ and *.egg-info next to its sources
    src.mkdir()
    for name in (*BLOCKS, "dbc", "src"):
        shutil.copytree(ROOT / name, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels),
                        str(src)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout + r.stderr
    for word in ("Deprecat", "BuildBackendWarning", "would be ignored"):
        assert word not in out, out
    (wheel,) = wheels.glob("driftgate-*.whl")
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--target", str(target), str(wheel)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not any(p.is_symlink() for p in target.rglob("*")), "the wheel carries files, not links"
    probe = ("import driftgate, driftgate.gateway.codec as c, driftgate.vehicle.params as p, "
             "driftgate.simulator.outputs; "
             "assert driftgate.__file__.startswith(sys.argv[1]), driftgate.__file__; "
             "c.Codec(); p.load_params(); print(c.DEFAULT_DBC)")
    env = dict(os.environ, PYTHONPATH=str(target))
    r = subprocess.run([sys.executable, "-c", "import sys; " + probe, str(target)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith(str(target))
