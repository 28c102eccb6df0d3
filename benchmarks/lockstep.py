#!/usr/bin/env python3
"""Lockstep speed of the bench, next to a bare transport chain measured in the same run.

    python benchmarks/lockstep.py [--duration S] [--repeat N] [--rt]

The bench: `hil up paper-fig15 --lockstep --bus udp` with 3 joints and the recorder on;
its rate is taken from the log (SimTick timestamps, first to last), so process start-up
is not counted. The bare chain: the same processes, hops, frames per cycle and kernel
filters on the same udp backend, doing no computation (no DBC codec, no DOB, no
dynamics, a receive-only recorder). Runs alternate, bench and bare, so both see the
same machine load. Runs inside a private network namespace where `unshare -n` works.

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

import can

import netns

N_JOINTS = 3
CONTROL = ("239.74.163.60", 43160)
DRIVE = ("239.74.163.61", 43161)
ENC, TORQUE = 0x09, 0x0E
ACC, JS, MON, TRUTH, TICK = 0x100, 0x120, 0x140, 0x1FFF0000, 0x1FFF0100


_OPEN: list[can.BusABC] = []  # this process's buses


def _bus(addr, ids=None, fd=True):
    flt = None if ids is None else [{"can_id": i, "can_mask": 0x1FFFFFFF if i > 0x7FF else 0x7FF,
                                     "extended": i > 0x7FF} for i in ids]
    _OPEN.append(can.Bus(interface="hil_udp", channel=addr[0], port=addr[1], fd=fd, can_filters=flt))
    return _OPEN[-1]


def _proc(target, *args):
    """One bare-chain process: `target`, then its buses shut down on every way out."""
    try:
        target(*args)
    finally:
        for b in _OPEN:
            b.shutdown()


def _msg(i, n, fd=True):
    return can.Message(arbitration_id=i, is_extended_id=i > 0x7FF, is_fd=fd, data=bytes(n), check=False)


def _rt(role, rt):
    if rt:
        from hil.runtime.realtime import apply_rt

        apply_rt(role)


def _bare_emulator(cycles, ready, go, result, rt):
    _rt("emulator", rt)
    drive = _bus(DRIVE, [(j << 5) | TORQUE for j in range(N_JOINTS)], fd=False)
    control = _bus(CONTROL, [])
    ready.release()
    go.wait()
    t0 = time.perf_counter()
    for k in range(cycles):
        for j in range(N_JOINTS):
            drive.send(_msg((j << 5) | ENC, 8, fd=False))
        got = 0
        while got < N_JOINTS:
            if drive.recv(2.0) is None:
                raise SystemExit("bare emulator: timeout")
            got += 1
        control.send(_msg(TRUTH, 64))
    result.put(cycles / (time.perf_counter() - t0))


def _bare_servo(j, cycles, ready, go, rt):
    _rt("servo", rt)
    drive = _bus(DRIVE, [(j << 5) | ENC], fd=False)
    control = _bus(CONTROL, [ACC + j])
    ready.release()
    go.wait()
    for k in range(cycles):
        if drive.recv(2.0) is None:
            raise SystemExit("bare servo: timeout")
        if k > 0 and control.recv(2.0) is None:
            raise SystemExit("bare servo: no AccRef")
        drive.send(_msg((j << 5) | TORQUE, 4, fd=False))
        control.send(_msg(JS + j, 20))


def _bare_controller(cycles, ready, go, rt):
    _rt("controller", rt)
    control = _bus(CONTROL, [JS + j for j in range(N_JOINTS)])
    ready.release()
    go.wait()
    for _k in range(cycles):
        for _j in range(N_JOINTS):
            if control.recv(2.0) is None:
                raise SystemExit("bare controller: timeout")
        for j in range(N_JOINTS):
            control.send(_msg(ACC + j, 8))
        control.send(_msg(MON, 64))


def _bare_recorder(stop, ready, rt):
    """Receive-only, scheduled and polling as the bench's recorder does."""
    from hil.recorder.node import BATCH_S

    if not rt:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    buses = [_bus(CONTROL), _bus(DRIVE, fd=False)]
    ready.release()
    while not stop.is_set():
        for b in buses:
            while b.recv(0.0) is not None:
                pass
        time.sleep(BATCH_S)


def bare_chain(cycles: int, rt: bool) -> float:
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

    log = load(path)
    tick = log.buses["control"][TICK]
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
