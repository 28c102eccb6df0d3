"""The node runtime's bus helpers, on python-can's in-process virtual bus."""

from __future__ import annotations

import time

import can

from hil.runtime.lifecycle import drain, is_fresh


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
    assert is_fresh(can.Message(timestamp=now - 0.0002), 0.001)
    assert not is_fresh(can.Message(timestamp=now - 0.0006), 0.001)  # older: a newer may be queued
    assert not is_fresh(can.Message(timestamp=0.0), 0.001)  # no receive time: assume a backlog
