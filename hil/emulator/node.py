"""The emulator process: `EmulatorCore` on the control bus, every drive bus and the sim
channel. It owns the bench's clock.

Lockstep: the core's `poll` runs the cycles as the torques come in; the runner adds flow
control, so the emulator never runs more than RECORDER_WINDOW cycles ahead of the
recorder (whose NodeStatus.Cycle is the last SimTick it wrote).
Realtime: samples go out on absolute deadlines t0 + k T; the plant integrates from
mid-period on, once the torques of the cycle are in (or at the latest T/4 before the next
deadline, holding the previous setpoint of an axis that is late, as an ODrive does), so each
sample is ready and sent on time. The core decides all of it, how to wait included
(`EmulatorCore.wait`); the generic runner (`Node.serve`) sleeps, waits on the bus, switches
the `--rt` priority, and hands over frames with their arrival times on its clock. This
runner adds the bring-up, the cycles' start, and the serving after the last one.
"""

from __future__ import annotations

import time

from hil.emulator.core import EmulatorCore
from hil.runtime.lifecycle import BusGroup, Node
from hil.runtime.realtime import EMULATOR_BETWEEN_SAMPLES
from hil.runtime.spec import SIM_BUS, BenchSpec
from hil.transport.bus import open_for, open_send_only

RECORDER_WINDOW = 400  # lockstep: cycles the emulator may run ahead of the recorder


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
        self.core = self.with_faults(EmulatorCore(self.spec, self.free_run, self.forever), self.spec)
        self.core.flow_window = RECORDER_WINDOW
        self.bus = {name: open_for(self.spec.buses[name], ids) for name, ids in self.core.subscriptions.items()}
        if SIM_BUS in self.spec.buses:  # its sim-only frames: sent, never received
            self.bus[SIM_BUS] = open_send_only(self.spec.buses[SIM_BUS])
        self._buses += list(self.bus.values())
        self.drives = BusGroup({n: b for n, b in self.bus.items() if n in self.spec.drive_buses})  # its axes'
        self.send_now(self.core, self.bus)  # each axis's estimate out as it is made

    def _flush(self) -> None:
        self.flush(self.core, self.bus)

    def _take(self, bus: str, msg) -> None:
        """Hand a received frame to the core with its arrival time on this node's clock."""
        self.core.on_frame(bus, self.arrival(msg))

    def _drain_drives(self) -> None:
        self.drives.drain(self._take)

    def _recv_drive(self, timeout: float) -> None:
        """Wait up to `timeout` for a frame on any drive bus, and hand it over."""
        got = self.drives.recv_frame(timeout)
        if got is not None:
            self._take(*got)

    def activate(self) -> None:
        """Brakes on until every axis is in closed-loop torque control."""
        core = self.core
        while not self.stop:
            now = self.clock.now()
            if core.behind(now):  # its timeout is due: first what came meanwhile
                self._drain_drives()
            if core.bring_up(now):
                break
            self._flush()
            self._recv_drive(0.005)
            self._flush()
            self.status.beat(**core.status())
        self._flush()

    def run(self) -> None:
        if self.spec.lockstep:
            self.serve(self.core, self.bus)
        else:
            self._run_realtime()
        if self.serve_after:  # the servos' IDLE at stop still comes, and is answered
            self._serve_idle()
        # stopped: what is already on the bus (the servos' IDLE at their stop, maybe unread while
        # lockstep waited for the recorder) and what was latched for the next period act now,
        # and are answered, as a drive acts on each command it received
        self._drain_drives()
        self.core.stop()
        self._flush()

    def _serve_idle(self) -> None:
        core = self.core
        while not self.stop:
            self._recv_drive(0.01)
            core.serve(self.clock.now())
            self._flush()
            self.status.beat(**core.status())

    def _run_realtime(self) -> None:
        core = self.core
        now = self.clock.now()
        core.start(now)
        self.status.event("schedule", t0_wall_ns=time.time_ns() + round((core.t0 - now) * 1e9),
                          period_s=self.cfg.period_s)
        self.calm_priority = EMULATOR_BETWEEN_SAMPLES  # --rt: SCHED_FIFO 80 only for the sample
        self.serve(core, self.bus)
        if not core.finished:  # stopped: the last truth, and the Done event
            core.finish()
            self._flush()
            self.status.beat(force=True, **core.status())
