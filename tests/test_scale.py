"""Real robots at scale: the builtin UR5-class arm (arm6) and its two-arm robot (dual-arm6-12),
their scenarios scale6-joint, scale6-task, scale12-joint, scale12-task, and the null-space
posture task of a redundant arm in task space (hil/controller/law.py):

    q_ddot_ref = J+ (x_ddot_ref - J_dot q_dot) + (I - J+ J)(-K1_null q_dot - K2_null (q - q_start))

Tier 1 checks the term on the pure controller; the in-process engine runs every scenario
against its limits; one multi-process run (udp, in a network namespace) does scale6-joint.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hil import config
from hil.analysis import LogView, load
from hil.controller.law import Controller, ControllerInputs, ControllerState
from hil.kinematics import Kinematics, dls, load_model
from tests.conftest import inspect_json, up_log

SCENARIOS = ("scale6-joint", "scale6-task", "scale12-joint", "scale12-task")


def controller(cfg) -> Controller:
    return Controller(cfg, Kinematics(load_model(config.urdf_path(cfg), [j.name for j in cfg.joints]),
                                      cfg.robot.tool_frame))


def with_null_gains(name: str, k1: float, k2: float) -> config.Config:
    cfg, _ = config.load(name)
    cfg.control.null_K1, cfg.control.null_K2 = k1, k2
    return cfg


# ------------------------------------------------------------------ the robots
def test_arm6_is_a_ur5_class_arm():
    cfg, _ = config.load("scale6-joint")
    path = config.urdf_path(cfg)  # builtin:arm6 resolves to the shipped package data
    assert path.name == "arm6.urdf" and path.parent.name == "robots"
    model = pin.buildModelFromUrdf(str(path))
    assert [model.names[i] for i in range(1, model.njoints)] == \
        ["base", "shoulder", "elbow", "wrist1", "wrist2", "wrist3"]
    assert model.existFrame("tool0")
    masses = [inertia.mass for inertia in model.inertias[1:]]
    assert sum(masses) == pytest.approx(17.05, abs=0.01) and masses[1] == pytest.approx(8.393)
    assert all(np.all(np.linalg.eigvalsh(inertia.inertia) > 0) for inertia in model.inertias[1:])
    np.testing.assert_allclose(model.effortLimit, [150, 150, 150, 28, 28, 28])
    # UR5's DH at q = 0: stretched along -x by a2 + a3, offset by d4 + d6, at d1 - d5
    d = model.createData()
    pin.framesForwardKinematics(model, d, np.zeros(6))
    np.testing.assert_allclose(d.oMf[model.getFrameId("tool0")].translation,
                               [-0.425 - 0.39225, -0.10915 - 0.0823, 0.089159 - 0.09465], atol=1e-9)


@pytest.mark.parametrize("name", SCENARIOS)
def test_J_n_is_the_start_poses_inertia_with_the_rotor(name):
    """As each scenario's comment says: the CRBA diagonal at the start pose (no payload) plus
    the rotor inertia through the gear, to 3 digits; the gravity at the start well inside tau_max."""
    cfg, _ = config.load(name)
    model = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))
    tr = cfg.trajectory
    q0 = np.array(tr.points[0] if isinstance(tr, config.JointPTP) else tr.start_q)
    data = model.createData()
    M = pin.crba(model, data, q0)
    want = [M[j, j] + jc.plant.rotor_inertia * jc.gear_ratio ** 2 for j, jc in enumerate(cfg.joints)]
    np.testing.assert_allclose([j.J_n for j in cfg.joints], want, atol=6e-4)
    g = pin.computeGeneralizedGravity(model, data, q0)
    assert np.all(np.abs(g) < 0.3 * np.array([j.tau_max for j in cfg.joints]))
    assert 100 <= min(j.gear_ratio for j in cfg.joints) and max(j.gear_ratio for j in cfg.joints) <= 160


# ------------------------------------------------------------- tier 1: the term
def test_dls_is_a_right_pseudo_inverse_of_a_wide_jacobian():
    J = np.random.default_rng(1).normal(size=(3, 6))
    Jinv, lam = dls(J, 0.0)
    assert lam == 0.0 and Jinv.shape == (6, 3)
    np.testing.assert_allclose(J @ Jinv, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(Jinv, np.linalg.pinv(J), atol=1e-12)


@pytest.fixture(scope="module")
def arm6_at_a_generic_pose():
    cfg, _ = config.load("scale6-task")
    law = controller(cfg)
    q = law.q0 + np.array([0.11, -0.07, 0.05, 0.13, -0.09, 0.17])
    qd = np.array([0.3, -0.2, 0.25, -0.4, 0.35, 0.1])
    return cfg, law, q, qd


def test_the_null_space_term_does_not_disturb_the_task(arm6_at_a_generic_pose):
    cfg, law, q, qd = arm6_at_a_generic_pose
    _, J, _ = law.kin.state(q, qd)
    assert J.shape == (3, 6) and np.linalg.svd(J, compute_uv=False)[-1] > cfg.control.dls_threshold
    Jinv, lam, _ = law._inverse(J)
    assert lam == 0.0
    term = law.null_space(J, Jinv, ControllerInputs(q, qd))
    assert np.linalg.norm(term) > 1.0  # a real acceleration (rad/s^2) ...
    np.testing.assert_allclose(J @ term, 0.0, atol=1e-10)  # ... the tool does not feel
    # and in the controller's step: the task part of the acceleration is the same without it
    k = 1500
    _, on = law.step(ControllerState(k), ControllerInputs(q, qd))
    _, off = controller(with_null_gains("scale6-task", 0.0, 0.0)).step(ControllerState(k), ControllerInputs(q, qd))
    np.testing.assert_allclose(on.acc_ref - off.acc_ref, term, atol=1e-9)
    np.testing.assert_allclose(J @ on.acc_ref, J @ off.acc_ref, atol=1e-9)


def test_a_null_space_velocity_is_damped_with_the_task_satisfied(arm6_at_a_generic_pose):
    """At the start posture, the tool on its command and at rest in task space (J q_dot = 0),
    a self-motion q_dot is opposed: q_ddot_ref gains exactly -K1_null q_dot. Eq. (21) alone
    answers it with an acceleration orthogonal to it, which leaves it to drift."""
    cfg, law, _, _ = arm6_at_a_generic_pose
    q = law.q0.copy()
    _, J, _ = law.kin.state(q, np.zeros(6))
    null = np.linalg.svd(J)[2][3:]  # a basis of J's null space (rows)
    v = 0.5 * null[0] + 0.3 * null[2]
    np.testing.assert_allclose(J @ v, 0.0, atol=1e-12)
    x = ControllerInputs(q, v)
    _, on = law.step(ControllerState(0), x)  # cycle 0: the dwell, x_cmd = L(q_start), x_dot_cmd = 0
    _, off = controller(with_null_gains("scale6-task", 0.0, 0.0)).step(ControllerState(0), x)
    assert abs(v @ off.acc_ref) < 1e-9 * np.linalg.norm(off.acc_ref) + 1e-12
    assert v @ on.acc_ref < -0.9 * cfg.control.null_K1 * (v @ v)
    np.testing.assert_allclose(on.acc_ref - off.acc_ref, -cfg.control.null_K1 * v, atol=1e-9)


def test_three_joints_have_no_null_space_term():
    """paper-fig16 (arm3): the gains do nothing at all, the output is eq. (21) itself."""
    base = controller(config.load("paper-fig16")[0])
    other = controller(with_null_gains("paper-fig16", 500.0, 9000.0))
    q, qd = base.q0 + np.array([0.02, -0.03, 0.04]), np.array([0.2, -0.1, 0.3])
    for k in (0, 700, 2000):
        a = base.step(ControllerState(k), ControllerInputs(q, qd))[1].acc_ref
        b = other.step(ControllerState(k), ControllerInputs(q, qd))[1].acc_ref
        assert np.array_equal(a, b)


# -------------------------------------------------------- the runs, in-process
@pytest.fixture(scope="module")
def inproc_logs(tmp_path_factory):
    """Each scenario's in-process lockstep run, which must pass its limits (--check)."""
    done: dict[str, object] = {}

    def get(ref: str):
        if ref not in done:
            out = tmp_path_factory.mktemp(ref.replace("/", "_").replace(".", "_"))
            done[ref] = up_log(out, ref, "--engine", "inproc", "--lockstep", "--check")
        return done[ref]

    return get


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_passes_its_limits(inproc_logs, name):
    report = inspect_json(str(inproc_logs(name)))  # up_log asserted exit 0: every limit passed
    assert report["frames"]["lost"] == 0 and report["frames"]["corrupt"] == 0
    cfg, _ = config.load(name)
    assert report["cycles"] == cfg.cycles
    assert all(s["saturated"] == 0 for s in report["servo"].values())  # inside UR5's torques
    if cfg.control.space == "task":
        assert report["deviation"]["task"]["singular_cycles"] == 0
    # buses a robot could have: several drive and control buses, each within 80 % worst case and
    # its response-time analysis (the scenario's default limits say so too: bus_limits)
    buses = report["buses"]
    assert sum(b.startswith("drive") for b in buses) == cfg.n_joints // 2 and \
        sum(b.startswith("control") for b in buses) >= 2
    assert all(b["load_pct"] <= 80 and b["rta"]["schedulable"] and b["rta"]["frames_late"] == 0
               for b in buses.values()), {n: (b["load_pct"], b["rta"]["schedulable"]) for n, b in buses.items()}
    assert {lim["key"] for lim in report["run"]["limits"]} >= {"buses.*.load_pct", "buses.*.rta.frames_late"}


def joint_q(path) -> np.ndarray:
    """The measured q (JointState) of every joint, one row a cycle."""
    view = LogView(load(path))
    cols = [view.decoded("control", f"JointState_J{j}")[1] for j in range(len(view.joints))]
    n = min(len(c["Q"]) for c in cols)
    return np.stack([c["Q"][:n] for c in cols], axis=1)


def self_motion(path, start_q) -> np.ndarray:
    """|q - q_start| per joint over the rest after the closed path, where the tool is back at
    its start: what is left is null-space motion only."""
    Q = joint_q(path)
    return np.abs(Q[-300:] - np.asarray(start_q)).max(axis=0)


def test_scale6_task_does_not_drift_in_the_null_space(inproc_logs, tmp_path):
    cfg, _ = config.load("scale6-task")
    off_yaml = tmp_path / "scale6-task-no-null.yaml"
    off_yaml.write_text("extends: scale6-task\ncontrol: {null_K1: 0.0, null_K2: 0.0}\n")
    on = self_motion(inproc_logs("scale6-task"), cfg.trajectory.start_q)
    off = self_motion(up_log(tmp_path / "off", str(off_yaml), "--engine", "inproc", "--lockstep"),
                      cfg.trajectory.start_q)
    assert on.max() < 1e-3, on  # within a milliradian of the start posture (achieved 0.1 mrad)
    assert off.max() > 0.05, off  # without the posture task the self-motion stays (0.2 rad)
    assert off.max() > 50 * on.max()
    # and the task itself is tracked as well either way: the term is invisible to the tool
    dev_on = inspect_json(str(inproc_logs("scale6-task")))["deviation"]["task"]
    assert dev_on["pos_max_m"] < 6e-4


def test_scale12_task_holds_the_other_arm(inproc_logs):
    """Left tool on the path: the whole right arm is null space, held at its start posture."""
    cfg, _ = config.load("scale12-task")
    Q = joint_q(inproc_logs("scale12-task"))
    right = np.abs(Q[:, 6:] - np.asarray(cfg.trajectory.start_q)[6:]).max()
    left = np.abs(Q[:, :6] - np.asarray(cfg.trajectory.start_q)[:6]).max()
    assert left > 0.3 and right < 1e-3, (left, right)


# --------------------------------------------------------- the multi-process runs
@pytest.mark.multiprocess
@pytest.mark.parametrize("name", SCENARIOS)
def test_scale_scenario_on_real_processes(tmp_path, inproc_logs, name):
    """A servo process a joint, the controller, the emulator and the recorder on their udp buses
    (up to nine), in lockstep: the limits pass, and the deviation is the in-process engine's to
    the digit."""
    procs = inspect_json(str(up_log(tmp_path, name, "--lockstep", "--bus", "udp", "--check", timeout=600)))
    inproc = inspect_json(str(inproc_logs(name)))
    assert set(procs["buses"]) == set(inproc["buses"])
    assert procs["frames"]["lost"] == 0 and procs["frames"]["corrupt"] == 0
    assert procs["deviation"]["joint"] == inproc["deviation"]["joint"]
