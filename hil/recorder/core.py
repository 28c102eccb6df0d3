"""The recorder as a node on the bus, sans I/O: frames and events in, the log's records and
its NodeStatus out. It writes only through the `MCAPRecorder` its runner opened for it
(`hil.recorder.writer.open_log`), as the other cores send only through their runner. The
NodeStatus carries the last SimTick cycle written, which the multi-process emulator uses for
lockstep flow control (`hil.emulator.core`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from hil.protocol.codec import NODE_RECORDER, NodeRole, NodeState
from hil.protocol.counters import STATUS_PERIOD_S
from hil.protocol.frame import Frame
from hil.runtime.spec import BenchSpec

if TYPE_CHECKING:
    from hil.recorder.writer import MCAPRecorder


class RecorderCore:
    name = "recorder"

    def __init__(self, spec: BenchSpec, rec: MCAPRecorder):
        self.spec, self.rec = spec, rec
        self.rec.event("start", node="recorder", message=str(rec.path))
        self.stop_fields: dict = {}
        self.stop_at_ns: int | None = None
        self.t_status = -float("inf")
        self.status_counter = 0

    def on_event(self, name: str, fields: dict, at_ns: int | None = None) -> None:
        """An event for `/hil/events` (at `at_ns`, else now). The supervisor's `stop` (its
        category and reason) is held and merged into the one `stop` event written when the
        file is finalized."""
        if name == "stop":
            self.stop_fields, self.stop_at_ns = fields, at_ns
        else:
            self.rec.event(name, at_ns=at_ns, **fields)

    def finalize(self) -> None:
        """The `stop` event, then the file's summary. Safe to call twice."""
        if not self.rec._closed:
            self.rec.event("stop", at_ns=self.stop_at_ns, **{**self.stop_fields, "node": "recorder"})
            self.rec.stop()

    def next_wakeup(self) -> float:
        return self.t_status + STATUS_PERIOD_S

    def poll(self, now: float) -> list[tuple[str, Frame]]:
        """Its NodeStatus when due. The caller records it as sent: a socket does not receive
        its own frames, and the log holds every frame on the bus (as candump beside it sees)."""
        if now < self.t_status + STATUS_PERIOD_S:
            return []
        self.t_status = now
        self.status_counter += 1
        tick = self.rec.last_tick if self.rec.last_tick is not None else 0
        return [("control", self.spec.control.node_status(NODE_RECORDER, NodeRole.RECORDER, NodeState.RUN,
                                                          tick, 0, 0, self.status_counter))]

    def status(self) -> dict:
        return {"state": "recording", "cycle": self.rec.last_tick or 0,
                "frames": {n: s.frames for n, s in self.rec.stats.items()}}
