"""Central controller (hil/controller.py) and kinematics (hil/kinematics.py).

Joint space, eq. (16):  q_ddot_ref = q_ddot_cmd + K1 (q_dot_cmd - q_dot) + K2 (q_cmd - q)
Task space, eq. (20):   x_ddot_ref = x_ddot_cmd + K1 (x_dot_cmd - J q_dot) + K2 (x_cmd - L(q))
            eq. (21):   q_ddot_ref = J^-1 (x_ddot_ref - J_dot q_dot)
References here use finite differences of kin.fk only, never kin.state.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil import config
from hil.controller.law import Controller, ControllerInputs, ControllerState
from hil.kinematics import Kinematics, load_model
from hil.trajectory import quintic

L1, L2, H0 = 0.40, 0.35, 0.40  # arm3: upper arm, forearm, shoulder height (0.30 + 0.10)


def make_kin(cfg) -> Kinematics:
    return Kinematics(load_model(config.urdf_path(cfg), [j.name for j in cfg.joints]), cfg.robot.tool_frame)


@pytest.fixture(scope="module")
def fig15():
    cfg, _ = config.load("paper-fig15")
    return cfg


@pytest.fixture(scope="module")
def fig16():
    cfg, _ = config.load("paper-fig16")
    return cfg


@pytest.fixture(scope="module")
def kin(fig15):
    return make_kin(fig15)


def fd_jacobian(kin: Kinematics, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.zeros((3, len(q)))
    for j in range(len(q)):
        e = np.zeros(len(q))
        e[j] = h
        J[:, j] = (kin.fk(q + e) - kin.fk(q - e)) / (2 * h)
    return J


def fd_jdot_qdot(kin: Kinematics, q: np.ndarray, qd: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """J_dot q_dot = d/dt [J(q) q_dot] along q(t) = q + t q_dot."""
    return (fd_jacobian(kin, q + eps * qd) @ qd - fd_jacobian(kin, q - eps * qd) @ qd) / (2 * eps)


def analytic_fk(q: np.ndarray) -> np.ndarray:
    """arm3: yaw about z, then shoulder and elbow about y (positive angles lower the tool)."""
    r = L1 * np.cos(q[1]) + L2 * np.cos(q[1] + q[2])
    z = H0 - L1 * np.sin(q[1]) - L2 * np.sin(q[1] + q[2])
    return np.array([r * np.cos(q[0]), r * np.sin(q[0]), z])


# ------------------------------------------------------------------ kinematics
def test_fk_matches_analytic(kin):
    rng = np.random.default_rng(3)
    np.testing.assert_allclose(kin.fk(np.zeros(3)), [0.75, 0.0, 0.40], atol=1e-12)
    for _ in range(10):
        q = rng.uniform(-2.0, 2.0, 3)
        np.testing.assert_allclose(kin.fk(q), analytic_fk(q), atol=1e-12)


def test_kinematics_state_matches_finite_differences(kin):
    q, qd = np.array([0.3, -0.6, 1.2]), np.array([0.8, -0.5, 1.1])
    x, J, jdqd = kin.state(q, qd)
    np.testing.assert_allclose(x, kin.fk(q), atol=1e-14)
    np.testing.assert_allclose(J, fd_jacobian(kin, q), atol=1e-8)
    np.testing.assert_allclose(jdqd, fd_jdot_qdot(kin, q, qd), atol=1e-6)
    assert np.linalg.norm(jdqd) > 0.1  # the bias term is not trivially zero here


def test_fk_ik_round_trip(kin):
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = np.array([rng.uniform(-2.5, 2.5), rng.uniform(-1.5, 1.0), rng.uniform(0.4, 2.3)])  # elbow bent
        x = kin.fk(q)
        q_ik = kin.ik(x, q + rng.uniform(-0.1, 0.1, 3))
        np.testing.assert_allclose(kin.fk(q_ik), x, atol=1e-9)
        np.testing.assert_allclose(q_ik, q, atol=1e-7)  # the branch closest to the guess


def test_ik_unreachable_raises(kin):
    with pytest.raises(ValueError):
        kin.ik(np.array([2.0, 0.0, 0.4]), np.array([0.0, 0.0, 0.5]))  # 2 m: out of reach


# ------------------------------------------------------------------ joint space, eq. (16)
def test_joint_command_is_the_quintic_ptp(fig15, kin):
    ctl = Controller(fig15, kin)
    tr = fig15.trajectory
    a, b = np.array(tr.points[0]), np.array(tr.points[1])
    for t in (0.0, 0.3, 0.6, 0.85, 1.1, 1.6, 2.5):
        k = int(round(t / fig15.period_s))
        s, sd, sdd = quintic((t - tr.dwell_s) / tr.move_s)
        q, qd, qdd = ctl.command(k)
        np.testing.assert_allclose(q, a + s * (b - a), atol=1e-12)
        np.testing.assert_allclose(qd, sd / tr.move_s * (b - a), atol=1e-12)
        np.testing.assert_allclose(qdd, sdd / tr.move_s ** 2 * (b - a), atol=1e-10)


def test_joint_space_step_is_eq16(fig15, kin):
    ctl = Controller(fig15, kin)
    K1, K2 = fig15.control.K1, fig15.control.K2
    assert (K1, K2) == (90.0, 2000.0)  # Table 2
    rng = np.random.default_rng(5)
    for k in (0, 700, 1000, 1300, 2000):
        q_cmd, qd_cmd, qdd_cmd = ctl.command(k)
        q = q_cmd + rng.normal(0, 0.01, 3)
        qd = qd_cmd + rng.normal(0, 0.1, 3)
        s, out = ctl.step(ControllerState(cycle=k), ControllerInputs(q, qd))
        expected = qdd_cmd + K1 * (qd_cmd - qd) + K2 * (q_cmd - q)
        np.testing.assert_allclose(out.acc_ref, expected, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(out.q_cmd, q_cmd)
        assert s.cycle == k + 1
        assert not out.singular


# ------------------------------------------------------------------ task space, eq. (20)-(21)
def test_task_command_starts_at_fk_and_follows_the_line(fig16):
    kin = make_kin(fig16)
    ctl = Controller(fig16, kin)
    tr = fig16.trajectory
    p0 = analytic_fk(np.array(tr.start_q))
    x, xd, xdd = ctl.command(0)
    np.testing.assert_allclose(x, p0, atol=1e-12)
    np.testing.assert_allclose(xd, 0.0, atol=1e-15)
    seg = tr.segments[0]
    t = tr.dwell_s + 0.37 * seg.duration_s
    k = int(round(t / fig16.period_s))
    s, sd, sdd = quintic((k * fig16.period_s - tr.dwell_s) / seg.duration_s)
    d = np.array(seg.to) - p0
    x, xd, xdd = ctl.command(k)
    np.testing.assert_allclose(x, p0 + s * d, atol=1e-12)
    np.testing.assert_allclose(xd, sd / seg.duration_s * d, atol=1e-12)
    np.testing.assert_allclose(xdd, sdd / seg.duration_s ** 2 * d, atol=1e-10)


@pytest.mark.parametrize("k", [0, 500, 700, 1500, 2600])
def test_task_space_step_is_eq20_21(fig16, k):
    kin = make_kin(fig16)
    ctl = Controller(fig16, kin)
    K1, K2 = fig16.control.K1, fig16.control.K2
    rng = np.random.default_rng(k)
    q = np.array(fig16.trajectory.start_q) + rng.normal(0, 0.02, 3)
    qd = rng.normal(0, 0.8, 3)
    x_cmd, xd_cmd, xdd_cmd = ctl.command(k)
    s, out = ctl.step(ControllerState(cycle=k), ControllerInputs(q.copy(), qd.copy()))

    J = fd_jacobian(kin, q)
    jdqd = fd_jdot_qdot(kin, q, qd)
    xdd_ref = xdd_cmd + K1 * (xd_cmd - J @ qd) + K2 * (x_cmd - kin.fk(q))  # eq. 20
    expected = np.linalg.solve(J, xdd_ref - jdqd)  # eq. 21, J square and regular here
    assert np.linalg.svd(J, compute_uv=False)[-1] > 0.05
    np.testing.assert_allclose(out.acc_ref, expected, rtol=1e-6, atol=1e-5)
    # the J_dot q_dot term matters at this tolerance
    without_bias = np.linalg.solve(J, xdd_ref)
    assert np.max(np.abs(without_bias - expected)) > 1e-2
    np.testing.assert_allclose(out.x_cmd, x_cmd)
    assert not out.singular and out.damping == 0.0
    assert s.cycle == k + 1 and s.singular_events == 0


@pytest.mark.parametrize("q", [[0.1, 0.3, 0.0],  # straight arm: elbow singularity
                               [0.2, -0.4, 1e-4],  # next to it
                               # tool on the base axis (r = 0): yaw singular
                               [0.4, -1.2, -np.arccos(-L1 * np.cos(-1.2) / L2) + 1.2]])
def test_singularity_is_damped_and_flagged(fig16, q):
    kin = make_kin(fig16)
    ctl = Controller(fig16, kin)
    q = np.array(q)
    qd = np.array([0.3, -0.2, 0.5])
    J = fd_jacobian(kin, q)
    sigma = np.linalg.svd(J, compute_uv=False)[-1]
    assert sigma < fig16.control.dls_threshold
    k = 600
    x_cmd, xd_cmd, xdd_cmd = ctl.command(k)
    s, out = ctl.step(ControllerState(cycle=k, singular_events=2), ControllerInputs(q, qd))
    assert out.singular
    assert s.singular_events == 3
    assert np.all(np.isfinite(out.acc_ref))
    assert 0.0 < out.damping <= fig16.control.dls_damping
    # damped least squares: ||J^T (J J^T + lam^2)^-1 r|| <= ||r|| / (2 lam)
    xdd_ref = xdd_cmd + fig16.control.K1 * (xd_cmd - J @ qd) + fig16.control.K2 * (x_cmd - kin.fk(q))
    rhs = xdd_ref - fd_jdot_qdot(kin, q, qd)
    assert np.linalg.norm(out.acc_ref) <= np.linalg.norm(rhs) / (2 * out.damping) * 1.001
    lam = out.damping
    dls = J.T @ np.linalg.solve(J @ J.T + lam * lam * np.eye(3), rhs)
    np.testing.assert_allclose(out.acc_ref, dls, rtol=1e-4, atol=1e-3 * np.linalg.norm(dls))


def test_exact_singularity_uses_full_damping(fig16):
    kin = make_kin(fig16)
    ctl = Controller(fig16, kin)
    _, out = ctl.step(ControllerState(cycle=0), ControllerInputs(np.array([0.0, 0.0, 0.0]), np.zeros(3)))
    # sigma_min = 0 exactly: lam = lam_max * sqrt(1 - 0)
    assert out.singular and out.damping == pytest.approx(fig16.control.dls_damping, rel=1e-9)
    assert np.all(np.isfinite(out.acc_ref))


# ------------------------------------------------------------------ offline IK (eq. 13-15)
@pytest.fixture(scope="module")
def offline(fig16):
    cfg = fig16.model_copy(update={"control": fig16.control.model_copy(update={"space": "joint"})})
    kin = make_kin(cfg)
    return cfg, kin, Controller(cfg, kin)


def test_offline_ik_table_satisfies_eq13_15(offline):
    cfg, kin, ctl = offline
    n = cfg.cycles
    moving = 0
    for k in list(range(0, n + 1, 97)) + [n]:
        q_cmd, qd_cmd, qdd_cmd = ctl.command(k)
        x_cmd, xd_cmd, xdd_cmd = ctl.task_traj.sample(k * cfg.period_s)
        np.testing.assert_allclose(kin.fk(q_cmd), x_cmd, atol=1e-9)  # eq. 13
        J = fd_jacobian(kin, q_cmd)
        np.testing.assert_allclose(qd_cmd, np.linalg.solve(J, xd_cmd), rtol=1e-6, atol=1e-7)  # eq. 14
        np.testing.assert_allclose(J @ qdd_cmd + fd_jdot_qdot(kin, q_cmd, qd_cmd), xdd_cmd,
                                   atol=1e-5)  # eq. 15
        moving += np.linalg.norm(xd_cmd) > 0.05
    assert moving > 10  # the checks covered the moving parts of the path


def test_offline_ik_step_is_eq16_and_reports_x_cmd(offline):
    cfg, kin, ctl = offline
    tr = cfg.trajectory
    k = int(round((tr.dwell_s + 0.5 * tr.segments[0].duration_s) / cfg.period_s))
    q_cmd, qd_cmd, qdd_cmd = ctl.command(k)
    q, qd = q_cmd + 0.003, qd_cmd - 0.02
    _, out = ctl.step(ControllerState(cycle=k), ControllerInputs(q, qd))
    np.testing.assert_allclose(out.acc_ref, qdd_cmd + 90.0 * (qd_cmd - qd) + 2000.0 * (q_cmd - q), rtol=1e-13)
    np.testing.assert_allclose(kin.fk(out.q_cmd), out.x_cmd, atol=1e-9)
    # halfway along the first line, on the straight line between its ends
    p0, p1 = analytic_fk(np.array(tr.start_q)), np.array(tr.segments[0].to)
    np.testing.assert_allclose(out.x_cmd, p0 + 0.5 * (p1 - p0), atol=1e-9)
