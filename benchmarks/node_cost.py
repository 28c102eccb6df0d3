"""What each process of a run costs, from /proc and perf: a helper of `realtime.py`.

For a set of named processes (the `hil up` nodes, found by their `hil-<node>` names among
the supervisor's children, or the bare chain's), `snapshot` reads at one instant:

- CPU time, utime + stime of /proc/<pid>/stat (clock ticks, `os.sysconf("SC_CLK_TCK")`), and
  the scheduler's exact run time (/proc/<pid>/task/*/schedstat, ns), a check on the ticks;
- voluntary and involuntary context switches (/proc/<pid>/task/*/status, summed over the
  threads: /proc/<pid>/status counts the main thread only). A voluntary switch is the
  process going to sleep (and so, later, a wake-up); an involuntary one, being preempted;
- syscr and syscw of /proc/<pid>/io. These count read(2)- and write(2)-family calls on files
  and pipes only: sendto, recvmsg and select on a socket are not counted there (measured:
  1000 sendto calls leave syscw unchanged). So `PerfIntervals` counts the syscalls themselves,
  per thread, with perf's syscall tracepoints (about 0.05 us a syscall here), where perf is
  installed and permitted.

`Sampler` takes snapshots through a run; `window` picks the steady part afterwards and
gives the figures per cycle, over the cycles the log has in it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time

import numpy as np

TCK = os.sysconf("SC_CLK_TCK")
# perf tracepoints: all syscalls, and the ones a node's loop is made of
SYSCALLS = ("recvmsg", "sendto", "select", "pselect6", "clock_nanosleep", "read", "write", "sched_setparam")
PERF_EVENTS = ["raw_syscalls:sys_enter"] + [f"syscalls:sys_enter_{s}" for s in SYSCALLS] + ["cpu-migrations"]


def children(ppid: int, prefix: str = "hil-") -> dict[str, int]:
    """The processes whose parent is `ppid` and whose name starts with `prefix`, by name
    without the prefix."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                s = f.read()
        except OSError:
            continue
        comm = s[s.index("(") + 1:s.rindex(")")]
        fields = s[s.rindex(")") + 2:].split()
        if int(fields[1]) == ppid and comm.startswith(prefix):
            out[comm[len(prefix):]] = int(d)
    return out


def _tids(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def _proc(pid: int) -> dict | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            s = f.read()
        fields = s[s.rindex(")") + 2:].split()  # fields from the 3rd (state) on
        # utime + stime only: their split is not usable here (the kernel's 250 Hz tick samples it,
        # phase-locked with a 1 kHz cycle); their sum is scaled to the exact run time
        row = {"ticks": int(fields[11]) + int(fields[12]), "run_ns": 0, "vcs": 0, "ivcs": 0, "threads": 0}
        for tid in _tids(pid):
            try:
                with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                    row["run_ns"] += int(f.read().split()[0])
                with open(f"/proc/{pid}/task/{tid}/status") as f:
                    for line in f:
                        if line.startswith("voluntary_ctxt_switches"):
                            row["vcs"] += int(line.split()[1])
                        elif line.startswith("nonvoluntary_ctxt_switches"):
                            row["ivcs"] += int(line.split()[1])
                row["threads"] += 1
            except OSError:
                pass
        with open(f"/proc/{pid}/io") as f:
            io = dict(line.split(": ") for line in f.read().splitlines() if ": " in line)
        row["syscr"], row["syscw"] = int(io["syscr"]), int(io["syscw"])
        return row
    except (OSError, ValueError, KeyError):
        return None  # gone


def _cpu_line() -> list[int]:
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:]]


def snapshot(pids: dict[str, int]) -> dict:
    """Every process's counters now, the machine's /proc/stat, and the wall clock (ns)."""
    t = time.time_ns()
    return {"wall_ns": t, "cpu": _cpu_line(), "procs": {n: _proc(p) for n, p in pids.items()}}


def diff(a: dict, b: dict, cycles: float) -> dict:
    """Per process: the figures per cycle between two snapshots (None where the process was
    gone at either); under "machine", what the whole machine did meanwhile."""
    out = {}
    for name, ra in a["procs"].items():
        rb = b["procs"].get(name)
        if ra is None or rb is None:
            out[name] = None
            continue
        out[name] = {
            "cpu_us": (rb["ticks"] - ra["ticks"]) / TCK * 1e6 / cycles,
            "run_us": (rb["run_ns"] - ra["run_ns"]) / 1e3 / cycles,
            "vcs": (rb["vcs"] - ra["vcs"]) / cycles,
            "ivcs": (rb["ivcs"] - ra["ivcs"]) / cycles,
            "syscr": (rb["syscr"] - ra["syscr"]) / cycles,
            "syscw": (rb["syscw"] - ra["syscw"]) / cycles,
            "threads": rb["threads"],
        }
    # user nice system idle iowait irq softirq steal
    d = [y - x for x, y in zip(a["cpu"], b["cpu"])]
    wall = (b["wall_ns"] - a["wall_ns"]) / 1e9
    busy = sum(d[:3]) + sum(d[5:7])
    out["machine"] = {"busy_cores": busy / TCK / wall, "steal_cores": (d[7] if len(d) > 7 else 0) / TCK / wall,
                      "softirq_cores": d[6] / TCK / wall, "cores": os.cpu_count(), "wall_s": wall}
    return out


class Sampler:
    """`snapshot` of `pids` every `period` seconds, in a thread, until `stop`; the steady part
    of the run is chosen afterwards (`window`), once the log says when the cycles ran."""

    def __init__(self, pids: dict[str, int], period: float = 0.25):
        self.pids, self.period, self.snaps = pids, period, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            self.snaps.append(snapshot(self.pids))
            if self._stop.wait(self.period):
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


class PerfIntervals:
    """perf stat counting the syscall tracepoints of `pids` per thread, every `interval_ms`,
    from now until `stop`; None of it where perf is missing or refused."""

    def __init__(self, pids: dict[str, int], interval_ms: int = 250):
        self.tid = {t: name for name, p in pids.items() for t in _tids(p)}
        self.proc = None
        if shutil.which("perf") is None or not self.tid:
            return
        fd, self.path = tempfile.mkstemp(suffix=".perf")
        os.close(fd)
        self.wall0 = time.time_ns()  # perf's interval times count from about here
        self.proc = subprocess.Popen(["perf", "stat", "-I", str(interval_ms), "-x", ",", "--per-thread",
                                      "-e", ",".join(PERF_EVENTS), "-p", ",".join(map(str, pids.values())),
                                      "-o", self.path],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def stop(self) -> list[tuple[int, str, str, int]]:
        """Stop perf (SIGINT: it prints its last interval) and return its counts as (interval
        end, wall ns; process; syscall or "syscalls" for all; count)."""
        if self.proc is None:
            return []
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        out = []
        with open(self.path) as f:
            for line in f:
                parts = line.strip().split(",")
                if len(parts) < 5 or "-" not in parts[1]:
                    continue
                try:
                    t = self.wall0 + round(float(parts[0]) * 1e9)
                    tid = int(parts[1].rsplit("-", 1)[1])
                    n = int(parts[2])
                except ValueError:
                    continue  # "<not counted>": the thread did not run in that interval
                name = self.tid.get(tid)
                if name is None:
                    continue
                ev = parts[4].split(":")[-1].removeprefix("sys_enter_")
                ev = "syscalls" if ev == "sys_enter" else "select" if ev == "pselect6" else ev
                out.append((t, name, ev, n))
        os.unlink(self.path)
        return out


def window(snaps: list[dict], perf: list[tuple[int, str, str, int]], t_from: int, t_to: int,
           cycle_times: np.ndarray, interval_ns: int = 250_000_000) -> dict:
    """The figures per cycle over the snapshots that span [t_from, t_to] (wall ns) most closely
    from inside, with the cycles the log has in between (`cycle_times`: each run cycle's sample
    time, wall ns); perf's counts over the intervals that end inside it, per cycle likewise."""
    inside = [s for s in snaps if t_from <= s["wall_ns"] <= t_to]
    if len(inside) < 2:
        return {}
    a, b = inside[0], inside[-1]
    ts = cycle_times[np.isfinite(cycle_times)]
    cycles = int(np.sum((ts >= a["wall_ns"]) & (ts <= b["wall_ns"])))
    rows = diff(a, b, max(cycles, 1))
    got = [(t, name, ev, n) for t, name, ev, n in perf if a["wall_ns"] + interval_ns <= t <= b["wall_ns"]]
    if got:
        t0, t1 = min(t for t, *_ in got) - interval_ns, max(t for t, *_ in got)
        perf_cycles = max(int(np.sum((ts >= t0) & (ts <= t1))), 1)
        for _, name, ev, n in got:
            if rows.get(name) is not None:
                rows[name][ev] = rows[name].get(ev, 0.0) + n / perf_cycles
    wall = (b["wall_ns"] - a["wall_ns"]) / 1e9
    for name, r in rows.items():
        if name != "machine" and r is not None:
            r["core_pct"] = 100 * r["cpu_us"] * cycles / 1e6 / wall  # of one core, over the window's wall time
    m = rows["machine"]
    m["ours_cores"] = sum(r["cpu_us"] for n, r in rows.items() if n != "machine" and r is not None) * cycles / 1e6 / wall
    m["others_cores"] = m["busy_cores"] - m["ours_cores"]  # everything else on the machine meanwhile
    return {"cycles": cycles, "seconds": round(wall, 3), "per_cycle": rows}


COLUMNS = [("cpu_us", "CPU us", "{:7.0f}"), ("run_us", "(sched)", "{:7.0f}"), ("core_pct", "core %", "{:6.0f}"),
           ("vcs", "vol cs", "{:6.2f}"),
           ("ivcs", "invol cs", "{:8.2f}"), ("syscr", "syscr", "{:6.2f}"), ("syscw", "syscw", "{:6.2f}"),
           ("syscalls", "syscalls", "{:8.1f}"), ("recvmsg", "recvmsg", "{:7.1f}"), ("sendto", "sendto", "{:6.1f}"),
           ("select", "select", "{:6.1f}"), ("clock_nanosleep", "sleeps", "{:6.2f}"),
           ("cpu-migrations", "migr", "{:5.2f}")]


LEGEND = ("per cycle run (the cycles the log has in the steady part): CPU us = utime+stime (/proc/<pid>/stat); "
          "(sched) = the scheduler's run time; core % = CPU over the window's wall time; vol cs / invol cs = "
          "voluntary (sleeps) / involuntary (preemptions) context switches; syscr, syscw = /proc/<pid>/io (files "
          "and pipes only); syscalls = every syscall (perf), of which recvmsg, sendto, select, sleeps "
          "(clock_nanosleep); migr = moves to the other CPU (perf)")


def table(title: str, rows: dict[str, dict], nodes: list[str], extra: list[str], period_s: float = 0.001) -> str:
    """Per cycle run: one line per node, their sum, then the `extra` processes (not in the sum),
    and the sum's CPU against the period. "core %": CPU over the window's wall time, which
    differs from CPU per cycle / period where cycles were skipped."""
    head = f"{'':16}" + "".join(f"{h:>{len(fmt.format(0))+1}}" for _, h, fmt in COLUMNS)
    lines = [title, head]

    def line(name, r):
        cells = []
        for key, _, fmt in COLUMNS:
            w = len(fmt.format(0)) + 1
            v = None if r is None else r.get(key)
            cells.append(f"{'-':>{w}}" if v is None else " " + fmt.format(v))
        return f"{name:16}" + "".join(cells)

    total: dict[str, float] = {}
    for n in nodes:
        r = rows.get(n)
        lines.append(line(n, r))
        for key, _, _ in COLUMNS:
            if r is not None and r.get(key) is not None:
                total[key] = total.get(key, 0.0) + r[key]
    lines.append(line(f"sum of {len(nodes)}", total))
    for n in extra:
        if n in rows:
            lines.append(line(n, rows[n]))
    if total.get("cpu_us") is not None:
        lines.append(f"sum of the nodes' CPU per cycle run / {period_s * 1e3:g} ms period: "
                     f"{total['cpu_us'] / (period_s * 1e6):.2f} "
                     f"(sched run time {total.get('run_us', 0) / 1000:.2f}); per wall-clock ms: "
                     f"{total.get('core_pct', 0) / 100:.2f}; the machine has {os.cpu_count()} cores")
    return "\n".join(lines)
