"""Robot emulator (hil/emulator/): Plant (with its encoder PLL) and Axis (more in test_odrive.py).

The references come from Pinocchio's own dynamics algorithms on the plant's model and
from the arm3 geometry, not from running the emulator.
"""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pinocchio as pin
import pytest

from firmware_sim.servo import ServoParams, joint_from_encoder, motor_torque
from hil import config
from hil.runtime.spec import BenchSpec
from hil.transport.bus import open_for
from firmware_sim.odrive import AxisError, AxisState, ControlMode
from hil.emulator.axis import Axis
from hil.emulator.plant import Plant
from hil.emulator.node import EmulatorNode
from hil.kinematics import load_model
from hil.runtime.lifecycle import Clock, Status, StopFlag
from hil.protocol.cansimple import command_of
from tests.conftest import one_drive_bus


def handle(axis, message: str, signals: dict, now: float | None = None) -> bool:
    """A decoded frame to the axis, as the emulator hands it over: its typed command."""
    return axis.handle(command_of(message, signals), now)

L1, L2 = 0.40, 0.35  # arm3 upper arm and forearm
G0 = 9.81
Q0 = np.array([0.3, -0.2, 0.9])


def base_cfg():
    return one_drive_bus(config.load("paper-fig15")[0])


def ideal_cfg():
    """No friction, ripple or torque-constant error, no payload."""
    cfg = base_cfg()
    for j in cfg.joints:
        j.plant.viscous = 0.0
        j.plant.coulomb = 0.0
        j.plant.ripple = 0.0
        j.plant.kt_ratio = 1.0
    cfg.emulator.payload.mass = 0.0
    return cfg


def fresh_model(cfg) -> pin.Model:
    return load_model(config.urdf_path(cfg), [j.name for j in cfg.joints])


def make_plant(cfg, q0=Q0) -> Plant:
    return Plant(cfg, fresh_model(cfg), np.array(q0, dtype=float))


def gravity(plant: Plant, q=None) -> np.ndarray:
    q = plant.q if q is None else q
    return pin.computeGeneralizedGravity(plant.model, plant.model.createData(), q).copy()


def to_motor(plant: Plant, tau_joint: np.ndarray) -> np.ndarray:
    return tau_joint / (plant.gear * plant.dirn)


ALL = np.ones(3, dtype=bool)


# ------------------------------------------------------------------ statics and energy
def test_gravity_hold():
    cfg = ideal_cfg()
    cfg.joints[1].direction = -1  # exercise the mapping to the motor side
    cfg.joints[2].gear_ratio = 80.0
    plant = make_plant(cfg)
    q_start = plant.q.copy()
    for _ in range(500):  # 0.5 s
        plant.step(to_motor(plant, gravity(plant)), ALL)
    assert np.max(np.abs(plant.q - q_start)) < 1e-9
    assert np.max(np.abs(plant.v)) < 1e-9


def test_gravity_hold_is_sensitive_to_the_motor_mapping():
    """Control for the previous test: ignoring the direction lets the shoulder fall."""
    cfg = ideal_cfg()
    cfg.joints[1].direction = -1
    plant = make_plant(cfg)
    q_start = plant.q.copy()
    for _ in range(100):
        plant.step(gravity(plant) / plant.gear, ALL)
    assert abs(plant.q[1] - q_start[1]) > 1e-3


def test_energy_is_conserved_without_friction():
    cfg = ideal_cfg()
    plant = make_plant(cfg, [0.3, -0.2, 0.9])  # not an equilibrium: the arm falls and swings
    plant.v[:] = [0.5, 0.0, 0.0]
    E0 = plant.energy()
    E, kinetic = [E0], []
    for _ in range(500):  # 0.5 s
        plant.step(np.zeros(3), ALL)
        E.append(plant.energy())
        M = pin.crba(plant.model, plant.model.createData(), plant.q)
        M = np.triu(M) + np.triu(M, 1).T
        kinetic.append(0.5 * plant.v @ M @ plant.v)
    E = np.array(E)
    assert max(kinetic) > 2.0  # J: the arm really moved
    assert np.max(np.abs(E - E0)) <= 0.005 * abs(E0)
    # bounded oscillation, not a drift: the late mean is back at E0 within 0.02 %
    assert abs(E[-50:].mean() - E0) <= 2e-4 * abs(E0)
    # the energy error stays a small fraction of the energy exchanged
    assert np.max(np.abs(E - E0)) <= 0.01 * max(kinetic)


def test_rotor_inertia_is_armature():
    cfg = ideal_cfg()
    cfg.joints[0].plant.rotor_inertia = 2e-4
    cfg.joints[2].gear_ratio = 60.0
    plant = make_plant(cfg)
    bare = fresh_model(cfg)
    bare.armature = np.zeros(3)
    q = np.array([0.2, -0.5, 1.1])
    M_plant = pin.crba(plant.model, plant.model.createData(), q)
    M_bare = pin.crba(bare, bare.createData(), q)
    M_plant = np.triu(M_plant) + np.triu(M_plant, 1).T
    M_bare = np.triu(M_bare) + np.triu(M_bare, 1).T
    expected = np.array([2e-4 * 100.0 ** 2, 5e-5 * 100.0 ** 2, 5e-5 * 60.0 ** 2])
    np.testing.assert_allclose(np.diag(M_plant - M_bare), expected, rtol=1e-12)
    np.testing.assert_allclose(M_plant - M_bare - np.diag(expected), 0.0, atol=1e-12)


@pytest.mark.parametrize("com_x", [0.0, 0.05])
def test_payload_adds_gravity_torque(com_x):
    mass = 1.5
    cfg0 = ideal_cfg()
    cfg1 = ideal_cfg()
    cfg1.emulator.payload.mass = mass
    cfg1.emulator.payload.com = [com_x, 0.0, 0.0]  # tool frame: x along the forearm
    q = np.array([0.4, -0.3, 0.8])
    p0, p1 = make_plant(cfg0, q), make_plant(cfg1, q)
    dg = gravity(p1) - gravity(p0)
    # holding torque = dV/dq, V = m g z; positive shoulder/elbow angles lower the tool
    lever_elbow = (L2 + com_x) * math.cos(q[1] + q[2])
    lever_shoulder = L1 * math.cos(q[1]) + lever_elbow
    np.testing.assert_allclose(dg, [0.0, -mass * G0 * lever_shoulder, -mass * G0 * lever_elbow],
                               rtol=1e-6, atol=1e-9)


# ------------------------------------------------------------------ Axis (CANSimple)
def closed_loop_torque(a: Axis) -> Axis:
    handle(a, "Set_Controller_Mode", {"Control_Mode": ControlMode.TORQUE_CONTROL, "Input_Mode": 1})
    handle(a, "Set_Axis_State", {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL})
    return a


def test_axis_torque_needs_closed_loop_and_torque_mode():
    a = Axis(0)
    assert a.state == AxisState.IDLE and not a.torque_enabled
    assert handle(a, "Set_Axis_State", {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL})
    assert a.state == AxisState.CLOSED_LOOP_CONTROL
    assert not a.torque_enabled  # still in ODrive's default position control
    handle(a, "Set_Controller_Mode", {"Control_Mode": ControlMode.TORQUE_CONTROL, "Input_Mode": 1})
    assert a.torque_enabled
    handle(a, "Set_Axis_State", {"Axis_Requested_State": AxisState.IDLE})
    assert not a.torque_enabled


def test_unarmed_axes_are_braked_in_the_plant():
    cfg = ideal_cfg()
    plant = make_plant(cfg)
    axes = [Axis(j.node_id) for j in cfg.joints]
    q_start = plant.q.copy()
    # nothing armed: torques are sent but not applied; every joint braked
    for a in axes:
        handle(a, "Set_Input_Torque", {"Input_Torque": 0.3})
    enabled = np.array([a.torque_enabled for a in axes])
    assert not enabled.any()
    for _ in range(20):
        plant.step(np.array([a.input_torque for a in axes]), enabled)
    np.testing.assert_array_equal(plant.q, q_start)
    np.testing.assert_array_equal(plant.v, 0.0)

    # base and elbow armed in torque mode, shoulder in closed loop but position mode
    closed_loop_torque(axes[0])
    closed_loop_torque(axes[2])
    handle(axes[1], "Set_Axis_State", {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL})
    enabled = np.array([a.torque_enabled for a in axes])
    np.testing.assert_array_equal(enabled, [True, False, True])
    g = gravity(plant)
    cmd = to_motor(plant, g)
    cmd[1] = 0.8  # a large shoulder torque that must not act
    for _ in range(100):
        plant.step(cmd, enabled)
    assert plant.q[1] == q_start[1] and plant.v[1] == 0.0
    assert np.max(np.abs(plant.q - q_start)) < 1e-9  # the free joints are gravity compensated

    # elbow released with zero torque: it starts to fall at a = -g_2 / M_22
    M = pin.crba(plant.model, plant.model.createData(), plant.q)
    cmd[2] = 0.0
    plant.step(cmd, enabled)
    assert plant.q[1] == q_start[1] and plant.v[1] == 0.0
    assert plant.v[2] == pytest.approx(-g[2] / M[2, 2] * cfg.period_s, rel=0.02)
    assert abs(plant.v[0]) < 1e-9  # base: reaction from the elbow only, tiny at rest


def test_estop_latches_until_clear_errors():
    a = closed_loop_torque(Axis(1))
    handle(a, "Set_Input_Torque", {"Input_Torque": 0.2})
    assert a.torque_enabled
    assert handle(a, "Estop", {})
    assert a.error == AxisError.ESTOP_REQUESTED == 0x02000000  # ODriveError of firmware 0.6
    assert a.state == AxisState.IDLE and a.input_torque == 0.0 and not a.torque_enabled
    assert not handle(a, "Set_Axis_State", {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL})
    assert a.state == AxisState.IDLE and not a.torque_enabled
    assert handle(a, "Clear_Errors", {})
    assert a.error == 0
    assert handle(a, "Set_Axis_State", {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL})
    assert a.torque_enabled


# ------------------------------------------------------------------ sensing
def test_plant_pll_converges_for_constant_velocity():
    cfg = ideal_cfg()
    cfg.joints[0].direction = -1
    plant = make_plant(cfg)
    plant.v[:] = [0.5, 0.0, 0.0]  # base yaw spins freely; shoulder and elbow braked
    enabled = np.array([True, False, False])
    sp = ServoParams(J_n=1.2, K_tn=10.0, g=700.0, T=cfg.period_s, tau_max=60.0,
                     gear_ratio=cfg.joints[0].gear_ratio, direction=-1, stale_cycles=cfg.servo.stale_cycles,
                     hold_K1=cfg.servo.hold_K1, hold_K2=cfg.servo.hold_K2)
    vm_true = -1 * 0.5 * 100.0 / (2 * math.pi)  # motor rev/s
    cpr = cfg.joints[0].plant.encoder_cpr
    vel, qs, qds = [], [], []
    for _ in range(100):
        plant.step(np.zeros(3), enabled)
        s = plant.sample()
        assert s.q_dot[0] == pytest.approx(0.5, rel=1e-12)  # constant velocity (no torque, no friction)
        vel.append(s.vel_rev_s[0])
        q_est, qd_est = joint_from_encoder(sp, s.pos_rev[0], s.vel_rev_s[0])
        qs.append(q_est - s.q[0])
        qds.append(qd_est)
    vel = np.array(vel[50:])
    assert vel.mean() == pytest.approx(vm_true, rel=1e-3)
    assert np.max(np.abs(vel - vm_true)) < 0.01 * abs(vm_true)
    # position within two encoder counts, in joint radians
    count = 2 * math.pi / (100.0 * cpr)
    assert np.max(np.abs(qs[50:])) < 2 * count
    assert np.mean(qds[50:]) == pytest.approx(0.5, rel=1e-3)  # back to the joint side, sign included


def test_pll_steps_between_substeps_read_the_encoder_along_the_motion():
    """`emulator.pll_substeps`: the drive's PLL runs several steps within one integration
    substep, reading the encoder where the joint is along that substep's velocity. At a
    constant velocity the motion is exact at any substep, so 2 substeps with 8 PLL steps give
    the PLL estimates of 8 substeps, and not those of 2 PLL steps."""
    def run(substeps: int, pll: int | None) -> np.ndarray:
        cfg = ideal_cfg()
        cfg.emulator.substeps, cfg.emulator.pll_substeps = substeps, pll
        plant = make_plant(cfg)
        plant.v[:] = [0.5, 0.0, 0.0]  # base yaw spins freely; shoulder and elbow braked
        out = []
        for _ in range(30):
            plant.step(np.zeros(3), np.array([True, False, False]))
            s = plant.sample()
            out.append((s.pos_rev[0], s.vel_rev_s[0]))
        return np.array(out)

    fine, split, coarse = run(8, None), run(2, 8), run(2, None)
    assert np.allclose(split, fine, rtol=1e-9, atol=1e-9)
    assert not np.allclose(coarse, fine, rtol=1e-3, atol=1e-6)  # the test tells them apart


def test_sample_tau_dis_is_eq3():
    """tau_dis = K_tn i - J_n q_ddot, with the plant's real acceleration, all disturbances on."""
    cfg = base_cfg()  # fig15: friction, ripple, kt error and a 1 kg payload
    cfg.emulator.substeps = 1  # one acceleration per period, so q_ddot = delta v / T exactly
    cfg.joints[1].direction = -1
    plant = make_plant(cfg)
    plant.v[:] = [0.2, -0.3, 0.4]
    sc = cfg.servo
    sps = [ServoParams(j.J_n, j.K_tn, j.g, cfg.period_s, j.tau_max, j.gear_ratio, j.direction, sc.stale_cycles,
                       sc.hold_K1, sc.hold_K2) for j in cfg.joints]
    T = cfg.period_s
    for k in range(5):
        tau_nominal = np.array([5.0, -20.0 + 3 * k, -8.0])  # K_tn i_q, joint side
        cmd = np.array([motor_torque(sp, t) for sp, t in zip(sps, tau_nominal)])
        q, v = plant.q.copy(), plant.v.copy()
        # eq. (1) at (q, v): real torque with the K_t error and ripple, friction, dynamics
        motor_rev = plant.dirn * q * plant.gear / (2 * math.pi)
        ripple = np.array([1.0 + j.plant.ripple * math.sin(2 * math.pi * j.plant.ripple_per_rev * mr + ph)
                           for j, mr, ph in zip(cfg.joints, motor_rev, plant.ripple_phase)])
        kt = np.array([j.plant.kt_ratio for j in cfg.joints])
        visc = np.array([j.plant.viscous for j in cfg.joints])
        coul = np.array([j.plant.coulomb for j in cfg.joints])
        eps = np.array([j.plant.coulomb_vel_eps for j in cfg.joints])
        tau = tau_nominal * kt * ripple - visc * v - coul * np.tanh(v / eps)
        d = plant.model.createData()
        M = pin.crba(plant.model, d, q)
        M = np.triu(M) + np.triu(M, 1).T
        qdd_ref = np.linalg.solve(M, tau - pin.rnea(plant.model, d, q, v, np.zeros(3)))

        plant.step(cmd, ALL)
        qdd = (plant.v - v) / T  # the acceleration the plant integrated
        np.testing.assert_allclose(qdd, qdd_ref, rtol=1e-9, atol=1e-9)
        J_n = np.array([j.J_n for j in cfg.joints])
        np.testing.assert_allclose(plant.sample().tau_dis, tau_nominal - J_n * qdd, rtol=1e-9, atol=1e-9)


def test_same_seed_same_samples():
    def run(seed):
        cfg = base_cfg()
        cfg.seed = seed
        plant = make_plant(cfg)
        g = gravity(plant)
        out = []
        for k in range(200):
            plant.step(to_motor(plant, g * (1.0 + 0.3 * math.sin(0.05 * k))), ALL)
            out.append(plant.sample())
        return out

    a, b, c = run(7), run(7), run(8)
    for sa, sb in zip(a, b):
        for f in ("pos_rev", "vel_rev_s", "q", "q_dot", "tau_dis"):
            np.testing.assert_array_equal(getattr(sa, f), getattr(sb, f))
    assert any(not np.array_equal(sa.pos_rev, sc.pos_rev) for sa, sc in zip(a, c))


class SteppedClock(Clock):
    """Time that moves only when slept on, exactly to the deadline; one sleep overruns by
    `stall_s`, as if the machine took the CPU away."""

    def __init__(self, stall_at: int, stall_s: float):
        self.t, self.sleeps, self.stall_at, self.stall_s = 100.0, 0, stall_at, stall_s

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float, busy_tail: float = 0.0) -> None:
        self.t = max(self.t, deadline)
        self.sleeps += 1
        if self.sleeps == self.stall_at:
            self.t += self.stall_s


class StopAfterRun(StopFlag):
    def __init__(self, done):
        super().__init__(install=False)
        self.done = done

    def __bool__(self) -> bool:
        return self.done()


def test_realtime_emulator_skips_the_cycles_a_stall_took_and_logs_them():
    """A stall of 3.2 periods in the middle of cycle 5: cycles 6 and 7 are due before the
    emulator can sample again, so they are integrated but never sampled; the event names them,
    and the frames on the buses agree (no encoder sample, no SimTick for them)."""
    cfg = base_cfg()
    cfg.duration_s = 12 * cfg.period_s
    spec = BenchSpec.build(cfg, {"*": "udp"})
    status = io.StringIO()
    # streaming from power-on (`free_run`: no bring-up to wait for), two sleeps a cycle (to the
    # deadline, to mid-period): sleep 12 is cycle 5's second
    node = EmulatorNode(spec, free_run=True, status=Status("emulator", stream=status),
                        clock=SteppedClock(12, 3.2 * cfg.period_s), stop=StopAfterRun(lambda: node.cycle >= cfg.cycles))
    sim, drive = open_for(spec.buses["sim"]), open_for(spec.buses["drive"])
    try:
        node.configure()
        node.run()
        frames = {"sim": [], "drive": []}
        for name, bus in (("sim", sim), ("drive", drive)):
            while (m := bus.recv(timeout=0.0)) is not None:
                frames[name].append(m)
    finally:
        node.shutdown()
        sim.shutdown()
        drive.shutdown()
    events = [json.loads(line) for line in status.getvalue().splitlines()]
    skipped = [e for e in events if e.get("event") == "skipped"]
    assert [(e["cycle"], e["count"]) for e in skipped] == [(6, 2)]
    assert next(e for e in events if e.get("event") == "done")["skipped"] == 2
    tick_id = spec.sim_codec.message("SimTick").frame_id
    ticks = [int(spec.sim_codec.decode(m.arbitration_id, m.data)[1]["Cycle"]) for m in frames["sim"]
             if m.arbitration_id == tick_id]
    assert ticks == [k for k in range(cfg.cycles) if k not in (6, 7)]
    enc_id = spec.drive.message(f"Axis{cfg.joints[0].node_id}_Get_Encoder_Estimates").frame_id
    assert sum(m.arbitration_id == enc_id for m in frames["drive"]) == cfg.cycles - 2
