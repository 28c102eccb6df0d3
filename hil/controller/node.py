"""The controller process: `ControllerCore` on the control buses. The runner owns the buses,
the clock and the waiting; what each frame means and when a cycle steps is the core's."""

from __future__ import annotations

from hil.controller.core import ControllerCore
from hil.runtime.lifecycle import BusGroup, Node, is_fresh
from hil.runtime.spec import BenchSpec
from hil.transport.bus import open_for

POLL_S = 0.01  # a stop signal is seen within this


class ControllerNode(Node):
    name = "controller"

    def __init__(self, spec: BenchSpec, **kw):
        super().__init__(**kw)
        self.spec = spec

    def configure(self) -> None:
        self.core = self.with_faults(ControllerCore(self.spec), self.spec)
        self.bus = {name: open_for(self.spec.buses[name], ids) for name, ids in self.core.subscriptions.items()}
        self._buses += list(self.bus.values())
        self.rx = BusGroup(self.bus)
        self.send_now(self.core, self.bus)  # each AccRef out as it is made

    def _poll(self) -> None:
        self.core.poll(self.clock.now())
        self.flush(self.core, self.bus)

    def _recv(self, limit: float):
        """(bus, frame) of the next JointState on any control bus, or None by the core's wakeup."""
        wake = self.core.next_wakeup()
        left = limit if wake is None else min(limit, max(0.0, wake - self.clock.now()))
        return self.rx.recv(left)

    def activate(self) -> None:
        """Heartbeat until the first JointState arrives: the servos wait for it to enable."""
        core = self.core
        while not self.stop and not core.started:
            self._poll()
            got = self._recv(0.005)
            if got is not None:
                core.on_frame(*got)
            self.status.beat(state="waiting", cycle=0)

    def run(self) -> None:
        core = self.core
        while not self.stop and not core.done:
            self._poll()
            if core.done:
                break
            got = self._recv(POLL_S)
            if got is not None:
                core.on_frame(*got)
                if not self.spec.lockstep and not is_fresh(got[1], core.T):  # we are late: skip to the newest
                    self.rx.drain(core.on_frame)
            if self.status.due():  # built only when due: after a cycle's last JointState, the step is next
                self.status.beat(**core.status())
        self.status.beat(force=True, **core.status())
