"""Service configs: strict TOML loading (unknown key / wrong type / non-loopback -> one clear line,
exit 2), the deploy/ examples, the TOML writer round trip; the clock-free ECU emulation and the
gateway's feedback assembly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from driftgate.bus import messages as m
from driftgate.bus.service import ConfigFileError, ZenohSection, load_config, to_toml, write_config
from driftgate.controller.service import ControllerServiceConfig, check_controller_config
from driftgate.estimator.service import EstimatorServiceConfig, check_estimator_config
from driftgate.gateway.codec import Codec, FrameReceiver, FrameSender
from driftgate.gateway.node import FeedbackAssembler, command_frames
from driftgate.gateway.service import GatewayServiceConfig, check_gateway_config
from driftgate.simulator.car import EcuEmulation
from driftgate.simulator.service import SimulatorConfig, check_simulator_config

ROOT = Path(__file__).resolve().parents[1]
SERVICES = {
    "gateway": (GatewayServiceConfig, check_gateway_config),
    "estimator": (EstimatorServiceConfig, check_estimator_config),
    "controller": (ControllerServiceConfig, check_controller_config),
    "simulator": (SimulatorConfig, check_simulator_config),
}


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_deploy_examples_load(name):
    typ, check = SERVICES[name]
    cfg = load_config(ROOT / "deploy" / f"{name}.toml", typ)
    check(cfg)
    assert cfg.vehicle == "amg" and cfg.clock.mode == "wall"
    # the mesh members reach the router's relay (7449) with the low-latency transport
    assert cfg.zenoh.mode == "peer" and cfg.zenoh.connect[0] == "tcp/127.0.0.1:7449" and cfg.zenoh.lowlatency
    if name in PATH:  # the latency path: SCHED_FIFO above the stage feeding it
        assert cfg.zenoh.listen and cfg.realtime.sched_priority == PATH[name]
    else:
        assert cfg.realtime.sched_priority == 0


PATH = {"estimator": 28, "controller": 29, "gateway": 30}


def test_deploy_mesh_links_every_pair_of_path_services():
    """Zenoh's router does not forward between peers: each pair must have its own link."""
    cfgs = {n: load_config(ROOT / "deploy" / f"{n}.toml", SERVICES[n][0]) for n in PATH}
    for a in PATH:
        for b in PATH:
            if a < b:
                za, zb = cfgs[a].zenoh, cfgs[b].zenoh
                assert set(za.listen) & set(zb.connect) or set(zb.listen) & set(za.connect), (a, b)


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_write_then_load_is_identity(name, tmp_path):
    typ, _ = SERVICES[name]
    cfg = typ(zenoh=ZenohSection(connect=["tcp/127.0.0.1:12345"]))
    p = write_config(cfg, tmp_path / f"{name}.toml")
    assert load_config(p, typ) == cfg


def test_unknown_key_names_it(tmp_path):
    p = tmp_path / "g.toml"
    p.write_text('vehicle = "amg"\nwatchdog_ms = 30\n')
    with pytest.raises(ConfigFileError, match="unknown field `watchdog_ms`") as e:
        load_config(p, GatewayServiceConfig)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_unknown_key_in_a_section(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('[zenoh]\nmode = "client"\nrouter = "x"\n')
    with pytest.raises(ConfigFileError, match=r"unknown field `router`.*\$\.zenoh"):
        load_config(p, EstimatorServiceConfig)


def test_wrong_type(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('ncom_port = "3000"\n')
    with pytest.raises(ConfigFileError, match="ncom_port"):
        load_config(p, EstimatorServiceConfig)


def test_bad_mode(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('[zenoh]\nmode = "router"\n')
    with pytest.raises(ConfigFileError, match="mode"):
        load_config(p, EstimatorServiceConfig)


def test_non_loopback_endpoint_refused_unless_allowed(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[zenoh]\nconnect = ["tcp/192.168.1.2:7447"]\n')
    with pytest.raises(ConfigFileError, match="zenoh.connect.*loopback"):
        load_config(p, ControllerServiceConfig)
    p.write_text('[zenoh]\nconnect = ["tcp/192.168.1.2:7447"]\nallow_non_loopback = true\n')
    assert load_config(p, ControllerServiceConfig).zenoh.allow_non_loopback


def test_invalid_toml_and_missing_file(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("vehicle = \n")
    with pytest.raises(ConfigFileError, match="not valid TOML"):
        load_config(p, GatewayServiceConfig)
    with pytest.raises(ConfigFileError, match="No such file"):
        load_config(tmp_path / "missing.toml", GatewayServiceConfig)


def test_bad_mission_override_is_a_config_error():
    cfg = ControllerServiceConfig(overrides=["track.nope=1"])
    with pytest.raises(ConfigFileError, match="track.nope"):
        check_controller_config(cfg)
    # the controller is given a mission: no plant key exists for it
    with pytest.raises(ConfigFileError, match=r"plant\.mu"):
        check_controller_config(ControllerServiceConfig(overrides=["plant.mu=0.9"]))
    with pytest.raises(ConfigFileError, match="ncom_host"):
        check_simulator_config(SimulatorConfig(ncom_host="10.1.2.3"))


def test_a_participants_own_grace_is_checked_and_read(tmp_path):
    """The simulator's `grace_by_participant` (bus/clock.py's Conductor.grace_of): the operator's
    5 s by default, a value out of 0.01..60 s or not a number refused with the key named."""
    assert SimulatorConfig().grace_by_participant == {"operator": 5.0}
    check_simulator_config(SimulatorConfig(grace_by_participant={"operator": 2.0, "gateway": 0.1}))
    for bad in (0.0, -1.0, 61.0, float("nan")):
        with pytest.raises(ConfigFileError, match="grace_by_participant.operator"):
            check_simulator_config(SimulatorConfig(grace_by_participant={"operator": bad}))
    with pytest.raises(ConfigFileError, match="grace_by_participant"):
        check_simulator_config(SimulatorConfig(grace_by_participant={"op/erator": 1.0}))
    p = tmp_path / "s.toml"
    p.write_text('[grace_by_participant]\noperator = "long"\n')
    with pytest.raises(ConfigFileError, match="grace_by_participant"):
        load_config(p, SimulatorConfig)
    p.write_text("[grace_by_participant]\noperator = 3.5\n")
    assert load_config(p, SimulatorConfig).grace_by_participant == {"operator": 3.5}


def test_bad_vehicle_name(tmp_path):
    p = tmp_path / "g.toml"
    p.write_text('vehicle = "a/b"\n')
    with pytest.raises(ConfigFileError, match="vehicle"):
        load_config(p, GatewayServiceConfig)


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_cli_exit_2_one_line(name, tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("bogus_key = 1\n")
    r = subprocess.run([sys.executable, "-m", "driftgate", name, "--config", str(p)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "bogus_key" in lines[0] and lines[0].startswith("driftgate: error:")


def test_up_without_sim_and_bad_override_exit_2():
    r = subprocess.run([sys.executable, "-m", "driftgate", "up"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--sim" in r.stderr
    r = subprocess.run([sys.executable, "-m", "driftgate", "up", "--sim", "--set", "nope.x=1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "nope.x" in r.stderr


def test_toml_writer_escapes():
    assert to_toml({"a": 'x"y', "b": [1.5, True], "t": {"c": 1}}) == 'a = "x\\"y"\nb = [1.5, true]\n\n[t]\nc = 1\n'


# --------------------------------------------------------------------------- ECU emulation
def _frames(codec, sender, mode, steer=0.1, torque=200.0, brake=0.0, seq=1):
    class S:
        pass

    s = S()
    s.seq, s.mode, s.steer_angle_rad, s.engine_torque_nm, s.brake_torque_nm = seq, mode, steer, torque, brake
    s.source_seq, s.controller_mode = seq, 3
    return [sender.encode(n, v) for n, v in command_frames(s)]


def test_ecu_applies_active_commands_and_falls_back_after_50_ms():
    codec = Codec()
    sender = FrameSender(codec)
    ecu = EcuEmulation(codec, 50_000_000, driver_brake_nm=1500.0)
    # nothing received: the driver holds the car
    assert ecu.apply(0, 0.05) == (0.05, 0.0, 1500.0, m.MODE_OFF)
    for fid, data in _frames(codec, sender, m.MODE_ACTIVE, seq=1):
        assert ecu.on_frame(fid, data, False, 1_000_000)
    steer, tau, brake, mode = ecu.apply(2_000_000, 0.0)
    assert mode == m.MODE_ACTIVE and steer == pytest.approx(0.1, abs=1e-4) and tau == pytest.approx(200.0, abs=0.1)
    # 50 ms later still fresh, 51 ms later: driver, steering held where it is
    assert ecu.apply(51_000_000, 0.2)[3] == m.MODE_ACTIVE
    assert ecu.apply(52_000_000, 0.2) == (0.2, 0.0, 1500.0, m.MODE_OFF)
    assert ecu.fallbacks == 1


def test_ecu_rejects_bad_crc_and_repeated_counter():
    codec = Codec()
    sender = FrameSender(codec)
    ecu = EcuEmulation(codec)
    frames = _frames(codec, sender, m.MODE_ACTIVE)
    fid, data = frames[0]
    bad = bytes([data[0] ^ 0xFF]) + data[1:]
    assert not ecu.on_frame(fid, bad, False, 0)
    assert ecu.on_frame(fid, data, False, 0)
    assert not ecu.on_frame(fid, data, False, 1)  # same alive counter again
    assert ecu.frames_rejected == 2


def test_ecu_armed_or_off_is_driver():
    codec = Codec()
    sender = FrameSender(codec)
    ecu = EcuEmulation(codec)
    for fid, data in _frames(codec, sender, m.MODE_ARMED):
        ecu.on_frame(fid, data, False, 0)
    assert ecu.apply(1_000_000, 0.0)[1:] == (0.0, 1500.0, m.MODE_OFF)


def test_feedback_assembler_validity_and_timeouts():
    fa = FeedbackAssembler(50_000_000)
    assert fa.feedback(0) is None
    vals = {"STEER_FB": {"SteerAngle": 0.1}, "ENGINE_FB": {"EngineTorque": 100.0},
            "WHEEL_SPEEDS": {"WheelSpeedRL": 40.0, "WheelSpeedRR": 42.0, "WheelSpeedFL": 38.0, "WheelSpeedFR": 39.0},
            "BRAKE_FB": {"BrakeTorque": 0.0}, "VEHICLE_STATUS": {"DriftMode": 2}}
    for n, v in vals.items():
        fa.on_frame(n, v, 0)
    fb = fa.feedback(10_000_000)
    assert fb.valid and fb.wheel_speed_rear_radps == 41.0 and fb.drift_mode == 2 and fb.steer_angle_rad == 0.1
    fb = fa.feedback(60_000_000)
    assert not fb.valid and fa.timeouts == 5
    fa.feedback(70_000_000)
    assert fa.timeouts == 5  # counted once per frame


def test_command_frames_carry_the_control_command_seq():
    """CmdSeq = low 16 bits of the ControlCommand.seq the frame was shaped from (DBC comment), not
    the gateway's own output counter: that is what lets a frame be matched to its command."""
    from driftgate.gateway.core import GatewayCore

    core = GatewayCore()
    codec = Codec()
    for seq in (70_000, 70_001):
        shaped = core.on_command(m.ControlCommand(seq=seq, steer_angle_rad=0.01), seq * 10_000_000)
        for name, values in command_frames(shaped):
            assert values["CmdSeq"] == seq % 65536, name
    assert shaped.seq == 2  # the gateway's own counter is something else
    fid, data = FrameSender(codec).encode(*command_frames(shaped)[-1])
    assert FrameReceiver(codec).receive(fid, data)[1]["CmdSeq"] == 70_001 % 65536


def test_up_gives_the_estimator_the_ins_mount_and_a_bad_one_is_a_config_error(tmp_path):
    from driftgate.bus.service import ConfigFileError, write_config
    from driftgate.estimator.service import EstimatorServiceConfig, check_estimator_config
    from driftgate.simulator.up import service_configs

    cfgs = service_configs("tcp/127.0.0.1:7449", 3000, "figure8", [], "mission.toml", ins_lever_arm_m=(0.5, -0.1))
    assert (cfgs["estimator"].lever_arm_x_m, cfgs["estimator"].lever_arm_y_m) == (0.5, -0.1)
    with pytest.raises(ConfigFileError, match="lever_arm_x_m"):
        check_estimator_config(EstimatorServiceConfig(lever_arm_x_m=7.0))
    write_config(EstimatorServiceConfig(lever_arm_y_m=float("nan")), tmp_path / "e.toml")
    r = subprocess.run([sys.executable, "-m", "driftgate", "estimator", "--config", str(tmp_path / "e.toml")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "lever_arm_y_m" in r.stderr, r.stderr
