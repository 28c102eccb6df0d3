"""The emulator process: `EmulatorCore` on the control bus, every drive bus and the sim
channel. It owns the bench's clock.

Lockstep: the core's `poll` runs the cycles as the torques come in; the runner adds flow
control, so the emulator never runs more than RECORDER_WINDOW cycles ahead of the
recorder (whose NodeStatus.Cycle is the last SimTick it wrote).
Realtime: samples go out on absolute deadlines t0 + k T; the plant integrates from
mid-period on, once the torques of the cycle are in (or at the latest T/4 before the next
deadline, holding the previous setpoint of an axis that is late, as an ODrive does), so each
sample is ready and sent on time. The core decides all of it, how to wait included
(`EmulatorCore.wait`), from the bring-up to the serving after the last cycle; the generic
runner (`Node.serve`) sleeps, waits on the bus, switches the `--rt` priority, and hands
over frames with their arrival times on its clock. This runner adds the stop's tail.
"""

from __future__ import annotations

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
        self.core = self.with_faults(EmulatorCore(self.spec, self.free_run, self.forever, self.serve_after),
                                     self.spec)
        self.core.flow_window = RECORDER_WINDOW
        self.bus = {name: open_for(self.spec.buses[name], ids) for name, ids in self.core.subscriptions.items()}
        if SIM_BUS in self.spec.buses:  # its sim-only frames: sent, never received
            self.bus[SIM_BUS] = open_send_only(self.spec.buses[SIM_BUS])
        self._buses += list(self.bus.values())
        self.drives = BusGroup({n: b for n, b in self.bus.items() if n in self.spec.drive_buses})  # its axes'
        self.send_now(self.core, self.bus)  # each axis's estimate out as it is made

    def run(self) -> None:
        """The whole life of the core in the generic runner: the bring-up, the cycles, and,
        under `hil up`, the serving after the last one (the servos' IDLE at their stop still
        comes, and is answered)."""
        if not self.spec.lockstep:
            self.calm_priority = EMULATOR_BETWEEN_SAMPLES  # --rt: SCHED_FIFO 80 only for the sample
        self.serve(self.core, self.bus)
        # stopped: what is already on the bus (the servos' IDLE at their stop, maybe unread while
        # lockstep waited for the recorder) and what was latched for the next period act now,
        # and are answered, as a drive acts on each command it received
        self.drives.drain(self.feeder(self.core))
        self.core.stop()
        self.flush(self.core, self.bus)
        self.status.beat(force=True, **self.core.status())
