"""Joint j's servo on the buses, sans I/O: frames and time in, frames and events out.

The numerical firmware (`firmware_sim`: DOB, eq. (6)/(8), the ODrive bring-up) is wrapped
in what a servo does on CAN:

- wait for the controller's heartbeat, then bring the axis up (closed loop, torque mode);
  with torque disabled (a dry run against real drives) the axis is never armed;
- on encoder frame k, use the reference of cycle k-1: AccRef(k-1), or under a central
  torque law (`control.law` pd_gravity, computed_torque) TorqueRef(k-1), passed through
  (`firmware_sim.servo`). Lockstep: step only once that very reference is in (matched by
  counter). Realtime: act on the freshest encoder sample (older queued ones advance the
  DOB and the cycle count, `servo_skip`, and get no JointState: declared, `NotSent`), with
  whatever reference of k-1 is there, and count a stale input when it is missing;
- send JointState(k) first (the controller's AccRef(k) is the loop's critical path), then
  the torque, and NodeStatus every 10 cycles;
- a controlled stop (`begin_stop`, stop category 1): the axis holds where it is on its own
  DOB loop for `servo.stop_hold_s`, whatever the controller says, then goes IDLE; in
  realtime never longer than that past the last sample it acted on (the plant's cycles
  over, the emulator or the drive gone: there is nothing to hold on, and an armed axis fed
  nothing would trip its watchdog), though a sample still to act on is held on first;
- at any stop: zero torque and IDLE (`shutdown`, safe to call twice).

A runner feeds `on_frame` and calls `poll(now)`; `next_wakeup()` says when `poll` must run
even if no frame comes (bring-up and timeouts). Outputs accumulate in `frames` and
`events` until the runner takes them (`take`).
"""

from __future__ import annotations

from typing import NamedTuple

from firmware_sim.odrive import SHUTDOWN_COMMANDS, Bringup, DriveCommand, Heartbeat, Phase, SetInputTorque
from firmware_sim.servo import (ServoInputs, ServoParams, ServoState, joint_from_encoder, motor_torque,
                                servo_skip, servo_step)
from hil.config import TORQUE_LAWS
from hil.errors import DecodeError, NodeFault
from hil.logfile.events import AxisRunning, ControlledStop, Event, NotSentBook, TorqueDisabled
from hil.protocol.cansimple import command_frame
from hil.protocol.codec import NODE_CONTROLLER, NodeRole, NodeState, servo_node
from hil.protocol.counters import behind, counter, status_due
from hil.protocol.frame import Frame
from hil.runtime.contract import Take, Wait, fresh
from hil.runtime.outbox import Outbox
from hil.runtime.spec import BenchSpec


class Reference(NamedTuple):
    """The controller's latest reference to this joint: AccRef or TorqueRef."""

    counter: int  # the cycle it answers, mod 256
    value: float  # rad/s^2, or N m under a torque law
    hold: bool
    t: float  # receive time


class Stage:
    """The servo's stages, each its status line's `state`. Plain strings, not an Enum: in
    Python 3.11 an Enum member costs 0.2 us a lookup, and the servo looks at its stage
    several times a poll."""

    WAIT_CONTROLLER = "wait_controller"
    BRINGUP = "bringup"
    RUN = "run"
    DONE = "done"


class ServoCore(Outbox):
    def __init__(self, spec: BenchSpec, joint: int):
        self.spec, self.j = spec, joint
        self.name = f"servo{joint}"
        jc = self.jc = spec.cfg.joints[joint]
        sc = spec.cfg.servo
        law = spec.cfg.control.law
        self.p = ServoParams(jc.J_n, jc.K_tn, jc.g, spec.cfg.period_s, jc.tau_max, jc.gear_ratio,
                             jc.direction, sc.stale_cycles, sc.hold_K1, sc.hold_K2, dob_enabled=law != "pd",
                             torque_mode=law in TORQUE_LAWS)
        dc, cc, node = spec.drive, spec.control, jc.node_id
        self.dc, self.cc, self.node = dc, cc, node
        self.id_hb = dc.message(f"Axis{node}_Heartbeat").frame_id
        self.id_enc = dc.message(f"Axis{node}_Get_Encoder_Estimates").frame_id
        self.ref_message = "TorqueRef" if self.p.torque_mode else "AccRef"
        self.ref_signal = "TauRef" if self.p.torque_mode else "AccRef"
        self.id_ref = cc.message(f"{self.ref_message}_J{joint}").frame_id
        self.id_ctl = cc.message(f"NodeStatus_{NODE_CONTROLLER}").frame_id
        self.js_message = f"JointState_J{joint}"
        self.not_sent = NotSentBook()  # realtime: the JointStates of superseded samples
        # what the kernel (or the in-process engine) delivers to this node
        self.drive_bus, self.control_bus = spec.drive_bus(joint), spec.control_bus(joint)  # its buses
        self._on_drive, self._on_control = (self.drive_bus,), (self.control_bus,)
        self._take_refs = Wait(take=(Take(self.control_bus, self.ref_in),))
        self._take_late = Wait(take=(Take(self.drive_bus), *self._take_refs.take))
        self.subscriptions = {self.drive_bus: [self.id_hb, self.id_enc], self.control_bus: [self.id_ref, self.id_ctl]}
        self.lockstep = spec.lockstep
        self.n = spec.cfg.cycles
        self.bringup_timeout = sc.bringup_timeout_s
        self.stop_hold_s = sc.stop_hold_s
        self.stop_at: float | None = None  # a controlled stop ends then
        self.loss_timeout = spec.cfg.runtime.loss_timeout_s
        self.t_lost: float | None = None  # lockstep: since then (its sample) the awaited AccRef is due
        # a missing encoder estimate is a fault; in lockstep at half the lockstep timeout, so the
        # servo, nearest the lost sample, names it before the controller (missing JointState)
        # and the emulator (missing torque) time out on what follows from it
        self.input_timeout = spec.cfg.runtime.lockstep_timeout_s / 2 if self.lockstep else sc.encoder_timeout_s
        self.s = ServoState()
        self.bringup = Bringup()
        self.stage = Stage.WAIT_CONTROLLER
        self.hb: Heartbeat | None = None
        self.hb_fresh = False  # a heartbeat arrived since the last poll
        self.ref: Reference | None = None
        self.enc: list[Frame] = []  # encoder frames not acted on yet
        self.k = 0
        self.t_enc_prev = 0.0  # receive time of the previous encoder frame
        self.t_wait: float | None = None  # since when the current wait has lasted
        self.t_poll = 0.0
        self.holding = False
        self.loop_lat: list[float] = []  # encoder(k-1) -> reference(k-1), s, since last taken
        self.stale = self.late = self.corrupt = self.out_of_order = 0
        self.status_counter = 0
        Outbox.__init__(self)
        self.events: list[Event] = []
        self._shut = False

    # ------------------------------------------------------------------ outputs
    def _fault(self, reason: str) -> NodeFault:
        return NodeFault(self.name, self.k, reason)

    def _drive(self, cmds) -> None:
        for cmd in cmds:
            if isinstance(cmd, SetInputTorque) and not self.bringup.torque_allowed and (
                    cmd.torque != 0.0 or self.bringup.phase is Phase.WAIT_HEARTBEAT):
                continue  # no torque to an axis not confirmed in closed loop; none at all if never armed
            self.emit(self.drive_bus, command_frame(self.dc, self.node, cmd))

    # ------------------------------------------------------------------- inputs
    def on_frame(self, bus: str, msg: Frame) -> None:
        if msg.is_remote_frame:
            return  # someone's RTR request on a drive's ID: no data of the drive's
        fid = msg.arbitration_id
        if fid == self.id_enc:
            if self.stage is Stage.RUN:  # samples before the axis runs are not acted on
                self.enc.append(msg)  # decoded when acted on: realtime skips most of a backlog
        elif fid == self.id_ref:
            try:
                _, sig = self.cc.decode(fid, msg.data)
            except DecodeError:
                self.corrupt += 1  # counted, never applied
                return
            c = int(sig["Counter"])
            if behind(c, self.k - 1):  # older than the next cycle needs (delayed on
                self.out_of_order += 1  # the way): never applied, nor let to replace a newer one
                return
            self.ref = Reference(c, float(sig[self.ref_signal]), bool(sig["Hold"]), msg.timestamp)
        elif fid == self.id_ctl:
            try:
                self.cc.check(fid, msg.data)
            except DecodeError:
                self.corrupt += 1
                return
            if self.stage is Stage.WAIT_CONTROLLER:
                self.stage = Stage.BRINGUP
                self.t_wait = None
        elif fid == self.id_hb:
            try:
                _, sig = self.dc.decode(fid, msg.data)
            except DecodeError:
                self.corrupt += 1
                return
            self.hb, self.hb_fresh = Heartbeat(int(sig["Axis_Error"]), int(sig["Axis_State"])), True

    def ref_in(self) -> bool:
        """The reference of k-1 is in, for the sample to be acted on next (in realtime the freshest)."""
        k = self.k + (len(self.enc) - 1 if self.enc and not self.lockstep else 0)
        return self.ref is not None and self.ref.counter == counter(k - 1)

    def _awaiting_ref(self) -> bool:
        """Lockstep, a sample in: the reference of k-1 is still to come (none before cycle 1,
        and none awaited once a stop has begun)."""
        return self.k > 0 and not self.ref_in() and self.stop_at is None

    def wait(self, now: float) -> Wait:
        """How the runner waits before the next poll: for the controller's heartbeat, then on
        the drive bus (bring-up; the next encoder sample). With a sample in: lockstep, for the
        reference of k-1 on the control bus, until it is lost; realtime, no wait at all, but
        first every reference already queued (until that of k-1 is in: AccRef(k) cannot precede
        our JointState(k)), and before it, when the sample came late (a stall held us up), the
        drive's whole backlog, so the poll acts on the freshest."""
        if self.stage is Stage.WAIT_CONTROLLER:
            return Wait(self._on_control, self.next_wakeup())
        if self.stage is not Stage.RUN or not self.enc:
            return Wait(self._on_drive, self.next_wakeup())
        if self.lockstep:
            return Wait(self._on_control, self.next_wakeup()) if self._awaiting_ref() else Wait()
        return self._take_late if not fresh(self.enc[-1].timestamp, now, self.p.T) else self._take_refs

    # ------------------------------------------------------------------ decisions
    def begin_stop(self, now: float) -> None:
        """A controlled stop: hold for `servo.stop_hold_s`, then done (the runner shuts down)."""
        if self.stage is not Stage.RUN:
            self.stage = Stage.DONE
        elif self.stop_at is None:
            self.stop_at = now + self.stop_hold_s
            self.events.append(ControlledStop(self.node, self.k, self.stop_hold_s))

    def _stop_end(self) -> float:
        """When the controlled stop ends: at `stop_at`, or in realtime `stop_hold_s` after the
        last sample acted on, whichever is first: a hold begun after the plant's last cycle
        is cut short, one with samples coming is whole (the plant's own stalls on a loaded
        machine, tens of ms, do not end it). A sample still to act on is held on first: the
        servo may have been held up itself."""
        if self.lockstep or self.enc:  # lockstep: samples come at the machine's pace, not the period's
            return self.stop_at
        return min(self.stop_at, self.t_enc_prev + self.stop_hold_s)

    def next_wakeup(self) -> float | None:
        if self.stage is Stage.DONE:
            return None
        if self.stop_at is not None:
            return self._stop_end()
        if self.t_lost is not None:
            return self.t_lost + self.loss_timeout
        if self.stage is Stage.BRINGUP:
            return self.t_poll + 0.01  # the bring-up's own timeouts need polls without frames
        return None if self.t_wait is None else self.t_wait + self._timeout()

    def _timeout(self) -> float:
        return 10 * self.bringup_timeout + 30 if self.stage is Stage.WAIT_CONTROLLER else self.input_timeout

    def poll(self, now: float) -> None:
        """Act on what has come in. Call it after every frame, and at `next_wakeup()`."""
        self.t_poll = now
        if self.t_wait is None:
            self.t_wait = now
        if self.stage is Stage.WAIT_CONTROLLER:
            if now >= self.t_wait + self._timeout():
                raise self._fault("no heartbeat from the controller")
            return
        if self.stage is Stage.BRINGUP:
            self._bringup(now)
            if self.stage is not Stage.RUN:
                return
        if self.stage is Stage.RUN:
            self._run(now)

    def _bringup(self, now: float) -> None:
        if not self.spec.torque_enabled:
            self.events.append(TorqueDisabled(self.node, "dry run: the axis stays idle and no torque is sent"))
            self._enter_run(now)
            return
        fresh, self.hb_fresh = (self.hb if self.hb_fresh else None), False
        self.bringup, cmds = self.bringup.step(fresh, now, self.bringup_timeout)
        self._drive(cmds)
        if self.bringup.phase is Phase.FAULT:
            raise self._fault(f"drive node {self.node} not driven: {self.bringup.reason}")
        if self.bringup.phase is Phase.WAIT_HEARTBEAT and now >= self.t_wait + 10 * self.bringup_timeout:
            raise self._fault(f"no heartbeat from drive node {self.node}")
        if self.bringup.phase is Phase.RUNNING:
            self.events.append(AxisRunning(self.node))
            self._enter_run(now)

    def _enter_run(self, now: float) -> None:
        self.stage, self.t_wait, self.hb_fresh = Stage.RUN, now, False

    def _run(self, now: float) -> None:
        while self.stage is Stage.RUN:
            if self.stop_at is not None and now >= self._stop_end():
                self.stage = Stage.DONE
                return
            if not self.enc:
                if now >= self.t_wait + self.input_timeout:
                    raise self._fault(f"encoder estimate of drive node {self.node} missing")
                return
            if self.lockstep:
                if self._awaiting_ref() and not self._lost(now):
                    return  # the reference of k-1 awaited, until it is lost
                enc = self.enc.pop(0)
            else:
                enc = self._freshest()
            self.t_wait = now
            try:
                _, sig = self.dc.decode(enc.arbitration_id, enc.data)
            except DecodeError:
                self.corrupt += 1  # the cycle waits for the next sample
                continue
            self._step(enc, sig, now)

    def _lost(self, now: float) -> bool:
        """Lockstep: the awaited reference is not in `runtime.loss_timeout_s` after the sample: it
        is lost (dropped, or corrupt on the wire), and this cycle runs stale, counted. It comes
        within milliseconds otherwise: the controller sends it as the emulator makes the
        sample, so a lockstep run's frames do not depend on this."""
        if self.t_lost is None:
            self.t_lost = now
        return now >= self.t_lost + self.loss_timeout

    def _freshest(self) -> Frame:
        """Realtime: only the newest sample is acted on. Older ones (a stall held us up) still
        advance the DOB and the cycle count, so counters stay aligned with samples; their
        JointStates are never sent (`NotSent`)."""
        *old, enc = self.enc
        self.enc = []
        if old:  # their cycles get no JointState: declared, so the log shows no loss
            self.not_sent.add(self.js_message, self.k, len(old))
        for m in old:
            try:
                _, sig = self.dc.decode(m.arbitration_id, m.data)
            except DecodeError:
                self.corrupt += 1
            else:
                self.s = servo_skip(self.p, self.s, joint_from_encoder(self.p, sig["Pos_Estimate"],
                                                                       sig["Vel_Estimate"])[1])
            self.late += 1
            self.k += 1
        return enc

    def _step(self, enc: Frame, sig: dict, now: float) -> None:
        k = self.k
        q, q_dot = joint_from_encoder(self.p, sig["Pos_Estimate"], sig["Vel_Estimate"])
        if k == 0:
            acc, hold = 0.0, False
        elif self.ref_in():
            self.loop_lat.append(self.ref.t - self.t_enc_prev)  # sample k-1 -> reference(k-1)
            acc, hold = self.ref.value, self.ref.hold
        else:
            self.stale += 1
            acc, hold = None, False
        self.s, out = servo_step(self.p, self.s, ServoInputs(q, q_dot, acc, hold or self.stop_at is not None))
        # the drive's latest heartbeat first: a drive that reported an error (or left closed
        # loop) since the last cycle gets no torque from this one
        cmds = []
        if self.hb is not None and self.spec.torque_enabled:  # a dry run never arms the axis
            self.bringup, cmds = self.bringup.step(self.hb, now, self.bringup_timeout)
        self.emit(self.control_bus, self.cc.joint_state(
            self.j, k, Q=q, Qd=q_dot, TauDisHat=out.tau_dis_hat, Iq=out.i_q,
            DobActive=int(self.p.dob_enabled and not self.p.torque_mode), Saturated=int(out.saturated),
            AccRefStale=int(out.acc_ref_stale and k > 0), Holding=int(out.holding),
            DriveFault=int(not self.bringup.torque_allowed), EncoderLate=0))
        self._drive([SetInputTorque(motor_torque(self.p, out.tau_cmd))])
        self._drive(cmds)
        self.holding = out.holding
        if status_due(k):
            self.status_counter += 1
            self.emit(self.control_bus, self.cc.node_status(
                servo_node(self.j), NodeRole.SERVO, NodeState.HOLD if out.holding else NodeState.RUN,
                k, 0, self.stale, self.status_counter))
        self.t_enc_prev = enc.timestamp
        self.t_lost = None
        self.k = k + 1
        self.events += self.not_sent.due(self.k)
        if self.k >= self.n:
            self.stage = Stage.DONE

    # ----------------------------------------------------------------- status
    @property
    def done(self) -> bool:
        return self.stage is Stage.DONE

    def status(self) -> dict:
        state = "hold" if self.holding else self.stage
        lat = sorted(self.loop_lat) or [0.0]
        self.loop_lat.clear()
        return {"state": "done" if self.done else state, "cycle": self.k, "stale": self.stale,
                "late": self.late, "corrupt": self.corrupt, "out_of_order": self.out_of_order,
                "lat_p50_ms": round(1e3 * lat[len(lat) // 2], 3), "lat_max_ms": round(1e3 * lat[-1], 3)}

    def shutdown(self) -> None:
        """Torque off and the axis idle (IDLE is always safe; no torque frame to an axis never
        armed). Safe to call twice: the commands go out once."""
        self.events += self.not_sent.take()
        if self._shut:
            return
        self._shut = True
        armed = self.bringup.phase is not Phase.WAIT_HEARTBEAT
        cmds: tuple[DriveCommand, ...] = SHUTDOWN_COMMANDS if armed else SHUTDOWN_COMMANDS[1:]
        self._drive(cmds)
