"""What every node process shares: the lifecycle, the injected clock, the stop flag, the
status stream to the supervisor, and waiting on a bus with a deadline.

Lifecycle, as ros2_control: configure -> activate -> run -> deactivate -> shutdown;
`shutdown` is safe to call twice and runs on every exit path.
"""

from __future__ import annotations

import ctypes
import gc
import json
import os
import select
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import IO, Callable

import can

from hil.errors import NodeFault
from hil.protocol.frame import Frame
from hil.runtime.realtime import fifo_priority, set_fifo_priority
from hil.runtime.transmit import SHUTDOWN_TX_S, Transmitter
from hil.transport.bus import recv_frame

PR_SET_TIMERSLACK = 29


class Clock:
    """Monotonic time, injected so lockstep and realtime share the node code.

    A Clock is its process's timebase: it asks for 1 us timer slack, so a sleep (or a
    select timeout) ends when asked and not up to the default 50 us later, which lets the
    busy-wait tail before a deadline be short (benchmarks/README.md has the figures)."""

    def __init__(self) -> None:
        try:
            ctypes.CDLL(None).prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
        except (OSError, AttributeError):
            pass  # not Linux: the default slack only costs precision

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float, busy_tail: float = 0.0) -> None:
        """Sleep to `deadline - busy_tail`, then spin: sub-millisecond wake-up precision."""
        rest = deadline - busy_tail - time.monotonic()
        if rest > 0:
            time.sleep(rest)
        while time.monotonic() < deadline:
            pass


class StopFlag:
    """Set by SIGINT/SIGTERM; loops poll it so a node stops within one bus timeout."""

    def __init__(self, install: bool = True):
        self._set = False
        self.signal = 0
        self.count = 0  # signals received: a second one asks for an immediate stop
        if install:
            for s in (signal.SIGINT, signal.SIGTERM):
                signal.signal(s, self._handler)

    def _handler(self, signum, _frame):
        self._set = True
        self.signal = signum
        self.count += 1

    def set(self) -> None:
        self._set = True

    def __bool__(self) -> bool:
        return self._set


@dataclass
class Status:
    """JSON lines to the supervisor: a periodic heartbeat line and one line per event."""

    node: str
    stream: IO[str] = field(default_factory=lambda: sys.stdout)
    period_s: float = 0.2
    _last: float = 0.0

    def _emit(self, obj: dict) -> None:
        try:
            self.stream.write(json.dumps(obj) + "\n")
            self.stream.flush()
        except (BrokenPipeError, ValueError):
            pass  # the supervisor is gone; the node still shuts down cleanly

    def due(self) -> bool:
        """A status line is due: lets a caller skip building it on other cycles."""
        return time.monotonic() - self._last >= self.period_s

    def beat(self, force: bool = False, **fields) -> None:
        now = time.monotonic()
        if force or now - self._last >= self.period_s:
            self._last = now
            self._emit({"node": self.node, "type": "status", **fields})

    def event(self, event: str, **fields) -> None:
        self._emit({"node": self.node, "type": "event", "event": event, **fields})


def drain(bus: can.BusABC, handle: Callable[[Frame], None], limit: int = 10_000,
          until: Callable[[], bool] | None = None) -> int:
    """Handle every frame already queued, without blocking; or, with `until`, stop as soon as
    it holds, which spares the poll that finds the queue empty (15 us in place on this VM: a
    syscall and an exception) when the frame a loop waits for is the last one queued."""
    n = 0
    while n < limit:
        msg = recv_frame(bus, 0.0)
        if msg is None:
            break
        handle(msg)
        n += 1
        if until is not None and until():
            break
    return n


class BusGroup:
    """Several buses a node waits on together, by name: their sockets resolved once, for the
    wait loops that run every period."""

    def __init__(self, buses: Mapping[str, can.BusABC]):
        self.buses = dict(buses)
        try:  # socketcan's and udp's fileno; an interface without one is polled in turns
            self.fds: dict[int, str] | None = {bus.fileno(): name for name, bus in self.buses.items()}
        except (NotImplementedError, AttributeError):
            self.fds = None
        self._fd_list = list(self.fds or ())
        self._one = next(iter(self.buses.items())) if len(self.buses) == 1 else None

    def recv_frame(self, timeout: float) -> tuple[str, Frame] | None:
        """The next frame of any bus (name, frame), waiting up to `timeout`: one bus in
        `recv_frame`, several in one select() on their sockets, or where an interface has none, in
        turns of 1 ms."""
        if self._one is not None:
            name, bus = self._one
            msg = recv_frame(bus, timeout)
            return None if msg is None else (name, msg)
        fds, buses = self.fds, self.buses
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            if fds is not None:
                ready, _, _ = select.select(self._fd_list, [], [], max(0.0, deadline - time.monotonic()))
                names = [fds[fd] for fd in ready]
            else:
                names = list(buses)
            for name in names:
                msg = recv_frame(buses[name], 0.0 if fds is not None else 0.001 / len(buses))
                if msg is not None:
                    return name, msg
            if time.monotonic() >= deadline:
                return None

    def ready(self, timeout: float, also: Sequence[int] = ()) -> tuple[list[str], list[int]]:
        """The buses with frames queued and which of the other file descriptors `also` are
        readable, waiting up to `timeout` for any, in one select() (an interface without a
        socket counts as ready)."""
        if self.fds is None:
            return list(self.buses), select.select(list(also), [], [], timeout)[0] if also else []
        fds = self.fds
        ready, _, _ = select.select([*self._fd_list, *also], [], [], max(0.0, timeout))
        return [fds[fd] for fd in ready if fd in fds], [fd for fd in ready if fd not in fds]

    def drain(self, handle: Callable[[str, Frame], None]) -> int:
        """`drain` of each bus: every frame already queued, `handle(name, frame)`."""
        return sum(drain(bus, lambda m, name=name: handle(name, m)) for name, bus in self.buses.items())


STOP_POLL_S = 0.01  # a runner waiting on the buses sees a stop signal within this
STAMP_WINDOW_S = 60.0  # a receive time further back than this is on another clock: taken as now


SUPERVISOR_ENV = "HIL_SUPERVISOR_PID"  # set by the supervisor for the nodes it starts
GATE_ENV = "HIL_START_GATE"  # set by the supervisor: once ready, wait for "go" on stdin
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def stop_with_supervisor() -> None:
    """A node the supervisor started gets SIGTERM, its controlled stop, when the supervisor
    dies, however it dies (Linux's parent-death signal): a killed supervisor leaves no node
    running, and the recorder finalizes the log."""
    pid = os.environ.get(SUPERVISOR_ENV)
    if not pid:
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != int(pid):  # it died before the prctl took
        os.kill(os.getpid(), signal.SIGTERM)


class Node:
    """Base of the node processes. Subclasses implement the phases; `main` sequences them."""

    name = "node"

    def __init__(self, status: Status | None = None, stop: StopFlag | None = None, clock: Clock | None = None):
        self.status = status or Status(self.name)
        self.stop = stop if stop is not None else StopFlag()
        self.clock = clock or Clock()
        self._buses: list[can.BusABC] = []
        self._shut = False
        self.cycle = 0
        self.crash_at: int | None = None  # an injected kill's cycle (`with_faults`)
        self.tx = Transmitter(now=self.clock.now)  # its patience set for the run (`hil.bench.roles`)
        self.stopping = False  # deactivating: every last frame is tried, a bus's failure faults nothing more
        self.rt = False  # --rt: SCHED_FIFO, affinity and locked memory where permitted
        self.calm_priority: int | None = None  # --rt: its SCHED_FIFO priority outside urgent waits (`serve`)
        # start-up phases (monotonic): the interpreter up (`hil.cli.STARTED`), the node built
        # (imports, config, DBCs), then ready (buses open)
        self.t_started: float | None = None
        self.t_created = time.monotonic()

    @property
    def role(self) -> str:
        return self.name.rstrip("0123456789")

    def configure(self) -> None: ...

    def activate(self) -> None: ...

    def run(self) -> None: ...

    def deactivate(self) -> None: ...

    def with_faults(self, core, spec):
        """The node's core inside the run's injected faults for it (`hil.runtime.faults`), and
        the cycle of its injected kill, if any."""
        from hil.runtime.faults import crash_cycle, faulted

        self.crash_at = crash_cycle(spec, self.name)
        return faulted(core, spec, self.clock.now)

    def send_now(self, core, buses: dict[str, can.BusABC]) -> None:
        """From now on each frame the core makes goes on its bus at once, not at the next
        `flush` (`Outbox.send_now`)."""
        core.send_now = lambda bus, msg: self.transmit(buses, bus, msg)

    def transmit(self, buses: dict[str, can.BusABC], bus: str, msg: Frame) -> None:
        """One frame on its bus (`Transmitter.send`: a full transmit queue is waited on, then
        the frame refused and counted); a bus that cannot be sent on is the node's fault, but
        for the frames of its stop, which are each tried in turn (torque off, then the axis idle)."""
        why = self.tx.send(buses, bus, msg)
        if why is not None and not self.stopping:
            raise NodeFault(self.name, self.cycle, why)

    def flush(self, core, buses: dict[str, can.BusABC]) -> None:
        """Send what the core has still to send, and report its events."""
        if self.crash_at is not None and core.k >= self.crash_at:
            # an injected kill: said first (the supervisor logs it), then the crash itself
            self.status.event("fault_injected", kind="kill", target=self.name, cycle=core.k)
            os.kill(os.getpid(), signal.SIGKILL)
        for bus, msg in core.take():
            self.transmit(buses, bus, msg)
        self.report_events(core.events)
        self.report_events(self.tx.events)
        self.cycle = max(core.k, 0)

    def report_events(self, events: list) -> None:
        """Each typed event on the status stream, its times on the wall clock; the list emptied."""
        for ev in events:
            self.status.event(ev.name, **ev.fields(self.wall_ns))
        events.clear()

    def wall_ns(self, t: float) -> int:
        """A time on this node's clock, on the wall clock (ns), as the log holds times."""
        return time.time_ns() + round((t - self.clock.now()) * 1e9)

    def arrival(self, msg: Frame) -> Frame:
        """`msg` with its receive time on this node's clock, the clock of `poll(now)`, as the
        cores judge time by when frames arrived, not when they were read. The kernel stamps
        a frame on the wall clock as it arrives (python-can's `timestamp`); a frame the
        transport left unstamped, or stamped on another clock, counts as arriving now."""
        now = self.clock.now()
        t = msg.timestamp - time.time() + now
        msg.timestamp = min(t, now) if t > now - STAMP_WINDOW_S else now
        return msg

    def feeder(self, core) -> Callable[[str, Frame], None]:
        """`handle(bus, frame)` for frames read off the buses: to `core.on_frame`, with the
        frame's arrival on this node's clock (`arrival`)."""
        on_frame, arrival = core.on_frame, self.arrival
        return lambda bus, msg: on_frame(bus, arrival(msg))

    def serve(self, core, buses: dict[str, can.BusABC]) -> None:
        """The generic runner: run `core` (a `hil.runtime.contract.Served`) until it is done,
        waiting as it asks (`core.wait(now)`, a `Wait`), every frame handed over with its
        arrival on this clock, and polled after every frame and at its deadlines. A stop
        signal begins the core's controlled stop; a second one ends the loop at once. Under
        `--rt` with a `calm_priority`, a wait that is not `urgent` lowers the node to it."""
        groups: dict[tuple[str, ...], BusGroup] = {}
        clock = self.clock
        urgent = fifo_priority() if self.calm_priority is not None else None
        calm = min(self.calm_priority, urgent) if urgent else None
        at_urgent = True
        feed = self.feeder(core)
        while not core.done:
            if self.stop:
                if self.stop.count > 1:
                    break
                core.begin_stop(clock.now())
                if core.done:
                    self.flush(core, buses)  # what the stop itself made (its events) is still reported
                    break
            now = clock.now()
            w = core.wait(now)
            if calm is not None and w.urgent is not at_urgent:
                set_fifo_priority(urgent if w.urgent else calm)
                at_urgent = w.urgent
            if w.on and not w.take:
                group = groups.get(w.on)
                if group is None:
                    group = groups[w.on] = BusGroup({name: buses[name] for name in w.on})
                left = STOP_POLL_S if w.until is None else min(STOP_POLL_S, max(0.0, w.until - now))
                got = group.recv_frame(left)
                if got is not None:
                    feed(*got)
                    w = core.wait(clock.now())  # what the frame leaves to take first
            elif w.until is not None and not w.take:  # on the timer
                clock.sleep_until(min(w.until, now + STOP_POLL_S), w.busy)
            for bus, enough in w.take:
                drain(buses[bus], lambda m, bus=bus: feed(bus, m), until=enough)
            core.poll(clock.now())
            self.flush(core, buses)
            if self.status.due():
                self.status.beat(**core.status())
        self.status.beat(force=True, **core.status())

    def shutdown(self) -> None:
        if self._shut:
            return
        self._shut = True
        for b in self._buses:
            try:
                b.shutdown()
            except Exception:
                pass

    def _gate(self) -> bool:
        """Wait for the supervisor's "go" (stdin), which it sends once every node is ready: the
        nodes start up in parallel, and none sends before all are subscribed. False when the
        node is stopped, or the supervisor gone, first."""
        import select

        while not self.stop:
            if select.select([sys.stdin], [], [], 0.05)[0]:
                return sys.stdin.readline().strip() == "go"
        return False

    def main(self) -> int:
        """Run the whole lifecycle. Returns the exit code; faults are reported, then re-raised."""
        stop_with_supervisor()
        try:
            self.configure()
            if self.rt:
                from hil.runtime.realtime import apply_rt

                self.status.event("rt", **apply_rt(self.role))
            # everything built so far (models, DBCs, codecs) lives for the whole run: keep it out
            # of the cyclic GC's scans, which otherwise walk it again and again in the loop
            gc.collect()
            gc.freeze()
            # buses open and subscribed: the bench may start
            self.status.event("ready", t_started=self.t_started, t_created=self.t_created,
                              t_ready=time.monotonic())
            if os.environ.get(GATE_ENV) and not self._gate():
                return 0  # stopped before the start
            self.activate()
            self.run()
            return 0
        except NodeFault as f:
            self.status.event("fault", cycle=f.cycle, message=str(f), reason=f.reason)
            raise
        finally:
            try:
                self.stopping, self.tx.patience_s = True, SHUTDOWN_TX_S  # the last frames wait a little
                self.deactivate()
            finally:
                self.tx.report()
                self.report_events(self.tx.events)
                self.shutdown()
                if self.rt:
                    from hil.runtime.realtime import leave_rt

                    leave_rt()
