"""Tracking deviation: joint q and q_dot against the command, and the tool's position and
velocity against x_cmd through forward kinematics (`hil.kinematics.Kinematics`)."""

from __future__ import annotations

import numpy as np

from hil.analysis.pairing import paired_cycles
from hil.logfile import CONFIG_YAML, ROBOT_URDF


def joint_series(view, j: int):
    """Joint j over the cycles JointState and MonitorJoint share: (cycles, q_cmd, q, qd_cmd, qd),
    or None when either message is absent."""
    js = view.decoded("control", f"JointState_J{j}")
    mon = view.grouped("MonitorJoint", j, "QCmd")
    if js is None or mon is None:
        return None
    common, (iq, im) = paired_cycles(js[1].cycle, mon[1].cycle)
    return common, mon[1]["QCmd"][im], js[1]["Q"][iq], mon[1]["QdCmd"][im], js[1]["Qd"][iq]


def joint_deviation(view, warnings: list[str]) -> dict:
    out = {}
    for j, name in enumerate(view.joints):
        s = joint_series(view, j)
        if s is None:
            continue
        common, qc, q, qdc, qd = s
        if not len(common):
            warnings.append(f"joint {name}: no cycle has both JointState and MonitorJoint; no deviation")
            continue
        e, ed = qc - q, qdc - qd
        out[name] = {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(np.max(np.abs(e))),
                     "final": float(abs(e[-1])), "vel_rms": float(np.sqrt(np.mean(ed ** 2))),
                     "vel_max": float(np.max(np.abs(ed)))}
    return out


def tool_frame(log) -> str | None:
    """The tool frame of the attached config (robot.tool_frame); None without config.yaml."""
    if CONFIG_YAML not in log.attachments:
        return None
    import yaml

    return yaml.safe_load(log.attachments[CONFIG_YAML])["robot"]["tool_frame"]


def kinematics(log, tool: str | None = None):
    """`Kinematics` of the attached URDF and tool frame (`tool_frame`, else 'tool0')."""
    import pinocchio as pin

    from hil.kinematics import Kinematics

    model = pin.buildModelFromXML(log.attachments[ROBOT_URDF].decode())
    return Kinematics(model, tool or tool_frame(log) or "tool0")


def _tool(kin, Q: np.ndarray, Qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tool's position and velocity (J q_dot) at each row of Q, Qd, by forward kinematics."""
    X = np.zeros((len(Q), 3))
    V = np.zeros((len(Q), 3))
    for i in range(len(Q)):
        X[i], J, _ = kin.state(Q[i], Qd[i])
        V[i] = J @ Qd[i]
    return X, V


def task_series(view, kin):
    """The tool over the cycles the command and every JointState share: (cycles, x, x_dot
    through Kinematics.state of the measured q, q_dot; x_cmd, x_dot_cmd; singular flags).
    The command is MonitorTask's x_cmd where the run has it (task space), else the forward
    kinematics of MonitorJoint's q_cmd, q_dot_cmd (joint space). None when a message is absent."""
    n = len(view.joints)
    js = [view.decoded("control", f"JointState_J{j}") for j in range(n)]
    if not js or any(x is None for x in js):
        return None
    task = view.decoded("control", "MonitorTask")
    if task is not None:
        common, (it, *ij) = paired_cycles(task[1].cycle, *[x[1].cycle for x in js])
        Xc = np.stack([task[1][k][it] for k in ("XCmd", "YCmd", "ZCmd")], axis=1)
        Vc = np.stack([task[1][k][it] for k in ("XdCmd", "YdCmd", "ZdCmd")], axis=1)
        singular = task[1]["Singular"][it]
    else:
        mon = [view.grouped("MonitorJoint", j, "QCmd") for j in range(n)]
        if any(m is None for m in mon):
            return None
        common, idx = paired_cycles(*[m[1].cycle for m in mon], *[x[1].cycle for x in js])
        im, ij = idx[:n], idx[n:]
        Xc, Vc = _tool(kin, np.stack([m[1]["QCmd"][i] for m, i in zip(mon, im)], axis=1),
                       np.stack([m[1]["QdCmd"][i] for m, i in zip(mon, im)], axis=1))
        singular = np.zeros(len(common))
    X, V = _tool(kin, np.stack([x[1]["Q"][i] for x, i in zip(js, ij)], axis=1),
                 np.stack([x[1]["Qd"][i] for x, i in zip(js, ij)], axis=1))
    return common, X, V, Xc, Vc, singular


def task_deviation(series) -> dict:
    """The tool's deviation figures of a `task_series`."""
    _k, X, V, Xc, Vc, singular = series
    ep = np.linalg.norm(Xc - X, axis=1)
    ev = np.linalg.norm(Vc - V, axis=1)
    return {"pos_rms_m": float(np.sqrt(np.mean(ep ** 2))), "pos_max_m": float(ep.max()),
            "pos_final_m": float(ep[-1]), "vel_rms_mps": float(np.sqrt(np.mean(ev ** 2))),
            "vel_max_mps": float(ev.max()), "cmd_speed_max_mps": float(np.linalg.norm(Vc, axis=1).max()),
            "singular_cycles": int(np.sum(singular > 0))}


def deviation_figures(view, warnings: list[str]) -> dict:
    """Joint deviation, and the tool's in task space for every run (joint-space runs through
    the forward kinematics of their command)."""
    deviation: dict = {"joint": joint_deviation(view, warnings)}
    if ROBOT_URDF not in view.log.attachments or not view.joints:
        warnings.append(f"no {ROBOT_URDF} attachment: task-space deviation skipped")
        return deviation
    series = task_series(view, kinematics(view.log))
    if series is not None and len(series[0]):
        deviation["task"] = task_deviation(series)
    return deviation
