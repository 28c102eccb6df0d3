"""kill -9 of each role in a realtime run: the bench exits non-zero at once naming the role,
every axis ends safe in bounded time, and the log (read by `hil inspect`) says how. And a
servo only held up (SIGSTOP): the run goes on, and its log counts no frame lost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil import config
from hil.analysis.view import LogView
from hil.logfile import load
from tests.conftest import Bench, hil_argv

pytestmark = pytest.mark.multiprocess

CFG, _ = config.load("paper-fig15")
T = CFG.period_s
WATCHDOG_S = CFG.emulator.drive.watchdog_timeout_s
EXIT_S = 0.5
CHUNK_BYTES = 3 << 19  # 1.5 MiB: past the recorder's first 1 MiB chunk


def _children(pid: int) -> dict[int, str]:
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{d}/comm") as fh:
                    cmd = fh.read().strip()  # hil-<node>, as the supervisor names its forked nodes
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out[int(d)] = cmd
    return out


def _node_pid(sup: int, role: str, joint: int | None = None) -> int | None:
    name = f"hil-{role}{'' if joint is None else joint}"
    return next((pid for pid, comm in _children(sup).items() if comm == name), None)


def kill_run(out: Path, role: str, joint: int | None = None) -> tuple[int, float, str, Path]:
    """A realtime fig15 run with `role` killed (SIGKILL) as its cycles start: the exit code,
    the seconds from the kill to the bench's exit line, its stderr and its log."""
    b = Bench(hil_argv("up", "paper-fig15", "--bus", "udp", "--duration", "8", "--out", str(out)))
    try:
        b.wait_for("hil: running: cycle")  # the cycles are on
        if role == "recorder":  # a chunk closed first (1 MiB): what a killed recorder keeps, however far it lags
            deadline = time.monotonic() + 30
            while sum(p.stat().st_size for p in out.glob("*.mcap")) < CHUNK_BYTES and time.monotonic() < deadline:
                time.sleep(0.05)
        os.kill(_node_pid(b.p.pid, role, joint), signal.SIGKILL)
        t_kill = time.monotonic()
        r = b.wait(60)
    except BaseException:
        b.kill()
        raise
    # the bench's own exit line: the fault seen, the safe stop made, the nodes stopped and the
    # log finalized (the interpreter's teardown after it takes 0.2-0.4 s more, and is no part of it)
    exit_s = (b.seen_at("cycles in") or float("inf")) - t_kill
    assert r.stdout.strip(), f"no log path on stdout (exit code {r.returncode}): {r.stderr}"
    return r.returncode, exit_s, r.stderr, Path(r.stdout.strip().splitlines()[-1])


def inspect(path: Path) -> dict:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "inspect", "--json", str(path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr  # the log is readable, whatever died
    return json.loads(r.stdout)


def holding_after(path: Path, t_ns: int, joints: list[int]) -> dict[int, bool]:
    """Whether each joint's servo reported Holding after `t_ns`."""
    view = LogView(load(path))
    out = {}
    for j in joints:
        fr, sig = view.decoded("control", f"JointState_J{j}")
        after = fr.t > t_ns
        out[j] = bool((sig["Holding"][after] == 1).any())
    return out


def exit_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("hil: ") and "cycles in" in ln]
    assert len(lines) == 1, stderr
    return lines[0]


def stop_event(rep: dict) -> dict:
    stops = [e for e in rep["events"] if e["event"] == "stop"]
    assert len(stops) == 1, stops  # one stop event, with the category and the reason
    return stops[0]


def test_killed_servo_axis_is_disarmed_and_the_others_hold_then_idle(tmp_path):
    rc, exit_s, err, path = kill_run(tmp_path, "servo", 1)
    line = exit_line(err)
    assert rc != 0 and exit_s < EXIT_S and "servo1 died" in line, (exit_s, line)
    rep = inspect(path)
    stop, f = stop_event(rep), rep["faults"]
    assert stop["category"] == 1 and stop["estop_axis"] == CFG.joints[1].node_id
    assert f["node"] == "servo1" and f["detect_ms"] >= 0  # from its last frame to the supervisor's detection
    safe = f["safe_ms"]
    assert safe["shoulder"] <= 1e3 * (WATCHDOG_S + 2 * T), safe  # Estop (or the watchdog) disarmed it
    assert all(v is not None for v in safe.values()), safe  # every axis ended IDLE
    onset = [e for e in rep["events"] if e["event"] == "stop"][0]["t_detect_ns"]
    assert holding_after(path, onset - int(5e6), [0, 2]) == {0: True, 2: True}  # the others held first
    text = subprocess.run([sys.executable, "-m", "hil.cli", "inspect", str(path)], capture_output=True, text=True,
                          timeout=120).stdout
    assert "stopped:" in text and "servo1 died" in text  # the text report says how it stopped


def test_killed_controller_makes_every_servo_hold_then_idle(tmp_path):
    rc, exit_s, err, path = kill_run(tmp_path, "controller")
    line = exit_line(err)
    assert rc != 0 and exit_s < EXIT_S and "controller died" in line, (exit_s, line)
    rep = inspect(path)
    assert stop_event(rep)["category"] == 1 and rep["faults"]["node"] == "controller"
    assert all(v is not None for v in rep["faults"]["safe_ms"].values())
    onset = stop_event(rep)["t_detect_ns"] - int(20e6)
    assert holding_after(path, onset, [0, 1, 2]) == {0: True, 1: True, 2: True}


def test_killed_emulator_stops_the_bench_and_the_servos_set_idle(tmp_path):
    rc, exit_s, err, path = kill_run(tmp_path, "emulator")
    line = exit_line(err)
    assert rc != 0 and exit_s < EXIT_S and "emulator died" in line, (exit_s, line)
    rep = inspect(path)
    stop = stop_event(rep)
    assert stop["category"] == 0 and rep["faults"]["node"] == "emulator"
    view = LogView(load(path))
    for j in CFG.joints:  # with the drives gone, each servo still commands its axis IDLE
        fr, sig = view.decoded(view.drive_bus_of(j.node_id), f"Axis{j.node_id}_Set_Axis_State")
        assert sig["Axis_Requested_State"][fr.t > stop["t_detect_ns"] - int(20e6)].tolist()[-1:] == [1]


def test_killed_recorder_stops_the_bench_and_its_log_stays_readable(tmp_path):
    rc, exit_s, err, path = kill_run(tmp_path, "recorder")
    line = exit_line(err)
    assert rc != 0 and exit_s < EXIT_S and "recorder died" in line, (exit_s, line)
    rep = inspect(path)
    assert rep["integrity"]["truncated"] and rep["cycles"] > 100  # cut, not lost


def test_a_killed_supervisor_leaves_no_node_running_and_a_finalized_log(tmp_path):
    """kill -9 of `hil up` itself: every node gets its parent-death SIGTERM, makes its
    controlled stop and exits; the recorder finalizes the log."""
    from mcap.reader import make_reader

    b = Bench(hil_argv("up", "paper-fig15", "--bus", "udp", "--duration", "600", "--out", str(tmp_path)))
    nodes: dict[int, str] = {}
    try:
        b.wait_for("hil: running: cycle")  # the cycles are on
        nodes = _children(b.p.pid)
        assert len(nodes) == 6, nodes
        os.kill(b.p.pid, signal.SIGKILL)
        b.p.wait(timeout=10)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(os.path.exists(f"/proc/{p}") for p in nodes):
            time.sleep(0.05)
        left = [p for p in nodes if os.path.exists(f"/proc/{p}")]
        assert not left, [nodes[p] for p in left]
    finally:
        for p in nodes:  # never leave one behind, even on failure
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
        b.kill()
    (path,) = tmp_path.glob("*.mcap")
    with open(path, "rb") as fh:
        assert make_reader(fh).get_summary() is not None  # finalized


def test_a_servo_held_up_in_realtime_leaves_gaps_counted_not_sent_and_none_lost(tmp_path):
    """A servo stopped for 40 ms (SIGSTOP, as a stall of its machine) in a realtime run: its
    samples queue up, it acts on the newest and sends no JointState for the others, and the
    controller sends its joint no AccRef for them. Both say so (`not_sent` events), so the log
    counts those gaps as not sent; nothing was lost on the bus, and `frames.lost` is 0."""
    b = Bench(hil_argv("up", "paper-fig15", "--bus", "udp", "--duration", "3", "--out", str(tmp_path)))
    pid = None
    try:
        b.wait_for("hil: running: cycle")  # the cycles are on
        pid = _node_pid(b.p.pid, "servo", 1)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.04)
        os.kill(pid, signal.SIGCONT)
        r = b.wait(120)
    finally:
        if pid is not None:
            try:
                os.kill(pid, signal.SIGCONT)  # never leave it stopped, even on failure
            except ProcessLookupError:
                pass
        b.kill()
    assert r.returncode == 0, r.stderr
    rep = inspect(Path(r.stdout.strip().splitlines()[-1]))
    pm = rep["frames"]["per_message"]
    assert pm["JointState_J1"]["not_sent"] >= 20 and pm["AccRef_J1"]["not_sent"] >= 20, pm
    assert rep["frames"]["lost"] == 0, {m: v["lost"] for m, v in pm.items() if v.get("lost")}
