"""The emulator process: the plant and its ODrive axes on the drive bus, ground truth on
the control bus (sim-only IDs). It owns the bench's clock: one cycle per period T.

Lockstep: sample k is sent when every enabled axis has answered cycle k-1 with its torque.
Realtime: samples go out on absolute deadlines t0 + k T; the plant integrates from mid-period
on, once the torques of the cycle are in (or at the latest `late_margin` before the next
deadline, holding the previous setpoint of an axis that is late, as an ODrive does), so each
sample is ready and sent on time.
"""

from __future__ import annotations

import time

import numpy as np

from hil import config as config_mod
from hil.runtime.spec import BenchSpec
from hil.protocol.codec import NODE_RECORDER
from hil.emulator.plant import Axis, Plant, Sample
from hil.kinematics import load_model
from hil.runtime.realtime import EMULATOR_BETWEEN_SAMPLES, fifo_priority, set_fifo_priority
from hil.runtime.lifecycle import Node, drain, wait_for

DRIVE_COMMANDS = ("Set_Axis_State", "Set_Controller_Mode", "Set_Input_Torque", "Estop", "Clear_Errors")
RECORDER_WINDOW = 400  # lockstep: cycles the emulator may run ahead of the recorder


class EmulatorNode(Node):
    name = "emulator"

    def __init__(self, spec: BenchSpec, free_run: bool = False, **kw):
        super().__init__(**kw)
        self.spec = spec
        self.cfg = spec.cfg
        self.free_run = free_run  # behave like real drives: stream even if nobody arms the axes

    def configure(self) -> None:
        cfg, dc = self.cfg, self.spec.drive
        model = load_model(config_mod.urdf_path(cfg), [j.name for j in cfg.joints])
        q0 = self._start_q()
        self.plant = Plant(cfg, model, q0)
        self.axes = [Axis(j.node_id) for j in cfg.joints]
        self.by_node = {a.node_id: a for a in self.axes}
        ids = [dc.message(f"Axis{j.node_id}_{c}").frame_id for j in cfg.joints for c in DRIVE_COMMANDS]
        self.drive_bus = self.spec.open("drive", ids)
        rec_id = self.spec.control.message(f"NodeStatus_{NODE_RECORDER}").frame_id
        self.control_bus = self.spec.open("control", [rec_id])
        self._buses += [self.drive_bus, self.control_bus]
        self.recorder_cycle: int | None = None
        self.hb_cycles = max(1, round(cfg.emulator.heartbeat_period_s / cfg.period_s))
        self.late = 0
        self.counter = 0

    def _start_q(self) -> np.ndarray:
        tr = self.cfg.trajectory
        return np.asarray(tr.points[0] if tr.kind == "joint_ptp" else tr.start_q, dtype=float)

    # ------------------------------------------------------------ frames in/out
    def _on_drive(self, msg) -> None:
        lay = self.spec.drive.lookup(msg.arbitration_id)
        if lay is None or lay.base not in DRIVE_COMMANDS:
            return
        try:
            _, sig = self.spec.drive.decode(msg.arbitration_id, msg.data)
        except Exception:
            return  # a malformed command is ignored, as a drive would
        axis = self.by_node[lay.index]
        if axis.handle(lay.base, sig):
            self._heartbeat(axis)
            self.status.event("axis_state", axis=axis.node_id, state=axis.state, error=axis.error)

    def _on_control(self, msg) -> None:
        try:
            _, sig = self.spec.control.decode(msg.arbitration_id, msg.data)
        except Exception:
            return
        self.recorder_cycle = int(sig["Cycle"])

    def _heartbeat(self, axis: Axis) -> None:
        self.drive_bus.send(self.spec.drive.heartbeat(axis.node_id, axis.error, axis.state))

    def _send_sample(self, k: int) -> Sample:
        """The drive side of sample k: what the servos wait for, sent first and alone."""
        s = self.plant.sample()
        dc = self.spec.drive
        for j, axis in enumerate(self.axes):
            self.drive_bus.send(dc.encoder_estimates(axis.node_id, float(s.pos_rev[j]), float(s.vel_rev_s[j])))
        if k % self.hb_cycles == 0:
            for a in self.axes:
                self._heartbeat(a)
        return s

    def _send_truth(self, k: int, s: Sample, applied: int) -> None:
        """Sim-only ground truth of sample k and the axes that applied torque over period k.
        Sent after the next sample, off the loop's critical path (in realtime at its mid-period,
        once the servos, who need the CPUs first, are done)."""
        cc = self.spec.control
        c = k & 0xFF
        for m in cc.grouped("SimTruth", c, QTrue=s.q, QdTrue=s.q_dot, TauDis=s.tau_dis):
            self.control_bus.send(m)
        self.control_bus.send(cc.encode("SimTick", {"Cycle": k, "Applied": applied}, c))

    # ---------------------------------------------------------------- phases
    def activate(self) -> None:
        """Brakes on until every axis is in closed-loop torque control. With `free_run` (standing
        in for real drives, realtime), it starts streaming after `emulator.start_timeout_s`
        anyway, with the joints of unarmed axes held by their brakes (a dry run)."""
        t_hb = 0.0
        t0 = self.clock.now()
        deadline = t0 + self.cfg.runtime.lockstep_timeout_s * 10
        while not self.stop and not all(a.torque_enabled for a in self.axes):
            now = self.clock.now()
            if self.free_run and not self.spec.lockstep and now - t0 > self.cfg.emulator.start_timeout_s:
                off = [a.node_id for a in self.axes if not a.torque_enabled]
                self.status.event("streaming_unarmed", axes=off)
                break
            if now > deadline:
                off = [a.node_id for a in self.axes if not a.torque_enabled]
                raise self.fault(f"axes {off} were never put into closed-loop torque control")
            t_hb = self._serve_idle(now, t_hb, 0.005)
            self.status.beat(state="bringup", cycle=0)

    def _serve_idle(self, now: float, t_hb: float, poll_s: float) -> float:
        """Outside the cycles: heartbeats on the wall clock, and the drives' commands served."""
        if now - t_hb >= self.cfg.emulator.heartbeat_period_s:
            t_hb = now
            for a in self.axes:
                self._heartbeat(a)
        msg = self.drive_bus.recv(timeout=poll_s)
        if msg is not None:
            self._on_drive(msg)
        return t_hb

    def _collect_lockstep(self) -> None:
        need = [a for a in self.axes if a.torque_enabled]
        timeout = self.cfg.runtime.lockstep_timeout_s
        while not self.stop and not all(a.torque_seen for a in need):
            msg = self.drive_bus.recv(timeout=min(timeout, 0.05))
            if msg is None:
                timeout -= 0.05
                if timeout <= 0:
                    missing = [a.node_id for a in need if not a.torque_seen]
                    raise self.fault(f"no torque from axes {missing} (lockstep timeout)")
                continue
            self._on_drive(msg)
            need = [a for a in self.axes if a.torque_enabled]

    def _backpressure(self, k: int) -> None:
        if k % 50:
            return
        drain(self.control_bus, self._on_control)
        if self.recorder_cycle is None:
            return
        while not self.stop and k - self.recorder_cycle > RECORDER_WINDOW:
            m = wait_for(self.control_bus, lambda _m: True, self.cfg.runtime.lockstep_timeout_s, self.stop)
            if m is None:
                raise self.fault(f"recorder stalled at cycle {self.recorder_cycle}")
            self._on_control(m)

    def _step_plant(self) -> int:
        """One period with the axes' setpoints; returns the mask of the axes that applied torque."""
        enabled = [a.torque_enabled for a in self.axes]
        self.plant.step(np.array([a.input_torque for a in self.axes]), np.array(enabled))
        return sum(1 << j for j, on in enumerate(enabled) if on) & 0xFF

    def run(self) -> None:
        cfg, T = self.cfg, self.cfg.period_s
        n = cfg.cycles
        busy = cfg.runtime.busy_wait_s
        late_margin = 0.25 * T
        t0 = self.clock.now() + 0.002
        self.skipped = 0
        # --rt: urgent (SCHED_FIFO 80) only from the sleep before a sample until it is sent
        urgent = fifo_priority() if not self.spec.lockstep else None
        calm = min(EMULATOR_BETWEEN_SAMPLES, urgent) if urgent else None
        self.status.event("schedule", t0_wall_ns=time.time_ns() + 2_000_000, period_s=T)
        k = 0
        truth = None  # ground truth of the last period, sent after the next sample
        while k < n and not self.stop:
            self.cycle = k
            if self.spec.lockstep:
                self._backpressure(k)
            else:
                due = min(int((self.clock.now() - t0) / T), n)
                if due > k:
                    # more than a period late (the machine stalled us): the robot kept moving,
                    # so integrate the missed periods with the held setpoints, but send no
                    # stale samples; the schedule stays on its absolute deadlines. The log
                    # says which cycles were never sampled.
                    self.status.event("skipped", cycle=k, count=due - k)
                    for _ in range(due - k):
                        self._step_plant()
                    self.skipped += due - k
                    k = due
                if k >= n:
                    break
                self.cycle = k
                if urgent:
                    set_fifo_priority(urgent)
                self.clock.sleep_until(t0 + k * T, busy)
            for a in self.axes:
                a.torque_seen = False
            sample = self._send_sample(k)
            if calm:
                set_fifo_priority(calm)
            if self.spec.lockstep:
                if truth is not None:
                    self._send_truth(*truth)
                self._collect_lockstep()
            else:
                # torque(k) acts over the whole period whenever it arrives, so sleep on the
                # timer to mid-period and take what came, instead of being woken by each
                # torque frame: a frame that wakes a sleeping reader costs its sender (the
                # servo) 20-50 us on a VM, a timer wake-up costs nobody else anything
                self.clock.sleep_until(t0 + (k + 0.5) * T)
                if truth is not None:
                    self._send_truth(*truth)
                drain(self.drive_bus, self._on_drive)
                cutoff = t0 + (k + 1) * T - late_margin
                while not all(a.torque_seen for a in self.axes if a.torque_enabled):
                    left = cutoff - self.clock.now()
                    if left <= 0:
                        self.late += 1
                        break
                    msg = self.drive_bus.recv(timeout=left)
                    if msg is not None:
                        self._on_drive(msg)
            truth = (k, sample, self._step_plant())
            self.status.beat(state="run", cycle=k + 1, misses=self.late + self.skipped)
            k += 1
        if truth is not None:
            self._send_truth(*truth)
        self.cycle = n
        self.status.beat(force=True, state="done", cycle=n, misses=self.late + self.skipped)
        self.status.event("done", cycle=n, late=self.late, skipped=self.skipped)
        # keep serving the drives (heartbeats, Set_Axis_State IDLE) until told to stop
        t_hb = 0.0
        while not self.stop:
            t_hb = self._serve_idle(self.clock.now(), t_hb, 0.01)
            self.status.beat(state="done", cycle=n, misses=self.late)
