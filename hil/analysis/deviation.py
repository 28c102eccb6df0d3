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


def task_series(view, kin):
    """The tool over the cycles MonitorTask and every JointState share: (cycles, x, x_dot
    through Kinematics.state of the measured q, q_dot; x_cmd, x_dot_cmd; MonitorTask's frames
    index), or None when a message is absent."""
    task = view.decoded("control", "MonitorTask")
    js = [view.decoded("control", f"JointState_J{j}") for j in range(len(view.joints))]
    if task is None or not js or any(x is None for x in js):
        return None
    common, (it, *ij) = paired_cycles(task[1].cycle, *[x[1].cycle for x in js])
    Q = np.stack([x[1]["Q"][i] for x, i in zip(js, ij)], axis=1)
    Qd = np.stack([x[1]["Qd"][i] for x, i in zip(js, ij)], axis=1)
    X = np.zeros((len(Q), 3))
    V = np.zeros((len(Q), 3))
    for i in range(len(Q)):
        X[i], J, _ = kin.state(Q[i], Qd[i])
        V[i] = J @ Qd[i]
    Xc = np.stack([task[1][k][it] for k in ("XCmd", "YCmd", "ZCmd")], axis=1)
    Vc = np.stack([task[1][k][it] for k in ("XdCmd", "YdCmd", "ZdCmd")], axis=1)
    return common, X, V, Xc, Vc, task[1]["Singular"][it]


def task_deviation(view, kin) -> dict:
    _k, X, V, Xc, Vc, singular = task_series(view, kin)
    ep = np.linalg.norm(Xc - X, axis=1)
    ev = np.linalg.norm(Vc - V, axis=1)
    return {"pos_rms_m": float(np.sqrt(np.mean(ep ** 2))), "pos_max_m": float(ep.max()),
            "pos_final_m": float(ep[-1]), "vel_rms_mps": float(np.sqrt(np.mean(ev ** 2))),
            "vel_max_mps": float(ev.max()), "cmd_speed_max_mps": float(np.linalg.norm(Vc, axis=1).max()),
            "singular_cycles": int(np.sum(singular > 0))}


def deviation_figures(view, warnings: list[str]) -> dict:
    deviation: dict = {"joint": joint_deviation(view, warnings)}
    task = view.decoded("control", "MonitorTask")
    if task is not None and ROBOT_URDF in view.log.attachments and view.joints:
        deviation["task"] = task_deviation(view, kinematics(view.log))
    elif task is not None:
        warnings.append(f"no {ROBOT_URDF} attachment: task-space deviation skipped")
    return deviation
