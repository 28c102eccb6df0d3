"""One ODrive axis as a CANSimple 0.6 client sees it. Pure: no bus, no clock; time comes in
as an argument, frames are the caller's (`hil.protocol.codec.DriveCodec`).

What it emulates (firmware references are to odriverobotics/ODrive fw-v0.5.6, the last
public firmware source: the 0.6 firmware of ODrive Pro/S1 is closed, but it keeps the
controller structure and defaults; the 0.6 error bits come from the odrive 0.6.11 package
and ODrive's 0.6.10 DBC):

- the state machine IDLE <-> CLOSED_LOOP_CONTROL. Arming with an error latched is refused;
  arming resets the controller (motor.cpp:202, controller.cpp:12-19) and, in position
  control, sets the position setpoint to the estimate (controller.cpp:115-128);
- Estop (IDLE + ESTOP_REQUESTED), Clear_Errors;
- the cascaded controller of controller.cpp:143-443: position P, velocity PI with its
  integrator decay while limited, velocity limit, torque-mode velocity limit, overspeed
  fault, torque limit current_lim * torque_constant (motor.cpp:385-392), in TORQUE,
  VELOCITY and POSITION control with the input modes INACTIVE, PASSTHROUGH, VEL_RAMP,
  TORQUE_RAMP and POS_FILTER;
- the watchdog (axis.cpp:165-181): any command to the axis feeds it (can_simple.cpp:60),
  so does entering closed loop (axis.cpp:577); expired in closed loop, the axis disarms
  with WATCHDOG_TIMER_EXPIRED. A frame given its arrival time feeds it then, however late
  the caller reads it, and one that arrived after the expiry finds the axis disarmed: the
  firmware's CAN interrupt takes each frame as it comes, and its loop judges the watchdog
  continuously;
- the answers to RTR requests (Get_*) and the cyclic messages at their configured rates;
- malformed commands (too short for their signals): fed and counted, never applied.

Errors follow 0.6: `active_errors` and `disarm_reason`; the heartbeat reports their OR as
`error`. Torques are motor side (N m), positions in turns, velocities in turns/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_sim.odrive import (AxisError, AxisState, ClearErrors, ControlMode, DriveCommand, Estop, InputMode,
                                 SetAbsolutePosition, SetAxisState, SetControllerMode, SetInputPos, SetInputTorque,
                                 SetInputVel, SetLimits, SetPosGain, SetTrajAccelLimits, SetTrajInertia,
                                 SetTrajVelLimit, SetVelGains)

TWO_PI = 2.0 * math.pi
# the modes and the state looked at every period, bound once: an Enum member costs 0.2 us a
# lookup in Python 3.11, and the controller update looks at about five
CLOSED_LOOP = AxisState.CLOSED_LOOP_CONTROL
POSITION, VELOCITY, TORQUE = ControlMode.POSITION_CONTROL, ControlMode.VELOCITY_CONTROL, ControlMode.TORQUE_CONTROL
PASSTHROUGH = InputMode.PASSTHROUGH


# cyclic messages and the config field of their rate, in the order they go out when due together
CYCLIC = {
    "Heartbeat": "heartbeat_rate_ms",
    "Get_Encoder_Estimates": "encoder_rate_ms",
    "Get_Iq": "iq_rate_ms",
    "Get_Error": "error_rate_ms",
    "Get_Bus_Voltage_Current": "bus_vi_rate_ms",
    "Get_Temperature": "temperature_rate_ms",
    "Get_Torques": "torques_rate_ms",
    "Get_Powers": "powers_rate_ms",
}


@dataclass
class AxisConfig:
    """Firmware defaults unless noted. Values that CAN commands change (modes, gains, limits)
    are the power-on values; the live ones are attributes of `Axis`.

    Mind the defaults for a geared joint: vel_limit = 2 turn/s applies in torque control
    too (enable_torque_mode_vel_limit), and the overspeed fault trips above 1.2 vel_limit."""

    # controller.config (controller.hpp:25-47)
    control_mode: int = ControlMode.POSITION_CONTROL
    input_mode: int = InputMode.PASSTHROUGH
    pos_gain: float = 20.0  # (turn/s) / turn
    vel_gain: float = 1.0 / 6.0  # N m / (turn/s)
    vel_integrator_gain: float = 2.0 / 6.0  # N m / turn
    vel_limit: float = 2.0  # turn/s
    vel_limit_tolerance: float = 1.2  # overspeed fault above this times vel_limit
    vel_integrator_limit: float = math.inf  # N m
    vel_ramp_rate: float = 1.0  # (turn/s) / s
    torque_ramp_rate: float = 0.01  # N m / s
    inertia: float = 0.0  # N m / (turn/s^2)
    input_filter_bandwidth: float = 2.0  # 1/s
    enable_vel_limit: bool = True
    enable_overspeed_error: bool = True
    enable_torque_mode_vel_limit: bool = True
    # motor.config (motor.hpp:19-30)
    torque_constant: float = 0.04  # N m / A
    current_lim: float = 10.0  # A (0.6: current_soft_max; Set_Limits' Current_Limit)
    torque_lim: float = math.inf  # N m (0.6: torque_soft_min/max)
    phase_resistance: float = 0.0  # ohm, set by calibration on a real drive
    # axis.config (axis.hpp:57-66, 86-87); the rates the 0.5 source lacks are 0.6's messages, off
    enable_watchdog: bool = False
    watchdog_timeout: float = 0.0  # s
    heartbeat_rate_ms: int = 100
    encoder_rate_ms: int = 10
    iq_rate_ms: int = 0
    bus_vi_rate_ms: int = 0
    error_rate_ms: int = 0
    temperature_rate_ms: int = 0
    torques_rate_ms: int = 0
    powers_rate_ms: int = 0
    # the board, as emulated (not firmware values)
    vbus_voltage: float = 24.0  # V
    fet_temperature: float = 25.0  # deg C
    motor_temperature: float = 25.0  # deg C
    hw_version: tuple[int, int, int] = (4, 4, 58)  # ODrive Pro (odrive 0.6.11 hw_version.py)
    fw_version: tuple[int, int, int, int] = (0, 6, 10, 0)  # major, minor, revision, unreleased
    control_period_s: float = 0.001  # one torque_command() per period (the drive loop is 8 kHz)


class Axis:
    """One axis. `handle` applies a received command, `torque_command` runs the controller
    once per control period, `tick` runs the watchdog, `due` says which cyclic messages to
    send, `answer` gives the signals of a drive-to-master message."""

    def __init__(self, node_id: int, config: AxisConfig | None = None):
        c = self.config = config or AxisConfig()
        self.node_id = node_id
        self.state = AxisState.IDLE
        self.active_errors = 0
        self.disarm_reason = 0
        self.procedure_result = 0
        self.control_mode, self.input_mode = int(c.control_mode), int(c.input_mode)
        # live, CAN-settable
        self.pos_gain, self.vel_gain, self.vel_integrator_gain = c.pos_gain, c.vel_gain, c.vel_integrator_gain
        self.vel_limit, self.current_lim = c.vel_limit, c.current_lim
        self.traj_vel_limit = self.traj_accel_limit = self.traj_decel_limit = 0.0
        self.inertia = c.inertia
        # inputs (controller.input_*)
        self.input_pos = self.input_vel = 0.0
        self.input_torque = 0.0  # N m, motor side
        self.malformed_frames = 0  # commands too short for their signals (`malformed`)
        self.torque_seen = False  # a Set_Input_Torque arrived (the caller resets it)
        # controller state
        self.pos_setpoint = self.vel_setpoint = self.torque_setpoint = 0.0
        self.vel_integrator_torque = 0.0
        # estimates: the latest the plant reported
        self.pos_estimate = self.vel_estimate = 0.0
        self._pos_raw = 0.0
        self._pos_offset = 0.0  # Set_Absolute_Position
        self.torque_target = 0.0  # controller output (motor side N m)
        self.torque_estimate = 0.0  # measured (defaults to the target: an ideal current loop)
        # watchdog and schedule
        self._fed = False
        self._last_feed: float | None = None
        self._next: dict[str, float] = {}
        self._changed = False

    # ---------------------------------------------------------------- status
    @property
    def error(self) -> int:
        """What the heartbeat reports: active_errors | disarm_reason."""
        return self.active_errors | self.disarm_reason

    @property
    def armed(self) -> bool:
        return self.state == CLOSED_LOOP

    @property
    def torque_enabled(self) -> bool:
        """Armed in torque control: the setpoint `input_torque` is the torque (the bench's
        torque-mode servos). Use `armed` + `torque_command` for every control mode."""
        return self.state == CLOSED_LOOP and self.control_mode == TORQUE

    @property
    def torque_limit(self) -> float:
        return max(0.0, min(self.current_lim * self.config.torque_constant, self.config.torque_lim))

    # -------------------------------------------------------------- commands
    def handle(self, cmd: DriveCommand | None, now: float | None = None) -> bool:
        """Apply one received CANSimple command (`hil.protocol.cansimple.command_of`; None: a
        message the axis does not act on). Any message to the axis feeds the watchdog: at
        `now`, when the message arrived (s), if given, else at the next `tick` (`feed`). Returns
        True when state or error changed (send a heartbeat)."""
        before = (self.state, self.error)
        if self.feed(now):
            self._changed = False  # the watchdog expired before this message: this return says so
        match cmd:
            case SetAxisState(state=req):
                if req == AxisState.CLOSED_LOOP_CONTROL and not self.armed and not self.error:
                    self._arm(now)
                elif req == AxisState.IDLE:
                    self._disarm()
                # arming with an error is refused; calibration and other states are not emulated
            case SetControllerMode(control_mode=cm, input_mode=im):
                self.control_mode, self.input_mode = cm, im
                self._control_mode_updated()
            case SetInputTorque(torque=t):
                self.input_torque = t
                self.torque_seen = True
            case SetInputVel(vel=v, torque_ff=tff):
                self.input_vel, self.input_torque = v, tff
            case SetInputPos(pos=pos, vel_ff=vff, torque_ff=tff):
                self.input_pos, self.input_vel, self.input_torque = pos, vff, tff
            case SetLimits(vel_limit=vl, current_limit=cl):
                self.vel_limit, self.current_lim = vl, cl
            case SetPosGain(pos_gain=g):
                self.pos_gain = g
            case SetVelGains(vel_gain=g, vel_integrator_gain=gi):
                self.vel_gain, self.vel_integrator_gain = g, gi
            case SetTrajVelLimit(vel_limit=vl):
                self.traj_vel_limit = vl
            case SetTrajAccelLimits(accel_limit=a, decel_limit=d):
                self.traj_accel_limit, self.traj_decel_limit = a, d
            case SetTrajInertia(inertia=i):
                self.inertia = i
            case SetAbsolutePosition(position=x):
                self._set_absolute_position(x)
            case Estop():
                self.input_torque = 0.0
                self._disarm(AxisError.ESTOP_REQUESTED)
            case ClearErrors():
                self.active_errors = self.disarm_reason = 0
                self.procedure_result = 0
        return (self.state, self.error) != before

    def malformed(self, now: float | None = None) -> None:
        """A frame to the axis too short for its command's signals. The firmware feeds the
        watchdog on any frame to the axis before it decodes one (can_simple.cpp:59-61) and never
        reads the length (it would apply the stale bytes of its receive mailbox): the axis is
        fed, applies nothing, and counts it."""
        self.feed(now)
        self.malformed_frames += 1

    def request(self, cmd: str, now: float | None = None) -> dict | None:
        """An RTR (or empty-frame) request for `cmd`: feeds the watchdog, returns `answer(cmd)`."""
        self.feed(now)
        return self.answer(cmd)

    def feed(self, now: float | None = None) -> bool:
        """A frame to the axis arrived at `now` (s): it feeds the watchdog then. If the watchdog
        had expired by `now`, the axis is disarmed first (True; the next `tick` reports it): a
        caller that reads frames late still judges them by when they came. Without `now`, the
        watchdog is fed at the next `tick` (lockstep, where time is the plant's)."""
        if now is None:
            self._fed = True
            return False
        expired = self._expired(now)
        if expired:
            self._disarm(AxisError.WATCHDOG_TIMER_EXPIRED)
            self._changed = True
        self._fed = False  # fed now, not at the next tick
        self._fed_at(now)
        return expired

    def watchdog_expiry(self) -> float | None:
        """When the watchdog expires unless a frame feeds it first (s), or None: off, not
        armed, or fed at the next `tick`. A caller must have handed over every frame that
        arrived before this instant when it `tick`s past it."""
        c = self.config
        if not (c.enable_watchdog and self.armed) or self._fed or self._last_feed is None:
            return None
        return self._last_feed + c.watchdog_timeout

    # --------------------------------------------------------------- sensing
    def observe(self, pos_rev: float, vel_rev_s: float, torque_nm: float | None = None) -> None:
        """The latest encoder estimate (motor side, before any Set_Absolute_Position offset)
        and, optionally, the torque actually produced (after the plant's saturation): it
        becomes Torque_Estimate and Iq_Measured, until the next `torque_command`."""
        self._pos_raw = pos_rev
        self.pos_estimate = pos_rev + self._pos_offset
        self.vel_estimate = vel_rev_s
        if torque_nm is not None:
            self.torque_estimate = torque_nm

    # -------------------------------------------------------------- control
    def torque_command(self, pos_rev: float | None = None, vel_rev_s: float | None = None,
                       dt: float | None = None) -> float:
        """One controller update (controller.cpp:143-443) from the encoder estimate (pos_rev and
        vel_rev_s as `observe` takes them; omitted: the last observed). Returns the motor-side
        torque to apply, 0 unless armed. A fault (overspeed, unsupported input mode) disarms the
        axis; the next `tick` reports the change."""
        if pos_rev is not None:
            self.observe(pos_rev, self.vel_estimate if vel_rev_s is None else vel_rev_s)
        if self.state != CLOSED_LOOP:
            self.torque_target = self.torque_estimate = 0.0
            return 0.0
        c = self.config
        dt = c.control_period_s if dt is None else dt
        pos, vel = self.pos_estimate, self.vel_estimate
        mode = self.control_mode

        # inputs -> setpoints
        im = self.input_mode
        if im == PASSTHROUGH:
            self.pos_setpoint, self.vel_setpoint, self.torque_setpoint = self.input_pos, self.input_vel, self.input_torque
        elif im == InputMode.VEL_RAMP:
            step = _clamp(self.input_vel - self.vel_setpoint, abs(dt * c.vel_ramp_rate))
            self.vel_setpoint += step
            self.torque_setpoint = step / dt * self.inertia
        elif im == InputMode.TORQUE_RAMP:
            self.torque_setpoint += _clamp(self.input_torque - self.torque_setpoint, abs(dt * c.torque_ramp_rate))
        elif im == InputMode.POS_FILTER:
            bw = min(c.input_filter_bandwidth, 0.25 / dt)  # controller.cpp:131-135
            ki = 2.0 * bw
            kp = 0.25 * ki * ki
            accel = kp * (self.input_pos - self.pos_setpoint) + ki * (self.input_vel - self.vel_setpoint)
            self.torque_setpoint = accel * self.inertia
            self.vel_setpoint += dt * accel
            self.pos_setpoint += dt * self.vel_setpoint
        elif im != InputMode.INACTIVE:  # MIX_CHANNELS, TRAP_TRAJ, MIRROR, TUNING: not emulated
            return self._fault(AxisError.BAD_CONFIG)

        vel_lim, t_lim = self.vel_limit, self.torque_limit
        if c.enable_vel_limit:
            self.vel_setpoint = _clamp(self.vel_setpoint, vel_lim)
        self.torque_setpoint = _clamp(self.torque_setpoint, t_lim)

        vel_des = self.vel_setpoint
        if mode >= POSITION:
            vel_des += self.pos_gain * (self.pos_setpoint - pos)
        if c.enable_vel_limit:
            vel_des = _clamp(vel_des, vel_lim)
        if c.enable_overspeed_error and abs(vel) > c.vel_limit_tolerance * vel_lim:
            return self._fault(AxisError.VELOCITY_LIMIT_VIOLATION)

        torque = self.torque_setpoint
        v_err = 0.0
        if mode >= VELOCITY:
            v_err = vel_des - vel
            torque += self.vel_gain * v_err + self.vel_integrator_torque
        elif c.enable_torque_mode_vel_limit:  # limitVel, controller.cpp:137-141
            torque = min(max(torque, (-vel_lim - vel) * self.vel_gain), (vel_lim - vel) * self.vel_gain)

        limited = abs(torque) > t_lim
        torque = _clamp(torque, t_lim)
        if mode < VELOCITY:
            self.vel_integrator_torque = 0.0
        else:
            if limited:
                self.vel_integrator_torque *= 0.99
            else:
                self.vel_integrator_torque += self.vel_integrator_gain * dt * v_err
            self.vel_integrator_torque = _clamp(self.vel_integrator_torque, c.vel_integrator_limit)
        self.torque_target = self.torque_estimate = torque
        return torque

    # ----------------------------------------------------------------- time
    def tick(self, now: float) -> bool:
        """Run the watchdog at time `now` (s; call at least once per control period). Returns
        True when state or error changed since the last tick, by the watchdog or by a fault
        in `torque_command` (send a heartbeat)."""
        if self._fed:
            self._fed = False
            self._fed_at(now)
        if self._expired(now):
            self._disarm(AxisError.WATCHDOG_TIMER_EXPIRED)
            self._changed = True
        changed, self._changed = self._changed, False
        return changed

    def due(self, now: float) -> list[str]:
        """The cyclic messages to send at `now` (s), each at its configured rate (0: off). The
        first call makes every enabled one due; a schedule that fell behind restarts from now."""
        out = []
        for name, field in CYCLIC.items():
            rate = getattr(self.config, field) * 1e-3
            if rate <= 0:
                continue
            t = self._next.get(name)
            if t is None or now >= t - 1e-9:
                out.append(name)
                t = now if t is None else t
                self._next[name] = t + rate if t + rate > now else now + rate
        return out

    # --------------------------------------------------------------- answers
    def answer(self, cmd: str) -> dict | None:
        """The signals of a drive-to-master message from the emulated state, or None if `cmd`
        is not one (Heartbeat, Get_Version, Get_Error, Get_Encoder_Estimates, Get_Iq,
        Get_Temperature, Get_Bus_Voltage_Current, Get_Torques, Get_Powers)."""
        c = self.config
        kt = c.torque_constant
        if cmd == "Heartbeat":
            return {"Axis_Error": self.error, "Axis_State": int(self.state),
                    "Procedure_Result": self.procedure_result, "Trajectory_Done_Flag": 1}
        if cmd == "Get_Encoder_Estimates":
            return {"Pos_Estimate": self.pos_estimate, "Vel_Estimate": self.vel_estimate}
        if cmd == "Get_Error":
            return {"Active_Errors": self.active_errors, "Disarm_Reason": self.disarm_reason}
        if cmd == "Get_Iq":
            return {"Iq_Setpoint": self.torque_target / kt, "Iq_Measured": self.torque_estimate / kt}
        if cmd == "Get_Torques":
            return {"Torque_Target": self.torque_target, "Torque_Estimate": self.torque_estimate}
        if cmd == "Get_Powers":
            mech, elec = self._powers()
            return {"Electrical_Power": elec, "Mechanical_Power": mech}
        if cmd == "Get_Bus_Voltage_Current":
            return {"Bus_Voltage": c.vbus_voltage, "Bus_Current": self._powers()[1] / c.vbus_voltage}
        if cmd == "Get_Temperature":
            return {"FET_Temperature": c.fet_temperature, "Motor_Temperature": c.motor_temperature}
        if cmd == "Get_Version":
            hw, fw = c.hw_version, c.fw_version
            return {"Protocol_Version": 2, "Hw_Version_Major": hw[0], "Hw_Version_Minor": hw[1],
                    "Hw_Version_Variant": hw[2], "Fw_Version_Major": fw[0], "Fw_Version_Minor": fw[1],
                    "Fw_Version_Revision": fw[2], "Fw_Version_Unreleased": fw[3]}
        return None

    # -------------------------------------------------------------- internal
    def _expired(self, now: float) -> bool:
        """Armed with the watchdog on, and no feed for longer than its timeout at `now`."""
        c = self.config
        return (c.enable_watchdog and self.armed and not self._fed and self._last_feed is not None
                and now - self._last_feed > c.watchdog_timeout + 1e-9)  # 1e-9: float time

    def _fed_at(self, now: float) -> None:
        if self._last_feed is None or now > self._last_feed:  # never back: frames read late
            self._last_feed = now

    def _arm(self, now: float | None = None) -> None:
        self.state = AxisState.CLOSED_LOOP_CONTROL
        # Motor::arm -> Controller::reset; start_closed_loop_control: setpoint at the estimate
        self.vel_setpoint = self.torque_setpoint = self.vel_integrator_torque = 0.0
        self._control_mode_updated()
        # the state machine feeds the watchdog on entering closed loop
        if now is None:
            self._fed = True
        else:
            self._fed_at(now)

    def _disarm(self, error: int = 0) -> None:
        self.state = AxisState.IDLE
        self.active_errors |= int(error)
        self.disarm_reason |= int(error)
        self.torque_target = self.torque_estimate = 0.0

    def report_error(self, error: int) -> None:
        """The drive raises `error` (bits of ODriveError) and disarms, as on a real fault;
        the next `tick` reports the change."""
        self._fault(error)

    def _fault(self, error: int) -> float:
        self._disarm(error)
        self._changed = True
        return 0.0

    def _control_mode_updated(self) -> None:
        if self.control_mode >= ControlMode.POSITION_CONTROL:
            self.pos_setpoint = self.input_pos = self.pos_estimate

    def _set_absolute_position(self, pos: float) -> None:
        delta = pos - self.pos_estimate
        self._pos_offset = pos - self._pos_raw
        self.pos_estimate = pos
        # keep a holding position loop where it is: the setpoints move with the frame (an emulator choice)
        self.pos_setpoint += delta
        self.input_pos += delta

    def _powers(self) -> tuple[float, float]:
        """(mechanical, electrical) W: torque times speed, plus the copper loss 1.5 R Iq^2."""
        mech = self.torque_estimate * self.vel_estimate * TWO_PI
        iq = self.torque_estimate / self.config.torque_constant
        return mech, mech + 1.5 * self.config.phase_resistance * iq * iq


def _clamp(x: float, lim: float) -> float:
    return -lim if x < -lim else lim if x > lim else x
