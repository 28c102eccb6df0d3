"""The controller process: `ControllerCore` on the control buses. The generic runner
(`Node.serve`) owns the buses, the clock and the waiting, as the core asks
(`ControllerCore.wait`); what each frame means and when a cycle steps is the core's."""

from __future__ import annotations

from hil.controller.core import ControllerCore
from hil.runtime.lifecycle import Node
from hil.runtime.spec import BenchSpec
from hil.transport.bus import open_for


class ControllerNode(Node):
    name = "controller"

    def __init__(self, spec: BenchSpec, **kw):
        super().__init__(**kw)
        self.spec = spec

    def configure(self) -> None:
        self.core = self.with_faults(ControllerCore(self.spec), self.spec)
        self.bus = {name: open_for(self.spec.buses[name], ids) for name, ids in self.core.subscriptions.items()}
        self._buses += list(self.bus.values())
        self.send_now(self.core, self.bus)  # each AccRef out as it is made

    def run(self) -> None:
        """Heartbeats until the first JointState (the servos wait for it to enable), then
        every cycle to the last; a stop signal ends it."""
        self.serve(self.core, self.bus)
