#!/usr/bin/env python3
"""Start-up time of `hil up`, from launch to the first cycle, with its phases.

    python benchmarks/startup.py [--repeat 3] [--scenario paper-fig15]

Runs `hil up SCENARIO --bus udp --duration 0.2`, in realtime and in lockstep alternately,
and reads each run's log: the first cycle is the first encoder sample on the drive bus (its
receive time), against the wall-clock time just before the launch. The phases:

- supervisor: launch to the first node spawned (interpreter, config, DBCs, the bus probe);
- nodes: first spawn to every node ready, the nodes starting in parallel; per node, from the
  `bench_started` event: spawn (fork, exec, interpreter, the CLI), imports (the role's modules,
  config, DBCs), bus open (buses subscribed, models built);
- bring-up: every node ready to the first cycle (heartbeats, arming the drives).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import netns

FLOOR_S = 2.0


def one_run(scenario: str, lockstep: bool, out: Path) -> dict:
    argv = [sys.executable, "-m", "hil.cli", "up", scenario, "--bus", "udp", "--duration", "0.2",
            "--out", str(out)]
    if lockstep:
        argv.append("--lockstep")
    t_launch = time.time_ns()
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise SystemExit(f"hil up failed: {r.stderr.strip().splitlines()[-1:]}")
    from hil.analysis import LogView, load

    view = LogView(load(Path(r.stdout.strip().splitlines()[-1])))
    first = int(view.sample_t().min())
    started = next(e for e in view.log.events if e.get("event") == "bench_started")
    out = {"total_s": (first - t_launch) / 1e9}
    su = started.get("startup")
    if su is None:  # a bench from before the phases were logged: the total only
        return out
    t_ready = su["t_go_ns"]  # every node ready: the supervisor's "go" (wall clock, as the frames' times)
    t_spawn = t_ready - int(su["ready_s"] * 1e9)
    return {**out, "supervisor_s": (t_spawn - t_launch) / 1e9, "nodes_s": su["ready_s"],
            "bringup_s": (first - t_ready) / 1e9, "per_node": su["nodes"]}


def main() -> None:
    ap = netns.parser(__doc__, repeat=3)
    ap.add_argument("--scenario", default="paper-fig15")
    args = ap.parse_args()
    runs: dict[str, list[dict]] = {"realtime": [], "lockstep": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            for mode in runs:
                runs[mode].append(one_run(args.scenario, mode == "lockstep", Path(tmp) / f"{mode}{i}"))
    print(f"{args.scenario}: launch -> first cycle (s), {args.repeat} runs a mode; floor {FLOOR_S:g} s")
    print(f"{'mode':9} {'run':>3} {'total':>6} {'superv.':>7} {'nodes':>6} {'bring-up':>8}   slowest node: "
          "spawn / imports / bus open")
    for mode, rs in runs.items():
        for i, r in enumerate(rs):
            line = f"{mode:9} {i:>3} {r['total_s']:6.2f}"
            if "per_node" in r:
                name, ph = max(r["per_node"].items(), key=lambda kv: sum(kv[1].values()))
                line += (f" {r['supervisor_s']:7.2f} {r['nodes_s']:6.2f} {r['bringup_s']:8.2f}   {name} "
                         f"{ph['spawn_s']:.2f} / {ph['imports_s']:.2f} / {ph['bus_open_s']:.2f}")
            print(line)
    phased = [r for rs in runs.values() for r in rs if "per_node" in r]
    if phased:
        print("per node, median over all runs (s): spawn / imports / bus open")
        for name in phased[0]["per_node"]:
            ph = [r["per_node"][name] for r in phased]
            print(f"  {name:10} " + " / ".join(f"{np.median([p[k] for p in ph]):.3f}"
                                               for k in ("spawn_s", "imports_s", "bus_open_s")))
    summary = {}
    for mode, rs in runs.items():
        worst = max(r["total_s"] for r in rs)
        summary[mode] = {"total_s": [round(r["total_s"], 3) for r in rs], "worst_over_floor": worst / FLOOR_S}
        print(f"{mode}: worst {worst:.2f} s = {worst / FLOOR_S:.2f} of the {FLOOR_S:g} s floor")
    print(json.dumps({"scenario": args.scenario, "floor_s": FLOOR_S, "runs": runs, "summary": summary}))


if __name__ == "__main__":
    netns.enter()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
