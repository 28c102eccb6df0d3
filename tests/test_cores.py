"""Tier 1: the sans-I/O node cores with a stepped clock. Frames in (built with the bench's
codecs, as a peer would send them), frames and events out; no bus, no process."""

from __future__ import annotations

import pytest

from firmware_sim.odrive import AxisState, ControlMode
from hil import config
from hil.controller.core import ControllerCore
from hil.emulator.core import EmulatorCore
from hil.errors import NodeFault
from hil.logfile import events as ev
from hil.protocol.codec import NODE_CONTROLLER, NODE_RECORDER, NodeRole, NodeState
from hil.protocol.counters import STATUS_PERIOD_S
from hil.runtime.contract import Take, Wait
from hil.runtime.spec import BenchSpec
from hil.servo.core import ServoCore, Stage

from tests.conftest import one_drive_bus

T = 1e-3


def spec(lockstep: bool = True, **kw) -> BenchSpec:
    cfg = one_drive_bus(config.load("paper-fig15")[0])
    return BenchSpec.build(cfg, {"*": "udp"}, lockstep=lockstep, **kw)


def decoded(codec, frames):
    """(message name, signals) of each frame, through the codec's checks."""
    out = []
    for _, m in frames:
        lay, sig = codec.decode(m.arbitration_id, bytes(m.data))
        out.append((lay.msg.name, sig))
    return out


def feed(core, bus, msg, now):
    msg.timestamp = now
    core.on_frame(bus, msg)
    core.poll(now)


# ---------------------------------------------------------------------------- servo
def running_servo(sp: BenchSpec, j: int = 0) -> tuple[ServoCore, float]:
    """A servo brought up against a hand-played drive: controller heartbeat, drive heartbeat
    IDLE, then CLOSED_LOOP once the servo asked for it."""
    s = ServoCore(sp, j)
    cc, dc, node = sp.control, sp.drive, sp.cfg.joints[j].node_id
    s.poll(0.0)
    assert s.stage is Stage.WAIT_CONTROLLER and s.take() == []
    feed(s, "control", cc.node_status(NODE_CONTROLLER, NodeRole.CONTROLLER, NodeState.RUN, 0, 0, 0, 1), 0.001)
    feed(s, "drive", dc.heartbeat(node, 0, AxisState.IDLE), 0.002)
    names = [n for n, _ in decoded(dc, s.take())]
    assert names == [f"Axis{node}_{c}" for c in ("Clear_Errors", "Set_Controller_Mode", "Set_Input_Torque",
                                                 "Set_Axis_State")]
    feed(s, "drive", dc.heartbeat(node, 0, AxisState.CLOSED_LOOP_CONTROL), 0.003)
    assert s.stage is Stage.RUN and ev.AxisRunning(axis=node) in s.events
    return s, 0.003


def joint_state_out(sp, s: ServoCore) -> dict:
    """The signals of the JointState the servo has sent since the last take."""
    return dict(decoded(sp.control, [f for f in s.take() if f[0] == "control"]))[f"JointState_J{s.j}"]


def encoder(sp, j, pos=0.0, vel=0.0):
    return sp.drive.encoder_estimates(sp.cfg.joints[j].node_id, pos, vel)


def test_servo_lockstep_waits_for_the_acc_ref_of_its_own_previous_cycle():
    sp = spec()
    s, t = running_servo(sp)
    feed(s, "drive", encoder(sp, 0), t + T)  # cycle 0 needs no AccRef
    out = decoded(sp.control, [f for f in s.take() if f[0] == "control"])
    assert out[0][0] == "JointState_J0" and out[0][1]["Counter"] == 0
    feed(s, "drive", encoder(sp, 0, 0.01), t + 2 * T)
    assert s.take() == [] and s.k == 1  # waits: no AccRef(0) yet
    feed(s, "control", sp.control.acc_ref(0, 5.0, counter=7), t + 2 * T)  # another cycle's: ignored
    assert s.take() == [] and s.k == 1
    feed(s, "control", sp.control.acc_ref(0, 5.0, counter=0), t + 2 * T)
    js = joint_state_out(sp, s)
    assert js["Counter"] == 1 and js["AccRefStale"] == 0 and s.stale == 0


def test_servo_lockstep_runs_stale_once_the_awaited_acc_ref_is_lost():
    sp = spec()
    s, t = running_servo(sp)
    feed(s, "drive", encoder(sp, 0), t + T)
    s.take()
    feed(s, "drive", encoder(sp, 0), t + 2 * T)  # AccRef(0) never comes
    loss = sp.cfg.runtime.loss_timeout_s
    assert s.next_wakeup() == pytest.approx(t + 2 * T + loss)
    s.poll(t + 2 * T + loss / 2)
    assert s.take() == [] and s.stale == 0  # still waiting
    s.poll(s.next_wakeup())
    js = joint_state_out(sp, s)
    assert js["Counter"] == 1 and js["AccRefStale"] == 1 and s.stale == 1


def test_servo_lockstep_without_encoder_samples_is_a_fault_naming_the_cycle():
    sp = spec()
    s, t = running_servo(sp)
    feed(s, "drive", encoder(sp, 0), t + T)
    with pytest.raises(NodeFault, match="encoder estimate of drive node 0 missing"):
        s.poll(s.next_wakeup())


def test_servo_realtime_acts_on_the_freshest_sample_and_counts_the_skipped():
    sp = spec(lockstep=False)
    s, t = running_servo(sp)
    for i in range(3):  # a stall: three samples queued at once
        enc = encoder(sp, 0, 0.001 * i)
        enc.timestamp = t + i * T
        s.on_frame("drive", enc)
    s.poll(t + 3 * T)
    js = [sig for name, sig in decoded(sp.control, [f for f in s.take() if f[0] == "control"])
          if name == "JointState_J0"]
    assert [j["Counter"] for j in js] == [2] and s.late == 2 and s.k == 3


def test_servo_realtime_declares_the_joint_states_of_superseded_samples_not_sent():
    """Their counters' gaps are no loss: the servo says so, in one event a message at most every
    few hundred cycles and at its end, so a log's gaps and its declarations can be matched."""
    sp = spec(lockstep=False)
    s, t = running_servo(sp)
    for burst in ((0, 1, 2), (3,), (4, 5)):  # stalls: 2 samples superseded, then none, then 1
        for i in burst:
            enc = encoder(sp, 0, 0.001 * i)
            enc.timestamp = t + i * T
            s.on_frame("drive", enc)
        s.poll(t + (burst[-1] + 1) * T)
    assert [e for e in s.events if isinstance(e, ev.NotSent)] == []  # not due yet
    s.shutdown()
    assert [e.fields() for e in s.events if isinstance(e, ev.NotSent)] == [
        {"message": "JointState_J0", "ranges": ((0, 2), (4, 1))}]


def test_lockstep_nodes_declare_nothing_not_sent():
    """In lockstep every cycle is sent; a gap there is a loss, and nothing says otherwise."""
    sp = spec()
    c = ControllerCore(sp)
    c.poll(0.0)
    for k in (0, 2):
        for j in range(3):
            feed(c, "control", joint_state(sp, j, k), 1e-3 * (k + 1))
    c.begin_stop(4e-3)  # what it holds is given out at its end
    assert c.k == 2 and not any(isinstance(e, ev.NotSent) for e in c.events)


def test_not_sent_ranges_merge_and_are_given_out_every_few_hundred_cycles():
    book = ev.NotSentBook()
    book.add("AccRef_J0", 5, 2)
    book.add("AccRef_J0", 7, 1)  # adjacent: one range
    book.add("AccRef_J0", 10, 1)
    assert book.due(ev.NotSentBook.DECLARE_EVERY - 1) == []
    [e] = book.due(ev.NotSentBook.DECLARE_EVERY)
    assert (e.message, e.ranges) == ("AccRef_J0", ((5, 3), (10, 1)))
    assert book.take() == [] and book.due(ev.NotSentBook.DECLARE_EVERY + 1) == []


def test_servo_realtime_holds_after_stale_cycles_without_acc_ref():
    sp = spec(lockstep=False)
    s, t = running_servo(sp)
    holding = []
    for k in range(sp.cfg.servo.stale_cycles + 3):
        feed(s, "drive", encoder(sp, 0), t + (k + 1) * T)
        js = joint_state_out(sp, s)
        holding.append(js["Holding"])
    assert s.stale == sp.cfg.servo.stale_cycles + 2  # every cycle after the first lacked its AccRef
    assert holding[-1] == 1 and holding[0] == 0


def test_servo_realtime_stop_holds_while_samples_come_and_ends_once_they_stop():
    """A controlled stop holds on the DOB loop for `servo.stop_hold_s`. In realtime, while
    samples come, whole (a stall of the plant within it does not end it); begun after the
    samples stopped (the plant's cycles over), it ends `stop_hold_s` after the last one.
    Lockstep holds it all."""
    hold = spec().cfg.servo.stop_hold_s
    for lockstep in (False, True):
        sp = spec(lockstep=lockstep)
        s, t = running_servo(sp)
        feed(s, "drive", encoder(sp, 0), t + T)
        s.begin_stop(t + T)
        for k in (2, 3, 30):  # samples still coming, then one after a 27 ms stall: holding
            feed(s, "drive", encoder(sp, 0), t + k * T)
            s.on_frame("control", sp.control.acc_ref(0, 0.0, counter=s.k - 1))
            assert not s.done and s.holding
        assert s.next_wakeup() == pytest.approx(t + T + hold)  # the whole hold
        s.poll(t + T + hold)
        assert s.done
        s.shutdown()
        names = [n for n, _ in decoded(sp.drive, [f for f in s.take() if f[0] == "drive"])]
        assert names[-2:] == ["Axis0_Set_Input_Torque", "Axis0_Set_Axis_State"]  # zero torque, IDLE
    for lockstep in (False, True):  # the stop signal comes after the last sample
        sp = spec(lockstep=lockstep)
        s, t = running_servo(sp)
        feed(s, "drive", encoder(sp, 0), t + T)
        s.begin_stop(t + T + 0.6 * hold)
        want = t + T + (1.6 if lockstep else 1.0) * hold
        assert s.next_wakeup() == pytest.approx(want)
        s.poll(want - 1e-6)
        assert not s.done
        s.poll(want)
        assert s.done


def test_servo_realtime_stop_holds_on_a_sample_that_waited_for_it_before_judging_the_quiet():
    """The servo itself held up (a loaded machine) for longer than `stop_hold_s` after a
    sample came, within its hold: it holds on that sample, and only then judges from it that
    nothing has come since."""
    sp = spec(lockstep=False)
    hold = sp.cfg.servo.stop_hold_s
    s, t = running_servo(sp)
    s.begin_stop(t + 0.6 * hold)  # the hold lasts to t + 1.6 hold
    s.take()
    enc = encoder(sp, 0)
    enc.timestamp = t + T  # it came in time, and the servo reads it late
    s.on_frame("drive", enc)
    s.poll(t + T + 1.1 * hold)
    js = [sig for name, sig in decoded(sp.control, [f for f in s.take() if f[0] == "control"])
          if name == "JointState_J0"]
    assert [j["Holding"] for j in js] == [1]  # held on it
    assert s.done  # and then over: nothing since it, for longer than the hold


def test_servo_says_how_to_wait_for_each_input_it_needs():
    """`wait(now)`: what the servo needs next, for the runner to wait on (`Node.serve`)."""
    sp = spec()
    s = ServoCore(sp, 0)
    assert s.wait(0.0).on == ("control",)  # the controller's heartbeat
    s, t = running_servo(sp)
    assert s.wait(t).on == ("drive",) and not s.wait(t).take  # the next sample
    feed(s, "drive", encoder(sp, 0), t + T)
    s.on_frame("drive", encoder(sp, 0))
    w = s.wait(t + 2 * T)  # lockstep, sample 1 in: the reference of cycle 0 on the control bus
    assert w.on == ("control",) and w.until == s.next_wakeup() and not w.take
    s.poll(t + 2 * T)
    assert s.wait(t + 2 * T).until == pytest.approx(t + 2 * T + sp.cfg.runtime.loss_timeout_s)  # until lost
    s.on_frame("control", sp.control.acc_ref(0, 5.0, counter=0))
    assert s.wait(t + 2 * T) == Wait()  # all in: poll now


def test_servo_realtime_takes_the_queued_references_and_after_a_stall_the_drive_backlog():
    sp = spec(lockstep=False)
    s, t = running_servo(sp)
    enc = encoder(sp, 0)
    enc.timestamp = t + T
    s.on_frame("drive", enc)
    w = s.wait(t + T + 0.1 * T)  # a fresh sample: no wait, only the references already queued
    assert [x.bus for x in w.take] == ["control"] and not w.on
    assert w.take[0].enough() is False  # until the reference of k-1 is in
    w = s.wait(t + T + 0.6 * T)  # read half a period after it came: a backlog may be behind it
    assert [x.bus for x in w.take] == ["drive", "control"] and w.take[0].enough is None


def test_servo_counts_a_corrupt_acc_ref_and_never_applies_it():
    sp = spec()
    s, t = running_servo(sp)
    feed(s, "drive", encoder(sp, 0), t + T)
    s.take()
    feed(s, "drive", encoder(sp, 0), t + 2 * T)
    bad = sp.control.acc_ref(0, 1e3, counter=0)
    bad.data[0] ^= 0xFF  # the CRC no longer matches
    feed(s, "control", bad, t + 2 * T)
    assert s.corrupt == 1 and s.take() == [] and s.k == 1


def test_servo_shutdown_is_safe_to_call_twice_and_sends_torque_off_then_idle_once():
    sp = spec()
    s, _ = running_servo(sp)
    s.take()
    s.shutdown()
    s.shutdown()
    out = decoded(sp.drive, s.take())
    assert [(n, sig.get("Input_Torque", sig.get("Axis_Requested_State"))) for n, sig in out] == [
        ("Axis0_Set_Input_Torque", 0.0), ("Axis0_Set_Axis_State", AxisState.IDLE)]


def test_a_dry_run_servo_never_arms_its_axis():
    sp = spec(torque_enabled=False)
    s = ServoCore(sp, 0)
    s.poll(0.0)
    feed(s, "control", sp.control.node_status(NODE_CONTROLLER, NodeRole.CONTROLLER, NodeState.RUN, 0, 0, 0, 1), 1e-3)
    feed(s, "drive", sp.drive.heartbeat(0, 0, AxisState.IDLE), 2e-3)
    assert s.stage is Stage.RUN and s.take() == []
    feed(s, "drive", encoder(sp, 0), 3e-3)
    s.shutdown()
    names = [n for n, _ in decoded(sp.drive, [f for f in s.take() if f[0] == "drive"])]
    assert names == ["Axis0_Set_Axis_State"]  # only the always-safe IDLE


# ----------------------------------------------------------------------- controller
def joint_state(sp, j, k):
    return sp.control.joint_state(j, k, Q=0.0, Qd=0.0)


def test_controller_heartbeats_until_the_first_joint_state():
    sp = spec()
    c = ControllerCore(sp)
    for i in range(3):
        c.poll(i * 0.01)
    beats = decoded(sp.control, c.take())
    assert [n for n, _ in beats] == ["NodeStatus_0"] * 3 and c.next_wakeup() == pytest.approx(0.03)


def test_controller_lockstep_runs_cycle_k_when_every_joint_reported_k():
    sp = spec()
    c = ControllerCore(sp)
    c.poll(0.0)
    c.take()
    feed(c, "control", joint_state(sp, 0, 0), 1e-3)
    feed(c, "control", joint_state(sp, 1, 0), 1e-3)
    assert c.take() == [] and c.k == -1
    feed(c, "control", joint_state(sp, 2, 0), 1e-3)
    acc = [(n, s["Counter"]) for n, s in decoded(sp.control, c.take()) if n.startswith("AccRef")]
    assert acc == [("AccRef_J0", 0), ("AccRef_J1", 0), ("AccRef_J2", 0)] and c.k == 0


def test_controller_realtime_runs_at_half_a_period_with_the_late_joint_stale():
    sp = spec(lockstep=False)
    c = ControllerCore(sp)
    c.poll(0.0)
    c.take()
    feed(c, "control", joint_state(sp, 0, 0), 1e-3)
    feed(c, "control", joint_state(sp, 1, 0), 1e-3)
    assert c.take() == [] and c.next_wakeup() == pytest.approx(1e-3 + 0.5 * T)
    c.poll(1e-3 + 0.5 * T)
    acc = [n for n, _ in decoded(sp.control, c.take()) if n.startswith("AccRef")]
    assert acc == ["AccRef_J0", "AccRef_J1"] and c.stale == 1  # joint 2 never heard from: none


def test_controller_realtime_never_answers_a_joint_state_twice():
    """A joint still late at the next cycle's cutoff gets no AccRef for the JointState it
    answered already (its servo is a cycle on and would discard it as out of order); its
    next JointState is answered again."""
    sp = spec(lockstep=False)
    c = ControllerCore(sp)
    c.poll(0.0)
    c.take()

    def acc_refs():
        return [(n, s["Counter"]) for n, s in decoded(sp.control, c.take()) if n.startswith("AccRef")]

    for j in range(3):
        feed(c, "control", joint_state(sp, j, 0), 1e-3)
    assert acc_refs() == [("AccRef_J0", 0), ("AccRef_J1", 0), ("AccRef_J2", 0)]
    feed(c, "control", joint_state(sp, 0, 1), 2e-3)
    feed(c, "control", joint_state(sp, 1, 1), 2e-3)
    c.poll(2e-3 + 0.5 * T)  # joint 2 late: cycle 1 runs without it
    assert acc_refs() == [("AccRef_J0", 1), ("AccRef_J1", 1)] and c.stale == 1
    feed(c, "control", joint_state(sp, 2, 2), 3e-3)
    c.poll(3e-3 + 0.5 * T)
    assert acc_refs() == [("AccRef_J2", 2)] and c.stale == 3


def test_controller_realtime_declares_what_it_skips_for_newer_cycles_not_sent():
    """A cycle it never ran (the servos' next one came first) has no monitoring frame, and a
    JointState a newer one overtook gets no AccRef: both declared (`NotSent`) at its end."""
    sp = spec(lockstep=False)
    c = ControllerCore(sp)
    c.poll(0.0)
    for k, at in ((0, 1e-3), (3, 4e-3)):  # cycles 1 and 2 never reach it in time
        for j in range(3):
            feed(c, "control", joint_state(sp, j, k), at)
    c.take()
    assert c.k == 3 and not any(isinstance(e, ev.NotSent) for e in c.events)
    c.begin_stop(5e-3)
    got = {e.message: e.ranges for e in c.events if isinstance(e, ev.NotSent)}
    assert got == {"MonitorJoint_G0": ((1, 2),), **{f"AccRef_J{j}": ((1, 2),) for j in range(3)}}


def test_controller_waits_on_every_control_bus_and_takes_a_late_backlog_in_realtime():
    sp = spec(lockstep=False)
    c = ControllerCore(sp)
    c.poll(0.0)
    assert c.wait(0.0).on == tuple(sp.control_buses) and c.wait(0.0).until == pytest.approx(STATUS_PERIOD_S)
    feed(c, "control", joint_state(sp, 0, 0), 1e-3)
    c.on_frame("control", joint_state(sp, 1, 0))  # stamped 0, read at 1 ms: late
    assert [x.bus for x in c.wait(1e-3).take] == list(sp.control_buses)
    c.poll(1e-3)
    assert not c.wait(1e-3).take  # taken: the next wait is on the buses again
    c.begin_stop(2e-3)
    assert c.done  # a stop signal ends the controller at once (each servo holds on its own)


# ------------------------------------------------------------------------- emulator
def arm(sp, emu, now):
    dc = sp.drive
    for j in sp.cfg.joints:
        for m in (dc.set_controller_mode(j.node_id, ControlMode.TORQUE_CONTROL, 1),
                  dc.set_axis_state(j.node_id, AxisState.CLOSED_LOOP_CONTROL)):
            feed(emu, "drive", m, now)


def test_emulator_lockstep_samples_once_every_armed_axis_answered():
    sp = spec()
    emu = EmulatorCore(sp)
    emu.poll(0.0)
    assert not emu.running
    arm(sp, emu, 0.001)
    names = [n for n, _ in decoded(sp.drive, emu.take())]
    assert emu.running and names.count("Axis0_Get_Encoder_Estimates") == 1
    for j in sp.cfg.joints[:-1]:
        feed(emu, "drive", sp.drive.set_input_torque(j.node_id, 0.1), 0.002)
    assert emu.k == 0
    feed(emu, "drive", sp.drive.set_input_torque(sp.cfg.joints[-1].node_id, 0.1), 0.002)
    out = [n for n, _ in decoded(sp.drive, [f for f in emu.take() if f[0] == "drive"])]
    assert emu.k == 1 and out.count("Axis0_Get_Encoder_Estimates") == 1


def test_emulator_lockstep_says_how_to_wait_at_each_step_of_a_cycle_and_of_the_flow_control():
    sp = spec()
    emu = EmulatorCore(sp)
    emu.flow_window = 400  # as the process runner sets it
    for j in sp.cfg.joints:  # armed, as the runner's bring-up hands the commands over
        for m in (sp.drive.set_controller_mode(j.node_id, ControlMode.TORQUE_CONTROL, 1),
                  sp.drive.set_axis_state(j.node_id, AxisState.CLOSED_LOOP_CONTROL)):
            emu.on_frame("drive", m)
    assert emu.bring_up(0.0) and emu.wait(0.0) == Wait()  # the first sample is due: no wait
    emu.poll(0.0)  # held at the first checkpoint
    assert emu.at_checkpoint and emu.wait(0.0).take == (Take("control"),)  # the recorder's status first
    emu.poll(0.0)
    assert emu.sampled and emu.wait(0.0) == Wait(("drive",), emu.next_wakeup())  # the torques
    late = emu.next_wakeup()
    assert emu.wait(late).take == (Take("drive"),)  # the timeout due: what is queued first
    emu.recorder_cycle, emu.k, emu.sampled = 0, 500, False  # 500 cycles ahead of the recorder
    emu.poll(0.1)
    assert emu.wait(0.1) == Wait(take=(Take("control"),))  # a checkpoint
    emu.poll(0.1)
    assert emu.waiting_recorder and emu.wait(0.1).on == ("control",)
    emu.on_frame("control", sp.control.node_status(NODE_RECORDER, NodeRole.RECORDER, NodeState.RUN, 450, 0, 0, 1))
    emu.poll(0.1)
    assert not emu.waiting_recorder and emu.sampled


def test_emulator_says_how_to_wait_from_its_bring_up_to_the_serving_after_its_last_cycle():
    """Outside the cycles, on the drive buses until the next heartbeat; in realtime the bring-up's
    end starts the schedule and says so, its t0 on the wall clock in the log; under `hil up`
    (`serve_after`) the last cycle does not end the core, a stop does."""
    sp = spec(lockstep=False)
    hb = sp.cfg.emulator.heartbeat_period_s
    emu = EmulatorCore(sp, serve_after=True)
    emu.poll(0.0)
    assert not emu.running and not emu.done and emu.wait(0.0) == Wait(("drive",), hb)
    assert emu.wait(emu._bringup_deadline()).take == (Take("drive"),)  # the timeout due: what is queued first
    arm(sp, emu, 0.01)
    [schedule] = [e for e in emu.events if isinstance(e, ev.Schedule)]
    assert schedule == ev.Schedule(t0=emu.t0, period_s=T) and emu.t0 > 0.01
    assert schedule.fields(lambda t: round(t * 1e9) + 7) == {"t0_wall_ns": round(emu.t0 * 1e9) + 7, "period_s": T}
    emu.k = emu.n
    emu.poll(1.0)  # the last cycle run: its truth and counts
    assert emu.finished and not emu.done and emu.wait(1.0) == Wait(("drive",), emu.next_wakeup())
    assert emu.next_wakeup() <= 1.0 + hb  # still heartbeating to the drives' clients
    emu.begin_stop(1.1)
    assert emu.done
    plain = EmulatorCore(sp)
    plain.finished = True
    assert plain.done  # alone, the last cycle ends it


def test_emulator_realtime_says_how_to_wait_through_a_cycle_and_after_a_stall():
    """Sample k on the timer to its deadline, urgent, spinning the busy tail; mid-period on the
    timer, not on the torques; then the torques already queued, then the rest until the
    cutoff; periods a stall took are caught up at once, not urgently."""
    sp = spec(lockstep=False)
    emu = EmulatorCore(sp)
    arm(sp, emu, 0.0)  # the bring-up's end starts the cycles
    t0, busy = emu.t0, sp.cfg.runtime.busy_wait_s
    assert emu.wait(0.0) == Wait(until=t0, busy=busy, urgent=True)
    emu.poll(t0)
    assert emu.sampled and emu.wait(t0) == Wait(until=t0 + 0.5 * T)
    emu.poll(t0 + 0.5 * T)
    assert emu.wait(t0 + 0.5 * T) == Wait(take=(Take("drive"),))  # what came before mid-period
    emu.poll(t0 + 0.5 * T)
    assert emu.wait(t0 + 0.5 * T) == Wait(("drive",), emu.cutoff())
    assert emu.wait(emu.cutoff()).take == (Take("drive"),)  # the cutoff due: what is queued first
    emu.poll(emu.cutoff())  # no torques came: the plant steps with the held setpoints
    assert not emu.sampled and emu.wait(t0 + T).urgent
    assert emu.wait(t0 + 3.2 * T) == Wait()  # a stall took two periods: caught up now, calmly
    emu.poll(t0 + 3.2 * T)
    assert emu.k == 3 and emu.skipped == 2 and not emu.sampled
    assert emu.wait(t0 + 4.5 * T) == Wait(until=t0 + 3 * T, busy=busy, urgent=True)  # then the sample, urgent
    emu.poll(t0 + 4.5 * T)  # though catching up took another period: caught up again, and sampled
    assert emu.k == 4 and emu.skipped == 3 and emu.sampled and not emu.caught_up


def test_emulator_latches_a_command_that_follows_the_periods_torque():
    sp = spec()
    emu = EmulatorCore(sp)
    arm(sp, emu, 0.0)
    emu.take()
    node0 = sp.cfg.joints[0].node_id
    feed(emu, "drive", sp.drive.set_input_torque(node0, 0.1), 1e-3)
    feed(emu, "drive", sp.drive.set_axis_state(node0, AxisState.IDLE), 1e-3)  # before the others answered
    assert emu.axes[0].torque_enabled  # latched for the next period
    for j in sp.cfg.joints[1:]:
        feed(emu, "drive", sp.drive.set_input_torque(j.node_id, 0.1), 1e-3)
    assert emu.k == 1 and not emu.axes[0].torque_enabled
    tick = dict(decoded(sp.sim_codec, [f for f in emu.take() if f[0] == "sim"]))["SimTick"]
    assert tick["Applied"] == 0b111  # period 0 ran with every axis that answered it


def test_simtick_says_which_of_twelve_axes_applied_torque():
    """SimTick's Applied is a bit an axis (16 in sim.dbc): the ninth to the twelfth too."""
    sp = BenchSpec.build(one_drive_bus(config.load("dual-arm12")[0]), {"*": "udp"}, lockstep=True)
    emu = EmulatorCore(sp)
    arm(sp, emu, 0.0)
    emu.take()
    for j in sp.cfg.joints:
        feed(emu, "drive", sp.drive.set_input_torque(j.node_id, 0.0), 1e-3)
    tick = dict(decoded(sp.sim_codec, [f for f in emu.take() if f[0] == "sim"]))["SimTick"]
    assert emu.k == 1 and tick["Applied"] == (1 << 12) - 1


def test_emulator_never_applies_a_malformed_drive_frame_and_counts_it():
    """ODrive's CANSimple has no CRC: a command too short for its signals, or longer than
    classic CAN carries, is never applied; the axis counts the short one (it feeds the
    watchdog, as the firmware's receive path does) and the emulator the long one."""
    sp = spec()
    emu = EmulatorCore(sp)
    arm(sp, emu, 0.0)
    emu.take()
    nodes = [j.node_id for j in sp.cfg.joints]
    good = sp.drive.set_input_torque(nodes[0], 0.1)
    for data in (bytes(good.data)[:3], bytes(good.data) + bytes(4)):
        bad = sp.drive.set_input_torque(nodes[0], 5.0)
        bad.data = bytearray(data)
        feed(emu, "drive", bad, 1e-3)
    assert emu.axes[0].input_torque == 0.0 and not emu.axes[0].torque_seen
    assert emu.axes[0].malformed_frames == 1 and emu.malformed() == 2
    feed(emu, "drive", good, 1e-3)
    assert emu.axes[0].input_torque == pytest.approx(0.1)
    for n in nodes[1:]:
        feed(emu, "drive", sp.drive.set_input_torque(n, 0.1), 1e-3)
    assert emu.k == 1  # the period waited for the well-formed torque, not the malformed one


def test_emulator_skip_integrates_missed_periods_and_says_which():
    sp = spec(lockstep=False)
    emu = EmulatorCore(sp)
    emu.k = 5
    emu.skip(9)
    assert emu.k == 9 and emu.skipped == 4 and emu.events == [ev.Skipped(cycle=5, count=4)]
    assert emu.take() == []  # no stale sample is sent


def test_a_run_says_how_many_periods_its_emulator_did_not_run_in_time():
    from hil.bench.supervisor import RunResult

    emu = EmulatorCore(spec(lockstep=False))
    emu.start(0.0)
    emu.skip(4)
    emu.slip(3)
    emu.finish()  # its done event, as the runner reports it to the supervisor
    events = [{"node": "emulator", "event": e.name, **e.fields()} for e in emu.events]
    assert RunResult(None, True, "complete", 10, 10, 1.0, events, {}).periods_not_run == (4, 3)
    assert RunResult(None, True, "complete", 10, 10, 1.0, [], {}).periods_not_run == (0, 0)


def test_emulator_withholds_a_dropped_out_encoder_and_leaves_its_loss_to_the_servo():
    cfg = one_drive_bus(config.load("fault-encoder-dropout")[0])
    (f,) = cfg.faults
    cfg.faults = [f.model_copy(update={"at_cycle": 1})]
    sp = BenchSpec.build(cfg, {"*": "udp"}, lockstep=True)
    emu = EmulatorCore(sp)
    arm(sp, emu, 0.0)
    emu.take()
    for j in sp.cfg.joints:  # period 0: every axis answers; sample 1 drops the elbow's out
        feed(emu, "drive", sp.drive.set_input_torque(j.node_id, 0.1), 1e-3)
    names = [n for n, _ in decoded(sp.drive, [fr for fr in emu.take() if fr[0] == "drive"])]
    dropped = sp.cfg.joints[f.joint].node_id
    assert emu.k == 1 and f"Axis{dropped}_Get_Encoder_Estimates" not in names
    assert names.count("Axis0_Get_Encoder_Estimates") == 1
    assert ev.FaultInjected("encoder_dropout", f"servo{f.joint}", cycle=1, axis=dropped) in emu.events
    # the cycle goes on without the elbow's torque; the elbow's servo, without samples, times
    # out (at half the lockstep timeout) before the controller would on its JointState
    assert emu.pending == {j.node_id for j in sp.cfg.joints} - {dropped}
    for j in sp.cfg.joints:
        if j.node_id != dropped:
            feed(emu, "drive", sp.drive.set_input_torque(j.node_id, 0.1), 2e-3)
    assert emu.k == 2
    assert ServoCore(sp, f.joint).input_timeout == cfg.runtime.lockstep_timeout_s / 2


def test_servo_never_lets_a_delayed_old_acc_ref_replace_a_newer_one():
    sp = spec()
    s, t = running_servo(sp)
    feed(s, "drive", encoder(sp, 0), t + T)  # cycle 0: no AccRef needed
    feed(s, "control", sp.control.acc_ref(0, 0.5, 0), t + T)  # AccRef(0), for cycle 1
    feed(s, "control", sp.control.acc_ref(0, 9.0, 255), t + T)  # an old one (cycle -1), late
    assert s.out_of_order == 1 and s.ref_in()
    s.take()
    feed(s, "drive", encoder(sp, 0), t + 2 * T)
    js = joint_state_out(sp, s)
    assert js["Counter"] == 1 and js["AccRefStale"] == 0 and s.stale == 0


def test_controller_lockstep_takes_up_the_cycle_every_joint_reports_after_missing_some():
    """Back on the bus after a bus-off, the JointStates of the cycles it never heard gone: it
    runs the cycle every joint now reports, counting the missed ones; an old copy is ignored."""
    sp = spec()
    c = ControllerCore(sp)
    c.poll(0.0)
    for j in range(3):
        feed(c, "control", joint_state(sp, j, 0), 1e-3)
    assert c.k == 0
    c.take()
    feed(c, "control", joint_state(sp, 0, 3), 4e-3)
    feed(c, "control", joint_state(sp, 1, 3), 4e-3)
    feed(c, "control", joint_state(sp, 2, 255), 4e-3)  # from behind (cycle -1): an old copy, not applied
    assert c.k == 0
    feed(c, "control", joint_state(sp, 2, 3), 4e-3)
    acc = [(n, s["Counter"]) for n, s in decoded(sp.control, c.take()) if n.startswith("AccRef")]
    assert c.k == 3 and c.missed == 2 and acc == [(f"AccRef_J{j}", 3) for j in range(3)]
    assert ev.Resynced(cycle=3, missed=2) in c.events
