#!/usr/bin/env python3
"""The in-process engine's speed, beside the multi-process lockstep's, in one run.

    python benchmarks/inproc.py [--duration S] [--repeat N] [--no-processes]

For each repeat, alternating so both see the same machine load:
- `--engine inproc` on paper-fig15 (3 joints) and on dual-arm12 (12 joints), recorder on,
  its cycles timed from the first sample to the last (set-up not counted, as for the
  processes' rate);
- `--engine processes --lockstep` on paper-fig15, its rate from the log's SimTick times
  (on the sim channel; start-up not counted), in a private network namespace where
  `unshare -n` works.

Then, once: where an in-process cycle's time goes (the cores' on_frame + poll, the
hand-off to the recorder's process, the engine's delivery; instrumented, so a little slower
than the clean run) and the recorder process's own load per cycle (on the other core), the
pure cores alone (plant step, control law, servo steps: no frames), and python-can's
`virtual` interface against the engine's direct delivery, per frame.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections import defaultdict, deque
from pathlib import Path

import can
import netns
import numpy as np
from lockstep import bench_run  # the multi-process lockstep rate, as lockstep.py measures it

from hil import config
from hil.bench.inproc import InprocEngine
from hil.recorder.core import RecorderCore
from hil.recorder.writer import open_log
from hil.runtime.spec import BenchSpec


def spec_of(scenario: str, duration: float) -> BenchSpec:
    cfg, _ = config.load(scenario)
    cfg.duration_s = duration
    return BenchSpec.build(cfg, {"*": "udp"}, lockstep=True)  # every bus (control, drive, drive1, ..., sim)


def inproc_rate(scenario: str, duration: float, out: Path) -> float:
    eng = InprocEngine(spec_of(scenario, duration), out / f"{scenario}-inproc.mcap")
    res = eng.run()
    if not res.ok:
        raise SystemExit(f"inproc {scenario}: {res.reason}")
    return res.expected_cycles / eng.loop_s  # the cycles, as the processes' rate (no start-up)


def breakdown(scenario: str, duration: float, out: Path) -> dict:
    """Microseconds per cycle in each part of an in-process run (instrumented)."""
    eng = InprocEngine(spec_of(scenario, duration), out / f"{scenario}-breakdown.mcap")
    spent: dict[str, float] = defaultdict(float)
    clock = time.perf_counter

    def timed(obj, name, key):
        f = getattr(obj, name)

        def wrapper(*a):
            t = clock()
            try:
                return f(*a)
            finally:
                spent[key] += clock() - t
        setattr(obj, name, wrapper)

    for core in eng.cores:
        role = core.name.rstrip("0123456789")
        timed(core, "on_frame", role)
        timed(core, "poll", role)
    # the plant step inside the emulator's poll, counted apart
    timed(eng.emulator.plant, "step", "emulator: plant step")
    orig_run = eng.run
    handed: list[tuple[str, can.Message]] = []

    def run():
        # the recorder exists once run() starts: wrap its hand-off there
        orig_rec = InprocEngine._deliver

        def deliver(self, *a, **kw):
            if "recorder: hand-off" not in spent:
                timed(self.recorder, "record", "recorder: hand-off")
                spent["recorder: hand-off"] = 0.0
                record = self.recorder.record

                def keep(bus, msg):  # kept to write again (no frame is changed once sent)
                    handed.append((bus, msg))
                    record(bus, msg)
                self.recorder.record = keep
            orig_rec(self, *a, **kw)
        InprocEngine._deliver = deliver
        try:
            return orig_run()
        finally:
            InprocEngine._deliver = orig_rec
    t = clock()
    res = run()
    total = clock() - t
    n = res.expected_cycles
    out_us = {k: round(1e6 * v / n, 1) for k, v in sorted(spent.items())}
    out_us["emulator"] = round(out_us["emulator"] - out_us["emulator: plant step"], 1)  # the rest of it
    out_us["engine: delivery, timers"] = round(1e6 * total / n - sum(
        v for k, v in out_us.items() if k != "emulator: plant step") - out_us["emulator: plant step"], 1)
    out_us["total"] = round(1e6 * total / n, 1)
    # the recorder process's load, apart: the same frames written again, here
    rec = RecorderCore(eng.spec, open_log(eng.spec, out / f"{scenario}-rewrite.mcap"))
    t = clock()
    for bus, msg in handed:
        rec.rec.record(bus, msg)
    out_us["recorder process: writing (on its own core)"] = round(1e6 * (clock() - t) / n, 1)
    rec.finalize()
    return out_us


def pure_cores(scenario: str, cycles: int = 2000) -> dict:
    """The numerical cores alone, per cycle: no frames, no codec, no recorder."""
    from firmware_sim.servo import ServoInputs, ServoState, servo_step
    from hil.controller.core import ControllerCore
    from hil.controller.law import ControllerInputs, ControllerState
    from hil.emulator.core import EmulatorCore
    from hil.servo.core import ServoCore

    sp = spec_of(scenario, 3.0)
    emu, ctl = EmulatorCore(sp), ControllerCore(sp)
    params = [ServoCore(sp, j).p for j in range(sp.cfg.n_joints)]
    n = sp.cfg.n_joints
    tau, on = np.zeros(n), np.ones(n, bool)
    t = time.perf_counter()
    for _ in range(cycles):
        emu.plant.step(tau, on)
    plant = time.perf_counter() - t
    q = np.zeros(n)
    t = time.perf_counter()
    for k in range(cycles):
        ctl.law.step(ControllerState(k, 0), ControllerInputs(q, q))
    law = time.perf_counter() - t
    states = [ServoState() for _ in params]
    t = time.perf_counter()
    for _ in range(cycles):
        for j, p in enumerate(params):
            states[j], _ = servo_step(p, states[j], ServoInputs(0.0, 0.0, 0.0))
    servo = time.perf_counter() - t
    us = {"plant step": plant, "control law": law, f"{n} servo steps": servo}
    us = {k: round(1e6 * v / cycles, 1) for k, v in us.items()}
    us["sum"] = round(sum(us.values()), 1)
    return us


def delivery_cost(frames: int = 20000) -> dict:
    """Per frame: python-can's virtual interface (send, then recv on the receiving bus)
    against the engine's direct delivery (one deque append and popleft)."""
    msg = can.Message(arbitration_id=0x120, is_fd=True, data=bytes(20), check=False)
    tx = can.Bus(interface="virtual", channel="hil-bench-inproc", receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel="hil-bench-inproc", receive_own_messages=False)
    try:
        t = time.perf_counter()
        for _ in range(frames):
            tx.send(msg)
            rx.recv(0.0)
        virtual = time.perf_counter() - t
    finally:
        tx.shutdown()
        rx.shutdown()
    q: deque = deque()
    t = time.perf_counter()
    for _ in range(frames):
        q.append(("control", msg))
        q.popleft()
    direct = time.perf_counter() - t
    return {"python-can virtual us/frame": round(1e6 * virtual / frames, 2),
            "direct us/frame": round(1e6 * direct / frames, 2)}


def main() -> None:
    ap = netns.parser(__doc__, duration=4.0, repeat=3)
    ap.add_argument("--no-processes", action="store_true", help="skip the multi-process lockstep runs")
    a = ap.parse_args()
    if not a.no_processes:
        netns.enter()
    runs: dict[str, list[float]] = defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for i in range(a.repeat):
            runs["inproc paper-fig15"].append(inproc_rate("paper-fig15", a.duration, out))
            runs["inproc dual-arm12"].append(inproc_rate("dual-arm12", a.duration, out))
            if not a.no_processes:
                runs["processes paper-fig15"].append(bench_run(a.duration, out / str(i), rt=False))
            print(f"run {i + 1}: " + "   ".join(f"{k} {v[-1]:6.0f} cycles/s" for k, v in runs.items()), flush=True)
        report = {"duration_s": a.duration,
                  "cycles_per_s": {k: [round(x) for x in v] for k, v in runs.items()},
                  "median_x_realtime": {k: round(float(np.median(v)) / 1000, 2) for k, v in runs.items()}}
        if not a.no_processes:
            report["inproc_over_processes_per_run"] = [
                round(x / y, 2) for x, y in zip(runs["inproc paper-fig15"], runs["processes paper-fig15"])]
        report["us_per_cycle_paper-fig15"] = breakdown("paper-fig15", a.duration, out)
        report["us_per_cycle_dual-arm12"] = breakdown("dual-arm12", a.duration, out)
    report["pure_cores_us_per_cycle_paper-fig15"] = pure_cores("paper-fig15")
    report["pure_cores_us_per_cycle_dual-arm12"] = pure_cores("dual-arm12")
    report["delivery"] = delivery_cost()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
