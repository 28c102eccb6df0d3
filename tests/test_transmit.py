"""A runner's sending when a bus's transmit queue is full (`hil.runtime.transmit`), tier 1.

The bus here is a python-can bus that refuses as the kernel does (ENOBUFS, errno 105, in
python-can's CanOperationError); the kernel's own refusal, from a vcan whose qdisc is full, is
in the SocketCAN VM tier (tests/vm/test_socketcan.py, step `tx_full`)."""

from __future__ import annotations

import errno

import can
import pytest

from hil.errors import NodeFault
from hil.protocol.frame import Frame
from hil.runtime.lifecycle import Node
from hil.runtime.transmit import REPORT_EVERY_S, TX_STALL_S, Transmitter, patience
from hil.transport.bus import send_within, tx_full


class Refusing(can.BusABC):
    """Refuses the next `refuse` sends with `code`, then takes every frame."""

    def __init__(self, refuse: int = 0, code: int | None = errno.ENOBUFS, text: str = "Failed to transmit"):
        super().__init__(channel="vcan9")
        self.channel_info, self.channel = "socketcan channel 'vcan9'", "vcan9"
        self.refuse, self.code, self.text, self.sent = refuse, code, text, []

    def send(self, msg, timeout=None):
        if self.refuse:
            self.refuse -= 1
            raise can.CanOperationError(self.text, self.code)
        self.sent.append(msg.arbitration_id)

    def _recv_internal(self, timeout):
        return None, False


def frame(i: int) -> Frame:
    return Frame(i, b"\x01")


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_a_full_queue_is_told_from_other_failures():
    assert tx_full(can.CanOperationError("Failed to transmit", errno.ENOBUFS))
    assert tx_full(can.CanOperationError("hil_udp send: ...", errno.EAGAIN))
    assert tx_full(can.CanOperationError("Transmit buffer full"))  # python-can's own wait ran out
    assert not tx_full(can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN))
    assert not tx_full(can.CanOperationError("cannot send a CAN FD frame on a classic hil_udp bus"))


def test_a_burst_over_the_queue_waits_within_its_patience_and_is_sent():
    bus = Refusing(refuse=3)
    assert send_within(bus, frame(0x101), 0.5)
    assert bus.sent == [0x101]
    tx = Transmitter(patience_s=0.5)
    bus.refuse = 2
    assert tx.send({"control": bus}, "control", frame(0x102)) is None
    assert bus.sent == [0x101, 0x102] and tx.refused == {} and tx.events == []


def test_refused_frames_are_counted_by_id_and_reported_cumulatively():
    clock = Clock()
    bus = Refusing(refuse=3)
    tx = Transmitter(patience_s=0.0, now=clock)
    buses = {"control": bus}
    for i in (0x101, 0x101, 0x111):
        assert tx.send(buses, "control", frame(i)) is None  # refused, counted, the node goes on
        clock.t += 0.001
    assert tx.refused["control"] == {"0x101": 2, "0x111": 1}
    assert [(e.bus, e.frames) for e in tx.events] == [("control", 1)]  # at the first, then every REPORT_EVERY_S
    assert tx.send(buses, "control", frame(0x101)) is None and bus.sent == [0x101]
    clock.t += REPORT_EVERY_S
    tx.report()
    assert tx.events[-1].fields() == {"bus": "control", "frames": 3, "ids": {"0x101": 2, "0x111": 1}}
    tx.report()  # nothing new: no second event
    assert len(tx.events) == 2


def test_a_bus_that_refuses_every_frame_for_the_stall_time_is_a_fault_naming_the_fix():
    clock = Clock()
    bus = Refusing(refuse=10 ** 6)
    tx = Transmitter(patience_s=0.0, now=clock)
    step = 2 ** -7  # s, exact in binary
    why, t_fault = None, None
    while why is None and clock.t < 1.0:
        why, t_fault = tx.send({"drive": bus}, "drive", frame(0x00C)), clock.t
        clock.t += step
    assert why is not None and TX_STALL_S <= t_fault < TX_STALL_S + step  # the first refusal past it
    assert f"the drive bus (socketcan channel 'vcan9') refused every frame for {1e3 * t_fault:.0f} ms" in why
    assert "sudo ip link set vcan9 txqueuelen 1000" in why


def test_a_frame_sent_between_refusals_restarts_the_stall_time():
    clock = Clock()
    bus = Refusing()
    tx = Transmitter(patience_s=0.0, now=clock)
    for _ in range(30):  # over 3 stall times, every other frame refused
        bus.refuse = 1
        assert tx.send({"control": bus}, "control", frame(0x101)) is None
        assert tx.send({"control": bus}, "control", frame(0x101)) is None
        clock.t += 0.01
    assert tx.refused["control"]["0x101"] == 30


def test_a_bus_that_cannot_send_at_all_is_the_nodes_fault_at_once():
    bus = Refusing(refuse=1, code=errno.ENETDOWN, text="Failed to transmit: Network is down")
    node = Node(stop=False)
    node.name = "servo0"
    with pytest.raises(NodeFault, match=r"cannot send on the drive bus \(socketcan channel 'vcan9'\): "
                                        r"Failed to transmit: Network is down"):
        node.transmit({"drive": bus}, "drive", frame(0x00C))


def test_patience_is_a_tenth_of_a_period_in_realtime_and_the_lockstep_timeout_in_lockstep():
    assert patience(False, 0.001, 10.0) == pytest.approx(1e-4)
    assert patience(True, 0.001, 10.0) == 10.0


def test_a_stopping_node_tries_each_of_its_last_frames_whatever_the_bus_did():
    """Torque off, then the axis idle: the second is sent though the first failed."""
    bus = Refusing(refuse=1, code=errno.ENETDOWN, text="Failed to transmit: Network is down")
    node = Node(stop=False)
    node.stopping = True
    for i in (0x00E, 0x007):
        node.transmit({"drive": bus}, "drive", frame(i))
    assert bus.sent == [0x007]


def test_hil_up_says_per_bus_what_was_refused_and_how_to_lengthen_that_queue():
    from hil.cli import refused_line
    from hil.transport.bus import ResolvedBus

    buses = {"control": ResolvedBus("control", "socketcan", "can0", True, 1_000_000, 5_000_000),
             "drive": ResolvedBus("drive", "pcan", "PCAN_USBBUS1", False, 1_000_000, None)}
    line = refused_line({"control": 3, "drive": 2}, buses, wire=False)
    assert "refused 5 frames (control 3, drive 2)" in line
    assert "(`sudo ip link set can0 txqueuelen 1000`)" in line and "PCAN_USBBUS1" not in line
    assert "(in the interface driver)" in refused_line({"drive": 2}, buses, wire=False)
    assert "(buses.control.txqueuelen, buses.drive.txqueuelen)" in refused_line({"control": 3, "drive": 2}, buses,
                                                                                 wire=True)
