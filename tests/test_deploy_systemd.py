"""deploy/systemd: the units pass `systemd-analyze verify` (offline, against this checkout's
`driftgate` and `ip`), and say what the deployment needs: Type=notify with a watchdog, restart on
failure but not on a config error, start limits, the driftgate user, the hardening, the router as
this project's own `driftgate router`, the gateway on its CAN link."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "deploy" / "systemd"
PREFIX = "/opt/driftgate/.venv/bin/driftgate"
IP = "/usr/sbin/ip"
SERVICES = ("router", "gateway", "estimator", "controller", "monitor")
SYSTEMD_ANALYZE = shutil.which("systemd-analyze") or "/usr/bin/systemd-analyze"


def parse(path: Path) -> dict[str, list[tuple[str, str]]]:
    """A unit file as {section: [(key, value), ...]} (keys repeat: Environment=, ExecStart=)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    cur = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            cur = sections.setdefault(line[1:-1], [])
            continue
        assert cur is not None and "=" in line, (path.name, raw)
        k, v = line.split("=", 1)
        cur.append((k.strip(), v.strip()))
    return sections


def values(unit: dict, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def one(unit: dict, section: str, key: str) -> str:
    vs = values(unit, section, key)
    assert len(vs) == 1, (section, key, vs)
    return vs[0]


def words(unit: dict, section: str, key: str) -> set[str]:
    return {w for v in values(unit, section, key) for w in v.split()}


def _driftgate_executable(tmp: Path) -> str:
    """This environment's `driftgate` (the venv's console script beside sys.executable), else a
    wrapper that runs this checkout's package with this interpreter."""
    exe = Path(sys.executable).parent / "driftgate"
    if exe.is_file() and os.access(exe, os.X_OK):
        return str(exe)
    wrapper = tmp / "bin" / "driftgate"
    wrapper.parent.mkdir(parents=True, exist_ok=True)
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} -m driftgate "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


def _install(tmp: Path) -> Path:
    """The units as they would be installed here: the install prefix and `ip` rewritten to what
    exists on this machine (verify checks that every ExecStart= binary is executable)."""
    dest = tmp / "units"
    dest.mkdir()
    exe = _driftgate_executable(tmp)
    ip = shutil.which("ip") or IP
    for f in UNITS.iterdir():
        (dest / f.name).write_text(f.read_text().replace(PREFIX, exe).replace(IP, ip))
    return dest


def _verify(dest: Path, names: list[str]) -> subprocess.CompletedProcess:
    # offline: no systemd manager or D-Bus needed (the container has neither); the units' folder
    # first in the search path so Requires=/Wants= between them resolve, then the system's
    env = dict(os.environ, SYSTEMD_UNIT_PATH=f"{dest}:", SYSTEMD_LOG_LEVEL="notice", LC_ALL="C")
    return subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", *names], cwd=dest, env=env,
                          capture_output=True, text=True, timeout=120)


needs_analyze = pytest.mark.skipif(not os.access(SYSTEMD_ANALYZE, os.X_OK),
                                   reason=f"{SYSTEMD_ANALYZE} not installed (apt-get install systemd)")


@needs_analyze
def test_systemd_analyze_verify_passes_on_every_unit(tmp_path):
    dest = _install(tmp_path)
    files = sorted(p.name for p in dest.iterdir())
    assert {f"driftgate-{s}.service" for s in SERVICES} | {"driftgate.target", "driftgate-can@.service"} <= set(files)
    # every file (the template as such: verify instantiates it), and the instance the gateway requires
    r = _verify(dest, [str(dest / f) for f in files] + ["driftgate-can@can0.service"])
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    ours = [ln for ln in out.splitlines() if "driftgate" in ln or str(dest) in ln]
    assert ours == [], out


@needs_analyze
def test_verify_does_catch_a_broken_unit_here(tmp_path):
    """The check above is not vacuous in this container: a missing ExecStart binary and an unknown
    key are reported."""
    dest = _install(tmp_path)
    text = (dest / "driftgate-gateway.service").read_text()
    exe = re.search(r"^ExecStart=(\S+)", text, re.M).group(1)
    (dest / "driftgate-gateway.service").write_text(text.replace(exe, "/nonexistent/driftgate")
                                                    .replace("[Service]\n", "[Service]\nWatchdogSecs=2\n", 1))
    r = _verify(dest, [str(dest / "driftgate-gateway.service")])
    out = r.stdout + r.stderr
    assert r.returncode != 0 and "/nonexistent/driftgate" in out and "WatchdogSecs" in out, out


def _realtime(name: str) -> bool:
    p = ROOT / "deploy" / f"{name}.toml"
    if not p.exists():
        return False
    return tomllib.loads(p.read_text()).get("realtime", {}).get("sched_priority", 0) > 0


@pytest.mark.parametrize("name", SERVICES)
def test_service_unit_contents(name):
    u = parse(UNITS / f"driftgate-{name}.service")
    # readiness and the watchdog
    assert one(u, "Service", "Type") == "notify" and one(u, "Service", "NotifyAccess") == "main"
    assert float(one(u, "Service", "WatchdogSec")) > 0
    # restarts: on failure, not on a config error (exit 2), and not for ever
    assert one(u, "Service", "Restart") == "on-failure" and float(one(u, "Service", "RestartSec")) > 0
    assert "2" in words(u, "Service", "RestartPreventExitStatus")
    assert int(one(u, "Unit", "StartLimitIntervalSec")) > 0 and int(one(u, "Unit", "StartLimitBurst")) > 0
    assert not values(u, "Service", "StartLimitIntervalSec") and not values(u, "Service", "StartLimitBurst")
    # the dedicated user
    assert one(u, "Service", "User") == "driftgate" and one(u, "Service", "Group") == "driftgate"
    # hardening
    for key, want in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                      ("PrivateTmp", "yes"), ("PrivateDevices", "yes"), ("ProtectKernelTunables", "yes"),
                      ("ProtectKernelModules", "yes"), ("ProtectKernelLogs", "yes"), ("ProtectControlGroups", "yes"),
                      ("RestrictNamespaces", "yes"), ("LockPersonality", "yes"), ("SystemCallArchitectures", "native")):
        assert one(u, "Service", key) == want, key
    assert not values(u, "Service", "MemoryDenyWriteExecute")  # numba's JIT needs W+X memory
    families = words(u, "Service", "RestrictAddressFamilies")
    assert {"AF_UNIX", "AF_INET"} <= families  # journald + notify socket; Zenoh
    assert ("AF_CAN" in families) == (name == "gateway")
    # SCHED_FIFO (and CAP_SYS_NICE, the only capability) exactly where the config asks for it
    rt = _realtime(name)
    assert one(u, "Service", "RestrictRealtime") == ("no" if rt else "yes")
    assert words(u, "Service", "CapabilityBoundingSet") == ({"CAP_SYS_NICE"} if rt else set())
    assert words(u, "Service", "AmbientCapabilities") == ({"CAP_SYS_NICE"} if rt else set())
    # numba's cache in the unit's CacheDirectory (source-keyed under $XDG_CACHE_HOME)
    assert "driftgate" in values(u, "Service", "CacheDirectory")
    assert "XDG_CACHE_HOME=%C/driftgate" in words(u, "Service", "Environment")
    # what it runs
    argv = one(u, "Service", "ExecStart").split()
    assert argv[0] == PREFIX
    if name == "router":
        assert argv[1] == "router" and "--listen" in argv and "--mesh" in argv  # ours, not zenohd
    else:
        assert argv[1:] == [name, "--config", f"/etc/driftgate/{name}.toml"]
    assert one(u, "Unit", "PartOf") == "driftgate.target"
    assert "driftgate.target" in words(u, "Install", "WantedBy")


def test_gateway_requires_its_can_link_and_only_wants_the_router():
    gw = parse(UNITS / "driftgate-gateway.service")
    assert "driftgate-can@can0.service" in words(gw, "Unit", "Requires")
    assert "driftgate-can@can0.service" in words(gw, "Unit", "After")
    for name in ("gateway", "estimator", "controller", "monitor"):  # the mesh does not run through the router
        u = parse(UNITS / f"driftgate-{name}.service")
        assert "driftgate-router.service" in words(u, "Unit", "Wants")
        assert "driftgate-router.service" in words(u, "Unit", "After")
        assert "driftgate-router.service" not in words(u, "Unit", "Requires") | words(u, "Unit", "BindsTo")


def test_can_link_unit_sets_bitrate_and_brings_the_link_up():
    u = parse(UNITS / "driftgate-can@.service")
    assert one(u, "Service", "Type") == "oneshot" and one(u, "Service", "RemainAfterExit") == "yes"
    starts = values(u, "Service", "ExecStart")
    assert starts == [f"{IP} link set dev %i type can bitrate ${{CAN_BITRATE}} $CAN_OPTIONS", f"{IP} link set dev %i up"]
    assert f"{IP} link set dev %i down" in values(u, "Service", "ExecStop")
    assert any(v.startswith("CAN_BITRATE=") for v in words(u, "Service", "Environment"))
    assert "-/etc/driftgate/can-%i.env" in values(u, "Service", "EnvironmentFile")
    assert one(u, "Unit", "BindsTo") == "sys-subsystem-net-devices-%i.device"
    assert words(u, "Service", "CapabilityBoundingSet") == {"CAP_NET_ADMIN"}


def test_target_pulls_in_the_car_and_sysusers_defines_the_user():
    t = parse(UNITS / "driftgate.target")
    assert words(t, "Unit", "Wants") == {f"driftgate-{s}.service" for s in ("router", "gateway", "estimator",
                                                                            "controller")}
    assert "multi-user.target" in words(t, "Install", "WantedBy")
    lines = [ln.split() for ln in (ROOT / "deploy" / "sysusers.d" / "driftgate.conf").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert lines and lines[0][:2] == ["u", "driftgate"]


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers not installed")
def test_sysusers_file_creates_the_user_and_group(tmp_path):
    """Dry run into an empty root: it would create user and group `driftgate` (no login)."""
    (tmp_path / "etc").mkdir()
    r = subprocess.run(["systemd-sysusers", f"--root={tmp_path}", "--dry-run",
                        str(ROOT / "deploy" / "sysusers.d" / "driftgate.conf")], capture_output=True, text=True,
                       timeout=60)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert re.search(r"Creating group '?driftgate'?", out) and re.search(r"Creating user '?driftgate'?", out), out
