"""Typed ODrive CANSimple commands (`firmware_sim.odrive`) to frames and back, through the
resolved drive DBC. Building a command is separate from sending it, so the bytes are tested
without a transport; a drive (the emulator's axes) gets the same typed values back
(`command_of`), never message names and signal dicts.

`COMMANDS` is the one map between a command's class, its DBC message and its signals, in
the class's field order."""

from __future__ import annotations

from dataclasses import astuple

from firmware_sim.odrive import (ClearErrors, DriveCommand, Estop, SetAbsolutePosition, SetAxisState,
                                 SetControllerMode, SetInputPos, SetInputTorque, SetInputVel, SetLimits, SetPosGain,
                                 SetTrajAccelLimits, SetTrajInertia, SetTrajVelLimit, SetVelGains)
from hil.errors import EncodeError
from hil.protocol.codec import DriveCodec
from hil.protocol.frame import Frame

COMMANDS: dict[str, tuple[type, tuple[str, ...], type]] = {  # DBC message: (class, its signals, value type)
    "Set_Axis_State": (SetAxisState, ("Axis_Requested_State",), int),
    "Set_Controller_Mode": (SetControllerMode, ("Control_Mode", "Input_Mode"), int),
    "Set_Input_Torque": (SetInputTorque, ("Input_Torque",), float),
    "Set_Input_Vel": (SetInputVel, ("Input_Vel", "Input_Torque_FF"), float),
    "Set_Input_Pos": (SetInputPos, ("Input_Pos", "Vel_FF", "Torque_FF"), float),
    "Set_Limits": (SetLimits, ("Velocity_Limit", "Current_Limit"), float),
    "Set_Pos_Gain": (SetPosGain, ("Pos_Gain",), float),
    "Set_Vel_Gains": (SetVelGains, ("Vel_Gain", "Vel_Integrator_Gain"), float),
    "Set_Traj_Vel_Limit": (SetTrajVelLimit, ("Traj_Vel_Limit",), float),
    "Set_Traj_Accel_Limits": (SetTrajAccelLimits, ("Traj_Accel_Limit", "Traj_Decel_Limit"), float),
    "Set_Traj_Inertia": (SetTrajInertia, ("Traj_Inertia",), float),
    "Set_Absolute_Position": (SetAbsolutePosition, ("Position",), float),
    "Estop": (Estop, (), float),
    "Clear_Errors": (ClearErrors, (), float),  # its Identify flag (the LED) is not emulated
}
_MESSAGE = {cls: name for name, (cls, _sigs, _t) in COMMANDS.items()}


def command_of(message: str, signals: dict) -> DriveCommand | None:
    """The command a decoded frame to a drive carries (its template message name and signals);
    None for a message the bench's drives do not act on (Reboot, Enter_DFU_Mode, requests)."""
    entry = COMMANDS.get(message)
    if entry is None:
        return None
    cls, names, kind = entry
    return cls(*(kind(signals[n]) for n in names))


def command_frame(dc: DriveCodec, node: int, cmd: DriveCommand) -> Frame:
    if isinstance(cmd, SetInputTorque):  # the hot ones through their compiled builders
        return dc.set_input_torque(node, cmd.torque)
    if isinstance(cmd, SetAxisState):
        return dc.set_axis_state(node, int(cmd.state))
    if isinstance(cmd, SetControllerMode):
        return dc.set_controller_mode(node, int(cmd.control_mode), int(cmd.input_mode))
    if isinstance(cmd, ClearErrors):
        return dc.clear_errors(node)
    if isinstance(cmd, Estop):
        return dc.estop(node)
    name = _MESSAGE.get(type(cmd))
    if name is None:
        raise EncodeError(f"not a CANSimple command: {cmd!r}")
    return dc.encode(f"Axis{node}_{name}", dict(zip(COMMANDS[name][1], astuple(cmd))))
