"""The joint-servo process: the thin I/O loop around `servo_step`.

Drive bus: ODrive CANSimple to its own axis (bring-up, torque, idle at stop).
Control bus: AccRef in, JointState and NodeStatus out. Kernel filters pass only this
joint's frames and the controller's heartbeat.

On encoder frame k it uses AccRef(k-1): in lockstep it waits for exactly that frame
(matched by counter; a timeout is a fault); in realtime it takes the freshest one and
counts a stale input when it is not k-1's.
"""

from __future__ import annotations

from firmware_sim.odrive import SHUTDOWN_COMMANDS, Bringup, Heartbeat, Phase
from firmware_sim.servo import (ServoInputs, ServoParams, ServoState, joint_from_encoder, motor_torque,
                                servo_skip, servo_step)
from hil.runtime.spec import BenchSpec
from hil.protocol.codec import NODE_CONTROLLER, servo_node
from hil.errors import DecodeError
from hil.runtime.lifecycle import Node, drain, is_fresh, wait_for

ROLE_SERVO = 2
STATE_RUN, STATE_HOLD, STATE_FAULT = 1, 2, 3


class ServoNode(Node):
    def __init__(self, spec: BenchSpec, joint: int, **kw):
        self.name = f"servo{joint}"
        super().__init__(**kw)
        self.spec, self.j = spec, joint
        jc = spec.cfg.joints[joint]
        self.jc = jc
        sc = spec.cfg.servo
        self.p = ServoParams(jc.J_n, jc.K_tn, jc.g, spec.cfg.period_s, jc.tau_max, jc.gear_ratio,
                             jc.direction, sc.stale_cycles, sc.hold_K1, sc.hold_K2, spec.dob)
        self.s = ServoState()
        self.bringup = Bringup()
        self.hb: Heartbeat | None = None
        self.acc_ref: tuple[int, float, bool, float] | None = None  # (counter, value, hold, rx time)
        self.t_enc_prev = 0.0  # receive time of the previous encoder frame (kernel timestamp)
        self.loop_lat: list[float] = []  # encoder(k) -> AccRef(k), s, since the last status line
        self.controller_seen = False
        self.stale = 0
        self.late = 0  # realtime: encoder samples skipped because a newer one was queued
        self.corrupt = 0
        self.status_counter = 0

    def configure(self) -> None:
        dc, cc, node = self.spec.drive, self.spec.control, self.jc.node_id
        self.id_hb = dc.message(f"Axis{node}_Heartbeat").frame_id
        self.id_enc = dc.message(f"Axis{node}_Get_Encoder_Estimates").frame_id
        self.id_acc = cc.message(f"AccRef_J{self.j}").frame_id
        self.id_ctl = cc.message(f"NodeStatus_{NODE_CONTROLLER}").frame_id
        self.drive_bus = self.spec.open("drive", [self.id_hb, self.id_enc])
        self.control_bus = self.spec.open("control", [self.id_acc, self.id_ctl])
        self._buses += [self.drive_bus, self.control_bus]

    # ------------------------------------------------------------- frames in
    def _on_control(self, msg) -> None:
        try:
            lay, sig = self.spec.control.decode(msg.arbitration_id, msg.data)
        except DecodeError:
            self.corrupt += 1  # counted, never applied
            return
        if msg.arbitration_id == self.id_acc:
            self.acc_ref = (int(sig["Counter"]), float(sig["AccRef"]), bool(sig["Hold"]), msg.timestamp)
        elif msg.arbitration_id == self.id_ctl:
            self.controller_seen = True

    def _on_drive(self, msg) -> None:
        if msg.arbitration_id == self.id_hb:
            try:
                _, sig = self.spec.drive.decode(msg.arbitration_id, msg.data)
            except DecodeError:
                self.corrupt += 1
                return
            self.hb = Heartbeat(int(sig["Axis_Error"]), int(sig["Axis_State"]))

    def _send_drive(self, cmds: list[tuple]) -> None:
        dc, node = self.spec.drive, self.jc.node_id
        for name, *args in cmds:
            if name == "set_input_torque" and not self.bringup.torque_allowed and (
                    args[0] != 0.0 or self.bringup.phase is Phase.WAIT_HEARTBEAT):
                continue  # no torque to an axis not confirmed in closed loop; none at all if never armed
            self.drive_bus.send(getattr(dc, name)(node, *args))

    # ---------------------------------------------------------------- phases
    def activate(self) -> None:
        """Wait for the controller's heartbeat, then bring the axis up (closed loop, torque mode).
        With torque disabled (a dry run against real drives) the axis is never armed."""
        timeout = self.spec.cfg.servo.bringup_timeout_s
        if wait_for(self.control_bus, lambda m: m.arbitration_id == self.id_ctl, 10 * timeout + 30,
                    self.stop, on_other=self._on_control,
                    idle=lambda: self.status.beat(state="wait_controller", cycle=0)) is None:
            if self.stop:
                return
            raise self.fault("no heartbeat from the controller")
        self.controller_seen = True
        if not self.spec.torque_enabled:
            self.status.event("torque_disabled", axis=self.jc.node_id,
                              message="dry run: the axis stays idle and no torque is sent")
            return
        t_start = self.clock.now()
        while not self.stop and self.bringup.phase is not Phase.RUNNING:
            msg = self.drive_bus.recv(timeout=0.01)
            hb_before = self.hb
            if msg is not None:
                self._on_drive(msg)
            fresh = self.hb if self.hb is not hb_before else None
            self.bringup, cmds = self.bringup.step(fresh, self.clock.now(), timeout)
            self._send_drive(cmds)
            if self.bringup.phase is Phase.FAULT:
                raise self.fault(f"drive node {self.jc.node_id} not driven: {self.bringup.reason}")
            if self.bringup.phase is Phase.WAIT_HEARTBEAT and self.clock.now() - t_start > 10 * timeout:
                raise self.fault(f"no heartbeat from drive node {self.jc.node_id}")
            self.status.beat(state="bringup", cycle=0)
        self.status.event("axis_running", axis=self.jc.node_id)

    def _acc_ref_for(self, k: int) -> tuple[float | None, bool]:
        """AccRef(k-1): waited for in lockstep, freshest in realtime."""
        want = (k - 1) & 0xFF
        if self.spec.lockstep:
            if self.acc_ref is None or self.acc_ref[0] != want:
                got = wait_for(self.control_bus, lambda m: m.arbitration_id == self.id_acc
                               and self._accept_acc(m, want), self.spec.cfg.runtime.lockstep_timeout_s,
                               self.stop, on_other=self._on_control, idle=self._idle)
                if got is None and not self.stop:
                    raise self.fault(f"no AccRef for cycle {k - 1} (lockstep timeout)")
        else:  # AccRef(k) cannot come before our JointState(k): none can be queued behind (k-1)'s
            drain(self.control_bus, self._on_control, until=lambda: self.acc_ref is not None
                  and self.acc_ref[0] == want)
        if self.acc_ref is None or self.acc_ref[0] != want:
            self.stale += 1
            return None, False
        self.loop_lat.append(self.acc_ref[3] - self.t_enc_prev)  # the loop: sample k-1 -> AccRef(k-1)
        return self.acc_ref[1], self.acc_ref[2]

    def _freshest(self, enc, k: int):
        """Realtime: act on the newest encoder sample only. Older queued ones (a stall held us
        up) still advance the DOB and the cycle count, so counters stay aligned with samples."""
        if is_fresh(enc, self.p.T):
            return enc, k
        newer = []
        drain(self.drive_bus, lambda m: newer.append(m) if m.arbitration_id == self.id_enc else self._on_drive(m))
        for old in [enc, *newer][:-1]:
            try:
                _, sig = self.spec.drive.decode(old.arbitration_id, old.data)
            except DecodeError:
                self.corrupt += 1
            else:
                self.s = servo_skip(self.p, self.s, joint_from_encoder(self.p, sig["Pos_Estimate"],
                                                                       sig["Vel_Estimate"])[1])
            self.late += 1
            k += 1
        return (newer[-1] if newer else enc), k

    def _idle(self) -> None:
        self.status.beat(state="wait", cycle=self.cycle, stale=self.stale, corrupt=self.corrupt)

    def _accept_acc(self, msg, want: int) -> bool:
        self._on_control(msg)
        return self.acc_ref is not None and self.acc_ref[0] == want

    def run(self) -> None:
        cfg, cc = self.spec.cfg, self.spec.control
        n = cfg.cycles
        timeout = cfg.runtime.lockstep_timeout_s if self.spec.lockstep else cfg.servo.encoder_timeout_s
        k = 0
        while k < n and not self.stop:
            enc = wait_for(self.drive_bus, lambda m: m.arbitration_id == self.id_enc, timeout, self.stop,
                           on_other=self._on_drive, idle=self._idle)
            if enc is None:
                if self.stop:
                    break
                raise self.fault(f"encoder estimate of drive node {self.jc.node_id} missing")
            if not self.spec.lockstep:
                enc, k = self._freshest(enc, k)
            self.cycle = k
            try:
                _, sig = self.spec.drive.decode(enc.arbitration_id, enc.data)
            except DecodeError:
                self.corrupt += 1
                continue
            q, q_dot = joint_from_encoder(self.p, sig["Pos_Estimate"], sig["Vel_Estimate"])
            acc, hold = (None, False) if k == 0 else self._acc_ref_for(k)
            if k == 0:
                acc = 0.0
            self.s, out = servo_step(self.p, self.s, ServoInputs(q, q_dot, acc, hold))
            torque_ok = self.bringup.torque_allowed
            # JointState first: the controller's AccRef(k) is the loop's critical path, while
            # the torque has until the emulator's mid-period collection
            self.control_bus.send(cc.joint_state(
                self.j, k, Q=q, Qd=q_dot, TauDisHat=out.tau_dis_hat, Iq=out.i_q,
                DobActive=int(self.p.dob_enabled), Saturated=int(out.saturated),
                AccRefStale=int(out.acc_ref_stale and k > 0), Holding=int(out.holding),
                DriveFault=int(not torque_ok), EncoderLate=0))
            self._send_drive([("set_input_torque", motor_torque(self.p, out.tau_cmd))])
            if self.hb is not None and self.spec.torque_enabled:  # a dry run never arms the axis
                self.bringup, cmds = self.bringup.step(self.hb, self.clock.now(), cfg.servo.bringup_timeout_s)
                self._send_drive(cmds)
            if k % 10 == 0:
                self._node_status(STATE_HOLD if out.holding else STATE_RUN)
            self.t_enc_prev = enc.timestamp
            if self.status.due():
                lat = sorted(self.loop_lat) or [0.0]
                self.loop_lat.clear()
                self.status.beat(state="hold" if out.holding else "run", cycle=k + 1, stale=self.stale,
                                 late=self.late, corrupt=self.corrupt, lat_p50_ms=round(1e3 * lat[len(lat) // 2], 3),
                                 lat_max_ms=round(1e3 * lat[-1], 3))
            k += 1
        self.cycle = k
        self.status.beat(force=True, state="done", cycle=k, stale=self.stale, corrupt=self.corrupt)

    def _node_status(self, state: int) -> None:
        self.status_counter += 1
        self.control_bus.send(self.spec.control.node_status(
            servo_node(self.j), ROLE_SERVO, state, self.cycle, 0, self.stale, self.status_counter))

    def deactivate(self) -> None:
        """Torque off and the axis idle, on every exit path where the bus still works."""
        try:
            armed = self.bringup.phase is not Phase.WAIT_HEARTBEAT
            self._send_drive(SHUTDOWN_COMMANDS if armed else SHUTDOWN_COMMANDS[1:])  # IDLE is always safe
        except Exception:
            pass
