#!/usr/bin/env python3
"""Lockstep speed of the bench, next to a bare transport chain measured in the same run.

    python benchmarks/lockstep.py [--duration S] [--repeat N] [--rt]

The bench: `hil up paper-fig15 --lockstep --bus udp` with 3 joints and the recorder on; its
rate is taken from the log (SimTick timestamps on the sim channel, first to last), so
process start-up is not counted. The bare chain: the same processes, buses, hops, frames per
cycle and kernel filters on the same udp backend, doing no computation (no DBC codec, no
DOB, no dynamics, a receive-only recorder), its frames through the bench's own edge of the
transport (`hil.transport.bus.send_frame`, `recv_frame`). Its buses are the bench's
(`layout`): the control bus, each drive bus a joint is on (paper-fig15: joints 0 and 1 on
`drive`, joint 2 on `drive1`) and the sim channel, where the emulator's ground truth goes.
Runs alternate, bench and bare, so both see the same machine load. Runs inside a private
network namespace where `unshare -n` works.

With --rt the bench runs with `hil up --rt` and every bare-chain process gets the same
scheduling as its bench counterpart (SCHED_FIFO at the role's priority, where permitted).
"""

from __future__ import annotations

import sys
from pathlib import Path

import json
import multiprocessing as mp
import os
import subprocess
import tempfile
import time
from functools import cache
from typing import NamedTuple

import can

import netns
from hil.logfile.names import bus_kind
from hil.protocol.frame import Frame
from hil.transport.bus import SEND_ONLY_ID, exact_filters, recv_frame, send_frame

SCENARIO = "paper-fig15"  # the bench's scenario: the bare chain has its joints and buses
N_JOINTS = 3
ENC, TORQUE = 0x09, 0x0E
ACC, JS, MON, TRUTH, TICK = 0x100, 0x120, 0x140, 0x1FFF0000, 0x1FFF0100  # TRUTH, TICK: on the sim channel
RECORDER_STATUS = 0x7F0  # an id nobody sends in the bare chain: the kernel filter drops every frame
SEND_ONLY = SEND_ONLY_ID  # a send-only handle's filter, the bench's
SIM = "sim"  # the sim channel (`hil.logfile.SIM_BUS`): SimTruth, SimTick
BARE_GROUP, BARE_PORT = 60, 43160  # bus i of the bare chain: 239.74.163.(60 + i), port 43160 + i (no bench's)


class Layout(NamedTuple):
    buses: dict[str, tuple[str, int, bool]]  # bus -> (udp group, port, CAN FD), in the bench's order
    drive: list[str]  # joint j's drive bus
    control: list[str]  # joint j's control bus

    @property
    def drives(self) -> list[str]:
        return [b for b in self.buses if bus_kind(b) == "drive"]

    @property
    def controls(self) -> list[str]:
        return [b for b in self.buses if bus_kind(b) == "control"]


@cache
def layout() -> Layout:
    """The bench's buses in SCENARIO, each on a bare group and port of its own: its real buses
    (`Config.bus_plan`: control, drive, drive1 for the default arm), then the sim channel; CAN FD
    where the bench's bus is; and each joint's drive and control bus."""
    from hil import config
    from hil.logfile import SIM_BUS

    assert SIM == SIM_BUS
    cfg, _ = config.load(SCENARIO)
    if cfg.n_joints != N_JOINTS:
        raise SystemExit(f"{SCENARIO} has {cfg.n_joints} joints; the bare chain has {N_JOINTS}")
    every = cfg.buses.all()
    names = [*cfg.bus_plan(), SIM]
    return Layout({b: (f"239.74.163.{BARE_GROUP + i}", BARE_PORT + i, every[b].data_bitrate is not None)
                   for i, b in enumerate(names)},
                  [j.drive_bus for j in cfg.joints], [j.control_bus for j in cfg.joints])


_OPEN: list[can.BusABC] = []  # this process's buses


def _bus(name: str, ids=None, **kw) -> can.BusABC:
    """Open bus `name` of the bare chain (`layout`), with exact-ID kernel filters when `ids` is given."""
    group, port, fd = layout().buses[name]
    flt = None if ids is None else exact_filters(ids)  # the bench's own (`hil.transport.bus.open_for`)
    _OPEN.append(can.Bus(interface="hil_udp", channel=group, port=port, fd=fd, can_filters=flt, **kw))
    return _OPEN[-1]


def _drives_of_emulator() -> dict[str, can.BusABC]:
    """The emulator's drive buses, each filtered to the torque frames of its axes."""
    lay = layout()
    return {b: _bus(b, [(j << 5) | TORQUE for j in range(N_JOINTS) if lay.drive[j] == b]) for b in lay.drives}


def _controls_of_controller() -> dict[str, can.BusABC]:
    """The controller's control buses (every one in the plan), each filtered to its joints' JointStates."""
    lay = layout()
    return {b: _bus(b, [JS + j for j in range(N_JOINTS) if lay.control[j] == b]) for b in lay.controls}


def _proc(target, *args):
    """One bare-chain process: `target`, then its buses shut down on every way out."""
    try:
        target(*args)
    finally:
        for b in _OPEN:
            b.shutdown()


def _msg(i, n, fd=True):
    return Frame(i, bytes(n), i > 0x7FF, fd)


def _rt(role, rt):
    if rt:
        from hil.runtime.realtime import apply_rt

        apply_rt(role)


def _bare_emulator(cycles, ready, go, result, rt):
    """Each cycle: the 3 encoder frames, each on its joint's drive bus; every torque frame, from
    whichever drive bus (`BusGroup.recv_frame`, as the bench's emulator waits); the truth on the sim channel.
    On the control bus it hears only the recorder, as the bench's."""
    from hil.runtime.lifecycle import BusGroup

    _rt("emulator", rt)
    lay = layout()
    drives = _drives_of_emulator()
    rx = BusGroup(drives)
    _bus("control", [RECORDER_STATUS])
    sim = _bus(SIM, [SEND_ONLY], rcvbuf=1 << 16)  # sent, never received, as the bench's `open_send_only`
    ready.release()
    go.wait()
    t0 = time.perf_counter()
    for k in range(cycles):
        for j in range(N_JOINTS):
            send_frame(drives[lay.drive[j]], _msg((j << 5) | ENC, 8, fd=False))
        got = 0
        while got < N_JOINTS:
            if rx.recv_frame(2.0) is None:
                raise SystemExit("bare emulator: timeout")
            got += 1
        send_frame(sim, _msg(TRUTH, 64))
    result.put(cycles / (time.perf_counter() - t0))


def _bare_servo(j, cycles, ready, go, rt):
    _rt("servo", rt)
    lay = layout()
    drive = _bus(lay.drive[j], [(j << 5) | ENC])
    control = _bus(lay.control[j], [ACC + j])
    ready.release()
    go.wait()
    for k in range(cycles):
        if recv_frame(drive, 2.0) is None:
            raise SystemExit("bare servo: timeout")
        if k > 0 and recv_frame(control, 2.0) is None:
            raise SystemExit("bare servo: no AccRef")
        send_frame(drive, _msg((j << 5) | TORQUE, 4, fd=False))
        send_frame(control, _msg(JS + j, 20))


def _bare_controller(cycles, ready, go, rt):
    """Each cycle: every JointState (on one control bus, that bus's recv, as before), then each
    joint's AccRef on its control bus and the monitoring frame on `control`."""
    from hil.runtime.lifecycle import BusGroup

    _rt("controller", rt)
    lay = layout()
    buses = _controls_of_controller()
    rx = BusGroup(buses)
    ready.release()
    go.wait()
    for _k in range(cycles):
        for _j in range(N_JOINTS):
            if rx.recv_frame(2.0) is None:
                raise SystemExit("bare controller: timeout")
        for j in range(N_JOINTS):
            send_frame(buses[lay.control[j]], _msg(ACC + j, 8))
        send_frame(buses["control"], _msg(MON, 64))


def _bare_recorder(stop, ready, rt):
    """Receive-only, scheduled and polling as the bench's recorder does."""
    from hil.recorder.node import BATCH_S

    if not rt:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    buses = [_bus(b) for b in layout().buses]  # every bus, the sim channel too, as the bench's
    ready.release()
    while not stop.is_set():
        for b in buses:
            while recv_frame(b, 0.0) is not None:
                pass
        time.sleep(BATCH_S)


def bare_chain(cycles: int, rt: bool) -> float:
    layout()  # resolved once, here: the forked processes inherit it
    ctx = mp.get_context("fork")
    ready, go, stop, result = ctx.Semaphore(0), ctx.Event(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_proc, args=(_bare_recorder, stop, ready, rt))]
    procs.append(ctx.Process(target=_proc, args=(_bare_emulator, cycles, ready, go, result, rt)))
    procs += [ctx.Process(target=_proc, args=(_bare_servo, j, cycles, ready, go, rt)) for j in range(N_JOINTS)]
    procs.append(ctx.Process(target=_proc, args=(_bare_controller, cycles, ready, go, rt)))
    try:
        for p in procs:
            p.start()
        for _ in procs:
            ready.acquire(timeout=30)
        go.set()
        rate = result.get(timeout=600)
        return rate
    finally:
        stop.set()
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
                p.join()


def bench_run(duration: float, out: Path, rt: bool) -> float:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "up", "paper-fig15", "--lockstep", "--bus", "udp",
                        "--duration", str(duration), "--out", str(out), *(["--rt"] if rt else [])],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench run failed: {r.stderr.strip()}")
    path = Path(r.stdout.strip().splitlines()[-1])
    from hil.analysis import load
    from hil.logfile import SIM_BUS

    log = load(path)
    tick = log.buses[SIM_BUS][TICK]  # SimTick: on the sim channel
    return (len(tick.t) - 1) / ((tick.t[-1] - tick.t[0]) / 1e9)


def main() -> None:
    ap = netns.parser(__doc__, duration=5.0, repeat=2)
    ap.add_argument("--rt", action="store_true", help="bench with --rt, bare chain with the same scheduling")
    a = ap.parse_args()
    netns.enter()
    cycles = int(a.duration * 1000)
    bench, bare = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.repeat):
            bench.append(bench_run(a.duration, Path(tmp) / str(i), a.rt))
            bare.append(bare_chain(cycles, a.rt))
            print(f"run {i + 1}: bench {bench[-1]:7.0f} cycles/s   bare chain {bare[-1]:7.0f} cycles/s",
                  flush=True)
    b, c = max(bench), max(bare)
    print(json.dumps({"joints": N_JOINTS, "rt": a.rt, "cycles_per_run": cycles, "bench_cycles_per_s": round(b),
                      "bare_chain_cycles_per_s": round(c), "ratio_to_realtime": round(b / 1000, 3),
                      "ratio_to_bare_chain": round(b / c, 3), "all_bench": [round(x) for x in bench],
                      "all_bare": [round(x) for x in bare]}, indent=2))


if __name__ == "__main__":
    main()
