"""The joint-servo process: `ServoCore` on two real buses.

Drive bus: ODrive CANSimple to its own axis. Control bus: AccRef (or TorqueRef) in, JointState and
NodeStatus out. Kernel filters pass only this joint's frames and the controller's
heartbeat. The runner owns the buses, the clock and the waiting (on the bus the core says
it awaits); what each frame means and when a cycle steps is the core's.
"""

from __future__ import annotations

from hil.runtime.lifecycle import Node, drain, is_fresh
from hil.runtime.spec import BenchSpec
from hil.servo.core import ServoCore, Stage
from hil.transport.bus import open_for, recv_frame

POLL_S = 0.05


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

    def _flush(self) -> None:
        self.flush(self.core, self.bus)

    def _poll(self) -> None:
        self.core.poll(self.clock.now())
        self._flush()

    def _feed(self, bus: str, msg) -> None:
        self.core.on_frame(bus, msg)

    def activate(self) -> None:
        """Wait for the controller's heartbeat, then bring the axis up."""
        core = self.core
        for stage, bus, poll_s in ((Stage.WAIT_CONTROLLER, self.core.control_bus, POLL_S),
                                   (Stage.BRINGUP, self.core.drive_bus, 0.01)):
            while not self.stop and core.stage is stage:
                msg = recv_frame(self.bus[bus], poll_s)
                if msg is not None:
                    self._feed(bus, msg)
                self._poll()
                self.status.beat(state=stage, cycle=0)

    def _wait_s(self) -> float:
        wake = self.core.next_wakeup()
        return POLL_S if wake is None else min(POLL_S, max(0.0, wake - self.clock.now()))

    def run(self) -> None:
        """Until the last cycle; a stop signal (SIGTERM, Ctrl-C) makes a controlled stop, a
        second one an immediate one."""
        core, lockstep = self.core, self.spec.lockstep
        on, ctl = core.drive_bus, core.control_bus
        drive, control = self.bus[on], self.bus[ctl]
        while not core.done:
            if self.stop:
                if self.stop.count > 1:
                    break
                core.begin_stop(self.clock.now())
            waiting = core.awaiting()
            if waiting == on:  # the encoder sample
                msg = recv_frame(drive, self._wait_s())
                if msg is not None:
                    self._feed(on, msg)
                    if not lockstep and core.enc:
                        if not is_fresh(msg, core.p.T):  # a stall held us up: take the backlog
                            drain(drive, lambda m: self._feed(on, m))
                        # AccRef(k) cannot precede our JointState(k): none is queued behind (k-1)'s
                        drain(control, lambda m: self._feed(ctl, m), until=core.ref_in)
            elif waiting == ctl:  # lockstep: the reference of k-1
                msg = recv_frame(control, self._wait_s())
                if msg is not None:
                    self._feed(ctl, msg)
            self._poll()
            if self.status.due():
                self.status.beat(**core.status())
        self.status.beat(force=True, **core.status())

    def deactivate(self) -> None:
        """Torque off and the axis idle, on every exit path where the bus still works."""
        try:
            self.core.shutdown()
            self._flush()
        except Exception:
            pass
