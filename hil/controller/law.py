"""The central position controller (the paper's DSP). Pure: `Controller.step(state, inputs)`.

Joint space, eq. (16):
    q_ddot_ref = q_ddot_cmd + K1 (q_dot_cmd - q_dot) + K2 (q_cmd - q)
with the command from the joint trajectory, or from a task path through offline inverse
kinematics (eq. 13-15), computed once at configure time.

Task space, eq. (20)-(21):
    x_ddot_ref = x_ddot_cmd + K1 (x_dot_cmd - x_dot) + K2 (x_cmd - x)
    q_ddot_ref = J_aco^-1 (x_ddot_ref - J_aco_dot q_dot)
with x = L(q), x_dot = J_aco q_dot. Near a singularity (smallest singular value of J_aco
below `dls_threshold`) J_aco^-1 becomes damped least squares, with the damping raised
smoothly to `dls_damping` at the singularity, and the event is flagged (MonitorTask.Singular).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.config import Config, JointPTP
from hil.kinematics import Kinematics, dls
from hil.trajectory import JointTrajectory, TaskTrajectory


@dataclass(frozen=True)
class ControllerInputs:
    q: np.ndarray
    q_dot: np.ndarray


@dataclass(frozen=True)
class ControllerOutputs:
    acc_ref: np.ndarray
    q_cmd: np.ndarray | None = None
    qd_cmd: np.ndarray | None = None
    qdd_cmd: np.ndarray | None = None
    x_cmd: np.ndarray | None = None
    xd_cmd: np.ndarray | None = None
    damping: float = 0.0
    singular: bool = False


@dataclass(frozen=True)
class ControllerState:
    cycle: int = 0
    singular_events: int = 0


class Controller:
    def __init__(self, cfg: Config, kin: Kinematics):
        c = cfg.control
        self.K1, self.K2, self.T = c.K1, c.K2, cfg.period_s
        self.space = c.space
        self.eps, self.lam_max = c.dls_threshold, c.dls_damping
        self.kin = kin
        tr = cfg.trajectory
        self.joint_table: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if isinstance(tr, JointPTP):
            self.joint_traj = JointTrajectory(tr)
            self.q0 = self.joint_traj.sample(0.0)[0]
        else:
            self.q0 = np.asarray(tr.start_q, dtype=float)
            self.task_traj = TaskTrajectory(tr, kin.fk(self.q0))
            if self.space == "joint":
                self.joint_table = self._offline_ik(cfg.cycles + 1)

    def _damping(self, sigma: float) -> float:
        """0 (the plain inverse) away from a singularity, rising smoothly to lam_max at it."""
        return 0.0 if sigma >= self.eps else self.lam_max * float(np.sqrt(1.0 - (sigma / self.eps) ** 2))

    def _inverse(self, J: np.ndarray) -> tuple[np.ndarray, float, bool]:
        Jinv, lam = dls(J, self._damping)
        return Jinv, lam, lam > 0.0

    def _offline_ik(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q_cmd, q_dot_cmd, q_ddot_cmd per cycle from the task path (eq. 13-15)."""
        Q = np.zeros((n, self.kin.n))
        Qd, Qdd = np.zeros_like(Q), np.zeros_like(Q)
        q = self.q0.copy()
        for k in range(n):
            x, xd, xdd = self.task_traj.sample(k * self.T)
            q = self.kin.ik(x, q)
            _, J, _ = self.kin.state(q, np.zeros_like(q))
            Jinv = self._inverse(J)[0]
            qd = Jinv @ xd  # eq. 14
            _, _, jdqd = self.kin.state(q, qd)
            Q[k], Qd[k], Qdd[k] = q, qd, Jinv @ (xdd - jdqd)  # eq. 15
        return Q, Qd, Qdd

    def command(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.joint_table is not None:
            k = min(k, len(self.joint_table[0]) - 1)
            return tuple(a[k] for a in self.joint_table)
        if hasattr(self, "joint_traj"):
            return self.joint_traj.sample(k * self.T)
        return self.task_traj.sample(k * self.T)

    def step(self, s: ControllerState, x: ControllerInputs) -> tuple[ControllerState, ControllerOutputs]:
        k = s.cycle
        if self.space == "joint":
            q_cmd, qd_cmd, qdd_cmd = self.command(k)
            acc = qdd_cmd + self.K1 * (qd_cmd - x.q_dot) + self.K2 * (q_cmd - x.q)  # eq. 16
            out = ControllerOutputs(acc, q_cmd=q_cmd, qd_cmd=qd_cmd, qdd_cmd=qdd_cmd)
            if self.joint_table is not None:
                xc, xdc, _ = self.task_traj.sample(k * self.T)
                out = ControllerOutputs(acc, q_cmd, qd_cmd, qdd_cmd, x_cmd=xc, xd_cmd=xdc)
            return ControllerState(k + 1, s.singular_events), out
        x_cmd, xd_cmd, xdd_cmd = self.command(k)
        pos, J, jdqd = self.kin.state(x.q, x.q_dot)
        vel = J @ x.q_dot  # eq. 11
        xdd_ref = xdd_cmd + self.K1 * (xd_cmd - vel) + self.K2 * (x_cmd - pos)  # eq. 20
        Jinv, lam, singular = self._inverse(J)
        acc = Jinv @ (xdd_ref - jdqd)  # eq. 21
        return (ControllerState(k + 1, s.singular_events + int(singular)),
                ControllerOutputs(acc, x_cmd=x_cmd, xd_cmd=xd_cmd, damping=lam, singular=singular))
