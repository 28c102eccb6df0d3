"""The recorder node's own inputs: the supervisor's events on its stdin."""

from __future__ import annotations

import io
import json
import os

from hil import config
from hil.analysis import load
from hil.recorder.node import POLL_MAX, RecorderNode
from hil.runtime.lifecycle import Status, StopFlag
from hil.runtime.spec import BenchSpec
from hil.transport.bus import open_for


def test_every_event_written_at_once_is_recorded(tmp_path):
    """Several event lines arrive in one write (as at stop): all of them reach the log, each in
    one poll. A buffered readline() would take one and leave the rest where select() never
    reports them."""
    cfg, _ = config.load("paper-fig15")
    spec = BenchSpec.build(cfg, {"*": "udp"})
    r, w = os.pipe()
    events_in = os.fdopen(r, "r")
    node = RecorderNode(spec, tmp_path / "run.mcap", events_in=events_in,
                        status=Status("recorder", stream=io.StringIO()), stop=StopFlag(install=False))
    try:
        node.configure()
        os.write(w, b"".join(json.dumps({"event": f"ev{i}", "node": "test"}).encode() + b"\n" for i in range(5)))
        node._poll(0.5)
        os.close(w)
        node._poll(0.5)  # EOF: the node stops reading its stdin
        assert node.events_in is None
        node.deactivate()
    finally:
        node.shutdown()
        events_in.close()
    names = [e["event"] for e in load(tmp_path / "run.mcap").events]
    assert [n for n in names if n.startswith("ev")] == [f"ev{i}" for i in range(5)]


def _status_frames(spec, n: int) -> list:
    from hil.protocol.codec import NodeRole, NodeState, servo_node
    from hil.transport.bus import to_message

    return [to_message(spec.control.node_status(servo_node(0), NodeRole.SERVO, NodeState.RUN, i, 0, 0, i))
            for i in range(n)]


def _stop_with_a_backlog(path, monkeypatch, n: int, *, stopped_before_they_came: bool = False) -> dict:
    """`n` frames queued on the control bus when the recorder stops, with no time for the
    drain after the run's frames (DRAIN_S = 0): its `finalized` event."""
    import hil.recorder.node as node_mod

    monkeypatch.setattr(node_mod, "DRAIN_S", 0.0)
    cfg, _ = config.load("paper-fig15")
    spec = BenchSpec.build(cfg, {"*": "udp"})
    stream = io.StringIO()
    node = RecorderNode(spec, path, status=Status("recorder", stream=stream), stop=StopFlag(install=False))
    tx = open_for(spec.buses["control"])
    try:
        node.configure()
        for msg in _status_frames(spec, n):
            tx.send(msg)
        node.stop.set()
        with monkeypatch.context() as m:
            if stopped_before_they_came:  # the frames' receive times are after the stop's
                m.setattr(node_mod.time, "time_ns", lambda: 1)
            node.run()
        node.deactivate()
    finally:
        tx.shutdown()
        node.shutdown()
    lines = [json.loads(ln) for ln in stream.getvalue().splitlines() if ln.startswith("{")]
    return next(ln for ln in lines if ln.get("event") == "finalized")


def test_a_starved_recorder_records_the_whole_run_at_its_stop(tmp_path, monkeypatch):
    """A recorder that got no CPU during the run (SCHED_IDLE on a loaded machine) finds the
    run's frames still queued at its stop: it records every one, however long it takes, and
    loses none."""
    n = 5 * POLL_MAX + 7
    fin = _stop_with_a_backlog(tmp_path / "run.mcap", monkeypatch, n)
    assert fin["frames"]["control"] == n and "control" not in fin["lost"], fin
    assert len(load(tmp_path / "run.mcap").buses["control"][0x700 + 1].t) == n


def test_frames_after_the_runs_are_counted_as_lost(tmp_path, monkeypatch):
    """Frames received after the recorder's stop (real drives stream on) get DRAIN_S, here
    none: what is still queued then is counted, never silently missing (the finalized event
    says it; `hil up` prints it)."""
    n = 3 * POLL_MAX
    fin = _stop_with_a_backlog(tmp_path / "run.mcap", monkeypatch, n, stopped_before_they_came=True)
    assert fin["frames"]["control"] == POLL_MAX, fin  # one poll, then no time left
    assert fin["lost"] == {"control": n - POLL_MAX}, fin
