"""The baseline control laws (`control.law`): the controller's torques against Pinocchio
computed here from the URDF, the servo's torque pass-through and its safety, the TorqueRef
frame from the DBC file, and whole in-process runs, where the laws' physics show."""

from __future__ import annotations

import math

import cantools
import numpy as np
import pinocchio as pin
import pytest

from dbc import CONTROL_DBC
from firmware_sim.dob import dob_update
from firmware_sim.servo import ServoInputs, ServoParams, ServoState, servo_step
from hil import config
from hil.controller.core import ControllerCore
from hil.controller.law import Controller, ControllerInputs, ControllerState
from hil.kinematics import Kinematics, load_model
from hil.runtime.spec import BenchSpec
from tests.conftest import inspect_json, up_log
from tests.test_cores import decoded, encoder, feed, joint_state_out, running_servo

T = 1e-3


def cfg_with(law: str, ref: str = "paper-fig15") -> config.Config:
    cfg, _ = config.load(ref)
    cfg.control.law = law
    return cfg


def nominal_model(cfg) -> pin.Model:
    """The model the torque laws must use, built here from the URDF: the links, the rotor
    inertias through the gears, the configured gravity; no payload."""
    m = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))
    m.armature = np.array([j.plant.rotor_inertia * j.gear_ratio ** 2 for j in cfg.joints])
    m.gravity.linear = np.array(cfg.emulator.gravity)
    return m


def controller(cfg) -> Controller:
    model = load_model(config.urdf_path(cfg), [j.name for j in cfg.joints])
    return Controller(cfg, Kinematics(model, cfg.robot.tool_frame))


@pytest.mark.parametrize("space", ["joint", "task"])
def test_computed_torque_is_rnea_of_the_nominal_model(space):
    cfg = cfg_with("computed_torque", "paper-fig15" if space == "joint" else "paper-fig16")
    law = controller(cfg)
    m = nominal_model(cfg)
    d = m.createData()
    rng = np.random.default_rng(3)
    for k in (0, 400, 900):
        q, qd = np.array(law.q0) + rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3)
        _, out = law.step(ControllerState(k), ControllerInputs(q, qd))
        np.testing.assert_allclose(out.tau_ref, pin.rnea(m, d, q, qd, out.acc_ref), rtol=1e-12, atol=1e-9)


def test_pd_gravity_is_the_nominal_inertia_times_the_reference_plus_gravity():
    cfg = cfg_with("pd_gravity")
    law = controller(cfg)
    m = nominal_model(cfg)
    J_n = np.array([j.J_n for j in cfg.joints])
    q, qd = np.array([0.3, -0.5, 0.9]), np.array([0.1, -0.2, 0.3])
    _, out = law.step(ControllerState(500), ControllerInputs(q, qd))
    g = pin.computeGeneralizedGravity(m, m.createData(), q)
    np.testing.assert_allclose(out.tau_ref, J_n * out.acc_ref + g, rtol=1e-12, atol=1e-9)
    assert abs(g[1]) > 1.0  # gravity really is in it


@pytest.mark.parametrize("law", ["dob", "pd"])
def test_acceleration_laws_send_no_torque(law):
    _, out = controller(cfg_with(law)).step(ControllerState(0), ControllerInputs(np.zeros(3), np.zeros(3)))
    assert out.tau_ref is None


def test_the_torque_ref_frame_as_the_dbc_file_defines_it():
    db = cantools.database.load_file(str(CONTROL_DBC), strict=False)
    msg = db.get_message_by_name("TorqueRef")
    assert msg.is_fd and msg.length == 8
    assert [s.name for s in msg.signals][-2:] == ["Counter", "CRC"]
    sp = BenchSpec.build(cfg_with("computed_torque"), {"*": "udp"}, lockstep=True)
    m = sp.control.torque_ref(2, -12.3456, counter=9)
    assert m.arbitration_id == msg.frame_id + 2  # per-joint copies at ID + joint
    sig = msg.decode(bytes(m.data))
    assert sig["TauRef"] == pytest.approx(-12.3456, abs=1e-4) and sig["Counter"] == 9


# ------------------------------------------------------------------ the servo's pass-through
P = ServoParams(J_n=1.5, K_tn=10.0, g=700.0, T=T, tau_max=80.0, gear_ratio=100.0, direction=1,
                stale_cycles=5, hold_K1=90.0, hold_K2=2000.0, torque_mode=True)


def test_pass_through_applies_the_torque_and_the_dob_only_observes():
    s0 = ServoState()
    s, out = servo_step(P, s0, ServoInputs(q=0.1, q_dot=0.4, ref=25.0))
    assert out.i_q == 25.0 / P.K_tn and out.tau_cmd == pytest.approx(25.0)
    assert math.isnan(out.acc_ref_used) and not out.holding
    assert s.dob == dob_update(P.dob, s0.dob, out.i_q, 0.4)  # fed the applied current


def test_pass_through_clamps_the_torque():
    _, out = servo_step(P, ServoState(), ServoInputs(q=0.0, q_dot=0.0, ref=-500.0))
    assert out.saturated and out.tau_cmd == pytest.approx(-P.tau_max)


def test_pass_through_holds_on_the_dob_loop_when_torques_go_stale():
    s, _ = servo_step(P, ServoState(), ServoInputs(q=0.2, q_dot=0.0, ref=30.0))
    outs = []
    for _ in range(P.stale_cycles + 2):
        s, out = servo_step(P, s, ServoInputs(q=0.2, q_dot=0.0, ref=None))
        outs.append(out)
    assert all(o.tau_cmd == pytest.approx(30.0) for o in outs[:P.stale_cycles])  # the last one, reused
    held = outs[-1]
    assert held.holding and held.acc_ref_used == 0.0  # at rest on q_hold: the hold's PD asks for nothing
    assert held.tau_cmd == pytest.approx(held.tau_dis_hat) and held.tau_dis_hat != 0.0  # the DOB holds it


def test_a_torque_law_servo_listens_to_torque_ref_only():
    sp = BenchSpec.build(cfg_with("computed_torque"), {"*": "udp"}, lockstep=True)
    s, t = running_servo(sp)
    feed(s, "drive", encoder(sp, 0), t + T)
    joint_state_out(sp, s)
    feed(s, "control", sp.control.acc_ref(0, 5.0, counter=0), t + 2 * T)  # not this law's frame
    feed(s, "drive", encoder(sp, 0), t + 2 * T)
    assert s.take() == []  # still waiting for TorqueRef(0)
    feed(s, "control", sp.control.torque_ref(0, 7.5, counter=0), t + 2 * T)
    out = s.take()
    js = dict(decoded(sp.control, [f for f in out if f[0] == "control"]))["JointState_J0"]
    torque = [sig for n, sig in decoded(sp.drive, [f for f in out if f[0] == "drive"]) if "Input_Torque" in n]
    assert js["DobActive"] == 0 and js["AccRefStale"] == 0
    assert torque[0]["Input_Torque"] == pytest.approx(7.5 / sp.cfg.joints[0].gear_ratio, abs=1e-3)
    assert sp.control.message("TorqueRef_J0").frame_id in s.subscriptions["control"]
    assert sp.control.message("AccRef_J0").frame_id not in s.subscriptions["control"]


def test_a_torque_law_controller_sends_torque_ref():
    sp = BenchSpec.build(cfg_with("pd_gravity"), {"*": "udp"}, lockstep=True)
    c = ControllerCore(sp)
    for j in range(3):
        feed(c, "control", sp.control.joint_state(j, 0, Q=0.0, Qd=0.0), 0.001)
    names = [n for n, _ in decoded(sp.control, c.take())]
    assert [n for n in names if n.endswith(("_J0", "_J1", "_J2"))] == ["TorqueRef_J0", "TorqueRef_J1", "TorqueRef_J2"]


# ------------------------------------------------------------------ whole runs
def run(out, law: str, *extra: str, scenario: str = "paper-fig15", duration: float | None = 1.8) -> dict:
    """`hil up SCENARIO --law LAW` on the in-process engine for `duration` seconds (None: the
    scenario's own): the `hil inspect --json` report of its log."""
    args = (scenario, "--engine", "inproc", "--law", law, "-q", *extra)
    if duration is not None:
        args += ("--duration", str(duration))
    return inspect_json(str(up_log(out, *args, timeout=300)), timeout=300)


def ideal_plant(tmp_path) -> str:
    """fig15 on a plant the nominal model describes exactly: no payload, friction, ripple or
    torque-constant error."""
    cfg, _ = config.load("paper-fig15")
    data = cfg.model_dump(mode="json")
    data["emulator"]["payload"]["mass"] = 0.0
    for j in data["joints"]:
        j["plant"].update(viscous=0.0, coulomb=0.0, kt_ratio=1.0, ripple=0.0)
    path = tmp_path / "ideal.yaml"
    import yaml

    path.write_text(yaml.safe_dump(data))
    return str(path)


def worst(report: dict) -> float:
    return max(d["max"] for d in report["deviation"]["joint"].values())


def test_the_laws_on_the_bench(tmp_path):
    """Computed torque is exact on a plant its model describes, and loses to the DOB on fig15's,
    with the unknown payload and friction: the paper's claim, measured."""
    fig15 = {law: run(tmp_path / law, law) for law in ("dob", "computed_torque")}
    ideal = run(tmp_path / "ideal", "computed_torque", scenario=ideal_plant(tmp_path))
    assert fig15["computed_torque"]["run"]["law"] == "computed_torque"
    assert fig15["computed_torque"]["frames"]["per_message"]["TorqueRef_J0"]["frames"] > 1000
    assert "AccRef_J0" not in fig15["computed_torque"]["frames"]["per_message"]
    assert fig15["computed_torque"]["timing"]["deadline_misses"] == 0  # paired on TorqueRef
    assert worst(ideal) < worst(fig15["computed_torque"]) / 10  # what the model knows, it cancels
    assert worst(fig15["dob"]) < worst(fig15["computed_torque"]) / 5  # what it does not, the DOB does


@pytest.mark.multiprocess
def test_a_torque_law_on_real_processes_matches_the_in_process_engine(tmp_path):
    """Servo and controller processes on the udp bus, in lockstep: the same deviation, to the
    digit, as the in-process engine's (one law, one set of frames, two runners)."""
    args = ("paper-fig15", "--lockstep", "--law", "computed_torque", "--duration", "0.6", "--data-id", "0x0BB0")
    procs = inspect_json(str(up_log(tmp_path / "p", *args, "--bus", "udp")))
    inproc = inspect_json(str(up_log(tmp_path / "i", *args, "--engine", "inproc")))
    assert procs["run"]["reference"] == "TorqueRef" and procs["frames"]["lost"] == 0
    assert procs["deviation"]["joint"] == inproc["deviation"]["joint"]


@pytest.fixture(scope="module")
def eq17(tmp_path_factory) -> dict:
    """paper-eq17's report under the DOB and under two baselines."""
    out = tmp_path_factory.mktemp("eq17")
    return {law: run(out, law, scenario="paper-eq17", duration=None) for law in ("dob", "pd", "computed_torque")}


@pytest.mark.parametrize("law", ["pd", "computed_torque"])
def test_the_baselines_sensitivity_is_the_sampled_pd_loops(eq17, law):
    """Without the DOB, eq. (17) loses its (1 - G) factor: paper-eq17 under pd, and under
    computed torque (its nominal inertia is the scenario's J_n at the pose), meets the sampled
    PD loop's theory, and its measured low-frequency gain is far above the DOB run's."""
    for joint, fit in eq17[law]["sensitivity_fit"].items():
        assert fit["max_error_db_to_100"] < 1.0 and fit["max_error_db_above_100"] < 3.0, (joint, fit)
        low, low_dob = eq17[law]["sensitivity"][joint][0], eq17["dob"]["sensitivity"][joint][0]
        assert low["w_rad_s"] == low_dob["w_rad_s"]
        assert low["measured_db"] - low_dob["measured_db"] > 40, (joint, low, low_dob)
