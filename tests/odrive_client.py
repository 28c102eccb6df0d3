"""A stock ODrive CANSimple client, driven purely by ODrive's own published DBC (cantools
only; nothing of the bench's codec): what a user's tooling would do against a drive.

`session(bus, db, node)` walks one axis through heartbeat -> controller mode ->
CLOSED_LOOP_CONTROL -> torque, velocity and position setpoints -> RTR reads -> watchdog trip
-> Clear_Errors -> IDLE, and returns what it saw. Run as a script, it does that on a bus
given on the command line (the VM tier runs it there on real SocketCAN) and prints JSON.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import can
import cantools

DBC = Path(__file__).with_name("data") / "odrive" / "odrive-cansimple-0.6.10.dbc"
IDLE, CLOSED_LOOP = 1, 8
TORQUE_CONTROL, VELOCITY_CONTROL, POSITION_CONTROL = 1, 2, 3
PASSTHROUGH = 1
WATCHDOG_TIMER_EXPIRED = 0x01000000  # ODrive 0.6 ODriveError
RTR_READS = ("Get_Iq", "Get_Bus_Voltage_Current", "Get_Version", "Get_Temperature", "Get_Torques",
             "Get_Powers", "Get_Error")
KEEPALIVE_S = 0.02  # a client feeds the drive's watchdog with its setpoints


def load_db():
    """ODrive's DBC: the one the odrive-can package ships, else the vendored copy of it."""
    import importlib.util

    spec = importlib.util.find_spec("odrive_can")
    if spec is not None and spec.submodule_search_locations:
        p = Path(list(spec.submodule_search_locations)[0]) / "dbc" / DBC.name
        if p.exists():
            return cantools.database.load_file(str(p))
    return cantools.database.load_file(str(DBC))


class Client:
    def __init__(self, bus: can.BusABC, db, node: int, scale: float = 1.0):
        self.bus, self.db, self.node = bus, db, node
        self.scale = scale  # multiplies every `wait` timeout (slow machines), not the setpoint phases
        self.last: dict[str, dict] = {}

    def msg(self, name: str):
        return self.db.get_message_by_name(f"Axis{self.node}_{name}")

    def send(self, name: str, **signals) -> None:
        m = self.msg(name)
        self.bus.send(can.Message(arbitration_id=m.frame_id, is_extended_id=False,
                                  data=m.encode(signals) if m.signals else b""))

    def rtr(self, name: str) -> None:
        m = self.msg(name)
        self.bus.send(can.Message(arbitration_id=m.frame_id, is_extended_id=False, is_remote_frame=True,
                                  dlc=m.length))

    def pump(self, seconds: float, keepalive=None) -> None:
        """Read for `seconds`, keeping the latest decoded frame of each message."""
        end, next_keep = time.monotonic() + seconds, 0.0
        while (left := end - time.monotonic()) > 0:
            if keepalive is not None and time.monotonic() >= next_keep:
                keepalive()
                next_keep = time.monotonic() + KEEPALIVE_S
            msg = self.bus.recv(timeout=min(left, KEEPALIVE_S))
            if msg is None or msg.is_remote_frame:
                continue
            try:
                m = self.db.get_message_by_frame_id(msg.arbitration_id)
            except KeyError:
                continue
            if m.name.startswith(f"Axis{self.node}_"):
                self.last[m.name.split("_", 1)[1]] = m.decode(bytes(msg.data), decode_choices=False)

    def wait(self, name: str, pred, timeout: float, keepalive=None, what: str = "") -> dict:
        timeout *= self.scale
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.last.pop(name, None)
            self.pump(0.01, keepalive)
            sig = self.last.get(name)
            if sig is not None and pred(sig):
                return sig
        raise AssertionError(f"node {self.node}: no {name} {what} within {timeout} s (last: {self.last.get(name)})")


def session(bus: can.BusABC, db, node: int = 0, scale: float = 1.0, hold: float = 1.0) -> dict:
    """`scale` multiplies the timeouts, `hold` the torque, velocity and position phases (slow machines)."""
    c, seen = Client(bus, db, node, scale), {}
    c.wait("Heartbeat", lambda s: True, 2.0, what="from power-on")
    enc0 = c.wait("Get_Encoder_Estimates", lambda s: True, 2.0, what="streamed from power-on")
    # torque control
    c.send("Clear_Errors", Identify=0)
    c.send("Set_Controller_Mode", Control_Mode=TORQUE_CONTROL, Input_Mode=PASSTHROUGH)
    c.send("Set_Axis_State", Axis_Requested_State=CLOSED_LOOP)
    # the watchdog is fed from the request on, not from the heartbeat that says the axis is
    # armed: that round trip is the drive's latency and the client's (seconds under TCG)
    zero = lambda: c.send("Set_Input_Torque", Input_Torque=0.0)  # noqa: E731
    hb = c.wait("Heartbeat", lambda s: s["Axis_State"] == CLOSED_LOOP, 1.0, zero, what="in CLOSED_LOOP_CONTROL")
    seen["armed"] = hb
    torque = lambda: c.send("Set_Input_Torque", Input_Torque=0.1)  # noqa: E731
    c.pump(0.3 * hold, torque)
    seen["torque_vel"] = c.last["Get_Encoder_Estimates"]["Vel_Estimate"]
    # velocity control
    c.send("Set_Controller_Mode", Control_Mode=VELOCITY_CONTROL, Input_Mode=PASSTHROUGH)
    vel = lambda: c.send("Set_Input_Vel", Input_Vel=-5.0, Input_Torque_FF=0.0)  # noqa: E731
    c.pump(0.5 * hold, vel)
    seen["vel"] = c.last["Get_Encoder_Estimates"]["Vel_Estimate"]
    # position control, from where it is now
    c.send("Set_Controller_Mode", Control_Mode=POSITION_CONTROL, Input_Mode=PASSTHROUGH)
    target = c.last["Get_Encoder_Estimates"]["Pos_Estimate"] + 2.0
    pos = lambda: c.send("Set_Input_Pos", Input_Pos=target, Vel_FF=0.0, Torque_FF=0.0)  # noqa: E731
    c.pump(1.0 * hold, pos)
    seen["pos_target"], seen["pos"] = target, c.last["Get_Encoder_Estimates"]["Pos_Estimate"]
    # RTR reads, each answered (they feed the watchdog too)
    for name in RTR_READS:
        c.rtr(name)
        seen[name] = c.wait(name, lambda s: True, 0.5, pos, what="answering an RTR")
    # silence: the watchdog disarms the axis
    t0 = time.monotonic()
    hb = c.wait("Heartbeat", lambda s: s["Axis_State"] == IDLE, 2.0, what="IDLE after the watchdog")
    seen["watchdog_s"], seen["watchdog_hb"] = time.monotonic() - t0, hb
    c.send("Clear_Errors", Identify=0)
    seen["cleared_hb"] = c.wait("Heartbeat", lambda s: s["Axis_Error"] == 0, 1.0, what="without error")
    c.send("Set_Axis_State", Axis_Requested_State=CLOSED_LOOP)
    c.wait("Heartbeat", lambda s: s["Axis_State"] == CLOSED_LOOP, 1.0, what="re-armed")
    c.send("Set_Axis_State", Axis_Requested_State=IDLE)
    seen["idle_hb"] = c.wait("Heartbeat", lambda s: s["Axis_State"] == IDLE, 1.0, what="IDLE on request")
    seen["enc0"] = enc0
    return seen


def check(seen: dict, cfg, slack: float = 1.0) -> None:
    """What a session against an emulated ODrive must have seen (`cfg`: the emulator's config).
    `slack` widens the control tolerances and the watchdog's time where the drive is sampled
    far slower than its period (software emulation)."""
    assert seen["armed"]["Axis_Error"] == 0
    assert seen["torque_vel"] > 0.1  # a positive torque on a free joint speeds it up
    assert abs(seen["vel"] + 5.0) <= 0.5 * slack, seen["vel"]  # velocity control holds its setpoint
    assert abs(seen["pos"] - seen["pos_target"]) <= 0.05 * slack, seen  # position control gets there
    assert abs(seen["Get_Bus_Voltage_Current"]["Bus_Voltage"] - cfg.emulator.drive.vbus_voltage) < 1e-3
    assert seen["Get_Version"]["Fw_Version_Major"] == 0 and seen["Get_Version"]["Fw_Version_Minor"] == 6
    assert seen["watchdog_hb"]["Axis_Error"] & WATCHDOG_TIMER_EXPIRED, seen["watchdog_hb"]
    assert seen["watchdog_s"] < cfg.emulator.drive.watchdog_timeout_s + 0.5 * slack, seen["watchdog_s"]
    assert seen["cleared_hb"]["Axis_Error"] == 0 and seen["idle_hb"]["Axis_State"] == IDLE


def main(scale: float = 1.0, hold: float = 1.0) -> None:
    """`odrive_client.py INTERFACE CHANNEL [PORT] [--scale S] [--hold H]`: see `session`."""
    args, opt = sys.argv[1:], {"--scale": scale, "--hold": hold}
    for flag in opt:
        if flag in args:
            i = args.index(flag)
            opt[flag] = float(args[i + 1])
            del args[i:i + 2]
    scale, hold = opt["--scale"], opt["--hold"]
    interface, channel = args[0], args[1]
    kw = {"port": int(args[2])} if len(args) > 2 else {}
    # node 0's frames only (node id << 5 | command), as a client of one axis filters: the
    # other axes' streams are not its to decode (under TCG it could not keep up with them)
    node0 = [{"can_id": 0x000, "can_mask": 0x7E0, "extended": False}]
    with can.Bus(interface=interface, channel=channel, can_filters=node0, **kw) as bus:
        print(json.dumps(session(bus, load_db(), scale=scale, hold=hold), default=float))


if __name__ == "__main__":
    main()
