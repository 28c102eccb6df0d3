"""`hil up --engine inproc`: every node core in one process, under one deterministic
scheduler, on virtual time. Lockstep, or the realtime schedule on the wire model (below).

The cores are the ones the processes engine runs (`hil.{servo,controller,emulator,recorder}
.core`), frames go through the same DBC codecs, and the same MCAP writer records them, so
per arbitration ID the log holds the payloads a `--engine processes --lockstep` run gives.

Delivery is direct and in memory: a frame a core sends is appended to one FIFO, and handed,
in order, to every core whose receive filter passes its ID (as the kernel's filters do),
and to the recorder, which writes the file in a child process on another core
(`hil.recorder.forked`): no core listens to it, so the cores never wait for the file.
python-can's `virtual` interface would add a queue and a lock per receiver and a
`can.Message` copy per delivery for nothing the engine needs (`benchmarks/inproc.py`
measures both).

Virtual time: every delivered frame advances it by HOP_S, and the emulator's sample k is
stamped no earlier than t_run + k T, so a log's times and periods read as a real run's;
timers (heartbeats, bring-up) and timeouts run on the same clock, so a lost input becomes a
timeout and a fault, never a hang.

The wire model (`wire=True`, `hil up --engine inproc --wire`): the cores run their realtime
logic (the spec is not lockstep: the emulator samples at t0 + k T and steps the plant at its
cutoff with what came, the controller gathers for T/2, each servo acts on its freshest sample),
on virtual time, deterministic. Each real bus is a `Wire` (`hil.bench.wire`): a frame a core
sends is queued on its bus at the virtual time the core acted, serialized at the bus's bit rate,
arbitrated by ID, and delivered at its end of frame; the cores themselves take no time. Each
sender's queue on a wire holds `buses.<bus>.txqueuelen` frames, as a real interface's: beyond that
a frame is refused and counted (`TxRefused`), and a sender refused every frame for a while faults,
as a runner on SocketCAN does (`hil.runtime.transmit`). So the log shows the latencies, stale
inputs, deadline misses and refused frames the wires alone would cause, and an overloaded plan
misses where a real bus would. The sim channel is no real bus: its frames are
delivered at once.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from pathlib import Path
from typing import Callable

from hil.bench.stops import StopCategory
from hil.bench.supervisor import RunResult
from hil.bench.wire import WireSet
from hil.controller.core import ControllerCore
from hil.emulator.core import EmulatorCore
from hil.errors import HilError, NodeFault
from hil.logfile.names import LOCKSTEP, REALTIME, WIRE_MODEL
from hil.recorder.forked import ForkedRecorder
from hil.runtime.faults import faulted, stopping_nodes
from hil.runtime.spec import SIM_BUS, BenchSpec
from hil.runtime.transmit import Refusals
from hil.servo.core import ServoCore

HOP_S = 1e-6  # virtual time a delivered frame takes
STATUS_S = 0.5  # wall-clock seconds between progress lines
DELIVER_BATCH = 4096  # frames delivered between two looks at the status clock (about 200 cycles)


class InprocEngine:
    def __init__(self, spec: BenchSpec, path: Path, on_status: Callable[[dict], None] | None = None,
                 wire: bool = False):
        if not spec.lockstep and not wire:
            raise HilError("--engine inproc runs lockstep, or the realtime schedule on its wire model (--wire)")
        self.spec, self.path = spec, path
        self.on_status = on_status or (lambda _s: None)
        buses = {n: dataclasses.replace(rb, backend="inproc", channel="memory", port=0, notice="")
                 for n, rb in spec.buses.items()}
        self.spec = spec = dataclasses.replace(spec, buses=buses)
        if any(f.kind == "kill" for f in spec.cfg.faults):
            raise HilError("a kill fault needs --engine processes: one process a node, to kill")
        cores = [EmulatorCore(spec), *(ServoCore(spec, j) for j in range(spec.cfg.n_joints)), ControllerCore(spec)]
        # the processes engine's start order; each inside its injected faults
        self.cores = [faulted(c, spec, lambda: self.now) for c in cores]
        self.emulator, *self.servos, self.controller = self.cores
        self.routes: dict[tuple[str, int], list] = {}
        for core in self.cores:
            for bus, ids in core.subscriptions.items():
                for i in ids:
                    self.routes.setdefault((bus, i), []).append(core)
        self.queue: deque = deque()
        self.events: list[dict] = []
        self.now = 0.0
        self.t_run: float | None = None
        self.t_loop = self.loop_s = 0.0  # wall clock of the cycles (first sample to last)
        self.recorder: ForkedRecorder | None = None
        self.wires = WireSet.of({b: (rb.bitrate, rb.data_bitrate) for b, rb in spec.buses.items()
                                 if b != SIM_BUS}) if wire else None
        # each sender's transmit queue on each wire: its depth, the frames in it (by sender and
        # bus, and each frame's sender while it is queued), and what a full one refused
        self.txqueuelen = {b: spec.cfg.buses.all()[b].txqueuelen for b in self.wires or ()}
        self._queued: dict[tuple[str, str], int] = {}
        self._sender: dict[int, tuple[str, str]] = {}
        self.refusals: dict[str, Refusals] = {}
        self.stopping = False

    # --------------------------------------------------------------- plumbing
    def _event(self, node: str, name: str, fields: dict) -> None:
        ev = {"node": node, "event": name, **fields}
        self.events.append(ev)
        fields = {k: v for k, v in ev.items() if k != "event"}
        self.recorder.on_event(name, fields, self._wall_ns(self.now))  # virtual time, as the frames

    def _collect(self, core) -> None:
        out = core.take()
        if out and self.wires is not None:  # onto the wires, at the time it acted
            for bus, msg in out:
                if bus in self.wires:
                    self._to_wire(core, bus, msg)
                else:
                    self.queue.append((bus, msg))
        elif out:
            self.queue.extend(out)
        if core.events:
            self._events(core.name, core.events)

    def _to_wire(self, core, bus: str, msg) -> None:
        """`msg` into its sender's transmit queue on `bus`'s wire; refused and counted when the queue
        is full (`buses.<bus>.txqueuelen`), as a runner refuses it on a real interface, and a
        fault once every frame of the sender's there has been refused for TX_STALL_S. No patience:
        the cores take no time. At a stop nothing is refused (a runner's last frames wait
        SHUTDOWN_TX_S, longer than a queue takes to drain)."""
        key = (core.name, bus)
        n = self._queued.get(key, 0)
        book = self.refusals.get(core.name)
        if n >= self.txqueuelen[bus] and not self.stopping:
            if book is None:
                book = self.refusals[core.name] = Refusals()
            stalled = book.refuse(bus, msg.arbitration_id, self.now, self.now)
            self._events(core.name, book.events)
            if stalled is not None:
                raise NodeFault(core.name, getattr(core, "k", 0), (
                    f"the {bus} bus refused every frame for {1e3 * stalled:.0f} ms: its transmit queue "
                    f"(buses.{bus}.txqueuelen, {n} frames) stays full, the wire carrying other frames first"))
            return
        if book is not None:
            book.sent(bus)
        self._queued[key] = n + 1
        self._sender[id(msg)] = key
        self.wires.queue(self.now, bus, msg)

    def _events(self, node: str, events: list) -> None:
        for ev in events:
            self._event(node, ev.name, ev.fields(self._wall_ns))
        events.clear()

    def _wall_ns(self, t: float) -> int:
        """A time on the virtual clock, on the wall clock as the log has it."""
        return int((self.wall0 + t) * 1e9)

    def _poll(self, core) -> None:
        core.poll(self.now)
        self._collect(core)

    def _deliver(self, poll: bool = True) -> None:
        """The queued frames, in order, to the recorder and to each core that receives it: in
        a run, up to DELIVER_BATCH of them (in lockstep the queue never empties, and the run's
        loop has its status to give); without `poll` (at a stop) every one, the cores taking
        the frames in but acting on nothing more, so the queue drains."""
        queue, routes, record, collect = self.queue, self.routes, self.recorder.record, self._collect
        emu, T, wall0, lockstep = self.emulator, self.spec.cfg.period_s, self.wall0, self.spec.lockstep
        now = self.now
        left = DELIVER_BATCH if poll else -1
        hop = HOP_S if self.wires is None else 0.0  # on the wire model, the wires take the time
        while queue and left:
            left -= 1
            bus, msg = queue.popleft()
            now += hop
            if hop and self.t_run is not None and now < (t := self.t_run + emu.k * T):
                now = t
            self.now = now
            msg.timestamp = wall0 + now
            record(bus, msg)
            if not lockstep:  # realtime cores judge arrival times on their own clock: the virtual one
                msg.timestamp = now
            for core in routes.get((bus, msg.arbitration_id), ()):
                core.on_frame(bus, msg)
                if poll:
                    core.poll(now)
                collect(core)
            if self.t_run is None and emu.running:
                self.t_run, self.t_loop = now, time.perf_counter()

    def _wire_step(self, poll: bool = True) -> bool:
        """The wires' next end of frame: virtual time goes to it, and the frames ending then go
        through the same delivery as the rest (`_deliver`). False when nothing is on a wire."""
        t = self.wires.next_delivery()
        if t is None:
            return False
        self.now = max(self.now, float(t))
        queued, sender = self._queued, self._sender
        for _end, bus, msg in self.wires.deliver(t):
            queued[sender.pop(id(msg))] -= 1
            self.queue.append((bus, msg))
        self._deliver(poll)
        return True

    def _timers(self) -> None:
        """Nothing queued: advance virtual time to the next end of frame on a wire or the next
        timer, whichever comes first, and deliver it or run the cores due."""
        wakes = [(w, c) for c in self.cores if (w := c.next_wakeup()) is not None]
        if self.wires is not None and (t := self.wires.next_delivery()) is not None and \
                (not wakes or t <= min(w for w, _ in wakes)):
            self._wire_step()
            return
        if not wakes:
            raise HilError("in-process engine: no frame queued and no timer set (a deadlock)")
        self.now = max(self.now, min(w for w, _ in wakes))
        for w, core in wakes:
            if w <= self.now:
                self._poll(core)

    def _finished(self) -> bool:
        return self.emulator.finished and self.controller.done and all(s.done for s in self.servos)

    # -------------------------------------------------------------------- run
    def run(self) -> RunResult:
        n = self.spec.cfg.cycles
        t_start = time.monotonic()
        self.wall0 = time.time()
        self.recorder = ForkedRecorder(self.spec, self.path, {"engine": "inproc", **(
            {WIRE_MODEL: "true"} if self.wires is not None else {})})
        ok, reason, fault_node = False, "", None
        try:
            self._event("supervisor", "bench_started", {"mode": LOCKSTEP if self.spec.lockstep else REALTIME,
                                                         "engine": "inproc", "cycles": n})
            for core in self.cores:
                self._poll(core)
            t_status = time.monotonic()
            while not self._finished():
                if self.queue:
                    self._deliver()
                else:
                    self._timers()
                if time.monotonic() - t_status >= STATUS_S:
                    t_status = time.monotonic()
                    self.on_status({"cycle": self.emulator.k, "cycles": n,
                                    "rate": self.emulator.k / (t_status - t_start)})
            ok, reason = True, "complete"
            self._event("supervisor", "bench_complete", {"cycles": n})
        except NodeFault as f:
            reason, fault_node = f"{f.node} at cycle {f.cycle}: {f.reason}", f.node
            self._event(f.node, "fault", {"cycle": f.cycle, "message": str(f)})
            self._event("supervisor", "bench_fault", {"message": reason})
        except KeyboardInterrupt:
            reason = "interrupted (Ctrl-C)"
            self._event("supervisor", "bench_interrupted", {"message": reason})
        finally:
            cat = StopCategory.CONTROLLED
            self._event("supervisor", "stop", {"category": int(cat), "category_name": cat.describe(),
                                               "reason": reason, "fault_node": fault_node,
                                               "t_detect_ns": self._wall_ns(self.now)})
            self._stop()
        if ok:  # the cycles until their log is complete, without set-up
            self.loop_s = time.perf_counter() - self.t_loop
        stats = self.recorder.stats
        done = min([self.controller.k + 1, *(s.k for s in self.servos)])
        return RunResult(self.path, ok, reason, done, n, time.monotonic() - t_start, self.events, stats,
                         expected_stop=fault_node in stopping_nodes(self.spec.cfg, True))

    def _drain(self) -> None:
        """At a stop: every frame still queued, and still on a wire, delivered."""
        self._deliver(poll=False)
        while self.wires is not None and self._wire_step(poll=False):
            pass

    def _stop(self) -> None:
        """Reverse start order, as the processes engine: every servo's axis torque-free and
        IDLE, delivered to the drives; then the recorder finalizes the file."""
        self.stopping = True
        try:
            for s in reversed(self.servos):
                s.shutdown()
                self._collect(s)
            self._drain()
            self.emulator.stop()  # the drives act on the commands now (lockstep latches some)
            self._collect(self.emulator)
            self._drain()
            for node, book in self.refusals.items():
                book.report(self.now)
                self._events(node, book.events)
        finally:
            self.recorder.finalize()
