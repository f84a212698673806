"""bus/zenoh_can.py: the Zenoh-backed python-can bus, over real Zenoh sessions on 127.0.0.1.

Every test uses its own free port; buses are shut down (sessions closed) by the test, and the
one test that starts a second OS process stops it by pid in a finally block.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import can
import msgspec
import pytest

from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.bus.zenoh_can import ZenohBus, _matching

PEER_WAIT_S = 10.0


def _endpoint() -> str:
    return zs.loopback_endpoint(zs.free_tcp_port())


@pytest.fixture
def pair():
    """Bus `a` listens, bus `b` connects; both see each other's subscription before the test."""
    ep = _endpoint()
    a = can.Bus(interface="zenoh", channel="vehicle", listen=ep)
    b = None
    try:
        b = can.Bus(interface="zenoh", channel="vehicle", connect=ep)
        assert a.wait_for_peers(PEER_WAIT_S) and b.wait_for_peers(PEER_WAIT_S)
        yield a, b, ep
    finally:
        if b is not None:
            b.shutdown()
        a.shutdown()


def test_entry_point_gives_zenoh_bus(pair):
    a, b, _ = pair
    assert isinstance(a, ZenohBus) and isinstance(b, ZenohBus)
    assert a.key == keys.can_key("amg", "vehicle") == "drift/amg/can/vehicle"
    assert ZenohBus._detect_available_configs() == []
    assert "drift/amg/can/vehicle" in str(a)


def test_exchange_frames(pair):
    a, b, _ = pair
    t0 = time.time()
    a.send(can.Message(arbitration_id=0x101, data=bytes([1, 2, 3, 4, 5, 6, 7, 8]), is_extended_id=False))
    t1 = time.time()
    b.send(can.Message(arbitration_id=0x1ABCDEF0, data=b"\xaa", is_extended_id=True))
    got_b = b.recv(timeout=PEER_WAIT_S)
    got_a = a.recv(timeout=PEER_WAIT_S)
    assert got_b is not None and got_a is not None
    assert (got_b.arbitration_id, bytes(got_b.data), got_b.is_extended_id, got_b.dlc) == (0x101, bytes(range(1, 9)), False, 8)
    assert (got_a.arbitration_id, bytes(got_a.data), got_a.is_extended_id, got_a.dlc) == (0x1ABCDEF0, b"\xaa", True, 1)
    assert got_b.is_rx and got_b.channel == "vehicle"
    # the sender's clock at send, carried in the payload (same host clock here)
    assert t0 - 1e-6 <= got_b.timestamp <= t1 + 1e-6
    assert a.tx_count == 1 and b.rx_count == 1


def test_preserved_timestamps_and_remote_frames():
    ep = _endpoint()
    a = ZenohBus("vehicle", listen=ep, preserve_timestamps=True)
    try:
        b = ZenohBus("vehicle", connect=ep)
        try:
            assert a.wait_for_peers(PEER_WAIT_S)
            a.send(can.Message(timestamp=123.456789, arbitration_id=0x205, data=bytes(8), is_extended_id=False))
            a.send(can.Message(timestamp=124.0, arbitration_id=0x7DF, is_remote_frame=True, dlc=8, is_extended_id=False))
            msg = b.recv(PEER_WAIT_S)
            assert msg.timestamp == pytest.approx(123.456789, abs=1e-9)
            rtr = b.recv(PEER_WAIT_S)
            assert rtr.is_remote_frame and rtr.dlc == 8 and rtr.arbitration_id == 0x7DF and rtr.timestamp == 124.0
        finally:
            b.shutdown()
    finally:
        a.shutdown()


def test_receive_timeout_returns_none(pair):
    a, b, _ = pair
    assert b.recv(timeout=0) is None
    start = time.monotonic()
    assert b.recv(timeout=0.05) is None
    assert time.monotonic() - start < 5.0  # returned (liveness guard, not a timing assertion)


def test_filters(pair):
    a, b, _ = pair
    b.set_filters([{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    # one publisher, one link: frames arrive in order, so 0x205 was filtered when 0x101 arrives
    a.send(can.Message(arbitration_id=0x205, data=b"\x01", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x101, data=b"\x02", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x100, data=b"\x03", is_extended_id=True))  # extended: filtered
    a.send(can.Message(arbitration_id=0x10F, data=b"\x04", is_extended_id=False))
    assert b.recv(PEER_WAIT_S).arbitration_id == 0x101
    assert b.recv(PEER_WAIT_S).arbitration_id == 0x10F
    assert b.recv(timeout=0.05) is None
    assert b.rx_count == 4  # all arrived, the software filter dropped two


def test_own_frames_not_echoed(pair):
    a, b, ep = pair
    a.send(can.Message(arbitration_id=0x1, data=b"\x01", is_extended_id=False))
    assert b.recv(PEER_WAIT_S).arbitration_id == 0x1  # it went out...
    assert a.recv(timeout=0) is None and a.rx_count == 0  # ...and zenoh's local delivery was dropped
    own = ZenohBus("vehicle", connect=ep, receive_own_messages=True)
    try:
        own.send(can.Message(arbitration_id=0x2, data=b"\x02", is_extended_id=False))
        echo = own.recv(PEER_WAIT_S)  # local delivery happens within send
        assert echo.arbitration_id == 0x2 and not echo.is_rx
    finally:
        own.shutdown()


def test_other_vehicle_and_channel_isolated(pair):
    a, b, ep = pair
    other = ZenohBus("chassis", connect=ep)
    other_car = ZenohBus("vehicle", vehicle="test", connect=ep)
    try:
        assert other.key == "drift/amg/can/chassis" and other_car.key == "drift/test/can/vehicle"
        a.send(can.Message(arbitration_id=0x3, data=b"", is_extended_id=False))
        assert b.recv(PEER_WAIT_S).arbitration_id == 0x3
        assert other.rx_count == 0 and other_car.rx_count == 0
    finally:
        other_car.shutdown()
        other.shutdown()


def test_malformed_payloads_counted_and_dropped(pair):
    a, b, ep = pair
    # a raw Zenoh peer connected to `a` (the listener; peers do not route for each other)
    raw = zs.open_session("peer", connect=ep)
    try:
        pub = raw.declare_publisher(a.key)
        deadline = time.monotonic() + PEER_WAIT_S
        while not _matching(pub) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _matching(pub)
        good = m.CanFrame(t_ns=5, arbitration_id=0x42, data=b"\x01", dlc=1, sender=7)
        bad_dlc = msgspec.msgpack.encode({**msgspec.to_builtins(good), "dlc": 3})
        pub.put(b"\xc1 not msgpack")
        pub.put(bad_dlc)
        pub.put(m.encode(m.Heartbeat()))  # a valid message of the wrong type
        pub.put(m.encode(msgspec.structs.replace(good, v=2)))  # wrong schema version
        pub.put(m.encode(good))
        msg = a.recv(PEER_WAIT_S)  # the bus survives and delivers the good frame after them
        assert msg is not None and msg.arbitration_id == 0x42 and msg.timestamp == 5e-9
        assert a.rx_errors == 4 and a.rx_count == 1
        pub.undeclare()
    finally:
        raw.close()


def test_send_validation_and_shutdown():
    bus = ZenohBus("vehicle")  # isolated peer: no listen, no connect
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=0x800, data=b"", is_extended_id=False, check=False))
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=0x1, data=bytes(12), is_fd=True, is_extended_id=False))
    got: list[BaseException] = []

    def reader():
        try:
            bus.recv(timeout=None)
        except can.CanOperationError as exc:
            got.append(exc)

    th = threading.Thread(target=reader)
    th.start()
    bus.shutdown()
    th.join(PEER_WAIT_S)
    assert not th.is_alive() and len(got) == 1  # a blocked recv wakes on shutdown
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))
    bus.shutdown()  # idempotent


def test_bad_config_is_initialization_error():
    with pytest.raises(can.CanInitializationError, match="loopback"):
        ZenohBus("vehicle", connect="tcp/192.0.2.1:7447")
    with pytest.raises(can.CanInitializationError):
        ZenohBus("vehicle", mode="bridge")


def test_shared_session_not_closed():
    s = zs.open_session("peer")
    try:
        bus1 = ZenohBus("vehicle", session=s)
        bus2 = ZenohBus("vehicle", session=s)
        bus1.send(can.Message(arbitration_id=0x9, data=b"\x09", is_extended_id=False))
        assert bus2.recv(PEER_WAIT_S).arbitration_id == 0x9  # sender id, not the session, drops echo
        assert bus1.recv(timeout=0) is None
        bus1.shutdown()
        bus2.shutdown()
        assert not s.is_closed()
    finally:
        s.close()


def test_shared_session_delivery_without_zenoh_loopback():
    """Buses on one session get each other's frames (handed over in send), own frames only with
    receive_own_messages, and the Zenoh put reaches remote sessions only: a plain subscriber on
    the same session sees nothing, one on another session sees every frame."""
    s = zs.open_session("peer")
    got_same: list = []
    try:
        s.declare_subscriber(keys.can_key("amg", "vehicle"), lambda smp: got_same.append(smp))
        own = ZenohBus("vehicle", session=s, receive_own_messages=True)
        other = ZenohBus("vehicle", session=s)
        own.send(can.Message(arbitration_id=0x11, data=b"\x01\x02", is_extended_id=False))
        echo = own.recv(timeout=1.0)
        assert echo is not None and echo.arbitration_id == 0x11 and not echo.is_rx
        seen = other.recv(timeout=1.0)
        assert seen is not None and seen.arbitration_id == 0x11 and seen.is_rx and bytes(seen.data) == b"\x01\x02"
        other.shutdown()
        own.send(can.Message(arbitration_id=0x12, data=b"", is_extended_id=False))  # after a sibling left
        assert own.recv(timeout=1.0).arbitration_id == 0x12
        time.sleep(0.2)
        assert got_same == []
        own.shutdown()
    finally:
        s.close()


SENDER = textwrap.dedent(
    """
    import sys, can
    ep = sys.argv[1]
    with can.Bus(interface="zenoh", channel="vehicle", connect=ep) as bus:
        if not bus.wait_for_peers(20.0):
            sys.exit(3)
        for i in range(5):
            bus.send(can.Message(arbitration_id=0x300 + i, data=bytes([i] * (i + 1)), is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x18DAF110, data=b"ext", is_extended_id=True))
        ack = bus.recv(timeout=20.0)  # stay up until the parent has everything
        sys.exit(0 if ack is not None and ack.arbitration_id == 0x7FF else 4)
    """
)


@pytest.mark.integration
def test_second_process_sender():
    ep = _endpoint()
    bus = can.Bus(interface="zenoh", channel="vehicle", listen=ep)
    proc = None
    try:
        proc = subprocess.Popen([sys.executable, "-c", SENDER, ep], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        frames = [bus.recv(timeout=30.0) for _ in range(6)]
        assert all(f is not None for f in frames), proc.poll()
        assert [f.arbitration_id for f in frames[:5]] == [0x300 + i for i in range(5)]
        assert [bytes(f.data) for f in frames[:5]] == [bytes([i] * (i + 1)) for i in range(5)]
        assert frames[5].is_extended_id and frames[5].arbitration_id == 0x18DAF110
        assert all(f.timestamp > 0 for f in frames)
        assert bus.wait_for_peers(PEER_WAIT_S)
        bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        if proc is not None and proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
        bus.shutdown()


def test_send_frames_classic_path_puts_the_same_frames_as_python_can_messages():
    """codec.send_frames on the Zenoh bus (ZenohBus.send_classic, no can.Message) against bus.send
    of python-can Messages: the same CanFrames arrive, timestamps preserved, counters alike."""
    from driftgate.gateway.codec import send_frames

    ep = _endpoint()
    a = ZenohBus("vehicle", listen=ep, preserve_timestamps=True)
    try:
        b = ZenohBus("vehicle", connect=ep, preserve_timestamps=True)
        try:
            assert a.wait_for_peers(PEER_WAIT_S)
            frames = [(0x101, bytes(range(8))), (0x102, b"\x01\x02")]
            assert send_frames(a, frames, 5_000_000_123) == (2, 0)
            for fid, data in frames:
                a.send(can.Message(timestamp=5.000000123, arbitration_id=fid, data=data, is_extended_id=False))
            got = [b.recv(PEER_WAIT_S) for _ in range(4)]
            assert [(g.arbitration_id, bytes(g.data), g.dlc, g.is_extended_id) for g in got[:2]] == \
                [(g.arbitration_id, bytes(g.data), g.dlc, g.is_extended_id) for g in got[2:]] == \
                [(0x101, bytes(range(8)), 8, False), (0x102, b"\x01\x02", 2, False)]
            assert [g.timestamp for g in got] == [pytest.approx(5.000000123, abs=1e-9)] * 4
            assert a.tx_count == 4
            assert send_frames(a, [(0x103, bytes(9))]) == (0, 1)  # a classic frame holds 8 bytes: refused
        finally:
            b.shutdown()
    finally:
        a.shutdown()
