"""``canlink``: CAN frames between processes over 127.0.0.1 TCP (sim/can_link.py). Real sockets,
the hub a virtual PIPER serves in ``adaptor sim``, and clients opened the way a driver opens its
bus, ``can.Bus(interface="canlink", ...)`` through python-can's interface entry point."""

from __future__ import annotations

import socket
import time

import can
import pytest

from sim.can_link import FRAME_BYTES, CanLinkHub, pack_frame, unpack_frame


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def hub():
    h = CanLinkHub(_free_port())
    yield h
    h.shutdown()


def _wait_clients(hub: CanLinkHub, n: int) -> None:
    deadline = time.monotonic() + 2.0
    while hub.clients != n and time.monotonic() < deadline:
        time.sleep(0.01)
    assert hub.clients == n


def _client(hub: CanLinkHub) -> can.BusABC:
    """A client opened as a driver opens its bus, once the hub has accepted it."""
    n = hub.clients
    bus = can.Bus(interface="canlink", channel=hub.channel_info.rsplit(" ", 1)[1], bitrate=1_000_000)
    _wait_clients(hub, n + 1)
    return bus


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x155, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x2A1, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE12, data=b"\xff" * 8, is_extended_id=True),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x0, data=b"", is_extended_id=False),
    ],
    ids=["std", "short", "ext", "rtr", "empty"],
)
def test_a_frame_survives_the_wire_format(msg):
    wire = pack_frame(msg)
    assert len(wire) == FRAME_BYTES == 16
    back = unpack_frame(wire)
    assert back.equals(msg, timestamp_delta=None, check_channel=False, check_direction=False)


def test_fd_frames_are_refused():
    with pytest.raises(ValueError, match="classic CAN"):
        pack_frame(can.Message(arbitration_id=0x1, data=bytes(12), is_fd=True))


def test_frames_flow_both_ways_and_reach_every_other_client(hub):
    a = _client(hub)
    b = _client(hub)
    _wait_clients(hub, 2)
    try:
        hub.send(can.Message(arbitration_id=0x2A5, data=b"\x00\x01\x02\x03\x04\x05\x06\x07", is_extended_id=False))
        for bus in (a, b):
            got = bus.recv(2.0)
            assert got is not None and got.arbitration_id == 0x2A5 and got.data == bytes(range(8))
        a.send(can.Message(arbitration_id=0x155, data=b"\x10" * 8, is_extended_id=False))
        at_hub = hub.recv(2.0)
        assert at_hub is not None and at_hub.arbitration_id == 0x155
        at_b = b.recv(2.0)  # a CAN bus: the other node sees the frame too
        assert at_b is not None and at_b.arbitration_id == 0x155
        assert a.recv(0.2) is None  # not echoed to its sender
    finally:
        a.shutdown()
        b.shutdown()


def test_a_burst_arrives_whole_and_in_order(hub):
    a = _client(hub)
    try:
        msgs = [can.Message(arbitration_id=0x251 + k % 6, data=bytes([k % 256]) * 8, is_extended_id=False)
                for k in range(300)]  # fmt: skip
        for k in range(0, 300, 15):
            hub.send_many(msgs[k:k + 15])
        got = [a.recv(2.0) for _ in range(300)]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in msgs]
    finally:
        a.shutdown()


def test_a_frame_split_across_segments_is_one_frame(hub):
    raw = socket.create_connection(("127.0.0.1", int(hub.channel_info.rsplit(":", 1)[1])))
    try:
        _wait_clients(hub, 1)
        wire = pack_frame(can.Message(arbitration_id=0x471, data=b"\x07\x00", is_extended_id=False))
        raw.sendall(wire[:5])
        assert hub.recv(0.2) is None
        raw.sendall(wire[5:])
        got = hub.recv(2.0)
        assert got is not None and got.arbitration_id == 0x471 and bytes(got.data) == b"\x07\x00"
    finally:
        raw.close()


def test_a_client_that_leaves_is_dropped_and_the_others_keep_the_bus(hub):
    a = _client(hub)
    b = _client(hub)
    _wait_clients(hub, 2)
    a.shutdown()
    _wait_clients(hub, 1)
    hub.send(can.Message(arbitration_id=0x2A1, data=bytes(8), is_extended_id=False))
    got = b.recv(2.0)
    assert got is not None and got.arbitration_id == 0x2A1
    b.shutdown()


def test_a_client_sees_the_hub_going_away_as_a_bus_error(hub):
    a = _client(hub)
    hub.shutdown()
    with pytest.raises(can.CanOperationError, match="closed the connection|receive failed"):
        a.recv(2.0)
    a.shutdown()


def test_nobody_listening_is_an_init_error_naming_the_endpoint():
    port = _free_port()
    with pytest.raises(can.CanInitializationError, match=f"127.0.0.1:{port}"):
        can.Bus(interface="canlink", channel=f"127.0.0.1:{port}")


@pytest.mark.parametrize("channel", ["can0", "127.0.0.1", ":47100", "127.0.0.1:port"])
def test_a_malformed_channel_says_what_it_expects(channel):
    with pytest.raises(ValueError, match="host:port"):
        can.Bus(interface="canlink", channel=channel)
