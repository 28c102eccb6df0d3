"""The node runtime's bus helpers, on python-can's in-process virtual bus."""

from __future__ import annotations

import io
import json
import os
import time

import can
import pytest

from hil.logfile.events import Schedule
from hil.protocol.frame import Frame
from hil.runtime.contract import Take, Wait, fresh
from hil.runtime.lifecycle import STOP_POLL_S, BusGroup, Node, Status, StopFlag, drain
from hil.runtime.realtime import apply_rt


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
    assert fresh(1.0 - 0.0002, 1.0, 0.001)
    assert not fresh(1.0 - 0.0006, 1.0, 0.001)  # older: a newer may be queued behind it


class Scripted:
    """A core whose successive `wait`s are scripted, and which logs what its runner hands it,
    in order; done once the script is played."""

    name, subscriptions, k, send_now = "scripted", {}, 0, None

    def __init__(self, waits):
        self.waits, self.log, self.events, self.done = list(waits), [], [], False

    def wait(self, now):
        return self.waits.pop(0)

    def on_frame(self, bus, msg):
        self.log.append((bus, bytes(msg.data), msg.timestamp))

    def poll(self, now):
        self.log.append(("poll", now))
        self.done = not self.waits

    def begin_stop(self, now):
        self.log.append(("stop",))
        self.done = True

    def take(self):
        return []

    def status(self):
        return {}


def _node() -> Node:
    return Node(status=Status("n", io.StringIO()), stop=StopFlag(install=False))


def test_the_generic_runner_waits_takes_and_polls_as_the_core_asks():
    """`Node.serve`: a frame on a bus the core waits on is handed over with its arrival on the
    node's clock; what the core then asks to take is taken (all of it, or until `enough`),
    before the poll; a wait with no bus sleeps to its deadline; an empty Wait polls at once."""
    (ta, ra), (tb, rb) = _pair("hil-test-serve-a"), _pair("hil-test-serve-b")
    node = _node()
    t0 = node.clock.now()
    try:
        for i in range(3):
            tb.send(can.Message(arbitration_id=0x200 + i, data=[i], is_extended_id=False))
        ta.send(can.Message(arbitration_id=0x100, data=b"a", is_extended_id=False))
        core = Scripted([Wait(("a",), node.clock.now() + 5.0),  # a frame: then asked again
                         Wait(take=(Take("b", lambda: core.log[-1][1] == b"\x01"),)),
                         Wait(take=(Take("b"),)),
                         Wait(until=node.clock.now() + 0.03),  # sleeps (in turns of STOP_POLL_S)
                         Wait()])
        node.serve(core, {"a": ra, "b": rb})
        kinds = [e[0] if e[0] == "poll" else (e[0], e[1]) for e in core.log]
        assert kinds == [("a", b"a"), ("b", b"\x00"), ("b", b"\x01"), "poll",
                         ("b", b"\x02"), "poll", "poll", "poll"]
        assert t0 <= core.log[0][2] <= core.log[3][1]  # the frame's arrival, on the node's clock
        assert core.log[-2][1] - core.log[-3][1] >= STOP_POLL_S and core.log[-1][1] - core.log[-2][1] < STOP_POLL_S
    finally:
        for b in (ta, ra, tb, rb):
            b.shutdown()


def test_the_generic_runner_begins_a_controlled_stop_and_a_second_signal_ends_it():
    node = _node()
    node.stop.set()
    node.stop.count = 1
    core = Scripted([Wait(until=node.clock.now() + 60.0)])
    node.serve(core, {})
    assert core.log == [("stop",)]
    node.stop.count = 2  # a second signal: out at once, the core's stop not waited for
    core = Scripted([Wait(until=node.clock.now() + 60.0)])
    node.serve(core, {})
    assert core.log == []


def test_a_time_on_the_cores_clock_in_an_event_is_logged_on_the_wall_clock():
    """`Event.on_clock`: the runner reports such a field as `<field>_wall_ns`, the same instant
    on the wall clock, as a log holds times (the realtime `schedule`'s t0)."""
    node = _node()
    core = Scripted([Wait()])
    wall_before = time.time_ns()
    t = node.clock.now()
    wall_after = time.time_ns()
    core.events.append(Schedule(t0=t + 2.0, period_s=0.001))
    time.sleep(0.01)  # converted later, at the flush: still the same instant
    node.flush(core, {})
    [line] = [json.loads(x) for x in node.status.stream.getvalue().splitlines()]
    assert line["event"] == "schedule" and line["period_s"] == 0.001 and "t0" not in line
    slack = 5_000_000  # ns: a preemption between the conversion's two clock readings (but < the 10 ms sleep)
    assert wall_before + 2_000_000_000 - slack <= line["t0_wall_ns"] <= wall_after + 2_000_000_000 + slack
    assert not core.events  # reported once


def _in_child(fn):
    """`fn()` in a forked child of its own (a realtime test must not change pytest's process):
    its JSON result, or None where the kernel refused it realtime (PermissionError)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 0
        try:
            os.write(w, json.dumps(fn()).encode())
        except PermissionError:
            os.write(w, b"null")
        except BaseException:  # noqa: BLE001 - whatever it was, the child must end here
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    got = os.read(r, 4096)
    os.close(r)
    assert os.waitpid(pid, 0)[1] == 0
    return json.loads(got)


def test_the_generic_runner_polls_urgent_waits_at_the_nodes_priority_and_the_rest_at_its_calm_one():
    """--rt: a node with a `calm_priority` (the emulator's between samples) runs each `urgent`
    wait and the poll after it at its own SCHED_FIFO priority, and the others at the calm one.
    In a child process of its own, at SCHED_FIFO 80 where the kernel grants it."""
    def run():
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
        node = _node()
        node.calm_priority = 55
        core = Scripted([Wait(urgent=True), Wait(), Wait(urgent=True), Wait(until=node.clock.now()), Wait()])
        core.poll = lambda now: (core.log.append(os.sched_getparam(0).sched_priority),
                                 setattr(core, "done", not core.waits))
        node.serve(core, {})
        return core.log

    got = _in_child(run)
    if got is None:
        pytest.skip("SCHED_FIFO refused here")
    assert got == [80, 55, 80, 55, 55]


def _locked_kib() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmLck:"))


def test_a_realtime_node_leaves_realtime_before_it_exits():
    """--rt: while it runs a node is SCHED_FIFO with its memory locked; once `main` is through
    (its last frames sent) it is a normal process, unlocked, so the kernel's teardown of its
    address space at exit does not starve the nodes still running. In a child process."""
    class Probe(Node):
        name = "servo0"  # a realtime role

        def run(self):
            self.seen = [os.sched_getscheduler(0), _locked_kib()]

    def run():
        node = Probe(status=Status("n", io.StringIO()), stop=StopFlag(install=False))
        node.rt = True
        node.main()
        return [*node.seen, os.sched_getscheduler(0), _locked_kib()]

    policy_run, locked_run, policy_after, locked_after = _in_child(run)
    if policy_run != os.SCHED_FIFO or locked_run == 0:
        pytest.skip("SCHED_FIFO or mlockall refused here")
    assert (policy_after, locked_after) == (os.SCHED_OTHER, 0)


def _private_dirty_kib() -> int:
    with open("/proc/self/smaps_rollup") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("Private_Dirty:"))


def test_locking_a_forked_nodes_memory_copies_none_of_what_it_shares_with_its_parent():
    """--rt in a node forked from the supervisor: its memory is locked as the node touches it,
    so the pages it shares with the supervisor and never writes stay shared (locking all of
    them at once copied about 120 MB a node). Here the parent holds 64 MiB the child never touches."""
    shared = bytearray(os.urandom(1 << 20)) * 64  # resident in the parent before the fork

    def run():
        before = _private_dirty_kib()
        got = apply_rt("servo")
        return [got["mlock"], _private_dirty_kib() - before]

    mlock, copied_kib = _in_child(run)
    assert len(shared) == 64 << 20
    if not mlock.startswith("locked"):
        pytest.skip(f"mlockall refused here: {mlock}")
    assert copied_kib < 16 << 10, f"{copied_kib} KiB copied into the child by locking its memory"


def test_a_frame_arrives_on_the_nodes_clock():
    node = _node()
    now = node.clock.now()
    assert abs(node.arrival(Frame(0x1, timestamp=time.time() - 0.5)).timestamp - (now - 0.5)) < 0.05
    assert node.arrival(Frame(0x1)).timestamp >= now  # unstamped: taken as arriving now
    assert node.arrival(Frame(0x1, timestamp=time.time() + 5)).timestamp <= node.clock.now()  # never later than read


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
        name, f = BusGroup({"drive": rx}).recv_frame(0.0)
        assert name == "drive" and type(f) is Frame and bytes(f.data) == b"\x03"
        tx.send(can.Message(arbitration_id=0x020, is_error_frame=True, data=bytes(8), is_extended_id=False))
        assert BusGroup({"drive": rx}).recv_frame(0.05) is None
        assert rx.error_frames == 4  # each counted on its bus
    finally:
        tx.shutdown()
        rx.shutdown()
