"""The joint-servo process: `ServoCore` on two real buses.

Drive bus: ODrive CANSimple to its own axis. Control bus: AccRef (or TorqueRef) in, JointState and
NodeStatus out. Kernel filters pass only this joint's frames and the controller's
heartbeat. The generic runner (`Node.serve`) owns the buses, the clock and the waiting, as the
core asks (`ServoCore.wait`); what each frame means and when a cycle steps is the core's.
"""

from __future__ import annotations

from hil.runtime.lifecycle import Node
from hil.runtime.spec import BenchSpec
from hil.servo.core import ServoCore
from hil.transport.bus import open_for


class ServoNode(Node):
    def __init__(self, spec: BenchSpec, joint: int, **kw):
        self.name = f"servo{joint}"
        super().__init__(**kw)
        self.spec = spec
        self.core = self.with_faults(ServoCore(spec, joint), spec)

    def configure(self) -> None:
        subs = self.core.subscriptions
        self.bus = {name: open_for(self.spec.buses[name], ids) for name, ids in subs.items()}
        self._buses += list(self.bus.values())
        self.send_now(self.core, self.bus)  # JointState out before the torque is encoded

    def run(self) -> None:
        """From the controller's heartbeat, through the axis's bring-up, to the last cycle; a
        stop signal (SIGTERM, Ctrl-C) makes a controlled stop, a second one an immediate one."""
        self.serve(self.core, self.bus)

    def deactivate(self) -> None:
        """Torque off and the axis idle, on every exit path where the bus still works."""
        try:
            self.core.shutdown()
            self.flush(self.core, self.bus)
        except Exception:
            pass
