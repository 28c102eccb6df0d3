"""The in-process engine against the processes engine: per arbitration ID, the same payloads
in the same order, for the same scenario and seed. The proof that the bus adds nothing but
delay. Read with the `mcap` library's own reader, not ours.

Exempt, as wall-clock artefacts: the recorder's NodeStatus (the cycle it has written so far),
and heartbeats outside the run (drive heartbeats tick on the wall clock while the axes are
idle, the controller's while it waits for the servos)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hil.protocol.codec import NODE_CONTROLLER, NODE_RECORDER
from tests.conftest import up_log

pytestmark = pytest.mark.multiprocess

NODE_STATUS = 0x700  # dbc/control.dbc: NodeStatus of node n at 0x700 + n
SIM_TICK = 0x1FFF0100
HEARTBEAT_CMD = 0x01  # ODrive CANSimple: node_id << 5 | cmd


def _is_drive(topic: str) -> bool:
    return topic.startswith("/can/drive")


def _is_heartbeat(topic: str, fid: int) -> bool:
    if _is_drive(topic):
        return fid & 0x1F == HEARTBEAT_CMD
    return NODE_STATUS <= fid < NODE_STATUS + 0x40


def per_id(path: str) -> dict[tuple[str, int], list[bytes]]:
    """Every bus's frames (/can/<bus>: the control buses, the drive buses, the sim channel)."""
    frames = defaultdict(list)
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(log_time_order=True):
            if ch.topic.startswith("/can/"):
                d = json.loads(msg.data)
                frames[(ch.topic, d["id"])].append((msg.log_time, bytes(d["data"])))
    first = min(t for (topic, fid), f in frames.items() if _is_drive(topic) and fid & 0x1F == 0x09
                for t, _ in f)
    last = frames[("/can/sim", SIM_TICK)][-1][0]
    out = {}
    for (topic, fid), f in frames.items():
        if topic.startswith("/can/control") and fid in (NODE_STATUS + NODE_RECORDER, NODE_STATUS + NODE_CONTROLLER):
            continue
        if _is_heartbeat(topic, fid):
            f = [(t, p) for t, p in f if first <= t <= last]
        out[(topic, fid)] = [p for _, p in f]
    return out


def up(out: Path, *args: str) -> Path:
    # one data ID for both: it is CRC'd into every control frame (a run's own, to reject others')
    return up_log(out, *args, "--lockstep", "--data-id", "0x1A2B", timeout=300)


@pytest.mark.parametrize("scenario", ["paper-fig15", "paper-fig16"])
def test_inproc_and_processes_give_the_same_frames_per_id(tmp_path, scenario):
    procs = per_id(up(tmp_path / "p", scenario, "--bus", "udp", "--seed", "7"))
    inproc = per_id(up(tmp_path / "i", scenario, "--engine", "inproc", "--seed", "7"))
    assert set(procs) == set(inproc)
    for key in sorted(procs):
        assert procs[key] == inproc[key], (key, len(procs[key]), len(inproc[key]))
    assert len(procs[("/can/sim", SIM_TICK)]) > 1000  # the run is really there
    assert {t for t, _ in procs} == {"/can/control", "/can/drive", "/can/drive1", "/can/sim"}


def _events(path: Path) -> list[dict]:
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None  # finalized: summary and index written
        return [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/hil/events"])]


@pytest.mark.parametrize("how", ["ctrl-c", "kill -9"])
def test_an_inproc_run_stopped_midway_leaves_a_finalized_log(bench, tmp_path, how):
    """Ctrl-C (SIGINT to the whole group, as a terminal sends it), or kill -9 of the engine
    alone: the recorder's process writes what it was sent, finalizes the file and exits."""
    import os
    import signal
    import time

    b = bench("up", "paper-fig15", "--engine", "inproc", "--lockstep", "--duration", "600",
              "--out", str(tmp_path))
    b.wait_for("hil: running: cycle")  # the cycles are on (600 s of them take minutes)
    assert b.p.poll() is None, "".join(b.err)
    if how == "ctrl-c":
        b.signal(signal.SIGINT)
    else:
        os.kill(b.p.pid, signal.SIGKILL)
    b.p.wait(timeout=30)
    deadline = time.monotonic() + 60  # the recorder's process, its own group member, ends too
    while time.monotonic() < deadline:
        try:
            os.killpg(b.p.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("a process of the run outlived it")
    (path,) = tmp_path.glob("*.mcap")
    stop = [e for e in _events(path) if e["event"] == "stop"]
    assert len(stop) == 1
    if how == "ctrl-c":
        assert b.p.returncode != 0 and "interrupted" in stop[0]["reason"]
    else:
        assert "ended without stopping" in stop[0]["reason"]


def test_inproc_events_are_logged_on_the_frames_clock(tmp_path):
    """The in-process engine runs on virtual time: its events are logged at it, so in Foxglove
    an event sits among the frames of its moment (here the injected bus-off, at the cycle
    of its fault_injected event)."""
    path = up_log(tmp_path, "fault-bus-off", "--engine", "inproc", timeout=300)
    ticks, events = {}, []
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(topics=["/dbc/sim/SimTick", "/hil/events"]):
            if ch.topic == "/hil/events":
                events.append((msg.log_time, json.loads(msg.data)))
            else:
                ticks[json.loads(msg.data)["Cycle"]] = msg.log_time
    t, ev = next((t, e) for t, e in events if e["event"] == "fault_injected")
    assert ticks[ev["cycle"] - 1] <= t <= ticks[ev["cycle"] + 1]
    t_stop = next(t for t, e in events if e["event"] == "stop")
    assert t_stop >= max(ticks.values())


@pytest.mark.parametrize("args, named", [(("--bus", "udp"), "--bus"), (("--rt",), "--rt"),
                                          (("--no-emulator",), "--no-emulator")])
def test_inproc_refuses_what_it_cannot_honour_in_one_line(tmp_path, args, named):
    from tests.conftest import run_hil

    r = run_hil("up", "paper-fig15", "--engine", "inproc", *args, "--out", str(tmp_path))
    assert r.returncode == 2 and named in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not list(tmp_path.glob("*.mcap"))
