"""Typed ODrive CANSimple commands (`firmware_sim.odrive`) to frames, through the resolved
drive DBC. Building a command is separate from sending it, so the bytes are tested
without a transport."""

from __future__ import annotations

import can

from firmware_sim.odrive import ClearErrors, DriveCommand, Estop, SetAxisState, SetControllerMode, SetInputTorque
from hil.errors import EncodeError
from hil.protocol.codec import DriveCodec


def command_frame(dc: DriveCodec, node: int, cmd: DriveCommand) -> can.Message:
    if isinstance(cmd, SetInputTorque):
        return dc.set_input_torque(node, cmd.torque)
    if isinstance(cmd, SetAxisState):
        return dc.set_axis_state(node, int(cmd.state))
    if isinstance(cmd, SetControllerMode):
        return dc.set_controller_mode(node, int(cmd.control_mode), int(cmd.input_mode))
    if isinstance(cmd, ClearErrors):
        return dc.clear_errors(node)
    if isinstance(cmd, Estop):
        return dc.estop(node)
    raise EncodeError(f"not a CANSimple command: {cmd!r}")
