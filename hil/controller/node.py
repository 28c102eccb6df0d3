"""The controller process: JointState of every joint in, AccRef per joint and the
monitoring frame out, on the control bus.

Lockstep: cycle k runs when JointState(k) of every joint is in (matched by counter).
Realtime: it runs when they are all in, or `0.5 T` after the first one arrived, with
the freshest state of the late joints; each late joint counts as a stale input.
"""

from __future__ import annotations

import numpy as np

from hil import config as config_mod
from hil.runtime.spec import BenchSpec
from hil.protocol.codec import NODE_CONTROLLER
from hil.controller.law import Controller, ControllerInputs, ControllerState
from hil.errors import DecodeError
from hil.kinematics import Kinematics, load_model
from hil.runtime.lifecycle import Node, drain, is_fresh

ROLE_CONTROLLER = 1
STATE_ACTIVE = 1


class ControllerNode(Node):
    name = "controller"

    def __init__(self, spec: BenchSpec, **kw):
        super().__init__(**kw)
        self.spec, self.cfg = spec, spec.cfg
        self.n = spec.cfg.n_joints
        self.stale = 0
        self.corrupt = 0
        self.singular = False
        self.hb_counter = 0

    def configure(self) -> None:
        cfg, cc = self.cfg, self.spec.control
        model = load_model(config_mod.urdf_path(cfg), [j.name for j in cfg.joints])
        self.ctl = Controller(cfg, Kinematics(model, cfg.robot.tool_frame))  # offline IK happens here
        self.s = ControllerState()
        self.js_ids = {cc.message(f"JointState_J{j}").frame_id: j for j in range(self.n)}
        self.bus = self.spec.open("control", list(self.js_ids))
        self._buses.append(self.bus)
        self.q = np.zeros(self.n)
        self.qd = np.zeros(self.n)
        # per joint, as plain ints (checked on every frame, where numpy scalars cost more)
        self.counter = [-1] * self.n  # 8-bit counter of the freshest JointState
        self.kj = [-1] * self.n  # its full cycle

    def _heartbeat(self, cycle: int) -> None:
        self.hb_counter += 1
        self.bus.send(self.spec.control.node_status(NODE_CONTROLLER, ROLE_CONTROLLER, STATE_ACTIVE,
                                                    cycle, 0, self.stale, self.hb_counter))

    def _on_frame(self, msg) -> None:
        j = self.js_ids.get(msg.arbitration_id)
        if j is None:
            return
        try:
            _, sig = self.spec.control.decode(msg.arbitration_id, msg.data)
        except DecodeError:
            self.corrupt += 1  # counted, never applied
            return
        c = int(sig["Counter"])
        # the servo's cycle, unwrapped from the 8-bit counter (its frames only move forward)
        self.kj[j] = c if self.kj[j] < 0 else self.kj[j] + ((c - self.kj[j]) & 0xFF)
        self.q[j], self.qd[j], self.counter[j] = sig["Q"], sig["Qd"], c

    def activate(self) -> None:
        """Heartbeat until the first JointState arrives: the servos wait for it to enable."""
        t_hb = -1.0
        while not self.stop:
            now = self.clock.now()
            if now - t_hb >= 0.01:
                t_hb = now
                self._heartbeat(0)
            msg = self.bus.recv(timeout=0.005)
            if msg is not None and msg.arbitration_id in self.js_ids:
                self._on_frame(msg)
                return
            self.status.beat(state="waiting", cycle=0)

    def _gather_lockstep(self, k: int) -> int:
        want = k & 0xFF
        left = self.cfg.runtime.lockstep_timeout_s
        while not self.stop and any(c != want for c in self.counter):
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                left -= 0.05
                if left <= 0:
                    late = [j for j in range(self.n) if self.counter[j] != want]
                    raise self.fault(f"no JointState({k}) from joints {late} (lockstep timeout)")
                continue
            self._on_frame(msg)
        return k

    def _gather_realtime(self, done: int) -> int:
        """The newest cycle any servo has reported (skipping a backlog), once every joint has
        reported it or T/2 after it arrived; late joints count as stale and keep their last state."""
        deadline = self.clock.now() + 0.5
        while not self.stop and max(self.kj) <= done:
            left = deadline - self.clock.now()
            if left <= 0:
                raise self.fault("JointState frames stopped arriving")
            msg = self.bus.recv(timeout=min(left, 0.05))
            if msg is not None:
                self._on_frame(msg)
                if not is_fresh(msg, self.cfg.period_s):  # we are late: skip to the newest
                    drain(self.bus, self._on_frame)
        k = max(self.kj)
        cutoff = self.clock.now() + 0.5 * self.cfg.period_s
        while not self.stop and min(self.kj) < k:
            left = cutoff - self.clock.now()
            if left <= 0:
                break
            msg = self.bus.recv(timeout=left)
            if msg is not None:
                self._on_frame(msg)
        self.stale += sum(kj < k for kj in self.kj)
        return k

    def run(self) -> None:
        cc = self.spec.control
        k = -1
        while k < self.cfg.cycles - 1 and not self.stop:
            k = self._gather_lockstep(k + 1) if self.spec.lockstep else self._gather_realtime(k)
            if self.stop:
                break
            self.cycle = k
            # the command of the plant's cycle k: realtime skips never shift the trajectory
            self.s, out = self.ctl.step(ControllerState(k, self.s.singular_events),
                                        ControllerInputs(self.q.copy(), self.qd.copy()))
            c = k & 0xFF
            for j in range(self.n):
                # AccRef_j answers JointState_j: it carries that frame's counter, so each servo
                # matches its own cycle even when the drives' cycles are offset (real drives).
                # A joint not heard from yet gets none (realtime start-up): nothing to answer.
                if self.counter[j] >= 0:
                    self.bus.send(cc.acc_ref(j, float(out.acc_ref[j]), self.counter[j]))
            if out.q_cmd is not None:
                for m in cc.grouped("MonitorJoint", c, QCmd=out.q_cmd, QdCmd=out.qd_cmd):
                    self.bus.send(m)
            if out.x_cmd is not None:
                x, xd = out.x_cmd, out.xd_cmd
                self.bus.send(cc.encode("MonitorTask", {
                    "XCmd": x[0], "YCmd": x[1], "ZCmd": x[2], "XdCmd": xd[0], "YdCmd": xd[1],
                    "ZdCmd": xd[2], "Damping": out.damping, "Singular": int(out.singular)}, c))
            if out.singular != self.singular:
                self.singular = out.singular
                self.status.event("singularity" if out.singular else "singularity_cleared", cycle=k,
                                  damping=round(out.damping, 5))
            if k % 10 == 0:
                self._heartbeat(k)
            self.status.beat(state="run", cycle=k + 1, stale=self.stale, corrupt=self.corrupt)
        self.cycle = self.cfg.cycles
        self.status.beat(force=True, state="done", cycle=self.cycle, stale=self.stale, corrupt=self.corrupt)
