#!/usr/bin/env python3
"""Per-frame cost of the transport's edge on the udp backend (`hil_udp`), the bench's path
beside python-can's in the same run.

    python benchmarks/transport.py [--repeat 5] [--frames 20000]

- send: `hil.transport.bus.send_frame(bus, frame)`, which packs the Frame into python-can's
  datagram itself, against python-can's `bus.send(to_message(frame))` (a can.Message made,
  then `pack_message`); the same datagram either way (tests/test_udp.py holds it).
- receive: `hil.transport.bus.recv_frame(bus, 0.0)`, a Frame built from the datagram, against
  python-can's `bus.recv(0.0)` (a can.Message), over the same number of queued frames, with
  the bench's exact-ID kernel filter.

The frame is a 20-byte CAN FD JointState-sized frame. Each repeat times both paths, one after
the other (the order alternates between repeats), and prints them in microseconds a frame;
the JSON at the end has every repeat and the median ratio, bench over python-can (below 1:
the bench's path is cheaper). Runs in a private network namespace where `unshare -n` works.
"""

from __future__ import annotations

import json
import statistics
import time

import can

import netns
from hil.protocol.frame import Frame
from hil.transport.bus import exact_filters, recv_frame, send_frame, to_message

GROUP, PORT, FRAME_ID = "239.74.163.61", 45110, 0x120


def _send(bus, frames: int, bench: bool) -> float:
    f = Frame(FRAME_ID, bytearray(20), False, True, True)
    t = time.perf_counter()
    if bench:
        for _ in range(frames):
            send_frame(bus, f)
    else:
        for _ in range(frames):
            bus.send(to_message(f))
    return 1e6 * (time.perf_counter() - t) / frames


def _recv(rx, frames: int, bench: bool) -> float:
    time.sleep(0.05)  # the kernel has queued them all
    n, t = 0, time.perf_counter()
    if bench:
        while recv_frame(rx, 0.0) is not None:
            n += 1
    else:
        while rx.recv(0.0) is not None:
            n += 1
    if n != frames:
        raise SystemExit(f"received {n} of {frames} frames (the receive queue overflowed?)")
    return 1e6 * (time.perf_counter() - t) / n


def main() -> None:
    ap = netns.parser(__doc__, repeat=5)
    ap.add_argument("--frames", type=int, default=20000, help="frames a timing")
    a = ap.parse_args()
    netns.enter()
    tx = can.Bus(interface="hil_udp", channel=GROUP, port=PORT)
    rx = can.Bus(interface="hil_udp", channel=GROUP, port=PORT, can_filters=exact_filters([FRAME_ID]),
                 rcvbuf=64 << 20)
    runs: dict[str, list[float]] = {k: [] for k in ("send bench", "send python-can", "recv bench", "recv python-can")}
    try:
        for i in range(a.repeat):
            for bench in ((True, False) if i % 2 == 0 else (False, True)):
                who = "bench" if bench else "python-can"
                runs[f"send {who}"].append(_send(tx, a.frames, bench))
                runs[f"recv {who}"].append(_recv(rx, a.frames, bench))
            print(f"run {i + 1}: " + "  ".join(f"{k} {v[-1]:.2f}" for k, v in runs.items()) + " us/frame", flush=True)
    finally:
        tx.shutdown()
        rx.shutdown()
    ratio = {op: round(statistics.median(b / p for b, p in zip(runs[f"{op} bench"], runs[f"{op} python-can"])), 3)
             for op in ("send", "recv")}
    print(json.dumps({"frames": a.frames, "us_per_frame": {k: [round(x, 2) for x in v] for k, v in runs.items()},
                      "median_ratio_bench_over_python_can": ratio}, indent=2))


if __name__ == "__main__":
    main()
