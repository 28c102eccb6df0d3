"""The recorder process: reads both buses (and the supervisor's events on stdin) into an
`MCAPRecorder` until stopped, then drains what the kernel still holds and finalizes the file.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import IO

import can

from hil.logfile.model import RawFrame
from hil.recorder.core import RecorderCore
from hil.recorder.writer import MCAPRecorder, frame_of, open_log
from hil.runtime.lifecycle import BusGroup, Node
from hil.runtime.spec import BenchSpec
from hil.transport.bus import open_for, recv_frame

BATCH_S = 0.010  # between two polls at most; its own NodeStatus (every 10 ms) sets the pace. A wake-up
# costs the recorder about 0.3 ms on the 2-core VM, cold caches included (benchmarks/README.md)
POLL_MAX = 512  # frames per bus and poll: a starved recorder still beats within the timeout
RCVBUF = 64 * 1024 * 1024  # per bus: about 14 s of the control bus (832 B a frame queued) if starved
DRAIN_S = 1.0  # after the run's own frames, until the buses are quiet and at most this long (real drives never are)
COUNT_S = 0.2  # then at most this long counting the frames left unrecorded
BACKLOG_MAX_S = 600.0  # the run's backlog, at most: for an interface whose receive times are on its own clock


def queued_frames(bus: can.BusABC, limit: int) -> list[RawFrame]:
    """Up to `limit` frames already queued, as `LoopbackUdpBus.recv_frames` gives them: in bulk
    where the backend can (hil_udp), else one at a time through the transport's edge. Error
    frames (a CAN controller's reports, not traffic) are skipped and counted on the bus
    (`error_frames`), never logged as a frame of their class bits' ID (the recorder logs them
    apart, on `/hil/errors/<bus>`)."""
    bulk = getattr(bus, "recv_frames", None)
    if bulk is not None:
        return bulk(limit)
    out = []
    while len(out) < limit:
        frame = recv_frame(bus, 0.0)
        if frame is None:
            break
        out.append(frame_of(frame))
    return out


class RecorderNode(Node):
    """The recorder process. Reads both buses (and events on stdin) until stopped, then
    drains what the kernel still holds and finalizes the file."""

    name = "recorder"

    def __init__(self, spec: BenchSpec, path: Path, events_in: IO[str] | None = None, **kw):
        super().__init__(**kw)
        self.spec, self.path = spec, path
        self.events_in = events_in
        self._events_buf = b""
        self.rec: MCAPRecorder | None = None

    def configure(self) -> None:
        # Off the control loop's CPU: the recorder runs only when a core would idle
        # (SCHED_IDLE; nice 19 where that is refused). It is off the critical path, the
        # kernel buffers (RCVBUF a bus) absorb its lag, lockstep backpressure bounds it, and a
        # kernel drop would still be counted (SO_RXQ_OVFL) and reported. With --rt the loop's
        # SCHED_FIFO nodes preempt it anyway, and SCHED_IDLE would let any other busy process
        # on the machine starve it: it stays a normal process then (see hil.runtime.realtime).
        if not self.rt:
            try:
                os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            except (OSError, AttributeError):
                try:
                    os.nice(19)
                except OSError:
                    pass
        # a large queue: under --rt the loop's SCHED_FIFO nodes come first, and on a loaded
        # machine the recorder can fall seconds behind before it catches up
        self.bus = {name: open_for(rb, rcvbuf=RCVBUF) for name, rb in self.spec.buses.items()}
        for b in self.bus.values():
            b.error_log = []  # the error frames its receive path skips, kept for the log (`skipped_error`)
        self._buses += list(self.bus.values())
        self.core = RecorderCore(self.spec, open_log(self.spec, self.path))
        self.rec = self.core.rec
        self.rx = BusGroup(self.bus)

    def _poll(self, timeout: float) -> tuple[int, list[int]]:
        """Record what is queued, up to POLL_MAX frames a bus: how many frames in all, and the
        receive time (ns) of the last frame of each full batch (that bus has a backlog)."""
        names, events = self.rx.ready(timeout, () if self.events_in is None else (self.events_in.fileno(),))
        n, full = 0, []
        record = self.rec.record_frame
        for name in names:
            # bounded, so a recorder that falls behind still beats its heartbeat; what it
            # cannot take stays queued (and a kernel drop would be counted)
            bus = self.bus[name]
            frames = queued_frames(bus, POLL_MAX)
            for frame in frames:
                record(name, *frame)
            if bus.error_log:
                for err in bus.error_log:
                    self.rec.record_error(name, *err)
                bus.error_log.clear()
            n += len(frames)
            if len(frames) == POLL_MAX:
                full.append(frames[-1][0])
        if events:
            self._read_events()
        return n, full

    def _read_events(self) -> None:
        """Every event line the supervisor has written so far. Read from the raw pipe, not with
        readline(): a buffered reader would keep lines that select() then never reports, and
        at stop they would be lost."""
        chunk = os.read(self.events_in.fileno(), 65536)
        if not chunk:
            self.events_in = None
        *lines, self._events_buf = (self._events_buf + chunk).split(b"\n")
        for line in lines:
            try:
                ev = json.loads(line)
                self.core.on_event(ev.pop("event", "event"), ev)
            except (ValueError, AttributeError):
                pass

    def _progress(self) -> None:
        for bus, msg in self.core.poll(self.clock.now()):
            self.transmit(self.bus, bus, msg)
            msg.timestamp = time.time()
            self.rec.record(bus, msg)  # recorded as sent: a socket does not receive its own frames

    def run(self) -> None:
        while not self.stop:
            # Poll on a timer, never block on the buses: a frame that wakes a sleeping reader
            # makes its sender pay for the wake-up (20-50 us on this VM, in the control loop).
            # Frames wait in the kernel meanwhile, with their kernel timestamps.
            if not self._poll(0.0)[1]:  # caught up: let the next batch gather, until the next NodeStatus
                self.clock.sleep_until(min(self.clock.now() + BATCH_S, self.core.next_wakeup()))
            self._progress()
            if self.status.due():
                self.status.beat(**self.core.status())
        # Drain. The supervisor stops the recorder last, so every frame received before now
        # is the run's, and a starved recorder (SCHED_IDLE, on a loaded machine) may still
        # hold a long backlog of them: it records all of them, however long that takes,
        # reporting meanwhile, so the supervisor waits. It is bounded: the queues hold what
        # the run sent (and BACKLOG_MAX_S where an interface stamps on its own clock). Then,
        # until the buses are quiet and at most DRAIN_S, what follows (real drives keep
        # streaming after the bench stops).
        stop_ns, t0 = time.time_ns(), self.clock.now()
        quiet, backlog = 0, True
        while backlog or (quiet < 3 and self.clock.now() < t0 + DRAIN_S):
            n, full = self._poll(0.02)
            quiet = quiet + 1 if n == 0 else 0
            backlog = any(t < stop_ns for t in full) and self.clock.now() < t0 + BACKLOG_MAX_S
            self.status.beat(**self.core.status())  # at its stop, and working: the supervisor waits
        # what a lagging recorder could not take in time is counted, never silently lost
        t_end = self.clock.now() + COUNT_S
        for name, b in self.bus.items():
            while self.clock.now() < t_end and (left := len(queued_frames(b, 256))):
                self.rec.stats[name].unrecorded_at_stop += left

    def deactivate(self) -> None:
        if self.rec is not None:
            for name, b in self.bus.items():
                self.rec.stats[name].kernel_dropped = int(getattr(b, "rx_dropped", 0))
                self.rec.stats[name].error_frames = int(getattr(b, "error_frames", 0))
            self.status.beat(force=True, **self.core.status())  # finalizing
            self.core.finalize()
            self.status.event("finalized", path=str(self.path),
                              frames={n: s.frames for n, s in self.rec.stats.items()},
                              corrupt={n: s.corrupt for n, s in self.rec.stats.items()},
                              lost={n: s.lost() for n, s in self.rec.stats.items() if s.lost()})

