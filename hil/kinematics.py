"""Direct and inverse kinematics of the arm (eq. 10-15) through Pinocchio.

Position of the tool frame x = L(q) (eq. 10), its translational Jacobian J_aco (eq. 11)
and the bias acceleration J_aco_dot q_dot (eq. 12), all in the world frame.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import pinocchio as pin

from hil.errors import ConfigError

WORLD = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@contextmanager
def _quiet_stderr():
    """File descriptor 2 pointed at /dev/null for the block: urdfdom (C++) prints its parse errors
    there itself, before Pinocchio raises the error we report in one line."""
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        sys.stderr.flush()
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def load_model(urdf: Path, joint_names: list[str]) -> pin.Model:
    try:
        with _quiet_stderr():
            model = pin.buildModelFromUrdf(str(urdf))
    except Exception as exc:
        raise ConfigError("robot.urdf", f"a URDF Pinocchio can load ({exc})", str(urdf)) from None
    names = [model.names[i] for i in range(1, model.njoints)]
    if names != joint_names or model.nq != model.nv:
        raise ConfigError("joints", f"one entry per URDF joint, in order: {names} (revolute or prismatic)",
                          joint_names)
    return model


def check_robot(cfg, model: pin.Model | None = None) -> None:
    """Fail early, with the key path, when the URDF (or its `model`, already loaded), its joints
    or the tool frame do not fit the config."""
    from hil.config import urdf_path

    if model is None:
        model = load_model(urdf_path(cfg), [j.name for j in cfg.joints])
    Kinematics(model, cfg.robot.tool_frame)


class Kinematics:
    def __init__(self, model: pin.Model, tool_frame: str):
        if not model.existFrame(tool_frame):
            raise ConfigError("robot.tool_frame", f"a frame of the URDF, e.g. {model.frames[-1].name}", tool_frame)
        self.model = model
        self.data = model.createData()
        self.fid = model.getFrameId(tool_frame)
        self.n = model.nv

    def fk(self, q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.fid].translation.copy()

    def state(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, J_aco (3 x n) and J_aco_dot q_dot at (q, q_dot), one kinematics pass."""
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, q, qd, np.zeros(self.n))
        pin.updateFramePlacements(m, d)
        x = d.oMf[self.fid].translation.copy()
        J = pin.computeFrameJacobian(m, d, q, self.fid, WORLD)[:3, :]
        # classical acceleration of the frame with q_ddot = 0 is J_dot q_dot (eq. 12)
        jdqd = pin.getFrameClassicalAcceleration(m, d, self.fid, WORLD).linear.copy()
        return x, J, jdqd

    def ik(self, x: np.ndarray, q_guess: np.ndarray, tol: float = 1e-10, iters: int = 100,
           damping: float = 1e-6) -> np.ndarray:
        """L^-1(x) (eq. 13): damped Newton from q_guess, the closest branch to it."""
        q = np.array(q_guess, dtype=float)
        for _ in range(iters):
            x_now, J, _ = self.state(q, np.zeros(self.n))
            e = x - x_now
            if e @ e < tol * tol:
                return q
            q = q + dls(J, damping)[0] @ e
        raise ValueError(f"IK did not converge to {x.tolist()} (residual {np.linalg.norm(e):.2e} m)")


def dls(J: np.ndarray, lam: float | Callable[[float], float]) -> tuple[np.ndarray, float]:
    """Damped least-squares inverse J^T (J J^T + lam^2 I)^-1 and the damping used, from one
    SVD: V diag(s / (s^2 + lam^2)) U^T, the pseudo-inverse at lam = 0. `lam` may be a function
    of the smallest singular value (the damping chosen from it)."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    lam = lam(float(s[-1])) if callable(lam) else lam
    return (Vt.T * (s / (s * s + lam * lam))) @ U.T, lam
