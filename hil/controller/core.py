"""The controller on the control buses, sans I/O: JointState of every joint in, AccRef per
joint (TorqueRef under a torque law) on that joint's control bus, the monitoring frame (on
`control`) and its heartbeat (on every control bus) out.

- Until the first JointState arrives it heartbeats (NodeStatus) every 10 ms: the servos
  wait for that to bring their axes up.
- Lockstep: cycle k runs when JointState(k) of every joint is in (matched by counter).
- Realtime: it runs on the newest cycle any servo has reported, once every joint has
  reported it or `T/2` after the first did, with the freshest state of the late joints;
  each late joint counts as a stale input.
- AccRef_j carries the counter of the JointState_j it answers, so each servo matches its
  own cycle even when real drives' cycles are offset; a joint not heard from yet gets none,
  and a late joint none again for a JointState already answered (its servo, a cycle on,
  would discard it).
- Realtime, what it does not send is declared (`NotSent`): the cycles it skipped for a newer
  one (no monitoring frame), and each joint's JointStates a newer one overtook (no AccRef),
  so that `hil inspect` counts no loss for them.

A runner feeds `on_frame`, calls `poll(now)` after each frame and at `next_wakeup()`, and
sends what `take()` gives.
"""

from __future__ import annotations

import numpy as np

from hil.config import TORQUE_LAWS
from hil.controller.law import Controller, ControllerInputs, ControllerState
from hil.errors import DecodeError, NodeFault
from hil.kinematics import Kinematics
from hil.logfile.events import Event, NotSentBook, Resynced, Singularity, SingularityCleared
from hil.protocol.codec import GROUPED, NODE_CONTROLLER, NodeRole, NodeState
from hil.protocol.counters import STATUS_PERIOD_S, ahead, behind, counter, status_due
from hil.protocol.frame import Frame
from hil.runtime.contract import Take, Wait, fresh
from hil.runtime.outbox import Outbox
from hil.runtime.spec import BenchSpec

STALL_S = 0.5  # realtime: no new JointState this long is a fault


class ControllerCore(Outbox):
    name = "controller"

    def __init__(self, spec: BenchSpec):
        self.spec, self.cfg = spec, spec.cfg
        cfg, cc = self.cfg, spec.control
        self.cc = cc
        self.n = cfg.n_joints
        self.law = Controller(cfg, Kinematics(spec.robot, cfg.robot.tool_frame))  # offline IK happens here
        self.s = ControllerState()
        self.js_ids = {cc.message(f"JointState_J{j}").frame_id: j for j in range(self.n)}
        self.bus_of = [spec.control_bus(j) for j in range(self.n)]  # each joint's control bus
        self.buses = spec.control_buses
        self.subscriptions = {b: [i for i, j in self.js_ids.items() if self.bus_of[j] == b] for b in self.buses}
        self.lockstep = spec.lockstep
        self.T = cfg.period_s
        self.q = np.zeros(self.n)
        self.qd = np.zeros(self.n)
        # per joint, as plain ints (checked on every frame, where numpy scalars cost more)
        self.counter = [-1] * self.n  # 8-bit counter of the freshest JointState
        self.kj = [-1] * self.n  # its full cycle, unwrapped
        self.answered = [-1] * self.n  # the cycle of the JointState each joint's last AccRef answered
        ref_message = "TorqueRef" if cfg.control.law in TORQUE_LAWS else "AccRef"  # as the servos take it
        self.ref_names = [f"{ref_message}_J{j}" for j in range(self.n)]
        groups = -(-self.n // GROUPED["MonitorJoint"])
        self.monitor_joint_names = [f"MonitorJoint_G{g}" for g in range(groups)]
        self.not_sent = NotSentBook()  # realtime: what it skipped for newer cycles
        self.k = -1  # the last cycle computed
        self.started = False  # a JointState has arrived: the run is on
        self.stopped = False  # a stop signal: the run ends at once (each servo holds on its own)
        self.t_rx = 0.0  # receive time of the last JointState (the runner's clock)
        self.rx_new = False  # one arrived since the last poll
        self._rx = tuple(self.buses)
        self._take_all = Wait(take=tuple(Take(b) for b in self.buses))
        self.t_hb = -float("inf")
        self.t_wait: float | None = None
        self.cutoff: float | None = None  # realtime: the gathering of cycle `target` ends then
        self.target = -1
        self.stale = self.corrupt = self.missed = 0
        self.singular = False
        self.hb_counter = 0
        self.last = self.cfg.cycles - 1  # the run's last cycle
        Outbox.__init__(self)
        self.events: list[Event] = []

    @property
    def done(self) -> bool:
        return self.stopped or self.k >= self.last

    def begin_stop(self, now: float) -> None:
        self.stopped = True
        self.events += self.not_sent.take()

    def wait(self, now: float) -> Wait:
        """How the runner waits before the next poll: for the next JointState on any control
        bus, by the next wakeup; in realtime, when the one just in came late (we are late),
        first every one queued, so the cycle runs on the newest."""
        if self.rx_new and not self.lockstep and not fresh(self.t_rx, now, self.T):
            return self._take_all
        return Wait(self._rx, self.next_wakeup())

    def _heartbeat(self, cycle: int) -> None:
        self.hb_counter += 1
        for bus in self.buses:  # the servos on each wait for it
            self.emit(bus, self.cc.node_status(NODE_CONTROLLER, NodeRole.CONTROLLER, NodeState.RUN,
                                               cycle, 0, self.stale, self.hb_counter))

    def on_frame(self, bus: str, msg: Frame) -> None:
        j = self.js_ids.get(msg.arbitration_id)
        if j is None:
            return
        try:
            _, sig = self.cc.decode(msg.arbitration_id, msg.data)
        except DecodeError:
            self.corrupt += 1  # counted, never applied
            return
        c = int(sig["Counter"])
        # the servo's cycle, unwrapped from the 8-bit counter; its frames only move forward
        # (lost ones leave gaps), so one from behind is an old copy and is not applied
        if self.kj[j] >= 0 and behind(c, self.kj[j]):
            return
        self.kj[j] = c if self.kj[j] < 0 else self.kj[j] + ahead(c, self.kj[j])
        self.q[j], self.qd[j], self.counter[j] = sig["Q"], sig["Qd"], c
        self.started = self.rx_new = True
        self.t_rx = msg.timestamp

    def next_wakeup(self) -> float | None:
        if self.done:
            return None
        if not self.started:
            return self.t_hb + STATUS_PERIOD_S
        if self.cutoff is not None:
            return self.cutoff
        if self.t_wait is None:
            return None
        return self.t_wait + (self.cfg.runtime.lockstep_timeout_s if self.lockstep else STALL_S)

    def poll(self, now: float) -> None:
        """Act on what has come in. Call it after every frame, and at `next_wakeup()`."""
        self.rx_new = False
        if self.done:
            return
        if not self.started:
            if now >= self.t_hb + STATUS_PERIOD_S:
                self.t_hb = now
                self._heartbeat(0)
            return
        if self.t_wait is None:
            self.t_wait = now
        if self.lockstep:
            k = self.kj[0]
            if k > self.k and all(kj == k for kj in self.kj):  # every joint reported cycle k
                if k > self.k + 1:  # cycles this controller never heard (off the bus, frames lost)
                    self.missed += k - self.k - 1
                    self.events.append(Resynced(k, k - self.k - 1))
                self._step(k, now)
            elif now >= self.t_wait + self.cfg.runtime.lockstep_timeout_s:
                want = self.k + 1
                late = [j for j in range(self.n) if self.kj[j] != want]
                raise NodeFault(self.name, self.k + 1, f"no JointState({self.k + 1}) from joints {late} "
                                "(lockstep timeout)")
            return
        if self.cutoff is None:
            if max(self.kj) > self.k:  # a new cycle: gather it for at most T/2
                self.target, self.cutoff = max(self.kj), now + 0.5 * self.T
            elif now >= self.t_wait + STALL_S:
                raise NodeFault(self.name, self.k, "JointState frames stopped arriving")
        if self.cutoff is not None and (min(self.kj) >= self.target or now >= self.cutoff):
            self.stale += sum(kj < self.target for kj in self.kj)
            self.cutoff = None
            self._step(self.target, now)

    def _step(self, k: int, now: float) -> None:
        cc = self.cc
        skipped = k - self.k - 1 if not self.lockstep and self.k >= 0 else 0  # realtime: newer cycles first
        self.k, self.t_wait = k, now
        # the command of the plant's cycle k: realtime skips never shift the trajectory
        self.s, out = self.law.step(ControllerState(k, self.s.singular_events),
                                    ControllerInputs(self.q.copy(), self.qd.copy()))
        c = counter(k)
        ref, make = (out.acc_ref, cc.acc_ref) if out.tau_ref is None else (out.tau_ref, cc.torque_ref)
        for j, kj in enumerate(self.kj):
            if kj > self.answered[j]:
                if not self.lockstep and 0 <= self.answered[j] < kj - 1:  # overtaken: never answered
                    self.not_sent.add(self.ref_names[j], self.answered[j] + 1, kj - self.answered[j] - 1)
                self.answered[j] = kj
                self.emit(self.bus_of[j], make(j, float(ref[j]), self.counter[j]))
        if out.q_cmd is not None:
            for m in cc.grouped("MonitorJoint", c, QCmd=out.q_cmd, QdCmd=out.qd_cmd):
                self.emit("control", m)
            if skipped > 0:
                for name in self.monitor_joint_names:
                    self.not_sent.add(name, k - skipped, skipped)
        if out.x_cmd is not None:
            if skipped > 0:
                self.not_sent.add("MonitorTask", k - skipped, skipped)
            x, xd = out.x_cmd, out.xd_cmd
            self.emit("control", cc.encode("MonitorTask", {
                "XCmd": x[0], "YCmd": x[1], "ZCmd": x[2], "XdCmd": xd[0], "YdCmd": xd[1],
                "ZdCmd": xd[2], "Damping": out.damping, "Singular": int(out.singular)}, c))
        if out.singular != self.singular:
            self.singular = out.singular
            self.events.append((Singularity if out.singular else SingularityCleared)(k, round(out.damping, 5)))
        if status_due(k):
            self._heartbeat(k)
        self.events += self.not_sent.take() if self.done else self.not_sent.due(k)

    def status(self) -> dict:
        return {"state": "done" if self.done else ("run" if self.started else "waiting"),
                "cycle": self.k + 1 if self.k < self.last else self.cfg.cycles, "stale": self.stale,
                "corrupt": self.corrupt, "missed": self.missed}
