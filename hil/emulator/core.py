"""The emulator on the buses, sans I/O: the plant and its ODrive axes on their drive buses,
ground truth on the sim channel (dbc/sim.dbc). It owns the bench's cycle.

- Bring-up: heartbeats every `emulator.heartbeat_period_s`, commands served, brakes on
  until every axis is in closed-loop torque control (with `free_run`, standing in for real
  drives in realtime, it streams from power-on, unarmed joints held by their brakes).
- The axes are ODrive 0.6 axes (`hil.emulator.axis`): torque, velocity and position
  control, the watchdog, RTR requests answered at once from the emulated state.
- Cycle k: `sample(k)` sends every axis's encoder estimate (and heartbeats every
  `heartbeat_period_s`); the ground truth of period k-1 follows, off the critical path
  (`send_truth`); the torques of cycle k are collected; `step_plant` applies them over the
  period.
- Lockstep (`poll`): sample k goes out once every enabled axis has answered k-1 with its
  torque. A drive latches its setpoint for the period: a command to an axis that already
  answered is applied after the plant step, so the period's torque and the axes it applied
  to never depend on arrival order.
- Realtime (`start`, as the bring-up ends; then `poll` at `next_wakeup()`): sample k at
  t0 + k T; at mid-period the truth of k-1; then the torques of cycle k until T/4 before the
  next deadline (`cutoff`; an axis still late keeps its previous setpoint for the period,
  counted `late`), and the plant steps. `skip` integrates the periods a stall made it miss,
  with the held setpoints; a runner slower than real time moves the schedule instead
  (`slip`, logged).
- Time is judged by when frames arrived, not when they were read: in realtime `msg.timestamp`
  is the frame's arrival on the clock of `poll(now)` (the runner's), each axis's watchdog is
  fed then, and a torque counts for its period if it arrived by the cutoff (one after it is
  held for the next, as a late torque is). A runner that fell behind (descheduled, a GC, a
  slow step) must hand over every frame already queued before a poll that judges time:
  `behind(now)` says when (also for the lockstep and bring-up timeouts). A real drive does
  not stall: its CAN controller takes each frame as it comes.
"""

from __future__ import annotations

import numpy as np

from hil.emulator.axis import Axis, AxisConfig
from hil.emulator.plant import Plant, Sample
from hil.errors import DecodeError, NodeFault
from hil.logfile.events import (AxisStateChanged, Done, Event, FaultInjected, Schedule, Skipped, Slipped,
                                StreamingUnarmed)
from hil.protocol.cansimple import command_of
from hil.protocol.codec import CAN_CLASSIC_MAX, NODE_RECORDER
from hil.protocol.counters import counter
from hil.protocol.frame import Frame
from hil.runtime.contract import Take, Wait
from hil.runtime.outbox import Outbox
from hil.runtime.spec import SIM_BUS, BenchSpec

FLOW_EVERY = 50  # lockstep: cycles between flow-control checkpoints
START_S = 0.002  # realtime: from `start` to the first deadline
LATE_MARGIN = 0.25  # realtime: a cycle's torques count until this many periods before the next deadline
SLIP_MIN = 3  # realtime: a backlog of this many periods that does not shrink moves the schedule (`slip`)


class EmulatorCore(Outbox):
    name = "emulator"

    def __init__(self, spec: BenchSpec, free_run: bool = False, forever: bool = False,
                 serve_after: bool = False):
        self.spec, self.cfg = spec, spec.cfg
        cfg, dc = self.cfg, spec.drive
        self.dc, self.cc = dc, spec.control
        self.free_run = free_run
        self.serve_after = serve_after  # after the last cycle, the drives served until stopped (`hil up`)
        tr = cfg.trajectory
        q0 = np.asarray(tr.points[0] if tr.kind == "joint_ptp" else tr.start_q, dtype=float)
        self.plant = Plant(cfg, spec.robot, q0)
        dr = cfg.emulator.drive
        self.axes = [Axis(j.node_id, AxisConfig(
            control_period_s=cfg.period_s, vel_limit=dr.vel_limit, torque_constant=dr.torque_constant,
            torque_lim=lim, current_lim=lim / dr.torque_constant, enable_watchdog=dr.enable_watchdog,
            watchdog_timeout=dr.watchdog_timeout_s, vbus_voltage=dr.vbus_voltage,
            heartbeat_rate_ms=round(1e3 * cfg.emulator.heartbeat_period_s), encoder_rate_ms=round(1e3 * cfg.period_s)))
            for j, lim in zip(cfg.joints, self.plant.tau_lim_motor.tolist())]
        self.by_node = {a.node_id: a for a in self.axes}
        self.bus_of = {j.node_id: j.drive_bus for j in cfg.joints}  # each axis's drive bus
        self.sc = spec.sim_codec  # built now: never in a cycle's time (a DBC parse and its builders)
        self.rec_id = self.cc.message(f"NodeStatus_{NODE_RECORDER}").frame_id
        # its axes' commands, and RTR requests on the IDs of what it sends only when asked; the
        # IDs it streams (encoder estimates, heartbeats) only where a client may request them
        # too (`free_run`): a socket gets its own frames back, and the kernel filter drops them
        streamed = {"Get_Encoder_Estimates", "Heartbeat"}
        self.subscriptions = {bus: [m.frame_id for m in dc.db.messages if self.bus_of.get(
            (lay := dc.lookup(m.frame_id)).index) == bus and (free_run or lay.base not in streamed)]
            for bus in spec.drive_buses if bus in self.bus_of.values()}
        self.subscriptions["control"] = [self.rec_id]
        self.lockstep = spec.lockstep
        self.n = 2 ** 62 if forever else cfg.cycles  # forever: stand-alone, until stopped
        self.hb_cycles = max(1, round(cfg.emulator.heartbeat_period_s / cfg.period_s))
        self.k = 0
        self.running = False  # bring-up over: cycles run
        self.sampled = False  # sample k is out, its torques are being collected
        self.collecting = False  # realtime: past mid-period (truth sent), collecting until the cutoff
        self.taking = False  # realtime: collecting began, what came before is still queued
        self.caught_up = False  # realtime: a poll caught up on a stall, the sample is next
        self.t0: float | None = None  # realtime: sample k is due at t0 + k T (`start`)
        self.finished = False  # every cycle run and its truth sent
        self.stopped = False  # a stop signal: the cycles end (the runner answers what is queued)
        self.t_hb = -float("inf")
        self.t_start: float | None = None
        self.t_wait = 0.0
        self.truth: tuple[int, Sample, int] | None = None  # ground truth of the last period
        self.latched: list[tuple[str, Frame]] = []  # lockstep: (bus, command) held for the next period
        self.pending: set[int] = set()  # axes in torque control whose torque for this cycle is not in
        self.recorder_cycle: int | None = None
        self.flow_window: int | None = None  # lockstep: cycles the recorder may trail (None: unbounded)
        self.checkpoint = -1
        self.at_checkpoint = self.waiting_recorder = False
        self.late = self.skipped = self.slipped = 0
        self._backlog = 0  # realtime: the periods the last catch-up found due
        self.oversized = 0  # drive frames longer than classic CAN's 8 bytes (possible on udp only)
        # injected faults of the drives (`faults:`): a stuck or dropped-out encoder, a drive error
        T = cfg.period_s
        window = {kind: [(f.joint, f.start_cycle(T), f.start_cycle(T) + max(1, round(f.duration_s / T)))
                         for f in cfg.faults if f.kind == kind] for kind in ("encoder_stuck", "encoder_dropout")}
        self.stuck, self.dropout = window["encoder_stuck"], window["encoder_dropout"]
        self.drive_errors = sorted(((f.joint, f.start_cycle(T), f.error) for f in cfg.faults
                                    if f.kind == "drive_error"), key=lambda e: e[1])
        self._held: dict[int, tuple[float, float]] = {}
        drives = tuple(b for b in self.subscriptions if b != "control")
        self._on_drives, self._on_control = drives, ("control",)
        self._take_drives = Wait(take=tuple(Take(b) for b in drives))
        self._take_control = Wait(take=(Take("control"),))
        Outbox.__init__(self)
        self.events: list[Event] = []

    def _fault(self, reason: str) -> NodeFault:
        return NodeFault(self.name, self.k, reason)

    # ------------------------------------------------------------------ inputs
    def on_frame(self, bus: str, msg: Frame) -> None:
        if bus == "control":
            if msg.arbitration_id == self.rec_id:
                try:
                    _, sig = self.cc.decode(msg.arbitration_id, msg.data)
                except Exception:
                    return
                self.recorder_cycle = int(sig["Cycle"])
            return
        lay = self.dc.lookup(msg.arbitration_id)
        axis = self.by_node.get(lay.index) if lay is not None else None
        if axis is None or self.bus_of[axis.node_id] != bus:
            return
        # realtime: the drive takes the frame when it arrived (the watchdog is fed then); lockstep:
        # at the next period, on the plant's time
        t = None if self.lockstep else msg.timestamp
        req = self.dc.request_of(msg.arbitration_id, msg.data, msg.is_remote_frame)
        if req is not None:  # an RTR: answered at once, from the emulated state
            self.emit(self.bus_of[axis.node_id], self.dc.answer(axis.node_id, req.base, axis.request(req.base, t)))
            return
        if lay.base in self.dc.drive_tx:
            return  # another drive's frame on our ID (a misconfigured bus): not a command
        if self.lockstep and self.sampled and axis.torque_seen:
            self.latched.append((bus, msg))  # this period's setpoint is latched
            return
        if len(msg.data) > CAN_CLASSIC_MAX:
            self.oversized += 1  # no classic CAN controller receives it: nothing to feed or apply
            return
        try:
            _, sig = self.dc.decode(msg.arbitration_id, msg.data)
        except DecodeError:
            axis.malformed(t)
            return
        if t is not None and self.sampled and self.t0 is not None and t > self.cutoff():
            # read late (the runner fell behind): it came after the period's cutoff, so it acts
            # from the next period, as it would have had it been read when it came
            axis.feed(t)
            self.latched.append((bus, msg))
            return
        changed = axis.handle(command_of(lay.base, sig), t)
        if axis.torque_seen or not axis.torque_enabled:
            self.pending.discard(axis.node_id)  # answered, or no longer in torque control
        if changed:
            self._axis_changed(axis)

    def _axis_changed(self, axis: Axis) -> None:
        self._heartbeat(axis)
        self.events.append(AxisStateChanged(axis.node_id, int(axis.state), axis.error))

    def _heartbeat(self, axis: Axis) -> None:
        self.emit(self.bus_of[axis.node_id], self.dc.heartbeat(axis.node_id, axis.error, axis.state))

    # ---------------------------------------------------------------- the cycle
    def sample(self) -> Sample:
        """The drive side of sample k: what the servos wait for, sent first."""
        k = self.k
        for a in self.axes:
            a.torque_seen = False
        s = self.plant.sample()
        dc = self.dc
        # axes whose estimate dropped out: their servos get no sample, so no torque is due (the
        # drive keeps its last setpoint, as ODrive does), and the cycle goes on without them
        withheld = {self.axes[j].node_id for j, start, end in self.dropout if start <= k < end}
        self.pending = {a.node_id for a in self.axes if a.torque_enabled} - withheld  # the torques k awaits
        for j, axis in enumerate(self.axes):
            if axis.node_id in withheld:
                if any(joint == j and start == k for joint, start, _ in self.dropout):
                    self.events.append(FaultInjected("encoder_dropout", f"servo{j}", k, axis=axis.node_id))
                continue
            pos, vel = float(s.pos_rev[j]), float(s.vel_rev_s[j])
            if self.stuck:
                pos, vel = self._stuck(j, k, pos, vel)
            self.emit(self.bus_of[axis.node_id], dc.encoder_estimates(axis.node_id, pos, vel))
        if k % self.hb_cycles == 0:
            for a in self.axes:
                self._heartbeat(a)
        self.sampled, self.caught_up = True, False
        self._sample = s
        return s

    def _stuck(self, j: int, k: int, pos: float, vel: float) -> tuple[float, float]:
        """An encoder stuck (`encoder_stuck` fault): its estimate frozen at the window's start."""
        for joint, start, end in self.stuck:
            if joint == j and start <= k < end:
                return self._held.setdefault(j, (pos, vel))
        self._held.pop(j, None)
        return pos, vel

    def send_truth(self) -> None:
        """Sim-only ground truth of the last period and the axes that applied torque over it."""
        if self.truth is None:
            return
        k, s, applied = self.truth
        self.truth = None
        sc = self.sc
        c = counter(k)
        for m in sc.grouped("SimTruth", c, QTrue=s.q, QdTrue=s.q_dot, TauDis=s.tau_dis):
            self.emit(SIM_BUS, m)
        self.emit(SIM_BUS, sc.encode("SimTick", {"Cycle": k, "Applied": applied}, c))

    def torques_in(self) -> bool:
        return not self.pending

    def step_plant(self, now: float | None = None) -> None:
        """Period k with the axes' setpoints; then on to k+1. The drives' watchdogs run on
        `now` (realtime) or, in lockstep, on the plant's own time, so that a lockstep run's
        frames never depend on how fast the machine is."""
        self.truth = (self.k, self._sample, self._integrate())
        t = self.k * self.cfg.period_s if now is None else now
        while self.drive_errors and self.drive_errors[0][1] <= self.k:
            j, _, error = self.drive_errors.pop(0)
            self.axes[j].report_error(error)
        for a in self.axes:
            if a.tick(t):
                self._axis_changed(a)
        self.sampled = self.collecting = False
        self.k += 1
        if self.k < self.n:  # after the last period, only once its truth is out (`finish`)
            self._apply_latched()

    def stop(self) -> None:
        """The bench stops: commands latched for the next period act now, as a drive acts on
        a command when it comes (latching keeps a period's setpoint). A realtime run stopped
        before its last cycle ends with it (`finish`): the last truth and its counts."""
        if not self.lockstep and not self.finished:
            self.finish()
        self.sampled = self.collecting = False
        self._apply_latched()

    def _apply_latched(self) -> None:
        latched, self.latched = self.latched, []
        for bus, msg in latched:
            self.on_frame(bus, msg)

    def _integrate(self) -> int:
        """One period: each armed drive's controller (torque, velocity or position control) on
        its encoder estimate; the joints of the others held by their brakes."""
        armed = [a.armed for a in self.axes]
        pos, vel = self.plant.pll_pos.tolist(), self.plant.pll_vel.tolist()
        tau = [a.torque_command(p, v) if on else 0.0 for a, on, p, v in zip(self.axes, armed, pos, vel)]
        self.plant.step(np.array(tau), np.array(armed))
        for a, p, v, t in zip(self.axes, self.plant.pll_pos.tolist(), self.plant.pll_vel.tolist(), tau):
            a.observe(p, v, t)
        return sum(1 << j for j, on in enumerate(armed) if on)

    def skip(self, due: int) -> None:
        """Realtime, more than a period late (the machine stalled us): the robot kept moving,
        so the missed periods are integrated with the held setpoints, but no stale sample is
        sent. The log says which cycles were never sampled."""
        count = min(due, self.n) - self.k
        if count <= 0:
            return
        self.events.append(Skipped(self.k, count))
        for _ in range(count):
            self._integrate()
        self.skipped += count
        self.k += count

    def finish(self) -> None:
        self.send_truth()
        self.finished = True
        self.events.append(Done(self.k, self.late, self.skipped, self.slipped, self.malformed()))
        self._apply_latched()

    # ------------------------------------------------------------- scheduling
    def serve(self, now: float) -> None:
        """Outside the cycles (bring-up, after the last one): heartbeats on the clock."""
        if now >= self.t_hb + self.cfg.emulator.heartbeat_period_s:
            self.t_hb = now
            for a in self.axes:
                self._heartbeat(a)

    def bring_up(self, now: float) -> bool:
        """Heartbeats on the clock until the axes are armed; True once the cycles may run
        (in realtime, on their schedule from now: `start`)."""
        self.serve(now)
        if self.armed(now):
            self.running, self.t_wait = True, now
            if not self.lockstep:
                self.start(now)
        return self.running

    def armed(self, now: float) -> bool:
        """Bring-up: every axis in closed-loop torque control (or, with `free_run` in realtime,
        the start timeout passed). Raises when the axes never come up."""
        if self.t_start is None:
            self.t_start = now
        if all(a.torque_enabled for a in self.axes):
            return True
        off = [a.node_id for a in self.axes if not a.torque_enabled]
        if self.free_run and not self.lockstep:  # a drive streams from power-on
            self.events.append(StreamingUnarmed(off))
            return True
        if now >= self._bringup_deadline():
            raise self._fault(f"axes {off} were never put into closed-loop torque control")
        return False

    def _bringup_deadline(self) -> float:
        return self.t_start + self.cfg.runtime.lockstep_timeout_s * 10

    def next_wakeup(self) -> float | None:
        if not self.running or self.finished:
            return self.t_hb + self.cfg.emulator.heartbeat_period_s
        if self.lockstep:
            return self.t_wait + self.cfg.runtime.lockstep_timeout_s
        return self._next_realtime()

    def behind(self, now: float) -> bool:
        """A poll at `now` would judge time against what has come in (a timeout, a cycle's
        torques, a drive's watchdog): the runner must first hand over every frame already
        queued. It may have fallen behind (descheduled, a GC, a slow step) while they came on
        time; a real drive's CAN controller takes each frame as it comes."""
        if self.finished:
            return False
        if not self.running:  # bring-up
            return self.t_start is not None and now >= self._bringup_deadline()
        if self.lockstep:
            return now >= self.t_wait + self.cfg.runtime.lockstep_timeout_s
        if not self.collecting:
            return False  # a sample or the truth: nothing judged from what came in
        if now >= self.cutoff():
            return True
        return any(e is not None and now >= e for e in (a.watchdog_expiry() for a in self.axes))

    # ------------------------------------------------------------- the runner's
    @property
    def done(self) -> bool:
        return self.stopped or (self.finished and not self.serve_after)

    def begin_stop(self, now: float) -> None:
        self.stopped = True

    def wait(self, now: float) -> Wait:
        """How the runner waits before the next poll. Whenever a timeout, a cycle's torques or
        a watchdog is due (`behind`), first every frame already queued on the bus awaited.

        Outside the cycles (bring-up, and serving after the last one): on the drive buses
        until the next heartbeat.

        Lockstep: for the torques on the drive buses; at a checkpoint, and while the recorder
        trails, for its NodeStatus on the control bus (flow control, `_flow_blocked`); none
        before a sample that is due.
        Realtime: on the timer to sample k's deadline, urgent, spinning the last
        `runtime.busy_wait_s`, or at once where a stall took periods (`catch_up`, not urgent);
        then on the timer to mid-period (the truth of k-1), and not on the torques: a frame
        that wakes a sleeping reader costs its sender (the servo) 20-50 us on a VM, a timer
        wake-up costs nobody else anything; then every torque already queued, and the rest on
        the drive buses until the cutoff."""
        if self.behind(now):
            return self._take_control if self.waiting_recorder else self._take_drives
        if not self.running or self.finished:
            return Wait(self._on_drives, self.next_wakeup())
        if not self.lockstep:
            T = self.cfg.period_s
            if not self.sampled:
                if self.k >= self.n or (now >= self.t0 + (self.k + 1) * T and not self.caught_up):
                    return Wait()  # the last cycle run, or periods to catch up on
                return Wait(until=self.t0 + self.k * T, busy=self.cfg.runtime.busy_wait_s, urgent=True)
            if not self.collecting:
                return Wait(until=self.t0 + (self.k + 0.5) * T)
            return self._take_drives if self.taking else Wait(self._on_drives, self.cutoff())
        if self.at_checkpoint:
            return self._take_control
        if self.waiting_recorder:
            return Wait(self._on_control, self.next_wakeup())
        if not self.sampled:
            return Wait()  # the next sample is due (the first, or one the flow control held)
        return Wait(self._on_drives, self.next_wakeup())

    # ------------------------------------------------------------- realtime
    def start(self, now: float) -> None:
        """Realtime: the cycles start, sample k due at t0 + k T, t0 = `now` + START_S."""
        self.t0 = now + START_S
        self.events.append(Schedule(self.t0, self.cfg.period_s))

    def cutoff(self) -> float:
        """Realtime: the torques of cycle k count if they arrived by this time."""
        T = self.cfg.period_s
        return self.t0 + (self.k + 1) * T - LATE_MARGIN * T

    def _next_realtime(self) -> float:
        T = self.cfg.period_s
        if not self.sampled:
            return self.t0 + self.k * T  # the deadline of sample k
        if not self.collecting:
            return self.t0 + (self.k + 0.5) * T  # mid-period: the truth of k-1
        return self.cutoff()

    def catch_up(self, now: float) -> bool:
        """Realtime, between cycles: more than a period late (a stall), `skip` the periods due.
        Integrating them takes time too, so a runner that is slower than real time (a slow or
        loaded machine) finds more due at each catch-up and would never catch up: when a
        backlog of SLIP_MIN or more has not shrunk since the last catch-up, the schedule moves
        instead (`slip`). True when it did either."""
        if self.t0 is None or self.sampled:
            return False
        due = min(int((now - self.t0) / self.cfg.period_s), self.n) - self.k
        if due <= 0:
            self._backlog = 0
            return False
        if self._backlog >= SLIP_MIN and due >= self._backlog:
            self.slip(due)
        else:
            self.skip(self.k + due)
        self._backlog = due
        return True

    def slip(self, count: int) -> None:
        """Realtime, the runner unable to keep up: the schedule moves `count` periods later
        (t0 += count T) and the plant does not run them. The robot's time falls behind the
        wall clock, as a simulator's real-time factor drops below 1; the log says by how much
        and where (a `slipped` event), and the periods count as misses."""
        self.events.append(Slipped(self.k, count, count * self.cfg.period_s))
        self.t0 += count * self.cfg.period_s
        self.slipped += count

    def _poll_realtime(self, now: float) -> None:
        if not self.running:
            self.bring_up(now)
            return
        if self.finished:
            self.serve(now)
            return
        T = self.cfg.period_s
        if not self.sampled:
            # a stall: the first catch-up in this poll, the sample in the next (the runner's
            # urgent part), which may catch up again (the first took time too) but samples
            if self.k < self.n and self.catch_up(now) and not self.caught_up:
                self.caught_up = True
                return
            if self.k >= self.n:
                self.finish()
            elif now >= self.t0 + self.k * T:
                self.sample()
            return
        if not self.collecting:
            if now >= self.t0 + (self.k + 0.5) * T:
                self.send_truth()  # off the critical path: once the servos are done with sample k
                self.collecting = self.taking = True
            return
        self.taking = False
        if self.torques_in() or now >= self.cutoff():
            if not self.torques_in():
                self.late += 1  # an axis still late keeps its previous setpoint, as an ODrive does
            self.step_plant(now)

    def poll(self, now: float) -> None:
        """Act on what has come in, and on time. Call it after every frame, and at
        `next_wakeup()`; in realtime, hand over first every frame already queued when
        `behind(now)` (frames carry their arrival times: `on_frame`)."""
        if not self.lockstep:
            self._poll_realtime(now)
            return
        if not self.running and not self.bring_up(now):
            return
        if self.finished:
            self.serve(now)
            return
        while True:
            if not self.sampled:
                if self.k >= self.n:
                    self.finish()
                    return
                if self._flow_blocked(now):
                    return
                self.sample()
                self.send_truth()
                self.t_wait = now
            if not self.torques_in():
                if now >= self.t_wait + self.cfg.runtime.lockstep_timeout_s:
                    missing = [a.node_id for a in self.axes if a.torque_enabled and not a.torque_seen]
                    raise self._fault(f"no torque from axes {missing} (lockstep timeout)")
                return
            self.step_plant()

    def _flow_blocked(self, now: float) -> bool:
        """Lockstep flow control (`flow_window` set by the multi-process runner): every
        FLOW_EVERY cycles, stop at a checkpoint so the runner can feed the recorder's
        NodeStatus (its Cycle is the last SimTick it wrote), and hold the next sample while
        the recorder trails by more than the window."""
        if self.flow_window is None or self.k % FLOW_EVERY:
            return False
        if self.checkpoint != self.k:
            self.checkpoint, self.t_wait = self.k, now
            self.at_checkpoint = True
            return True
        self.at_checkpoint = False
        self.waiting_recorder = self.recorder_cycle is not None and self.k - self.recorder_cycle > self.flow_window
        if self.waiting_recorder and now >= self.t_wait + self.cfg.runtime.lockstep_timeout_s:
            raise self._fault(f"recorder stalled at cycle {self.recorder_cycle}")
        return self.waiting_recorder

    def malformed(self) -> int:
        """Drive frames to the axes that were never applied: too short for their command's
        signals (each axis counts its own) or longer than classic CAN carries."""
        return self.oversized + sum(a.malformed_frames for a in self.axes)

    def status(self) -> dict:
        return {"state": "done" if self.finished else ("run" if self.running else "bringup"),
                "cycle": self.k, "misses": self.late + self.skipped + self.slipped}
