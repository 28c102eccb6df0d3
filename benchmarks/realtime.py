#!/usr/bin/env python3
"""Realtime at 1 kHz on this machine, next to the machine's own floors measured in the same run.

    python benchmarks/realtime.py [--duration 10] [--repeat 3] [--rt | --both] [--scenario paper-fig15]
                                  [--designs servos-in-one,recorder-in-emulator,three]

Three things at 1 kHz (at the scenario's period: `--scenario realtime-250hz` runs all three
at 4 ms), judged by one rule: cycle k is missed when its work is not done by deadline k+1.

- The bench: `hil up SCENARIO --bus udp --duration S` (realtime, 3 joints, recorder on). Its
  work is done when every joint's AccRef(k) is on the bus (the servos need it for cycle k+1).
- The bare chain: the same six processes, buses and hops on the same udp backend and the
  same edge of it (`send_frame`, `recv_frame`), doing no other work (no codec, no models, no
  DOB): at each absolute 1 ms deadline the emulator sends 3 encoder frames, each on its
  joint's drive bus (paper-fig15: joints 0, 1 on `drive`, 2 on `drive1`), each servo answers
  with a JointState and a torque frame, the controller sends 3 AccRefs (and its monitoring
  frame) after the last JointState, the emulator sends its ground truth on the sim channel
  at mid-period and collects the torques from every drive bus, a receive-only recorder polls
  every bus (control, the drive buses, sim) as the bench's does. The frames carry the cycle
  number; the misses come from the bare recorder's kernel receive times, as the bench's come
  from its log.
- With `--designs`: the bare chain of designs with fewer processes, in the same repeat, each
  the floor its design would have: the servos in one process (`servos-in-one`, 4 processes),
  the recorder inside the emulator, reading every bus in the calm part of each period
  (`recorder-in-emulator`, 5), or both (`three`, 3).
- The empty loop: in another process at the same time as either (it starts before and ends
  after), absolute 1 ms deadlines on the same monotonic clock with the same busy-wait tail,
  doing no work. Its work is done when it wakes up.

A bench (or bare-chain) miss in a cycle during which the empty loop met all of its
deadlines (within +-1 period) is not explained by a machine stall: it is counted apart.

What each process costs (`node_cost`): over the steady part of each run (from 1 s after
the cycles start to 1 s before they end), CPU per cycle (utime + stime of /proc/<pid>/stat;
the scheduler's run time beside it), voluntary and involuntary context switches, syscr and
syscw of /proc/<pid>/io, and each syscall counted by perf where it is permitted; cycles from
the log. With --rt, the bench runs with `hil up --rt`, and the empty loop and the bare chain's
processes get what it gives their counterparts (SCHED_FIFO at the role's priority, the
emulator's lowered between samples). Runs alternate bench, bare chain (and plain, --rt with
--both), so all see the same machine load; the load average is printed before each.
"""

from __future__ import annotations

import sys
from pathlib import Path

import ctypes
import json
import multiprocessing as mp
import os
import select
import shutil
import subprocess
import tempfile
import threading
import time

import numpy as np

import netns
import node_cost
from hil.protocol.frame import Frame
from hil.transport.bus import recv_frame, send_frame
from lockstep import (ACC, ENC, JS, MON, N_JOINTS, RECORDER_STATUS, SEND_ONLY, SIM, TICK, TORQUE, TRUTH,
                      _bus, _controls_of_controller, _drives_of_emulator, _proc, _rt, layout)

T = 0.001  # the period: the scenario's, set by main (1 ms for paper-fig15)
START_S = 0.002  # from "go" to the bare emulator's first deadline, as the bench's (`EmulatorCore.start`)
LATE_MARGIN = 0.25  # the bare emulator collects the torques until this many periods before the next deadline
WINDOW_MARGIN_S = 1.0  # the steady part: this long after the cycles start to this long before they end


def empty_loop(duration: float, busy: float, out: str, start_evt, rt: bool, period: float) -> None:
    """No work, the emulator's schedule: sleep to deadline - busy, spin, record the wake time.
    With `rt`, it gets what `--rt` gives the emulator (SCHED_FIFO at the emulator's priority)."""
    from hil.runtime.realtime import apply_rt
    from hil.runtime.lifecycle import Clock

    if rt:
        apply_rt("emulator")
    clock = Clock()
    n = int(duration / period)
    wake = np.zeros(n, dtype=np.int64)
    start_evt.wait()
    t0 = clock.now() + 0.002
    wall0 = time.time_ns() + 2_000_000
    for k in range(n):
        clock.sleep_until(t0 + k * period, busy)
        wake[k] = int((clock.now() - t0) * 1e9)  # lateness is wake - k T
    np.savez(out, wake_ns=wake, wall0_ns=wall0)


def bench_cycles(path: Path) -> dict:
    """Per sample: its schedule cycle, its time (the first encoder frame; NaN if the log lacks
    them all) and the time its AccRefs were all on the bus (NaN if the log lacks one).

    The servos count samples, so AccRef(c) answers the c-th sample. The emulator logs which
    cycles it skipped after a stall ("skipped" events), so the c-th sample's cycle is known
    exactly, and frames the recorder lost never shift the pairing."""
    from hil.analysis import LogView, by_cycle
    from hil.logfile import load

    log = load(path)
    view = LogView(log)  # hil inspect's view: DBCs from the log, CRC-checked frames, counters unwrapped
    events = {e["event"]: e for e in log.events}
    missing = [name for name in ("schedule", "done") if name not in events]
    if missing:
        raise SystemExit(f"{path}: no emulator {' or '.join(missing)} event in the log; cannot judge the run")
    t0, n_cycles = events["schedule"]["t0_wall_ns"], int(events["done"]["cycle"])
    enc = [log.buses[bus][m.frame_id].t for bus in view.drive_buses for m in view.dbs[bus].messages
           if m.name.endswith("Get_Encoder_Estimates") and m.frame_id in log.buses.get(bus, {})]
    # a sample goes out at or just after its deadline: floor finds its cycle
    enc_cycle = [np.clip(np.floor((t - t0) / (T * 1e9)).astype(np.int64), 0, n_cycles - 1) for t in enc]
    sampled = np.ones(n_cycles, bool)
    skips = [e for e in log.events if e["event"] == "skipped" and e.get("node") == "emulator"]
    for e in skips:
        sampled[e["cycle"]:e["cycle"] + e["count"]] = False
    if events["done"].get("skipped") and not skips:  # a log from before the "skipped" events
        sampled[:] = False
        for c in enc_cycle:
            sampled[c] = True
    sched = np.flatnonzero(sampled)
    n = len(sched)
    slot = np.full(n_cycles, -1)
    slot[sched] = np.arange(n)
    ts = np.full(n, np.nan)
    for t, c in zip(enc, enc_cycle):
        i = slot[c]
        ok = i >= 0  # not in a skipped cycle
        ts[i[ok]] = np.fmin(ts[i[ok]], t[ok])
    done = np.full(n, -np.inf)
    for m in (m for bus in view.control_buses for m in view.dbs[bus].messages):
        d = view.decoded("control", m.name) if m.name.startswith("AccRef_J") else None
        if d is not None:
            # paired as hil inspect pairs them: by counter (in realtime unwrapped with the frame
            # times, so gaps longer than the 8-bit counter never mispair); CRC failures left out
            done = np.maximum(done, by_cycle(d[0].t, d[1].cycle, n))  # NaN wherever an AccRef is missing
    dropped = sum(st.get("kernel_dropped", 0) + st.get("unrecorded_at_stop", 0) for st in log.stats.values())
    return {"cycles": n_cycles, "sched": sched, "ts": ts, "done": done, "t0": t0, "emu": events["done"],
            "dropped": dropped}


def judge(b: dict, e, period_ns: float | None = None) -> dict:
    """The misses of a run (the bench's, from `bench_cycles`, or the bare chain's in the same
    form) against the empty loop `e` that ran beside it, by the one rule."""
    period_ns = T * 1e9 if period_ns is None else period_ns
    # the empty loop, on its own schedule: wake k later than deadline k+1 is a miss
    wake = e["wake_ns"]
    k = np.arange(len(wake))
    late_e = wake - k * period_ns
    empty_miss_wall = e["wall0_ns"] + (k[late_e > period_ns] * period_ns)
    # only the part of the empty loop that overlaps the run counts
    t_first, t_last = np.nanmin(b["ts"]), np.nanmax(b["ts"])
    in_run = (e["wall0_ns"] + k * period_ns >= t_first) & (e["wall0_ns"] + k * period_ns <= t_last)
    empty_rate = float(np.mean(late_e[in_run] > period_ns)) if in_run.any() else float("nan")

    # sample k's AccRefs must be in before the deadline of k+1; cycles the emulator skipped
    # after a stall were never sampled, and count as misses too
    ts, done, t0, sched = b["ts"], b["done"], b["t0"], b["sched"]
    n_sched = b["cycles"]
    deadline_next = t0 + (sched + 1) * period_ns
    miss = np.isnan(done) | (done > deadline_next)
    skipped = int(b["emu"].get("skipped", 0))
    rate = (int(miss.sum()) + skipped) / max(n_sched, 1)
    # ours: a miss with no empty-loop miss within one period of its cycle
    miss_t = t0 + sched[miss] * period_ns
    if len(empty_miss_wall):
        idx = np.searchsorted(empty_miss_wall, miss_t)
        near = np.zeros(len(miss_t), bool)
        for off in (-1, 0):
            j = np.clip(idx + off, 0, len(empty_miss_wall) - 1)
            near |= np.abs(empty_miss_wall[j] - miss_t) <= 2 * period_ns
        ours = int(np.sum(~near))
    else:
        ours = int(len(miss_t))
    loop = (done - ts)[np.isfinite(done - ts)] / 1e6
    step = np.diff(ts)[np.diff(sched) == 1]  # the period between consecutive samples, both logged
    period = step[np.isfinite(step)] / 1e6

    def pct(x, q):
        return round(float(np.percentile(x, q)), 4) if len(x) else None

    return {
        "cycles_scheduled": n_sched,
        "cycles_sampled": int(len(ts)),
        "miss_rate_pct": round(100 * rate, 3),
        "empty_loop_miss_rate_pct": round(100 * empty_rate, 3),
        "difference_pct_points": round(100 * (rate - empty_rate), 3),
        "ratio_to_empty_loop": round(rate / empty_rate, 2) if empty_rate else None,
        "misses_not_explained_by_a_stall": ours,
        "emulator_skipped_cycles": skipped,
        # never sent (the controller, late, skipped to the newest JointStates) or not in the log
        "cycles_missing_an_accref": int(np.isnan(done).sum()),
        "frames_the_recorder_lost": b["dropped"],  # nonzero: the log, and so these figures, are partial
        "loop_latency_ms": {"p50": pct(loop, 50), "p99": pct(loop, 99),
                            "max": round(float(loop.max()), 4) if len(loop) else None},
        "period_ms": {"mean": round(float(period.mean()), 4) if len(period) else None,
                      "std": round(float(period.std()), 4) if len(period) else None,
                      "p99": pct(period, 99), "max": round(float(period.max()), 4) if len(period) else None},
        "floor_met": bool(rate <= empty_rate + 0.01),
    }


# ------------------------------------------------------------------ the bare chain, realtime
# lockstep.py's bare chain (its buses, groups, ids, frame sizes, scheduling: `lockstep.layout`,
# the bench's buses), on the bench's realtime schedule. Every frame carries its cycle number
# in its first 4 bytes.

def _name(name: str) -> None:
    try:
        ctypes.CDLL(None).prctl(15, f"bare-{name}".encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _frame(i: int, n: int, k: int, fd: bool = True) -> Frame:
    return Frame(i, (k & 0xFFFFFFFF).to_bytes(4, "little") + bytes(n - 4), i > 0x7FF, fd)


def _k(msg: Frame) -> int:
    return int.from_bytes(msg.data[:4], "little")


def _fresh(msg: Frame) -> bool:
    """`hil.runtime.contract.fresh`, on the wall clock: received less than half a period ago."""
    return msg.timestamp > 0 and time.time() - msg.timestamp < 0.5 * T


def _rt_emulator(cycles, busy, ready, go, out, rt, record_to=None):
    """Sample k (3 encoder frames, each on its joint's drive bus) at t0 + k T, at SCHED_FIFO 80
    from the sleep before it until it is sent and at the bench's between-samples priority after
    (with --rt); the truth of k-1 at mid-period, on the sim channel; the torques of k, from
    every drive bus, until T/4 before the next deadline; a stall's missed periods skipped, as
    the bench's emulator. With `record_to` (a design with the recorder inside the emulator), it
    also takes every bus's frames in bulk once the torques are in, as the recorder process
    would, and saves them there."""
    from hil.runtime.lifecycle import BusGroup, Clock
    from hil.runtime.realtime import EMULATOR_BETWEEN_SAMPLES, fifo_priority, set_fifo_priority

    _name("emulator")
    _rt("emulator", rt)
    urgent = fifo_priority()
    calm = min(EMULATOR_BETWEEN_SAMPLES, urgent) if urgent else None
    lay = layout()
    drives = _drives_of_emulator()
    rx = BusGroup(drives)
    _bus("control", [RECORDER_STATUS])  # the bench's emulator hears only the recorder there
    sim = _bus(SIM, [SEND_ONLY], rcvbuf=1 << 16)  # sent, never received, as the bench's `open_send_only`
    recorder = _Recording() if record_to else None
    clock = Clock()
    ready.release()
    go.wait()
    now = clock.now()
    t0 = now + START_S
    t0_wall = time.time_ns() + round(START_S * 1e9)
    skips, late, k = [], 0, 0
    while k < cycles:
        due = int((clock.now() - t0) / T)  # a stall: the periods it took are skipped, not sampled late
        if due > k:
            skips.append((k, min(due, cycles) - k))
            k = min(due, cycles)
            if k >= cycles:
                break
        if urgent:
            set_fifo_priority(urgent)
        clock.sleep_until(t0 + k * T, busy)
        for j in range(N_JOINTS):
            send_frame(drives[lay.drive[j]], _frame((j << 5) | ENC, 8, k, fd=False))
        if calm:
            set_fifo_priority(calm)
        clock.sleep_until(t0 + (k + 0.5) * T)
        send_frame(sim, _frame(TRUTH, 64, k - 1))
        send_frame(sim, _frame(TICK, 8, k - 1))
        got = 0
        for drive in drives.values():
            while (msg := recv_frame(drive, 0.0)) is not None:
                got += _k(msg) == k
        cutoff = t0 + (k + 1 - LATE_MARGIN) * T
        while got < N_JOINTS:
            left = cutoff - clock.now()
            one = rx.recv_frame(left) if left > 0 else None
            if one is None:
                late += 1  # the bench holds the previous setpoint of a late axis
                break
            got += _k(one[1]) == k
        if recorder is not None:  # the calm part of the period: the next sample is T/4 away at least
            recorder.poll()
        k += 1
    np.savez(out, t0_wall_ns=t0_wall, skips=np.array(skips, dtype=np.int64).reshape(-1, 2), late=late)
    if recorder is not None:
        while recorder.poll():
            pass
        recorder.save(record_to, cycles)


def _rt_servo(j, ready, stop, rt):
    """On encoder k (the newest, if a stall queued several): the AccRef of k-1 taken from the
    queue, then JointState(k) and torque(k)."""
    _name(f"servo{j}")
    _rt("servo", rt)
    lay = layout()
    drive = _bus(lay.drive[j], [(j << 5) | ENC])
    control = _bus(lay.control[j], [ACC + j])
    ready.release()
    while True:
        msg = recv_frame(drive, 0.05)
        if msg is None:
            if stop.is_set():
                return
            continue
        if not _fresh(msg):  # a stall held us up: take the backlog, act on the newest
            while (m := recv_frame(drive, 0.0)) is not None:
                msg = m
        k = _k(msg)
        while (ref := recv_frame(control, 0.0)) is not None and _k(ref) < k - 1:
            pass  # AccRef(k-1) cannot be queued behind anything newer
        send_frame(control, _frame(JS + j, 20, k))
        send_frame(drive, _frame((j << 5) | TORQUE, 8, k, fd=False))


def _rt_controller(ready, stop, rt):
    """Once every joint's JointState(k) is in (from every control bus): AccRef(k) of each joint on
    its control bus, then the monitoring frame on `control`."""
    from hil.runtime.lifecycle import BusGroup

    _name("controller")
    _rt("controller", rt)
    lay = layout()
    buses = _controls_of_controller()
    rx = BusGroup(buses)
    ready.release()
    latest, sent = [-1] * N_JOINTS, -1
    while True:
        one = rx.recv_frame(0.01)
        if one is None:
            if stop.is_set():
                return
            continue
        msg = one[1]
        latest[msg.arbitration_id - JS] = _k(msg)
        if not _fresh(msg):  # we are late: skip to the newest
            for control in buses.values():
                while (m := recv_frame(control, 0.0)) is not None:
                    latest[m.arbitration_id - JS] = _k(m)
        k = latest[0]
        if k > sent and all(x == k for x in latest):
            for jj in range(N_JOINTS):
                send_frame(buses[lay.control[jj]], _frame(ACC + jj, 8, k))
            send_frame(buses["control"], _frame(MON, 64, k))
            sent = k


class _Recording:
    """What the bare recorder does: every bus (the sim channel too) read in bulk with the
    kernel's receive times (`hil.recorder.node`'s POLL_MAX frames a bus and poll), sorted out
    only after the run."""

    def __init__(self):
        from hil.recorder.node import POLL_MAX, RCVBUF

        self.limit = POLL_MAX
        self.buses = [_bus(b, rcvbuf=RCVBUF) for b in layout().buses]
        self.fds = {b.fileno(): b for b in self.buses}
        self.got: list[list] = []

    def poll(self) -> int:
        n = 0
        for fd in select.select(list(self.fds), [], [], 0.0)[0]:
            frames = self.fds[fd].recv_frames(self.limit)
            self.got.append(frames)
            n += len(frames)
        return n

    def save(self, out: str, cycles: int) -> None:
        enc_ids = {(j << 5) | ENC for j in range(N_JOINTS)}
        ts = np.full(cycles, np.inf)
        acc = np.full((N_JOINTS, cycles), np.nan)
        for frames in self.got:
            for t, fid, _ext, _fd, _brs, data in frames:
                k = int.from_bytes(data[:4], "little")
                if not 0 <= k < cycles:
                    continue
                if fid in enc_ids:
                    ts[k] = min(ts[k], t)
                elif ACC <= fid < ACC + N_JOINTS:
                    acc[fid - ACC, k] = t  # of a cycle seen twice, the later frame, as `by_cycle`
        ts[np.isinf(ts)] = np.nan
        np.savez(out, ts=ts, done=acc.max(axis=0),
                 dropped=sum(int(getattr(b, "rx_dropped", 0)) for b in self.buses))


def _rt_recorder(stop, ready, out, cycles, rt):
    """Receive-only, scheduled and polling as the bench's recorder (`hil.recorder.node`)."""
    from hil.recorder.node import BATCH_S

    _name("recorder")
    if not rt:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    rec = _Recording()
    ready.release()
    while not stop.is_set():
        if rec.poll() < rec.limit:
            time.sleep(BATCH_S)
    while rec.poll():
        pass
    rec.save(out, cycles)


def _rt_servos(ready, stop, rt):
    """Every joint's servo in one process (a design with one servo process, not the bench's):
    each encoder frame answered as `_rt_servo` answers it, from one wait on every drive bus."""
    from hil.runtime.lifecycle import BusGroup

    _name("servos")
    _rt("servo", rt)
    lay = layout()
    drives = {b: _bus(b, [(j << 5) | ENC for j in range(N_JOINTS) if lay.drive[j] == b]) for b in lay.drives}
    controls = {b: _bus(b, [ACC + j for j in range(N_JOINTS) if lay.control[j] == b]) for b in lay.controls}
    rx = BusGroup(drives)
    ready.release()
    while True:
        one = rx.recv_frame(0.05)
        if one is None:
            if stop.is_set():
                return
            continue
        newest = {one[1].arbitration_id: one[1]}
        if not _fresh(one[1]):  # a stall held us up: take the backlog, act on each joint's newest
            for drive in drives.values():
                while (m := recv_frame(drive, 0.0)) is not None:
                    newest[m.arbitration_id] = m
        for fid, msg in newest.items():
            j, k = fid >> 5, _k(msg)
            control = controls[lay.control[j]]
            while (ref := recv_frame(control, 0.0)) is not None and _k(ref) < k - 1:
                pass  # the AccRefs of k-1 cannot be queued behind anything newer
            send_frame(control, _frame(JS + j, 20, k))
            send_frame(drives[lay.drive[j]], _frame((j << 5) | TORQUE, 8, k, fd=False))


# ------------------------------------------------------------------ runs
def _empty(ctx, seconds: float, busy: float, path: str, rt: bool):
    evt = ctx.Event()
    p = ctx.Process(target=empty_loop, args=(seconds, busy, path, evt, rt, T))
    p.start()
    return p, evt


class _Watch:
    """/proc snapshots and perf's syscall counts of `pids`, from now until `stop`."""

    def __init__(self, pids: dict[str, int], perf: bool):
        self.sampler = node_cost.Sampler(pids)
        self.perf = node_cost.PerfIntervals(pids) if perf else None

    def stop(self) -> None:
        self.counts = self.perf.stop() if self.perf is not None else []
        self.sampler.stop()

    def costs(self, t0_ns: int, cycles: int, cycle_times: np.ndarray) -> dict:
        """Per process, per cycle over the steady part: from WINDOW_MARGIN_S after the first
        deadline to WINDOW_MARGIN_S before the last one."""
        margin = min(WINDOW_MARGIN_S, cycles * T / 5)
        return node_cost.window(self.sampler.snaps, self.counts, t0_ns + round(margin * 1e9),
                                t0_ns + round((cycles * T - margin) * 1e9), cycle_times)


def run_bench(a, tmp: str, rt: bool, busy: float) -> dict:
    ctx = mp.get_context("spawn")
    empty, evt = _empty(ctx, a.duration + 8.0, busy, f"{tmp}/empty.npz", rt)
    with open(f"{tmp}/bench.out", "w") as out:
        bench = subprocess.Popen([sys.executable, "-m", "hil.cli", "up", a.scenario, "--bus", "udp",
                                  "--duration", str(a.duration), "--out", tmp, *(["--rt"] if rt else [])],
                                 stdout=out, stderr=subprocess.PIPE, text=True, start_new_session=True)
    evt.set()  # the empty loop covers the bench's start-up and the whole run
    err: list[str] = []
    up = threading.Event()

    def read_err():
        for line in bench.stderr:
            err.append(line)
            if line.startswith("hil: all "):  # "all N nodes up, running": forked, ready, go
                up.n = int(line.split()[2])
                up.set()
        up.set()

    up.n = 0
    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    watch = None
    if up.wait(120) and bench.poll() is None:
        pids = node_cost.children(bench.pid)
        if len(pids) == up.n:
            pids = dict(sorted(pids.items(), key=lambda kv: _order(kv[0])))
            pids["supervisor"], pids["empty loop"] = bench.pid, empty.pid
            watch = _Watch(pids, a.perf)
    bench.wait()
    if watch is not None:
        watch.stop()
    reader.join()
    empty.join()
    if bench.returncode != 0:
        raise SystemExit(f"bench run failed: {(err or ['?'])[-1].strip()}")
    log_path = Path(Path(f"{tmp}/bench.out").read_text().strip().splitlines()[-1])
    b = bench_cycles(log_path)
    res = judge(b, np.load(f"{tmp}/empty.npz"))
    if a.keep:
        a.keep.mkdir(parents=True, exist_ok=True)
        res["log"] = str(a.keep / log_path.name)
        shutil.copyfile(log_path, res["log"])
    if watch is not None:
        res["cost"] = watch.costs(b["t0"], b["cycles"], b["ts"])
    return res


def _order(name: str) -> tuple:
    roles = ["recorder", "emulator", "servo", "controller"]
    role = name.rstrip("0123456789")
    return (roles.index(role) if role in roles else len(roles), name)


# the bare chain's designs: the bench's six processes, and alternatives with fewer, each the
# floor its design would have (the same frames, hops and schedule; fewer processes to wake)
DESIGNS = {
    "six": "recorder, emulator, a servo per joint, controller (the bench's)",
    "servos-in-one": "recorder, emulator, one servo process, controller",
    "recorder-in-emulator": "the emulator recording in its calm phase, a servo per joint, controller",
    "three": "the emulator recording, one servo process, controller",
}


def run_bare(a, tmp: str, rt: bool, busy: float, cycles: int, design: str = "six") -> dict:
    empty, evt = _empty(mp.get_context("spawn"), a.duration + 3.0, busy, f"{tmp}/empty.npz", rt)
    layout()  # resolved once, here: the forked processes inherit it
    ctx = mp.get_context("fork")
    ready, go, stop = ctx.Semaphore(0), ctx.Event(), ctx.Event()
    recording = design in ("recorder-in-emulator", "three")
    procs = {} if recording else {
        "recorder": ctx.Process(target=_proc, args=(_rt_recorder, stop, ready, f"{tmp}/rec.npz", cycles, rt))}
    procs["emulator"] = ctx.Process(target=_proc, args=(_rt_emulator, cycles, busy, ready, go, f"{tmp}/emu.npz",
                                                        rt, f"{tmp}/rec.npz" if recording else None))
    if design in ("servos-in-one", "three"):
        procs["servos"] = ctx.Process(target=_proc, args=(_rt_servos, ready, stop, rt))
    else:
        for j in range(N_JOINTS):
            procs[f"servo{j}"] = ctx.Process(target=_proc, args=(_rt_servo, j, ready, stop, rt))
    procs["controller"] = ctx.Process(target=_proc, args=(_rt_controller, ready, stop, rt))
    watch = None
    try:
        for p in procs.values():
            p.start()
        for _ in procs:
            if not ready.acquire(timeout=30):
                raise SystemExit("bare chain: a process did not come up")
        evt.set()
        pids = {n: p.pid for n, p in procs.items()}
        pids["empty loop"] = empty.pid
        watch = _Watch(pids, a.perf)
        go.set()
        procs["emulator"].join(timeout=a.duration + 60)
    finally:
        if watch is not None:
            watch.stop()
        stop.set()
        for p in procs.values():
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join()
        empty.join()
    if any(procs[n].exitcode != 0 for n in ("emulator", "recorder") if n in procs):
        raise SystemExit(f"bare chain ({design}): the emulator or the recorder failed")
    emu, rec = np.load(f"{tmp}/emu.npz"), np.load(f"{tmp}/rec.npz")
    sampled = np.ones(cycles, bool)
    for k0, count in emu["skips"]:
        sampled[k0:k0 + count] = False
    sched = np.flatnonzero(sampled)
    b = {"cycles": cycles, "sched": sched, "ts": rec["ts"][sched], "done": rec["done"][sched],
         "t0": int(emu["t0_wall_ns"]), "emu": {"skipped": int(cycles - len(sched))}, "dropped": int(rec["dropped"])}
    res = judge(b, np.load(f"{tmp}/empty.npz"))
    res["late_torques"] = int(emu["late"])
    res["design"] = design
    res["cost"] = watch.costs(b["t0"], cycles, b["ts"])
    return res


# ------------------------------------------------------------------ report
def _nodes(cost: dict) -> list[str]:
    return [n for n in cost["per_cycle"] if n not in ("machine", "supervisor", "empty loop")]


def _cpu_sum(res: dict) -> float | None:
    c = res.get("cost")
    if not c:
        return None
    rows = [c["per_cycle"][n] for n in _nodes(c)]
    return None if any(r is None for r in rows) else sum(r["cpu_us"] for r in rows)


def _median_rows(runs: list[dict]) -> dict:
    """Per process and figure, the median over the runs."""
    out: dict[str, dict] = {}
    costs = [r["cost"]["per_cycle"] for r in runs if r.get("cost")]
    for name in (costs[0] if costs else {}):
        if name == "machine":
            continue
        rows = [c[name] for c in costs if c.get(name)]
        if rows:
            out[name] = {key: float(np.median([r[key] for r in rows if key in r]))
                         for key in rows[0] if all(key in r for r in rows)}
    return out


def _ratio(x, y):
    return round(x / y, 2) if x is not None and y else None


def main() -> None:
    ap = netns.parser(__doc__, duration=10.0, repeat=3)
    ap.add_argument("--scenario", default="paper-fig15")
    ap.add_argument("--rt", action="store_true", help="run with --rt (the empty loop and the bare chain likewise)")
    ap.add_argument("--both", action="store_true", help="without and with --rt, alternately")
    ap.add_argument("--no-bare", action="store_true", help="the bench and the empty loop only")
    ap.add_argument("--no-perf", dest="perf", action="store_false", help="no syscall counts with perf")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep the runs' MCAPs in DIR")
    ap.add_argument("--designs", default="", metavar="D,D",
                    help="also the bare chain of other designs, each repeat: " + "; ".join(
                        f"{k}: {v}" for k, v in DESIGNS.items() if k != "six"))
    a = ap.parse_args()
    designs = [d for d in a.designs.split(",") if d]
    if bad := [d for d in designs if d not in DESIGNS]:
        ap.error(f"--designs: unknown {', '.join(bad)}; expected some of {', '.join(DESIGNS)}")
    netns.enter()
    from hil import config

    global T
    T = config.load(a.scenario)[0].period_s  # the scenario's period, for every loop beside it
    if a.scenario != "paper-fig15" and not a.no_bare:
        print(f"note: the bare chain has {N_JOINTS} joints, as paper-fig15", file=sys.stderr)
    busy = config.RuntimeConfig().busy_wait_s
    cycles = round(a.duration / T)
    modes = [False, True] if a.both else [a.rt]
    runs: list[dict] = []
    t_start = time.monotonic()
    for i in range(a.repeat):
        for rt in modes:
            run = {"repeat": i + 1, "rt": rt, "loadavg": [round(x, 2) for x in os.getloadavg()]}
            with tempfile.TemporaryDirectory() as tmp:
                run["bench"] = run_bench(a, tmp, rt, busy)
            if not a.no_bare:
                run["loadavg_bare"] = [round(x, 2) for x in os.getloadavg()]
                with tempfile.TemporaryDirectory() as tmp:
                    run["bare"] = run_bare(a, tmp, rt, busy, cycles)
            for d in designs:  # beside the bench and its own bare chain, in the same minutes
                with tempfile.TemporaryDirectory() as tmp:
                    run[f"bare {d}"] = run_bare(a, tmp, rt, busy, cycles, d)
            runs.append(run)
            bb, br = run["bench"], run.get("bare")
            line = (f"run {i + 1} {'--rt ' if rt else 'plain'}: load {run['loadavg'][0]:.2f}  "
                    f"bench misses {bb['miss_rate_pct']:.2f} % (empty loop {bb['empty_loop_miss_rate_pct']:.2f} %)")
            if br:
                line += (f"  bare chain {br['miss_rate_pct']:.2f} % (empty loop {br['empty_loop_miss_rate_pct']:.2f} %)"
                         f"  CPU/cycle bench {_cpu_sum(run['bench']) or 0:.0f} us, bare {_cpu_sum(br) or 0:.0f} us")
            print(line, flush=True)
            for d in designs:
                bd = run[f"bare {d}"]
                print(f"    bare chain, {d}: {bd['miss_rate_pct']:.2f} % (empty loop {bd['empty_loop_miss_rate_pct']:.2f} %)"
                      f"  CPU/cycle {_cpu_sum(bd) or 0:.0f} us", flush=True)

    print()
    print(node_cost.LEGEND)
    print()
    for rt in modes:
        mine = [r for r in runs if r["rt"] == rt]
        tag = "--rt" if rt else "plain"
        for kind in ("bench", "bare", *(f"bare {d}" for d in designs)):
            sel = [r[kind] for r in mine if kind in r]
            if not sel or not any(s.get("cost") for s in sel):
                continue
            rows = _median_rows(sel)
            nodes = [n for n in rows if n not in ("supervisor", "empty loop")]
            what = "hil up" if kind == "bench" else "bare chain" if kind == "bare" else f"bare chain, {kind[5:]}"
            print(node_cost.table(f"{what}, {tag}: per cycle, median of {len(sel)} runs (steady part of each)",
                                  rows, nodes, ["supervisor", "empty loop"], T))
            print("CPU us per cycle, each run: " + "; ".join(
                f"{n} " + " / ".join(f"{x['cost']['per_cycle'][n]['cpu_us']:.0f}" for x in sel
                                     if x.get("cost") and x["cost"]["per_cycle"].get(n))
                for n in nodes + ["supervisor"] if n in rows))
            ms = [x["cost"]["per_cycle"]["machine"] for x in sel if x.get("cost")]
            print("the machine meanwhile, cores busy: " + ", ".join(
                f"{m['busy_cores']:.2f} (these processes {m['ours_cores']:.2f}, others {m['others_cores']:.2f}, "
                f"steal {m['steal_cores']:.2f})" for m in ms))
            print()
        print(f"side by side, {tag} (bench : bare chain : empty loop misses; bench / bare CPU per cycle):")
        for r in mine:
            bb, br = r["bench"], r.get("bare")
            s = f"  run {r['repeat']}: load {r['loadavg'][0]:.2f}: misses {bb['miss_rate_pct']:.2f} %"
            if br:
                s += (f" : {br['miss_rate_pct']:.2f} % : {bb['empty_loop_miss_rate_pct']:.2f} / "
                      f"{br['empty_loop_miss_rate_pct']:.2f} %   bench/bare misses "
                      f"{_ratio(bb['miss_rate_pct'], br['miss_rate_pct'])}, bench/empty "
                      f"{_ratio(bb['miss_rate_pct'], bb['empty_loop_miss_rate_pct'])}   CPU {_cpu_sum(bb) or 0:.0f} / "
                      f"{_cpu_sum(br) or 0:.0f} us = {_ratio(_cpu_sum(bb), _cpu_sum(br))}")
            print(s)
        print()

    summary = {}
    for rt in modes:
        mine = [r for r in runs if r["rt"] == rt]
        summary["rt" if rt else "plain"] = {
            "bench_miss_rate_pct": [r["bench"]["miss_rate_pct"] for r in mine],
            "bare_chain_miss_rate_pct": [r["bare"]["miss_rate_pct"] for r in mine if "bare" in r],
            "empty_loop_miss_rate_pct": [r["bench"]["empty_loop_miss_rate_pct"] for r in mine],
            "bench_cpu_us_per_cycle": [_cpu_sum(r["bench"]) and round(_cpu_sum(r["bench"])) for r in mine],
            "bare_chain_cpu_us_per_cycle": [_cpu_sum(r["bare"]) and round(_cpu_sum(r["bare"]))
                                            for r in mine if "bare" in r],
            "bench_over_bare_misses": [_ratio(r["bench"]["miss_rate_pct"], r["bare"]["miss_rate_pct"])
                                       for r in mine if "bare" in r],
            "bench_over_bare_cpu": [_ratio(_cpu_sum(r["bench"]), _cpu_sum(r["bare"])) for r in mine if "bare" in r],
            "loadavg_1min": [r["loadavg"][0] for r in mine],
            "bare_designs": {d: {"miss_rate_pct": [r[f"bare {d}"]["miss_rate_pct"] for r in mine],
                                 "cpu_us_per_cycle": [_cpu_sum(r[f"bare {d}"]) and round(_cpu_sum(r[f"bare {d}"]))
                                                      for r in mine]} for d in designs},
        }
    print(json.dumps({"duration_s": a.duration, "scenario": a.scenario, "wall_s": round(time.monotonic() - t_start),
                      "summary": summary, "runs": runs}, indent=1, default=_jsonable))


def _jsonable(x):
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    raise TypeError(type(x))


if __name__ == "__main__":
    main()
