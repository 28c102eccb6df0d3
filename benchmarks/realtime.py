#!/usr/bin/env python3
"""Realtime at 1 kHz on this machine, next to the machine's own floor measured in the same run.

    python benchmarks/realtime.py [--duration 30] [--scenario paper-fig15]

Runs `hil up SCENARIO --bus udp --duration S` (realtime, 3 joints, recorder on) and, at the
same time in another process, an empty loop on absolute 1 ms deadlines from the same
monotonic clock, with the same busy-wait tail, doing no work. Both are judged by one rule:
cycle k is missed when its work is not done by deadline k+1. For the bench, the work is
done when every joint's AccRef(k) is on the bus (the servos need it for cycle k+1); for
the empty loop, when it wakes up. A bench miss in a cycle during which the empty loop
met all of its deadlines (within +-1 period) is not explained by a machine stall: it is
one of ours, and counted separately.
"""

from __future__ import annotations

import sys
from pathlib import Path

import json
import multiprocessing as mp
import shutil
import subprocess
import tempfile
import time

import numpy as np

import netns

T = 0.001


def empty_loop(duration: float, busy: float, out: str, start_evt, rt: bool) -> None:
    """No work, the emulator's schedule: sleep to deadline - busy, spin, record the wake time.
    With `rt`, it gets what `--rt` gives the emulator (SCHED_FIFO at the emulator's priority)."""
    from hil.runtime.realtime import apply_rt
    from hil.runtime.lifecycle import Clock

    if rt:
        apply_rt("emulator")
    clock = Clock()
    n = int(duration / T)
    wake = np.zeros(n, dtype=np.int64)
    start_evt.wait()
    t0 = clock.now() + 0.002
    wall0 = time.time_ns() + 2_000_000
    for k in range(n):
        clock.sleep_until(t0 + k * T, busy)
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
    db, ddb = view.dbs["control"], view.dbs["drive"]
    events = {e["event"]: e for e in log.events}
    missing = [name for name in ("schedule", "done") if name not in events]
    if missing:
        raise SystemExit(f"{path}: no emulator {' or '.join(missing)} event in the log; cannot judge the run")
    t0, n_cycles = events["schedule"]["t0_wall_ns"], int(events["done"]["cycle"])
    enc = [log.buses["drive"][m.frame_id].t for m in ddb.messages
           if m.name.endswith("Get_Encoder_Estimates") and m.frame_id in log.buses["drive"]]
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
    for m in db.messages:
        d = view.decoded("control", m.name) if m.name.startswith("AccRef_J") else None
        if d is not None:
            # paired as hil inspect pairs them: by counter (in realtime unwrapped with the frame
            # times, so gaps longer than the 8-bit counter never mispair); CRC failures left out
            done = np.maximum(done, by_cycle(d[0].t, d[1].cycle, n))  # NaN wherever an AccRef is missing
    dropped = sum(st.get("kernel_dropped", 0) + st.get("unrecorded_at_stop", 0) for st in log.stats.values())
    return {"cycles": n_cycles, "sched": sched, "ts": ts, "done": done, "t0": t0, "emu": events["done"],
            "dropped": dropped}


def main() -> None:
    ap = netns.parser(__doc__, duration=30.0)
    ap.add_argument("--scenario", default="paper-fig15")
    ap.add_argument("--rt", action="store_true", help="run the bench with --rt, and the empty loop likewise")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep the run's MCAP in DIR")
    a = ap.parse_args()
    netns.enter()
    from hil import config

    busy = config.RuntimeConfig().busy_wait_s
    with tempfile.TemporaryDirectory() as tmp:
        ctx = mp.get_context("spawn")
        evt = ctx.Event()
        empty = ctx.Process(target=empty_loop, args=(a.duration + 8.0, busy, f"{tmp}/empty.npz", evt, a.rt))
        empty.start()
        bench = subprocess.Popen([sys.executable, "-m", "hil.cli", "up", a.scenario, "--bus", "udp",
                                  "--duration", str(a.duration), "--out", tmp, *(["--rt"] if a.rt else [])],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        evt.set()  # the empty loop covers the bench's start-up and the whole run
        out, err = bench.communicate()
        empty.join()
        if bench.returncode != 0:
            raise SystemExit(f"bench run failed: {err.strip().splitlines()[-1]}")
        log_path = Path(out.strip().splitlines()[-1])
        b = bench_cycles(log_path)
        if a.keep:
            a.keep.mkdir(parents=True, exist_ok=True)
            kept = a.keep / log_path.name
            shutil.copyfile(log_path, kept)
        e = np.load(f"{tmp}/empty.npz")

    # the empty loop, on its own schedule: wake k later than deadline k+1 is a miss
    wake = e["wake_ns"]
    k = np.arange(len(wake))
    late_e = wake - k * T * 1e9
    empty_miss_wall = e["wall0_ns"] + (k[late_e > T * 1e9] * T * 1e9)
    # only the part of the empty loop that overlaps the bench's run counts
    t_first, t_last = np.nanmin(b["ts"]), np.nanmax(b["ts"])
    in_run = (e["wall0_ns"] + k * T * 1e9 >= t_first) & (e["wall0_ns"] + k * T * 1e9 <= t_last)
    empty_rate = float(np.mean(late_e[in_run] > T * 1e9))

    # the bench: sample k's AccRefs must be in before the deadline of k+1; cycles the emulator
    # skipped after a stall were never sampled, and count as misses too
    ts, done, t0, sched = b["ts"], b["done"], b["t0"], b["sched"]
    n_sched = b["cycles"]
    deadline_next = t0 + (sched + 1) * T * 1e9
    miss = np.isnan(done) | (done > deadline_next)
    skipped = int(b["emu"].get("skipped", 0))
    bench_rate = (int(miss.sum()) + skipped) / max(n_sched, 1)
    # ours: a bench miss with no empty-loop miss within one period of its cycle
    miss_t = t0 + sched[miss] * T * 1e9
    if len(empty_miss_wall):
        idx = np.searchsorted(empty_miss_wall, miss_t)
        near = np.zeros(len(miss_t), bool)
        for off in (-1, 0):
            j = np.clip(idx + off, 0, len(empty_miss_wall) - 1)
            near |= np.abs(empty_miss_wall[j] - miss_t) <= 2 * T * 1e9
        ours = int(np.sum(~near))
    else:
        ours = int(len(miss_t))
    loop = (done - ts)[np.isfinite(done - ts)] / 1e6
    step = np.diff(ts)[np.diff(sched) == 1]  # the period between consecutive samples, both logged
    period = step[np.isfinite(step)] / 1e6
    res = {
        "duration_s": a.duration,
        "rt": a.rt,
        "cycles_scheduled": n_sched,
        "cycles_sampled": int(len(ts)),
        "bench_miss_rate_pct": round(100 * bench_rate, 3),
        "empty_loop_miss_rate_pct": round(100 * empty_rate, 3),
        "difference_pct_points": round(100 * (bench_rate - empty_rate), 3),
        "ratio_to_empty_loop": round(bench_rate / empty_rate, 2) if empty_rate else None,
        "bench_misses_not_explained_by_a_stall": ours,
        "emulator_skipped_cycles": skipped,
        # never sent (the controller, late, skipped to the newest JointStates) or not in the log
        "cycles_missing_an_accref": int(np.isnan(done).sum()),
        "frames_the_recorder_lost": b["dropped"],  # nonzero: the log, and so these figures, are partial
        "loop_latency_ms": {"p50": round(float(np.percentile(loop, 50)), 4),
                            "p99": round(float(np.percentile(loop, 99)), 4), "max": round(float(loop.max()), 4)},
        "period_ms": {"mean": round(float(period.mean()), 4), "std": round(float(period.std()), 4),
                      "p99": round(float(np.percentile(period, 99)), 4), "max": round(float(period.max()), 4)},
        "floor_met": bool(bench_rate <= empty_rate + 0.01),
    }
    if a.keep:
        res["log"] = str(kept)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
