#!/usr/bin/env python3
"""Per-call cost of the bench's frame builders and decoders (`hil.protocol.codec`), beside
cantools' own `Message.encode` / `Message.decode` of the same frame in the same run.

    python benchmarks/codec_speed.py [--repeat 7] [--min-time 0.2]

Every figure is the best of `--repeat` timings of a loop of at least `--min-time` seconds,
in microseconds per call (the machine is noisy: the best is the least disturbed). A builder
is what a node calls to make a frame: values in, a `Frame` (`hil.protocol.frame`) with counter
and E2E CRC out (3 joints, data ID 0x1234, as `hil up` runs). A decoder takes (frame id, payload) and returns
the checked values (length and CRC checked). The cantools reference does less: it packs or
unpacks the payload alone, no CRC, no frame object (`scaling=True, strict=False` and
`decode_choices=False`, as the bench would need); `x cantools` is its time over ours.

Prints one line per figure, then a JSON object: `us_per_call.<name>` (ours),
`cantools_us_per_call.<name>` and `x_cantools.<name>` where there is a reference, and the
parts (`crc8_j1850 over 20 bytes`; `can.Message(...)`, python-can's constructor, which the
transport's edge calls once a frame on an interface other than udp, `hil.transport.bus.to_message`
and `from_message`; `benchmarks/transport.py` measures the udp path, which makes none).
"""

from __future__ import annotations

import argparse
import json
import time
import timeit

import can

from firmware_sim.odrive import SetInputTorque
from hil.protocol import cansimple
from hil.protocol.codec import (
    ControlCodec,
    DriveCodec,
    crc8_j1850,
    crc_ok,
    resolve_control_db,
    resolve_drive_db,
)


def best_us(fn, repeat: int, min_time: float) -> float:
    """Best of `repeat` timings, in us per call, each of a loop of at least `min_time` s."""
    t = timeit.Timer(fn)
    n, dt = 1, 0.0
    while dt < min_time:  # calibrate the loop length
        n *= 2
        dt = t.timeit(n)
    return min(t.repeat(repeat, n)) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--min-time", type=float, default=0.2, help="seconds per timed loop")
    args = ap.parse_args()

    t0 = time.perf_counter()
    cc = ControlCodec(resolve_control_db(3), data_id=0x1234)
    dc = DriveCodec(resolve_drive_db([0, 1, 2]))
    built_ms = (time.perf_counter() - t0) * 1e3

    js = {"Q": 0.123456, "Qd": -1.5, "TauDisHat": 0.25, "Iq": 1.75, "DobActive": 1, "Saturated": 0,
          "AccRefStale": 0, "Holding": 0, "DriveFault": 0, "EncoderLate": 0}  # what a servo sends each cycle
    q3, qd3 = [0.1, -0.2, 0.3], [0.01, 0.02, -0.03]
    task = {"XCmd": 0.4, "YCmd": 0.1, "ZCmd": 0.3, "XdCmd": 0.01, "YdCmd": 0.0, "ZdCmd": -0.01,
            "Damping": 0.001, "Singular": 0}
    torque = SetInputTorque(0.5)

    # (name, ours, cantools message name or None, that frame's signals for cantools)
    builders = [
        ("ControlCodec.acc_ref", lambda: cc.acc_ref(1, 12.3456, 7), "AccRef_J1",
         {"AccRef": 12.3456, "Hold": 0, "Counter": 7, "CRC": 0}),
        ("ControlCodec.torque_ref", lambda: cc.torque_ref(1, 1.25, 7), "TorqueRef_J1",
         {"TauRef": 1.25, "Hold": 0, "Counter": 7, "CRC": 0}),
        ("ControlCodec.joint_state (10 signals)", lambda: cc.joint_state(1, 9, **js), "JointState_J1",
         {**js, "Counter": 9, "CRC": 0}),
        ("ControlCodec.node_status", lambda: cc.node_status(2, 2, 1, 12345, 0, 3, 5), "NodeStatus_2",
         {"Role": 2, "State": 1, "Cycle": 12345, "Misses": 0, "Stale": 3, "Counter": 5, "CRC": 0}),
        ("ControlCodec.grouped MonitorJoint (3 joints, 1 frame)",
         lambda: cc.grouped("MonitorJoint", 4, QCmd=q3, QdCmd=qd3), "MonitorJoint_G0",
         {**{f"QCmd_{i}": q3[i] if i < 3 else 0 for i in range(7)},
          **{f"QdCmd_{i}": qd3[i] if i < 3 else 0 for i in range(7)}, "Counter": 4, "CRC": 0}),
        ("ControlCodec.encode MonitorTask (dict)", lambda: cc.encode("MonitorTask", task, 4), "MonitorTask",
         {**task, "Counter": 4, "CRC": 0}),
        ("DriveCodec.set_input_torque", lambda: dc.set_input_torque(1, 0.5), "Axis1_Set_Input_Torque",
         {"Input_Torque": 0.5}),
        ("cansimple.command_frame(SetInputTorque)", lambda: cansimple.command_frame(dc, 1, torque),
         "Axis1_Set_Input_Torque", {"Input_Torque": 0.5}),
        ("DriveCodec.encoder_estimates", lambda: dc.encoder_estimates(1, 12.5, -3.25),
         "Axis1_Get_Encoder_Estimates", {"Pos_Estimate": 12.5, "Vel_Estimate": -3.25}),
        ("DriveCodec.heartbeat", lambda: dc.heartbeat(1, 0, 8), "Axis1_Heartbeat",
         {"Axis_Error": 0, "Axis_State": 8, "Procedure_Result": 0, "Trajectory_Done_Flag": 0}),
    ]
    frames = {
        "JointState": cc.joint_state(1, 9, **js), "AccRef": cc.acc_ref(1, 12.3456, 7),
        "NodeStatus": cc.node_status(2, 2, 1, 12345, 0, 3, 5),
        "Get_Encoder_Estimates": dc.encoder_estimates(1, 12.5, -3.25), "Set_Input_Torque": dc.set_input_torque(1, 0.5),
        "Heartbeat": dc.heartbeat(1, 0, 8),
    }
    fid = {k: m.arbitration_id for k, m in frames.items()}
    data = {k: bytes(m.data) for k, m in frames.items()}
    js_lay = cc.lookup(fid["JointState"])
    decoders = [
        ("ControlCodec.decode(JointState)", lambda: cc.decode(fid["JointState"], data["JointState"]),
         cc, "JointState"),
        ("ControlCodec.decode(AccRef)", lambda: cc.decode(fid["AccRef"], data["AccRef"]), cc, "AccRef"),
        ("ControlCodec.check(NodeStatus)", lambda: cc.check(fid["NodeStatus"], data["NodeStatus"]), None, None),
        ("DriveCodec.decode(Get_Encoder_Estimates)",
         lambda: dc.decode(fid["Get_Encoder_Estimates"], data["Get_Encoder_Estimates"]), dc, "Get_Encoder_Estimates"),
        ("DriveCodec.decode(Set_Input_Torque)",
         lambda: dc.decode(fid["Set_Input_Torque"], data["Set_Input_Torque"]), dc, "Set_Input_Torque"),
        ("DriveCodec.decode(Heartbeat)", lambda: dc.decode(fid["Heartbeat"], data["Heartbeat"]), dc, "Heartbeat"),
        ("recorder path: crc_ok + values (JointState)",
         lambda: crc_ok(js_lay, data["JointState"]) and js_lay.fast.values(data["JointState"]), None, None),
    ]
    d20 = bytes(range(20))
    parts = [
        ("crc8_j1850 over 20 bytes", lambda: crc8_j1850(d20)),
        ("can.Message(...) (python-can's constructor)",
         lambda: can.Message(data=bytearray(d20), check=False, arbitration_id=0x121, is_extended_id=False,
                             is_fd=True, bitrate_switch=True)),
    ]

    ours, ref = {}, {}
    width = 58
    print(f"codecs built in {built_ms:.1f} ms (3 joints, data ID; drive 3 axes)")
    print(f"{'':{width}} {'us/call':>8} {'cantools':>9} {'x cantools':>10}")
    for name, fn, mname, sig in builders:
        ours[name] = best_us(fn, args.repeat, args.min_time)
        db = cc.db if mname in {m.name for m in cc.db.messages} else dc.db
        m = db.get_message_by_name(mname)
        m.encode(sig, scaling=True, strict=False)  # fails here if the reference is wrong
        ref[name] = best_us(lambda m=m, sig=sig: m.encode(sig, scaling=True, strict=False), args.repeat,
                            args.min_time)
        print(f"{name:{width}} {ours[name]:8.2f} {ref[name]:9.2f} {ref[name] / ours[name]:10.1f}", flush=True)
    for name, fn, codec, key in decoders:
        ours[name] = best_us(fn, args.repeat, args.min_time)
        if codec is None:
            print(f"{name:{width}} {ours[name]:8.2f}", flush=True)
            continue
        m = codec.lookup(fid[key]).msg
        ref[name] = best_us(lambda m=m, d=data[key]: m.decode(d, decode_choices=False), args.repeat,
                            args.min_time)
        print(f"{name:{width}} {ours[name]:8.2f} {ref[name]:9.2f} {ref[name] / ours[name]:10.1f}", flush=True)
    for name, fn in parts:
        ours[name] = best_us(fn, args.repeat, args.min_time)
        print(f"{name:{width}} {ours[name]:8.2f}", flush=True)
    print(json.dumps({"codecs_built_ms": round(built_ms, 1),
                      "us_per_call": {k: round(v, 3) for k, v in ours.items()},
                      "cantools_us_per_call": {k: round(v, 3) for k, v in ref.items()},
                      "x_cantools": {k: round(ref[k] / ours[k], 2) for k in ref}}, indent=2))


if __name__ == "__main__":
    main()
