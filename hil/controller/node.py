"""The controller process: `ControllerCore` on the control bus. The runner owns the bus,
the clock and the waiting; every decision is the core's."""

from __future__ import annotations

from hil.controller.core import ControllerCore
from hil.runtime.lifecycle import Node, drain, is_fresh
from hil.runtime.faults import FaultPlan
from hil.runtime.spec import BenchSpec

POLL_S = 0.01  # a stop signal is seen within this


class ControllerNode(Node):
    name = "controller"

    def __init__(self, spec: BenchSpec, **kw):
        super().__init__(**kw)
        self.spec = spec

    def configure(self) -> None:
        self.core = ControllerCore(self.spec)
        self.plan = FaultPlan(self.spec, self.name)
        self.plan.gate_inbox(self.core, self.clock.now)
        self.bus = self.spec.open("control", self.core.subscriptions["control"])
        self._buses.append(self.bus)
        self.send_now(self.core, {"control": self.bus}, self.plan)  # each AccRef out as it is made

    def _poll(self) -> None:
        self.core.poll(self.clock.now())
        self.flush(self.core, {"control": self.bus}, self.plan)

    def _recv(self, limit: float):
        wake = self.core.next_wakeup()
        left = limit if wake is None else min(limit, max(0.0, wake - self.clock.now()))
        return self.bus.recv(timeout=left)

    def activate(self) -> None:
        """Heartbeat until the first JointState arrives: the servos wait for it to enable."""
        core = self.core
        while not self.stop and not core.started:
            self._poll()
            msg = self._recv(0.005)
            if msg is not None:
                core.on_frame("control", msg)
            self.status.beat(state="waiting", cycle=0)

    def run(self) -> None:
        core = self.core
        while not self.stop and not core.done:
            self._poll()
            if core.done:
                break
            msg = self._recv(POLL_S)
            if msg is not None:
                core.on_frame("control", msg)
                if not self.spec.lockstep and not is_fresh(msg, core.T):  # we are late: skip to the newest
                    drain(self.bus, lambda m: core.on_frame("control", m))
            if self.status.due():  # built only when due: after a cycle's last JointState, the step is next
                self.status.beat(**core.status())
        self.status.beat(force=True, **core.status())
