"""The emulator process: `EmulatorCore` on two real buses. It owns the bench's clock.

Lockstep: the core's `poll` runs the cycles as the torques come in; the runner adds flow
control, so the emulator never runs more than RECORDER_WINDOW cycles ahead of the
recorder (whose NodeStatus.Cycle is the last SimTick it wrote).
Realtime: samples go out on absolute deadlines t0 + k T; the plant integrates from
mid-period on, once the torques of the cycle are in (or at the latest `late_margin` before
the next deadline, holding the previous setpoint of an axis that is late, as an ODrive
does), so each sample is ready and sent on time.
"""

from __future__ import annotations

import time

from hil.emulator.core import EmulatorCore
from hil.runtime.lifecycle import Node, drain
from hil.runtime.realtime import EMULATOR_BETWEEN_SAMPLES, fifo_priority, set_fifo_priority
from hil.runtime.faults import FaultPlan
from hil.runtime.spec import BenchSpec

RECORDER_WINDOW = 400  # lockstep: cycles the emulator may run ahead of the recorder
POLL_S = 0.05


class EmulatorNode(Node):
    name = "emulator"

    def __init__(self, spec: BenchSpec, free_run: bool = False, serve_after: bool = False,
                 forever: bool = False, **kw):
        super().__init__(**kw)
        self.spec, self.cfg = spec, spec.cfg
        self.free_run = free_run  # behave like real drives: stream from power-on, armed or not
        self.serve_after = serve_after  # under `hil up`: keep serving the drives until stopped
        self.forever = forever  # stand-alone without --duration: run until Ctrl-C

    def configure(self) -> None:
        self.core = EmulatorCore(self.spec, self.free_run)
        self.core.flow_window = RECORDER_WINDOW
        self.plan = FaultPlan(self.spec, self.name)
        self.plan.gate_inbox(self.core, self.clock.now)
        if self.forever:
            self.core.n = 2 ** 62
        self.bus = {name: self.spec.open(name, ids) for name, ids in self.core.subscriptions.items()}
        self._buses += list(self.bus.values())
        self.send_now(self.core, self.bus, self.plan)  # each axis's estimate out as it is made

    def _flush(self) -> None:
        self.flush(self.core, self.bus, self.plan)

    def _feed_drive(self, msg) -> None:
        self.core.on_frame("drive", msg)

    def activate(self) -> None:
        """Brakes on until every axis is in closed-loop torque control."""
        core = self.core
        while not self.stop and not core.bring_up(self.clock.now()):
            self._flush()
            msg = self.bus["drive"].recv(timeout=0.005)
            if msg is not None:
                core.on_frame("drive", msg)
            self._flush()
            self.status.beat(**core.status())
        self._flush()

    def run(self) -> None:
        if self.spec.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()
        self.status.beat(force=True, **self.core.status())
        if self.serve_after:  # the servos' IDLE at stop still comes, and is answered
            self._serve_idle()
        # stopped: what is already on the bus (the servos' IDLE at their stop, maybe unread while
        # lockstep waited for the recorder) and what was latched for the next period act now,
        # and are answered, as a drive acts on each command it received
        drain(self.bus["drive"], self._feed_drive)
        self.core.stop()
        self._flush()

    def _serve_idle(self) -> None:
        core = self.core
        while not self.stop:
            msg = self.bus["drive"].recv(timeout=0.01)
            if msg is not None:
                core.on_frame("drive", msg)
            core.serve(self.clock.now())
            self._flush()
            self.status.beat(**core.status())

    def _run_lockstep(self) -> None:
        core = self.core
        drive, control = self.bus["drive"], self.bus["control"]
        while not self.stop and not core.finished:
            core.poll(self.clock.now())
            self._flush()
            if core.finished:
                break
            if core.at_checkpoint:
                drain(control, lambda m: core.on_frame("control", m))
                continue
            bus = control if core.waiting_recorder else drive
            msg = bus.recv(timeout=POLL_S)
            if msg is not None:
                core.on_frame("control" if bus is control else "drive", msg)
            self.status.beat(**core.status())

    def _run_realtime(self) -> None:
        core, cfg = self.core, self.cfg
        T, n = cfg.period_s, core.n
        drive = self.bus["drive"]
        busy = cfg.runtime.busy_wait_s
        late_margin = 0.25 * T
        t0 = self.clock.now() + 0.002
        # --rt: urgent (SCHED_FIFO 80) only from the sleep before a sample until it is sent
        urgent = fifo_priority()
        calm = min(EMULATOR_BETWEEN_SAMPLES, urgent) if urgent else None
        self.status.event("schedule", t0_wall_ns=time.time_ns() + 2_000_000, period_s=T)
        while core.k < n and not self.stop:
            core.skip(int((self.clock.now() - t0) / T))
            if core.k >= n:
                break
            self._flush()
            if urgent:
                set_fifo_priority(urgent)
            self.clock.sleep_until(t0 + core.k * T, busy)
            core.sample()
            self._flush()
            if calm:
                set_fifo_priority(calm)
            # torque(k) acts over the whole period whenever it arrives, so sleep on the timer
            # to mid-period and take what came, instead of being woken by each torque frame:
            # a frame that wakes a sleeping reader costs its sender (the servo) 20-50 us on a
            # VM, a timer wake-up costs nobody else anything
            self.clock.sleep_until(t0 + (core.k + 0.5) * T)
            core.send_truth()
            self._flush()  # at mid-period, once the servos are done: not near the next deadline
            drain(drive, self._feed_drive)
            cutoff = t0 + (core.k + 1) * T - late_margin
            while not core.torques_in():
                left = cutoff - self.clock.now()
                if left <= 0:
                    core.late += 1
                    break
                msg = drive.recv(timeout=left)
                if msg is not None:
                    core.on_frame("drive", msg)
            core.step_plant(self.clock.now())
            self._flush()
            self.status.beat(**core.status())
        core.finish()
        self._flush()
