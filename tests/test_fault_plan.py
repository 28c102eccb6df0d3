"""Tier 1: fault injection without a bus. The plan applied to a node's outbox, the emulated
drives' faults, and scenarios built on others (`extends:`)."""

from __future__ import annotations

import pytest

from firmware_sim.odrive import AxisState, ControlMode
from hil import config
from hil.emulator.core import EmulatorCore
from hil.errors import ConfigError, DecodeError
from hil.logfile import events as ev
from hil.runtime.faults import BABBLE_ID, FaultPlan, Faulted, faulted
from hil.runtime.spec import BenchSpec
from tests.conftest import one_drive_bus


def spec_with(faults: list[dict], **kw) -> BenchSpec:
    cfg = one_drive_bus(config.load("paper-fig15")[0])
    data = cfg.model_dump()
    data["faults"] = faults
    return BenchSpec.build(config.from_dict(data), {"*": "udp"}, lockstep=True, **kw)


def acc_refs(sp, n, start=0):
    return [("control", sp.control.acc_ref(1, 1.0, counter=k)) for k in range(start, start + n)]


def corrupt_count(sp, frames) -> int:
    bad = 0
    for _, m in frames:
        try:
            sp.control.decode(m.arbitration_id, bytes(m.data))
        except DecodeError:
            bad += 1
    return bad


def test_corrupt_hits_count_frames_of_its_message_from_its_cycle_on():
    sp = spec_with([{"kind": "corrupt", "message": "AccRef_J1", "count": 2, "at_cycle": 10}])
    plan = FaultPlan(sp, "controller")
    assert corrupt_count(sp, plan.outgoing(acc_refs(sp, 1), cycle=9)) == 0  # not yet
    other = [("control", sp.control.acc_ref(0, 1.0, counter=10))]
    assert corrupt_count(sp, plan.outgoing(other, cycle=10)) == 0  # another message
    assert [corrupt_count(sp, plan.outgoing(acc_refs(sp, 1, k), cycle=k)) for k in range(10, 14)] == [1, 1, 0, 0]


def test_corrupt_with_a_probability_is_seeded():
    f = [{"kind": "corrupt", "message": "AccRef_J1", "probability": 0.3, "at_cycle": 0}]
    runs = []
    for _ in range(2):
        sp = spec_with(f)
        plan = FaultPlan(sp, "controller")
        runs.append([corrupt_count(sp, plan.outgoing(acc_refs(sp, 1, k), cycle=k)) for k in range(200)])
    assert runs[0] == runs[1] and 30 < sum(runs[0]) < 90


def test_babble_floods_the_top_priority_id_for_its_duration_from_its_node_only():
    sp = spec_with([{"kind": "babble", "node": "emulator", "at_cycle": 5, "duration_s": 0.003,
                     "frames_per_cycle": 4}])
    assert not FaultPlan(sp, "controller").active
    plan = FaultPlan(sp, "emulator")
    per_cycle = [len([m for _, m in plan.outgoing([], cycle=k) if m.arbitration_id == BABBLE_ID])
                 for k in range(3, 10)]
    assert per_cycle == [0, 0, 4, 4, 4, 0, 0]


def test_a_core_off_the_bus_hears_nothing_and_sends_nothing_then_rejoins():
    """bus_off around the emulator core (`Faulted`): for its window, frames to it are lost and
    counted, what it makes (taken, or sent at once) never leaves; the plan's events join the
    core's. A node without faults gets its core as it is."""
    sp = spec_with([{"kind": "bus_off", "node": "emulator", "at_cycle": 0, "duration_s": 0.01}])
    t = [0.0]
    emu = faulted(EmulatorCore(sp), sp, lambda: t[0])
    assert isinstance(emu, Faulted) and faulted(EmulatorCore(sp), spec_with([]), lambda: 0.0).__class__ is EmulatorCore
    node = sp.cfg.joints[0].node_id
    emu.on_frame("drive", sp.drive.set_axis_state(node, AxisState.CLOSED_LOOP_CONTROL))
    assert emu.plan.lost_off_bus == 1 and emu.axes[0].state != AxisState.CLOSED_LOOP_CONTROL  # never heard
    emu.emit("drive", sp.drive.set_input_torque(node, 0.0))  # stands in for a frame the core makes
    assert emu.take() == [] and ev.FaultInjected("bus_off", "emulator", cycle=0,
                                                                  duration_s=0.01) in emu.events
    sent = []
    emu.send_now = lambda bus, msg: sent.append(msg)
    emu.emit("drive", sp.drive.set_input_torque(node, 0.0))
    assert sent == [] and emu.plan.lost_off_bus == 3
    t[0] = 0.02  # rejoined
    emu.on_frame("drive", sp.drive.set_controller_mode(node, ControlMode.TORQUE_CONTROL, 1))
    emu.on_frame("drive", sp.drive.set_axis_state(node, AxisState.CLOSED_LOOP_CONTROL))
    torque = sp.drive.set_input_torque(node, 0.0)
    emu.emit("drive", torque)
    assert emu.axes[0].torque_enabled and sent[-1] is torque and emu.plan.lost_off_bus == 3


def test_a_stuck_encoder_freezes_its_estimate_for_its_window():
    sp = spec_with([{"kind": "encoder_stuck", "joint": 0, "at_cycle": 0, "duration_s": 0.002}])
    emu = EmulatorCore(sp)
    node = sp.cfg.joints[0].node_id
    emu.plant.pll_pos[0] = 1.0
    first = emu.sample()
    frames = dict((m.arbitration_id, m) for _, m in emu.take())
    enc = sp.drive.decode(sp.drive.message(f"Axis{node}_Get_Encoder_Estimates").frame_id,
                          bytes(frames[sp.drive.message(f"Axis{node}_Get_Encoder_Estimates").frame_id].data))[1]
    assert enc["Pos_Estimate"] == pytest.approx(float(first.pos_rev[0]))
    emu.plant.pll_pos[0] = 2.0  # the plant moves on; the drive's estimate does not
    emu.k = 1
    emu.sample()
    fid = sp.drive.message(f"Axis{node}_Get_Encoder_Estimates").frame_id
    enc = next(sp.drive.decode(fid, bytes(m.data))[1] for _, m in emu.take() if m.arbitration_id == fid)
    assert enc["Pos_Estimate"] == pytest.approx(1.0)


def test_a_drive_that_reports_an_error_disarms_and_says_so_at_once():
    sp = spec_with([{"kind": "drive_error", "joint": 1, "error": 0x40, "at_cycle": 0}])
    emu = EmulatorCore(sp)
    dc = sp.drive
    for j in sp.cfg.joints:
        for m in (dc.set_controller_mode(j.node_id, ControlMode.TORQUE_CONTROL, 1),
                  dc.set_axis_state(j.node_id, AxisState.CLOSED_LOOP_CONTROL)):
            emu.on_frame("drive", m)
    emu.poll(0.0)
    emu.take()
    for j in sp.cfg.joints:
        emu.on_frame("drive", dc.set_input_torque(j.node_id, 0.0))
    emu.poll(0.001)  # period 0 runs: the error comes up with it
    node = sp.cfg.joints[1].node_id
    hb = [dc.decode(m.arbitration_id, bytes(m.data))[1] for _, m in emu.take()
          if m.arbitration_id == dc.message(f"Axis{node}_Heartbeat").frame_id]
    assert hb and hb[0]["Axis_State"] == AxisState.IDLE and hb[0]["Axis_Error"] & 0x40
    assert not emu.axes[1].armed and emu.axes[0].armed


def test_a_scenario_extends_another_and_overrides_what_it_names(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("extends: paper-fig15\nname: mine\nduration_s: 1.0\nemulator: {substeps: 8}\n")
    cfg, _ = config.load(str(p))
    base, _ = config.load("paper-fig15")
    assert cfg.name == "mine" and cfg.duration_s == 1.0 and cfg.emulator.substeps == 8
    assert cfg.emulator.payload == base.emulator.payload and cfg.trajectory == base.trajectory  # kept
    p.write_text("extends: nope\n")
    with pytest.raises(ConfigError, match="extends"):
        config.load(str(p))


def test_a_scenario_extends_one_that_extends_another(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("extends: fault-babble\nname: mine\nduration_s: 1.3\n")
    cfg, _ = config.load(str(p))
    babble, fig15 = config.load("fault-babble")[0], config.load("paper-fig15")[0]
    assert babble.faults and cfg.faults == babble.faults and cfg.limits == babble.limits  # from fault-babble
    assert cfg.trajectory == fig15.trajectory and cfg.emulator.payload == fig15.emulator.payload  # from its base
    assert cfg.name == "mine" and cfg.duration_s == 1.3


def test_a_fault_needs_its_target_and_a_time():
    with pytest.raises(ConfigError, match="needs node"):
        spec_with([{"kind": "kill", "at_s": 1.0}])
    with pytest.raises(ConfigError, match="at_cycle or at_s"):
        spec_with([{"kind": "kill", "node": "servo0"}])


def test_bus_off_loses_both_ways_for_its_duration_on_the_nodes_clock_then_rejoins():
    sp = spec_with([{"kind": "bus_off", "node": "controller", "at_cycle": 10, "duration_s": 0.5}])
    plan = FaultPlan(sp, "controller")
    assert FaultPlan(sp, "servo0").active is False  # only the node named
    heard = []

    class Core:
        k = 9

        def on_frame(self, bus, msg):
            heard.append(msg)
    now = [0.0]
    core = Faulted(Core(), plan, lambda: now[0])
    assert len(plan.outgoing(acc_refs(sp, 1), cycle=9, now=0.0)) == 1  # not yet
    core.on_frame("control", acc_refs(sp, 1)[0][1])
    assert len(heard) == 1
    assert plan.outgoing(acc_refs(sp, 2), cycle=10, now=1.0) == []  # off from its cycle 10 on ...
    core.k = 10
    now[0] = 1.4  # ... for 0.5 s of its clock, whatever its cycles do (they stop: it hears nothing)
    core.on_frame("control", acc_refs(sp, 1)[0][1])
    assert plan.outgoing(acc_refs(sp, 1), cycle=10, now=1.4) == []  # still off: lost both ways
    assert len(heard) == 1 and plan.lost_off_bus == 4
    assert isinstance(plan.events[0], ev.FaultInjected) and plan.events[0].target == "controller"
    now[0] = 1.5
    core.on_frame("control", acc_refs(sp, 1)[0][1])  # back on the bus
    assert len(heard) == 2 and len(plan.outgoing(acc_refs(sp, 1), cycle=10, now=1.5)) == 1
    assert plan.events[-1] == ev.BusRejoined(node="controller", cycle=10, lost=4)


def test_a_fault_naming_a_node_the_bench_has_not_is_refused():
    with pytest.raises(ConfigError, match="servo7"):
        spec_with([{"kind": "bus_off", "node": "servo7", "at_cycle": 10}])
