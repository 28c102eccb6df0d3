"""How a faulted run stopped, from the log alone: when the fault was detected after its onset,
and when each axis was safe.

- onset: the last frame of its cycle the faulted node sent before the stop (a servo's
  JointState, the controller's AccRef and heartbeat, the emulator's encoder estimates): the
  log's best bound of the moment it stopped working;
- detect_ms: the `stop` event's detection time (`t_detect_ns`) after the onset;
- safe_ms.<joint>: the first heartbeat of the joint's drive that reports IDLE after the onset
  (torque off, brake on), after the onset. A joint whose drive never reported IDLE gets null.
"""

from __future__ import annotations

import numpy as np
import yaml

from firmware_sim.odrive import AxisState
from hil.logfile import CONFIG_YAML


def _node_ids(view) -> list[int]:
    try:
        return [int(j["node_id"]) for j in yaml.safe_load(view.log.attachments[CONFIG_YAML])["joints"]]
    except (KeyError, TypeError, ValueError, yaml.YAMLError):
        return []


def _sent_by(view, node: str, nodes: list[int]) -> list[tuple[str, str]]:
    """(bus, message) of what `node` sends."""
    if node.startswith("servo") and node[5:].isdigit() and int(node[5:]) < len(nodes):
        j = int(node[5:])
        return [("control", f"JointState_J{j}")]  # its cycle's output (not its shutdown's torque frames)
    if node == "controller":
        return [("control", f"{view.reference}_J{j}") for j in range(len(nodes))] + [("control", "NodeStatus_0")]
    if node == "emulator":
        return [(view.drive_bus_of(n), f"Axis{n}_Get_Encoder_Estimates") for n in nodes]
    return []


def fault_figures(view) -> dict | None:
    """The `faults` section: how a run stopped on a fault (a `stop` event naming the node), and
    each drive that reported an error (`drive_error`); None when there was neither."""
    out = _stop_figures(view, _node_ids(view), view.joints) or {}
    errors = _drive_errors(view, _node_ids(view), view.joints)
    if errors:
        out["drive_error"] = errors
    return out or None


def _drive_errors(view, nodes: list[int], names: list[str]) -> dict:
    """Per joint whose drive reported an error: the error bits, how long until its heartbeat
    showed IDLE (ms), and the non-zero torque setpoints sent to it after the error was seen
    (two periods on: a frame may be in flight). None of those should there be."""
    out = {}
    margin = int(2 * view.period * 1e9)
    for name, node in zip(names, nodes):
        hb = view.decoded(view.drive_bus_of(node), f"Axis{node}_Heartbeat")
        if hb is None:
            continue
        fr, sig = hb
        err = np.asarray(sig["Axis_Error"]).astype(np.int64)
        if not (err != 0).any():
            continue
        i = int(np.argmax(err != 0))
        t_err = int(fr.t[i])
        idle = (np.asarray(sig["Axis_State"]) == AxisState.IDLE) & (fr.t >= t_err)
        tq = view.decoded(view.drive_bus_of(node), f"Axis{node}_Set_Input_Torque")
        after = 0
        if tq is not None:
            tfr, tsig = tq
            after = int(np.sum((tfr.t > t_err + margin) & (np.asarray(tsig["Input_Torque"]) != 0)))
        out[name] = {"error": int(err[i]), "idle_ms": round((int(fr.t[idle].min()) - t_err) / 1e6, 3)
                     if idle.any() else None, "torque_frames_after": after}
    return out


def _stop_figures(view, nodes: list[int], names: list[str]) -> dict | None:
    stop = next((e for e in reversed(view.log.events) if e.get("event") == "stop" and e.get("fault_node")), None)
    if stop is None or "t_detect_ns" not in stop:
        return None
    t_detect = int(stop["t_detect_ns"])
    onset = None
    for bus, name in _sent_by(view, stop["fault_node"], nodes):
        bus = view.where(bus, name)
        m = view.message(bus, name)
        fr = view.frames(bus, m.frame_id) if m is not None else None
        if fr is not None and len(fr.t):
            before = fr.t[fr.t <= t_detect]
            if len(before):
                onset = int(before.max()) if onset is None else max(onset, int(before.max()))
    out = {"node": stop["fault_node"], "category": stop.get("category"), "reason": stop.get("reason", "")}
    if onset is None:  # the node never sent anything: the log cannot date the onset
        return {**out, "detect_ms": None, "safe_ms": {}}
    out["detect_ms"] = round((t_detect - onset) / 1e6, 3)
    safe = {}
    for name, node in zip(names, nodes):
        hb = view.decoded(view.drive_bus_of(node), f"Axis{node}_Heartbeat")
        t_safe = None
        if hb is not None:
            fr, sig = hb
            idle = (np.asarray(sig["Axis_State"]) == AxisState.IDLE) & (fr.t >= onset)
            if idle.any():
                t_safe = int(fr.t[idle].min())
        safe[name] = None if t_safe is None else round((t_safe - onset) / 1e6, 3)
    out["safe_ms"] = safe
    return out
