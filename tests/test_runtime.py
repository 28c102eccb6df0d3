"""The node runtime's bus helpers, on python-can's in-process virtual bus."""

from __future__ import annotations

import time

import can

from hil.protocol.frame import Frame
from hil.runtime.lifecycle import BusGroup, drain, is_fresh


def _pair(channel: str) -> tuple[can.BusABC, can.BusABC]:
    return (can.Bus(interface="virtual", channel=channel, receive_own_messages=False),
            can.Bus(interface="virtual", channel=channel, receive_own_messages=False))


def test_drain_until_stops_at_the_awaited_frame_and_leaves_the_rest_queued():
    tx, rx = _pair("hil-test-drain")
    try:
        for i in range(5):
            tx.send(can.Message(arbitration_id=0x100 + i, data=[i], is_extended_id=False))
        seen = []
        n = drain(rx, lambda m: seen.append(m.arbitration_id), until=lambda: seen[-1] == 0x102)
        assert n == 3 and seen == [0x100, 0x101, 0x102]
        rest = []
        assert drain(rx, lambda m: rest.append(m.arbitration_id)) == 2 and rest == [0x103, 0x104]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_frame_is_fresh_for_half_a_period():
    now = time.time()
    assert is_fresh(Frame(0x100, timestamp=now - 0.0002), 0.001)
    assert not is_fresh(Frame(0x100, timestamp=now - 0.0006), 0.001)  # older: a newer may be queued
    assert not is_fresh(Frame(0x100), 0.001)  # no receive time: assume a backlog


def test_a_runner_hands_on_frames_and_never_an_error_frame():
    """What a runner receives from a python-can interface (here its virtual bus) is a Frame;
    an error frame (a controller's report, its class bits where an ID would be: 0x021 is
    CAN_ERR_TX_TIMEOUT | CAN_ERR_ACK, and drive node 1's Heartbeat) is skipped, and what is
    queued behind it still comes, to a poll too."""
    tx, rx = _pair("hil-test-errors")
    try:
        for m in (can.Message(arbitration_id=0x021, is_error_frame=True, data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=0x021, data=b"\x01", is_extended_id=False),
                  can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=0x009, data=b"\x02", is_extended_id=False, timestamp=5.0)):
            tx.send(m)
        got = []
        assert drain(rx, got.append) == 2
        assert [type(f) for f in got] == [Frame, Frame] and [bytes(f.data) for f in got] == [b"\x01", b"\x02"]
        tx.send(can.Message(arbitration_id=0x020, is_error_frame=True, data=bytes(8), is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x020, data=b"\x03", is_extended_id=False))
        name, f = BusGroup({"drive": rx}).recv(0.0)
        assert name == "drive" and type(f) is Frame and bytes(f.data) == b"\x03"
        tx.send(can.Message(arbitration_id=0x020, is_error_frame=True, data=bytes(8), is_extended_id=False))
        assert BusGroup({"drive": rx}).recv(0.05) is None
    finally:
        tx.shutdown()
        rx.shutdown()
