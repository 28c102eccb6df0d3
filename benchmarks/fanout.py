#!/usr/bin/env python3
"""What one frame on a broadcast bus costs in the kernel and at the bench's edge, with the
bench's fan-out: the udp backend (`hil_udp`, loopback multicast: this machine's stand-in) and
SocketCAN `vcan`, where the kernel has it (the microVM: `--vm`).

    python benchmarks/fanout.py [--frames 3000] [--repeat 3] [--vm]

One sender and five receivers, each a process with its bus opened as the bench opens it
(`hil.transport.bus.open_for`): a "recorder" with no filter (every frame, error frames too)
and four nodes with exact-ID kernel filters, one ID each, so every frame reaches the recorder
and one node, and the other three sockets' filters drop it, as on the control bus (the
controller, three servos). The sender sends bursts of 4 frames (a cycle's burst) and sleeps
1 ms between them, so the receivers wake per burst as in a run; each receiver blocks in
`recv_frame` until a last frame. CPU of every process (`getrusage`, user + system) over the
frames sent: per frame, the sender's and all receivers' together.

The two interfaces alternate within each repeat. Inside the microVM (TCG: every instruction
emulated, 30-300x slower than the host) only the ratio of the two means anything.
"""

from __future__ import annotations

import json
import multiprocessing
import resource
import statistics
import sys
import time
from pathlib import Path

import netns
from hil.protocol.frame import Frame
from hil.transport.bus import ResolvedBus, kernel_has_af_can, open_for, recv_frame, send_frame

REPO = Path(__file__).resolve().parents[1]

NODE_IDS = (0x120, 0x121, 0x122, 0x123)  # one a node; the recorder takes them all
LAST_ID = 0x7F0  # the end of a run: every receiver takes it
BURST, BURST_GAP_S = 4, 0.001
BUSES = {
    "udp": ResolvedBus("control", "udp", "239.74.163.62", True, 1_000_000, 5_000_000, port=45111),
    "socketcan": ResolvedBus("control", "socketcan", "vcan0", True, 1_000_000, 5_000_000),
}


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _receiver(rb: ResolvedBus, ids: list[int] | None, ready, out) -> None:
    bus = open_for(rb, None if ids is None else [*ids, LAST_ID])
    ready.send(True)
    got, cpu0 = 0, _cpu_s()
    while True:
        msg = recv_frame(bus, 5.0)
        if msg is None or msg.arbitration_id == LAST_ID:
            break
        got += 1
    out.send((got, _cpu_s() - cpu0))
    bus.shutdown()


def one_run(name: str, frames: int) -> dict:
    rb = BUSES[name]
    ctx = multiprocessing.get_context("fork")
    procs, results = [], []
    for ids in (None, *([i] for i in NODE_IDS)):
        r_ready, w_ready = ctx.Pipe(False)
        r_out, w_out = ctx.Pipe(False)
        p = ctx.Process(target=_receiver, args=(rb, ids, w_ready, w_out), daemon=True)
        p.start()
        procs.append(p)
        results.append(r_out)
        r_ready.recv()
    try:
        bus = open_for(rb, [])  # send only: the filter passes nothing
        cpu0, t0 = _cpu_s(), time.perf_counter()
        for k in range(frames):
            send_frame(bus, Frame(NODE_IDS[k % len(NODE_IDS)], bytearray(20), False, True, True))
            if k % BURST == BURST - 1:
                time.sleep(BURST_GAP_S)
        sender_cpu = _cpu_s() - cpu0
        wall = time.perf_counter() - t0
        send_frame(bus, Frame(LAST_ID, bytearray(8), False, True, True))
        got = [r.recv() for r in results]
        bus.shutdown()
    finally:
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.kill()
    recv_cpu = sum(c for _, c in got)
    return {"frames": frames, "received": [n for n, _ in got], "wall_s": round(wall, 3),
            "sender_us_per_frame": round(1e6 * sender_cpu / frames, 2),
            "receivers_us_per_frame": round(1e6 * recv_cpu / frames, 2),
            "total_us_per_frame": round(1e6 * (sender_cpu + recv_cpu) / frames, 2)}


def main() -> None:
    ap = netns.parser(__doc__, repeat=3)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--vm", action="store_true", help="run inside the microVM (vcan and udp both)")
    args = ap.parse_args()
    if args.vm:
        sys.path.insert(0, str(REPO))
        from tests.vm.vmrun import run_in_vm, vm_available

        ok, why = vm_available()
        if not ok:
            sys.exit(f"fanout.py: no microVM here: {why}")
        res = run_in_vm(f'ip link set lo up; modprobe vcan; cd {REPO} && '
                        f'"$VMRUN_PYTHON" benchmarks/fanout.py --frames {args.frames} --repeat {args.repeat} '
                        f'{netns.FLAG}', timeout=1800)
        sys.stdout.write(res.stdout)
        sys.stderr.write(res.stderr[-2000:])
        sys.exit(res.returncode)
    netns.enter()
    names = ["udp", *(["socketcan"] if kernel_has_af_can() else [])]
    runs: dict[str, list[dict]] = {n: [] for n in names}
    for i in range(args.repeat):
        for name in (names if i % 2 == 0 else names[::-1]):
            r = one_run(name, args.frames)
            runs[name].append(r)
            print(f"run {i + 1}: {name:9s} sender {r['sender_us_per_frame']:7.1f} us/frame  receivers "
                  f"{r['receivers_us_per_frame']:7.1f}  total {r['total_us_per_frame']:7.1f}  "
                  f"received {r['received']}", flush=True)
    summary = {n: statistics.median(r["total_us_per_frame"] for r in rs) for n, rs in runs.items()}
    if "socketcan" in summary:
        summary["socketcan / udp"] = round(summary["socketcan"] / summary["udp"], 3)
    print(json.dumps({"frames": args.frames, "median_total_us_per_frame": summary, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
