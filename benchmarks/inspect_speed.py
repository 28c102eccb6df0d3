#!/usr/bin/env python3
"""`hil inspect` throughput on a large generated log, next to a per-frame cantools decode loop.

    python benchmarks/inspect_speed.py [--minutes 1] [--keep FILE]

Generates a bench log of the given length at 1 kHz with 3 joints (the frames a paper-fig15
run puts on its buses: control, drive, drive1 and the sim channel; built with the bench's own
codecs and written by its recorder),
then, in the same run:
- times `hil inspect --json` on it in a child process (frames/s, peak RSS), and
- times a plain loop that decodes every frame with cantools (`Message.decode`), the way a
  script would without the bench, over the same frames.
"""

from __future__ import annotations

import sys
from pathlib import Path

# this file is named like the stdlib's `inspect`: keep its folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import can  # noqa: E402


def generate(path: Path, minutes: float) -> int:
    from hil import config
    from hil.logfile import SIM_BUS
    from hil.runtime.spec import BenchSpec
    from hil.recorder.writer import MCAPRecorder, run_attachments, run_metadata

    cfg, _ = config.load("paper-fig15")
    cfg.duration_s = minutes * 60
    spec = BenchSpec.build(cfg, {"*": "udp"}, lockstep=True)
    rec = MCAPRecorder(path, spec.codecs, run_metadata(spec), run_attachments(spec))
    nj = cfg.n_joints
    # each joint's frames on its own buses (paper-fig15: axes 0, 1 on drive, 2 on drive1), each
    # built by that bus's codec; the monitoring frames on `control`; ground truth on the sim channel
    dbus = [spec.drive_bus(j) for j in range(nj)]
    cbus = [spec.control_bus(j) for j in range(nj)]
    dc = [spec.codecs[b] for b in dbus]
    cc = [spec.codecs[b] for b in cbus]
    node = [jc.node_id for jc in cfg.joints]
    mon, sc = spec.codecs["control"], spec.sim_codec
    t0 = time.time_ns()
    n = cfg.cycles
    frames = 0
    for k in range(n):
        t = t0 + k * 1_000_000
        q = [0.3 * math.sin(1e-3 * k + j) for j in range(nj)]
        out: list[tuple[str, can.Message]] = []
        out += [(dbus[j], dc[j].encoder_estimates(node[j], q[j] * 15.9, 0.1)) for j in range(nj)]
        out += [(dbus[j], dc[j].set_input_torque(node[j], 0.01 * q[j])) for j in range(nj)]
        if k % 10 == 0:
            out += [(dbus[j], dc[j].heartbeat(node[j], 0, 8)) for j in range(nj)]
            out += [(cbus[j], cc[j].node_status(1 + j, 2, 1, k, 0, 0, k // 10)) for j in range(nj)]
        out += [(cbus[j], cc[j].joint_state(j, k, Q=q[j], Qd=0.1, TauDisHat=1.0, Iq=0.1)) for j in range(nj)]
        out += [(cbus[j], cc[j].acc_ref(j, 0.5, k)) for j in range(nj)]
        out += [("control", m) for m in mon.grouped("MonitorJoint", k, QCmd=q, QdCmd=[0.1] * nj)]
        out += [(SIM_BUS, m) for m in sc.grouped("SimTruth", k, QTrue=q, QdTrue=[0.1] * nj, TauDis=[1.0] * nj)]
        out.append((SIM_BUS, sc.encode("SimTick", {"Cycle": k, "Applied": 7}, k)))
        for i, (bus, m) in enumerate(out):
            m.timestamp = (t + 20_000 * i) / 1e9
            rec.record(bus, m)
        frames += len(out)
    rec.stop()
    return frames


def cantools_loop(path: Path, limit: int) -> tuple[int, float]:
    """Decode up to `limit` frames one by one with cantools, from the log's own DBC."""
    from hil.analysis import LogView
    from hil.logfile import load

    log = load(path)
    dbs = LogView(log).dbs  # the log's own DBC attachments
    work = []
    for bus, by_id in log.buses.items():
        msgs = {m.frame_id: m for m in dbs[bus].messages}
        for fid, fr in by_id.items():
            work += [(msgs[fid], bytes(row)) for row in fr.data[: limit]]
    work = work[:limit]
    t = time.perf_counter()
    for m, data in work:
        m.decode(data, decode_choices=False)
    return len(work), time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=1.0, help="length of the generated log")
    ap.add_argument("--loop-frames", type=int, default=300_000, help="frames for the cantools loop")
    ap.add_argument("--keep", type=Path, help="keep the generated log here")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = a.keep or Path(tmp) / "large.mcap"
        t = time.perf_counter()
        frames = generate(path, a.minutes)
        gen_s = time.perf_counter() - t
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "hil.cli", "inspect", "--json", str(path)],
                           capture_output=True, text=True)
        inspect_s = time.perf_counter() - t
        if r.returncode != 0:
            raise SystemExit(f"hil inspect failed: {r.stderr.strip()}")
        rss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        rep = json.loads(r.stdout)
        n_loop, loop_s = cantools_loop(path, a.loop_frames)
        size_mb = path.stat().st_size / 2**20
    inspect_fps = frames / inspect_s
    loop_fps = n_loop / loop_s
    print(json.dumps({
        "log_minutes": a.minutes, "frames": frames, "file_mib": round(size_mb, 1),
        "generate_s": round(gen_s, 1), "inspect_s": round(inspect_s, 2),
        "inspect_frames_per_s": round(inspect_fps), "inspect_peak_rss_mib": round(rss_mb),
        "cantools_loop_frames": n_loop, "cantools_loop_frames_per_s": round(loop_fps),
        "speedup": round(inspect_fps / loop_fps, 1), "cycles_reported": rep["cycles"],
    }, indent=2))


if __name__ == "__main__":
    main()
