"""Recording a drive and replaying it (issue 11): `driftgate record` / `up --sim --record DIR`
and `driftgate replay DIR`.

`tests/data/recording/` is a 2 s `up --sim --record` of the figure-eight (standstill, arming,
the hand-over and the launch; 800 KB), committed: its MCAP is read with the `mcap` library, its
CAN log with python-can's reader, and it replays through the estimator, controller and gateway
cores with zero divergence. A changed message is found, named and located. Over the real
processes: a whole figure-eight recorded and replayed with zero divergence, and a recorder killed
mid-drift changes nothing in the drive and leaves a recording readable to its last second."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.monitor.recorder import read_mcap, read_ncom
from driftgate.simulator.replay import replay, report

DATA = Path(__file__).resolve().parent / "data" / "recording"


def _summary(d: Path) -> dict:
    return json.loads((d / "recording.json").read_text())


def test_the_committed_recording_replays_with_zero_divergence():
    results = replay(DATA)
    text, ok = report(results)
    assert ok, text
    by = {r.core: r.compared for r in results}
    assert by["estimator"]["ins/state"] > 200 and by["controller"]["control/command"] > 200
    assert by["gateway"]["can/vehicle"] > 800 and by["gateway"]["vehicle/feedback"] > 200
    assert sum(p.stat().st_size for p in DATA.iterdir()) < 1_000_000


def test_the_mcap_lists_every_channel_with_its_schema_through_the_mcap_library():
    from mcap.reader import make_reader

    with open(DATA / "drive.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = {}
        for schema, channel, msg in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert summary is not None
    topics = {ch.topic: ch for ch in summary.channels.values()}
    expected = {f"drift/amg/{k}": n for k, n in _summary(DATA)["messages"].items()}
    assert counts == expected and set(topics) == set(expected)
    for topic, ch in topics.items():
        assert ch.message_encoding == "msgpack"
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema"
        typ = keys.spec(keys.split_key(topic)[1]).type
        assert schema.name == typ.__name__
        js = json.loads(schema.data)
        assert typ.__name__ in json.dumps(js)  # msgspec's JSON Schema of that type
    assert summary.statistics.message_count == sum(expected.values())


def test_the_can_log_opens_with_python_can():
    import can

    from driftgate.gateway.codec import Codec

    frames = list(can.ASCReader(str(DATA / "can.asc")))
    assert len(frames) == _summary(DATA)["messages"]["can/vehicle"]
    ids = {f.arbitration_id for f in frames}
    codec = Codec()
    for name in ("DRIFT_MODE_CMD", "DRIFT_STEER_CMD", "STEER_FB", "VEHICLE_STATUS"):
        assert codec.frame_id(name) in ids
    # the same frames as the MCAP's can/vehicle channel, in order
    mc = [m.decode(p, m.CanFrame) for t, _s, _l, _p, p in read_mcap(DATA / "drive.mcap") if t.endswith("can/vehicle")]
    assert [(f.arbitration_id, bytes(f.data)) for f in frames] == [(f.arbitration_id, bytes(f.data)) for f in mc]
    assert frames[0].timestamp == pytest.approx(mc[0].t_ns * 1e-9)


def test_the_raw_ncom_is_every_datagram_the_estimator_took():
    recs = read_ncom(DATA / "ncom.bin")
    assert len(recs) == _summary(DATA)["messages"]["ins/ncom"] and all(len(d) == 72 for _t, d in recs)
    assert all(b[0] > a[0] for a, b in zip(recs, recs[1:]))  # arrival times increase
    # a record cut off at the end (a power loss mid-write) is left out, the rest kept
    cut = DATA.parent / "_cut.bin"
    try:
        cut.write_bytes((DATA / "ncom.bin").read_bytes()[:-30])
        assert read_ncom(cut) == recs[:-1]
    finally:
        cut.unlink(missing_ok=True)


def _rewrite_mcap(src: Path, dst: Path, change) -> None:
    """Copy an MCAP message by message with `mcap`'s writer, `change(topic, payload) -> payload`."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        w = Writer(fo, use_chunking=False, compression=CompressionType.NONE)
        w.start()
        sch, chs = {}, {}
        for schema, channel, msg in r.iter_messages():
            if schema.id not in sch:
                sch[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in chs:
                chs[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sch[schema.id],
                                                     channel.metadata)
            w.add_message(chs[channel.id], msg.log_time, change(channel.topic, msg.data), msg.publish_time,
                          msg.sequence)
        w.finish()


def test_replay_names_the_first_divergence(tmp_path):
    """One recorded command's steering angle changed by 0.01 rad: the controller's replay finds it
    (that seq, that field, both values), and the gateway's, fed the changed command, diverges in its
    frames; the CLI exits 1."""
    d = tmp_path / "rec"
    shutil.copytree(DATA, d)
    target = 150

    def change(topic: str, payload: bytes) -> bytes:
        if topic.endswith("control/command"):
            c = m.decode(payload, m.ControlCommand)
            if c.seq == target:
                import msgspec

                return m.encode(msgspec.structs.replace(c, steer_angle_rad=c.steer_angle_rad + 0.01))
        return payload

    _rewrite_mcap(DATA / "drive.mcap", d / "drive.mcap", change)
    results = {r.core: r for r in replay(d)}
    div = results["controller"].divergence
    assert div is not None and (div.key, div.seq, div.field) == ("control/command", target, "steer_angle_rad")
    assert div.recorded == pytest.approx(div.replayed + 0.01)
    assert results["estimator"].divergence is None
    assert results["gateway"].divergence is not None and results["gateway"].divergence.key == "can/vehicle"
    r = subprocess.run([sys.executable, "-m", "driftgate", "replay", str(d)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 1 and f"control/command seq {target}: steer_angle_rad" in r.stdout, r.stdout
    r = subprocess.run([sys.executable, "-m", "driftgate", "replay", str(tmp_path / "none")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "not a recording" in r.stderr


@pytest.mark.slow
def test_up_sim_records_a_figure_eight_that_replays_with_zero_divergence(tmp_path, lockstep_ref):
    """The whole figure-eight, recorded by `up --sim --record` (the recorder a router client like any
    observer): the drive is `driftgate sim`'s to the last bit (the recorder changes nothing), and
    the recording replays through the three cores with zero divergence."""
    from test_services_up import assert_same_log

    ref = lockstep_ref
    rec = tmp_path / "rec"
    r = subprocess.run([sys.executable, "-m", "driftgate", "up", "--sim", "--out", str(tmp_path / "up"),
                        "--record", str(rec)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    assert_same_log(ref, tmp_path / "up")
    s = _summary(rec)
    assert s["dropped"] == 0 and not s["refused"] and not s["missed"] and s["messages"]["ins/state"] > 5000
    results = replay(rec)
    text, ok = report(results)
    assert ok, text
    assert {r.core: r.compared for r in results}["controller"]["control/command"] > 5000
    _assert_scored_like_the_simulator(rec, tmp_path / "up" / "metrics.json", tmp_path / "score")


# The INS's noise (simulator/scenario.py defaults: position 0.02 m, velocity 0.014 m/s, heading
# 0.0017 rad, each 1 sigma): a maximum over ~4,000 drift rows moves by up to ~4 sigma
_INS_TOLERANCE = {"max_lateral_error_m": 0.08, "max_sideslip_rad": 0.01, "max_sideslip_overshoot_rad": 0.01,
                  "max_heading_error_rad": 0.01, "max_yaw_rate_radps": 0.005, "min_speed_mps": 0.06,
                  "max_speed_mps": 0.06, "sideslip_error_rms_rad": 0.005, "max_speed_overshoot_mps": 0.06}


def _assert_scored_like_the_simulator(rec: Path, sim_metrics: Path, out: Path) -> None:
    """`driftgate report DIR` scores the drive from the INS alone (sim/truth is not used): the
    simulator's own metrics within the INS's noise, the same verdicts, and its files written."""
    r = subprocess.run([sys.executable, "-m", "driftgate", "report", str(rec), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    ins = json.loads((out / "metrics.json").read_text())
    sim = json.loads(sim_metrics.read_text())
    truth = json.loads((out / "truth_metrics.json").read_text())
    assert {k: v for k, v in truth.items() if k != "wall_time_s"} == {k: v for k, v in sim.items()
                                                                      if k != "wall_time_s"}  # exactly
    for k, tol in _INS_TOLERANCE.items():
        assert ins[k] == pytest.approx(sim[k], abs=tol), (k, ins[k], sim[k])
    assert ins["spun_out"] is sim["spun_out"] is False and ins["completed"] is sim["completed"] is True
    assert (out / "report.png").stat().st_size > 50_000 and (out / "log.parquet").exists()


@pytest.mark.slow
def test_a_recorder_killed_mid_drift_changes_nothing_and_keeps_its_recording(killed_clients_drive, lockstep_ref):
    """kill -9 of up's recorder 2 s into the drift: the drive is `driftgate sim`'s to the last bit,
    `up` completes (the recorder is not a service), and what it wrote up to its last flush reads
    back (the MCAP without its summary, record by record) and replays with zero divergence. (The
    suite's shared drive, tests/_shared_drives.py: its monitor is killed too.)"""
    from test_services_up import assert_same_log

    d = killed_clients_drive
    assert d.rc == 0, d.text
    assert "recorder_killed_after_s" in d.notes, d.notes
    assert_same_log(lockstep_ref, d.out)
    rec = d.rec
    assert not (rec / "recording.json").exists()  # it never got to write its summary
    n = sum(1 for t, *_ in read_mcap(rec / "drive.mcap") if t.endswith("ins/state"))
    assert n > 500, n
    results = replay(rec)
    msg, ok = report(results)
    assert ok, msg


def test_a_recording_becomes_a_rerun_recording_with_the_default_blueprint(tmp_path):
    """`driftgate replay DIR --rrd FILE`: what the live monitor would have drawn, checked with
    Rerun's own CLI (`rerun rrd verify`, `rerun rrd stats`)."""
    from test_monitor import _entities, _rrd

    out = tmp_path / "rec.rrd"
    r = subprocess.run([sys.executable, "-m", "driftgate", "replay", str(DATA), "--rrd", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "wrote rrd" in r.stdout, r.stdout + r.stderr
    _rrd("verify", str(out))
    ents = _entities(out)
    for path in ("/world/track", "/world/car", "/plots/speed/V", "/plots/steering/delta_cmd"):
        assert path in ents, (path, sorted(ents))


def test_report_scores_the_committed_recording_from_the_ins_alone(tmp_path):
    """Every INS state is one row (its pose as measured, matched against the mission's path); the
    simulator's truth in the recording changes nothing in the score; without a mission.toml the
    mission must be named."""
    from driftgate.simulator.replay import load
    from driftgate.simulator.score import score

    rec = load(DATA)
    states = [x for x in rec.get("ins/state") if x.valid]
    res = score(rec)
    assert res.invalid_states == 0 and res.unpaired_states == 0 and res.reason == ""
    assert len(res.log["t"]) == len(states) == res.states
    assert res.log["x"] == pytest.approx([x.x_m for x in states]) and res.log["V"] == pytest.approx(
        [x.speed_mps for x in states])
    cmd_of = {c.source_seq: c for c in rec.get("control/command")}
    assert list(res.log["mode"]) == [cmd_of[x.seq].mode for x in states]
    assert np.all(np.isnan(res.log["mu_rear"]))  # the surface is not measured on the car
    assert res.truth_metrics is not None  # shown beside the score, never in it:
    rec.msgs["sim/truth"] = [msgspec.structs.replace(t, x_m=t.x_m + 5.0, beta_rad=1.0) for t in rec.get("sim/truth")][:100]
    res2 = score(rec)
    for k in res.log:
        assert np.array_equal(res.log[k], res2.log[k], equal_nan=res.log[k].dtype.kind == "f"), k
    assert res2.metrics == res.metrics
    assert res2.truth_metrics["sim_time_s"] < res.truth_metrics["sim_time_s"] - 0.5  # the altered truth was read
    # a drive recorded without the mission: name it
    d = tmp_path / "rec"
    shutil.copytree(DATA, d)
    (d / "mission.toml").unlink()
    r = subprocess.run([sys.executable, "-m", "driftgate", "report", str(d)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--mission" in r.stderr
    r = subprocess.run([sys.executable, "-m", "driftgate", "report", str(d), "--mission", "figure8"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (d / "report" / "metrics.json").exists() and (d / "report" / "report.png").exists()


def test_recorder_drains_what_is_in_flight_before_it_closes():
    """On the stop request the recorder keeps receiving until the bus has been silent for a while
    (the tail of a drive is still in the router when `up` stops it), bounded on a live bus."""
    import itertools
    import time as _time

    from driftgate.monitor.recorder import drain

    arrivals = iter([1, 2, 3] + [3] * 1000)  # three late samples, then silence
    t0 = _time.monotonic()
    assert drain(lambda: next(arrivals), quiet_s=0.1, max_s=5.0) == 2
    assert _time.monotonic() - t0 < 4.0  # ended by the silence, not by max_s
    live = itertools.count()  # a bus that never falls silent: bounded by max_s
    t0 = _time.monotonic()
    assert drain(lambda: next(live), quiet_s=0.1, max_s=0.3) >= 2
    assert 0.3 <= _time.monotonic() - t0 < 4.0  # ended by max_s although the bus never fell silent


def test_the_recorders_reader_moves_every_sample_in_order_until_the_channel_closes(tmp_path):
    """Zenoh's receive thread puts samples into a channel of its own; the reader (pump_samples) hands
    each to the recorder in order, and ends when the channel is closed and empty (Zenoh's handler
    raises then), so `run` can join it before the recording is closed."""
    from types import SimpleNamespace

    from driftgate.bus import keys
    from driftgate.bus import messages as m
    from driftgate.monitor.recorder import MCAP_FILE, Recorder, pump_samples, read_mcap

    class Channel:
        def __init__(self, samples):
            self.samples = list(samples)

        def recv(self):
            if not self.samples:
                raise RuntimeError("channel is empty and closed")
            return self.samples.pop(0)

    key = keys.key(keys.DEFAULT_VEHICLE, "gateway/status")
    payloads = [m.encode(m.GatewayStatus(t_ns=i, seq=i)) for i in range(1, 6)]
    samples = [SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda p=p: p)) for p in payloads]
    rec = Recorder(tmp_path / "rec")
    assert pump_samples(Channel(samples), rec) == 5
    summary = rec.close()
    assert rec.received == 5 and summary["messages"] == {"gateway/status": 5} and not summary["missed"]
    assert [data for *_, data in read_mcap(tmp_path / "rec" / MCAP_FILE)] == payloads  # in order


def test_a_cut_recording_replays_to_where_every_periodic_stream_still_runs(tmp_path):
    """A recorder killed between a command's frames and the command itself: the replay ends at the
    last instant every 100 Hz stream reached (a complete recording: at its last message)."""
    from driftgate.bus import messages as m
    from driftgate.monitor.recorder import SUMMARY_FILE
    from driftgate.simulator.replay import Recording

    ms = 1_000_000
    msgs = {"control/command": [m.ControlCommand(t_ns=t * 10 * ms, seq=t) for t in range(1, 11)],
            "can/vehicle": [m.CanFrame(t_ns=t * 10 * ms, arbitration_id=0x100, data=b"", dlc=0) for t in range(1, 12)],
            "gateway/status": [m.GatewayStatus(t_ns=150 * ms)]}  # 10 Hz: not a stream of every period
    rec = Recording("amg", msgs, [(115 * ms, b"")], tmp_path)
    assert not rec.complete
    assert rec.end_ns(uses_ncom=False) == 100 * ms  # the command of 110 ms never reached the recorder
    (tmp_path / SUMMARY_FILE).write_text("{}")
    assert rec.complete and rec.end_ns(uses_ncom=True) == 150 * ms
