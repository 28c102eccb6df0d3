"""The recorder node's own inputs: the supervisor's events on its stdin."""

from __future__ import annotations

import io
import json
import os

from hil import config
from hil.analysis import load
from hil.runtime.spec import BenchSpec
from hil.recorder.node import RecorderNode
from hil.runtime.lifecycle import Status, StopFlag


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
