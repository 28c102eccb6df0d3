"""Multi-process tests: the whole bench on the udp backend, in a private network namespace."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import cantools
import numpy as np
import pytest
from mcap.reader import make_reader

from hil.analysis import decode_all
from hil.analysis import load as load_log
from tests.conftest import drive_payloads, inspect_json, run_hil

pytestmark = pytest.mark.multiprocess


def up(out: Path, *args: str, timeout: float = 240):
    r = run_hil("up", *args, "--out", str(out), timeout=timeout)
    path = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    return r, path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The three acceptance runs, each once for the module."""
    out = tmp_path_factory.mktemp("logs")
    res = {}
    for key, args in {"fig15": ("paper-fig15",), "fig15_nodob": ("paper-fig15", "--no-dob"),
                      "fig16": ("paper-fig16",)}.items():
        r, path = up(out, *args, "--lockstep", "--bus", "udp")
        assert r.returncode == 0, r.stderr
        res[key] = (path, inspect_json(path))
    return res


def test_mcap_layout(runs):
    path, rep = runs["fig15"]
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = {a.name for a in reader.iter_attachments()}
    assert {"/can/control", "/can/drive", "/can/drive1", "/can/sim", "/hil/events", "/dbc/control/JointState_J0",
            "/dbc/control/AccRef_J2", "/dbc/control/MonitorJoint_G0", "/dbc/sim/SimTruth_G0",
            "/dbc/drive/Axis1_Set_Input_Torque", "/dbc/drive1/Axis2_Set_Input_Torque"} <= topics
    assert not {t for t in topics if t.startswith("/dbc/control/Sim") or t.startswith("/dbc/drive/Axis2")}
    run = meta["hil.run"]
    for key in ("versions", "buses", "mode", "period_s", "seed", "config_hash"):
        assert key in run
    assert run["mode"] == "lockstep" and json.loads(run["buses"])["control"]["backend"] == "udp"
    assert {"control.dbc", "drive.dbc", "drive1.dbc", "sim.dbc", "config.yaml", "robot.urdf"} <= atts
    assert summary.statistics.channel_message_counts  # finalized: the summary section exists
    events = [e["event"] for e in rep["events"]]
    assert events[0] == "start" and "bench_complete" in events and events[-1] == "stop"
    assert rep["cycles"] == 3000 and rep["frames"]["lost"] == 0 and rep["frames"]["corrupt"] == 0
    run = rep["run"]  # typed: numbers as numbers, booleans as booleans
    assert run["cycles"] == 3000 and run["dob"] is True and run["seed"] == 0 and run["period_s"] == 0.001
    assert rep["timing"]["basis"] == "lockstep-wall-clock"  # said, so nobody reads it as real time
    # no cycle-time violation from wall-clock pacing: heartbeats are judged on the cycle they carry
    assert rep["timing"]["cycle_time_violations"] == 0, {
        k: v["cycle_time_violations"] for k, v in rep["frames"]["per_message"].items() if v.get("cycle_time_violations")}


def test_fig15_dob_settles(runs):
    dev = runs["fig15"][1]["deviation"]["joint"]
    assert set(dev) == {"base_yaw", "shoulder", "elbow"}
    for name, d in dev.items():
        assert d["final"] <= 1e-4, (name, d)


def test_fig15_dob_lags_the_true_disturbance(runs):
    """A causal first-order observer lags what it estimates. The full-band cross-correlation put
    the estimate ahead on base_yaw and elbow (-1.06, -0.92 ms): their tau_dis is small, and the
    estimate's own noise (velocity quantization times J_n g) comes back into the true tau_dis a
    period later through the commanded current and the inertia error. Below g/5 the arm's own
    disturbance decides, and the estimate lags, as it must."""
    for name, d in runs["fig15"][1]["dob"].items():
        assert 0.2 < d["lag_ms"] < 3.0, (name, d)


def test_fig15_without_dob_is_ten_times_worse(runs):
    with_dob = runs["fig15"][1]["deviation"]["joint"]
    without = runs["fig15_nodob"][1]["deviation"]["joint"]
    for name in with_dob:
        assert without[name]["max"] >= 10 * with_dob[name]["max"], (name, with_dob[name], without[name])


def test_joint_space_runs_have_a_task_space_deviation(runs):
    """fig15 commands joints: the tool's deviation comes from the forward kinematics of q_cmd,
    and tracks the joints' (the DOB's tool error is a tenth of PD's, as its joints' are)."""
    with_dob, without = (runs[k][1]["deviation"]["task"] for k in ("fig15", "fig15_nodob"))
    assert {"pos_rms_m", "pos_max_m", "vel_max_mps"} <= set(with_dob)
    assert with_dob["cmd_speed_max_mps"] > 0.1 and with_dob["singular_cycles"] == 0
    assert 0 < with_dob["pos_max_m"] <= 1e-3 and without["pos_max_m"] >= 10 * with_dob["pos_max_m"]


def test_fig16_task_space_velocity_deviation(runs):
    task = runs["fig16"][1]["deviation"]["task"]
    assert task["cmd_speed_max_mps"] >= 0.3
    assert task["vel_max_mps"] <= 0.02, task


def test_lockstep_is_deterministic(tmp_path):
    seqs = []
    for i in range(2):
        r, path = up(tmp_path / str(i), "paper-fig15", "--lockstep", "--bus", "udp", "--duration", "0.3",
                     "--seed", "7")
        assert r.returncode == 0, r.stderr
        seqs.append(drive_payloads(Path(path)))
    assert seqs[0] == seqs[1]
    assert sum(len(v) for v in seqs[0].values()) >= 300 * 6


def test_auto_picks_udp_here(tmp_path):
    r, path = up(tmp_path, "paper-fig15", "--lockstep", "--bus", "auto", "--duration", "0.05")
    assert r.returncode == 0, r.stderr
    assert "auto chose udp" in r.stderr


def test_ctrl_c_leaves_a_finalized_log(tmp_path, bench):
    b = bench("up", "paper-fig15", "--bus", "udp", "--duration", "30", "--out", str(tmp_path))
    b.wait_for("hil: running: cycle")  # the cycles are on
    t = time.monotonic()
    b.p.send_signal(signal.SIGINT)
    r = b.wait(30)
    stopped_in = time.monotonic() - t
    assert r.returncode != 0 and "interrupted" in r.stderr
    assert stopped_in < 5.0
    path = r.stdout.strip().splitlines()[-1]
    rep = inspect_json(path)
    assert rep["cycles"] > 0 and rep["timing"]["basis"] == "realtime"
    assert not any("early" in w for w in rep["warnings"]), rep["warnings"]
    assert "bench_interrupted" in [e["event"] for e in rep["events"]]
    assert_accrefs_answer_jointstates(Path(path))


@pytest.mark.parametrize("when", ["first line", "log created"])
def test_ctrl_c_while_starting_leaves_a_finalized_log_or_says_none_was_written(tmp_path, bench, when):
    """SIGINT during start-up, as soon as `hil up` says what it runs, or once the recorder has
    created the file: the log is finalized, its stop event says why, and its path is printed;
    or, where no file exists yet, one line says that no log was written."""
    b = bench("up", "paper-fig15", "--bus", "udp", "--duration", "30", "--out", str(tmp_path))
    b.wait_for("data ID")
    if when == "log created":
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob("*.mcap")):
            assert b.p.poll() is None and time.monotonic() < deadline, "".join(b.err)
            time.sleep(0.01)
    b.signal(signal.SIGINT)
    r = b.wait(60)
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    logs = list(tmp_path.glob("*.mcap"))
    if not r.stdout.strip():
        assert "no log was written" in r.stderr and not logs, (r.stderr, logs)
        assert len([ln for ln in r.stderr.splitlines() if "no log was written" in ln]) == 1
        return
    (path,) = logs
    assert r.stdout.strip().splitlines()[-1] == str(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None  # finalized
        stops = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/hil/events"])
                 if json.loads(m.data)["event"] == "stop"]
    assert len(stops) == 1 and "interrupted" in stops[0]["reason"], stops
    if when == "log created":
        assert stops[0]["reason"] == "interrupted while starting" or "running" in r.stderr, r.stderr


def assert_accrefs_answer_jointstates(path: Path) -> None:
    """Realtime: every AccRef_j carries the counter of a JointState_j already on the bus (the
    freshest the controller had, maybe a few old when it ran late), never one not yet sent."""
    log = load_log(path)
    db = cantools.database.load_string(log.attachments["control.dbc"].decode(), database_format="dbc")
    for j in range(3):
        js, acc = (db.get_message_by_name(f"{name}_J{j}") for name in ("JointState", "AccRef"))
        fj, fa = log.buses["control"][js.frame_id], log.buses["control"][acc.frame_id]
        cj, ca = decode_all(fj, js)["Counter"], decode_all(fa, acc)["Counter"]
        last = np.searchsorted(fj.t, fa.t) - 1  # the newest JointState_j before each AccRef_j
        assert (last >= 0).all(), f"AccRef_J{j} sent before any JointState_J{j}"
        back = (cj[last] - ca) % 256  # how many JointStates ago the answered one was sent
        assert (back < 128).all(), f"AccRef_J{j} answers a JointState_J{j} not yet sent"


def test_dead_node_stops_the_bench_with_its_name(tmp_path, bench):
    b = bench("up", "paper-fig15", "--bus", "udp", "--duration", "30", "--out", str(tmp_path))
    b.wait_for("hil: running: cycle")  # the cycles are on
    victim = next(child for child in _children(b.p.pid)
                  if Path(f"/proc/{child}/comm").read_text().strip() == "hil-servo1")
    import os

    os.kill(victim, signal.SIGKILL)
    r = b.wait(30)
    assert r.returncode != 0
    assert "servo1 died at cycle" in r.stderr


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        txt = (task / "children").read_text().split()
        out += [int(x) for x in txt]
    # unshare execs sh which execs python: the supervisor is this pid itself
    return out


@pytest.mark.parametrize("args,needle", [
    (("paper-fig99",), "SCENARIO"),
    (("paper-fig15", "--bus", "socketcan"), "SocketCAN"),
    (("paper-fig15", "--bus", "control=bogusiface"), "cannot open"),
])
def test_bad_input_one_clear_line(tmp_path, args, needle):
    r = run_hil("up", *args, "--out", str(tmp_path), "--duration", "0.05", timeout=60)
    assert r.returncode != 0
    assert needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.startswith("hil: error")]) == 1


def test_bad_yaml_key_and_missing_urdf(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("trajectory: {kind: joint_ptp, points: [[0, 0, 0]]}\ncontrol: {K3: 1}\n")
    r = run_hil("up", str(bad), "--out", str(tmp_path), timeout=60)
    assert r.returncode != 0 and "control.K3" in r.stderr and "Traceback" not in r.stderr
    nourdf = tmp_path / "nourdf.yaml"
    nourdf.write_text("trajectory: {kind: joint_ptp, points: [[0, 0, 0]]}\nrobot: {urdf: /nope/arm.urdf}\n")
    r = run_hil("up", str(nourdf), "--out", str(tmp_path), timeout=60)
    assert r.returncode != 0 and "robot.urdf" in r.stderr and "Traceback" not in r.stderr
    r = run_hil("--debug", "up", str(nourdf), "--out", str(tmp_path), timeout=60)
    assert "Traceback" in r.stderr
    notxml = tmp_path / "notxml.urdf"  # urdfdom prints its own parse error in C++: kept off the terminal
    notxml.write_text("not xml")
    bad = tmp_path / "badurdf.yaml"
    bad.write_text(f"trajectory: {{kind: joint_ptp, points: [[0, 0, 0]]}}\nrobot: {{urdf: {notxml}}}\n")
    r = run_hil("up", str(bad), "--out", str(tmp_path), timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0 and len(lines) == 1 and lines[0].startswith("hil: error: config error at robot.urdf"), \
        r.stderr


def test_packed_channel_equals_the_raw_channel(runs):
    """Analysis reads /hil/packed/<bus> (numpy); it must hold exactly the /can/<bus> frames."""
    import numpy as np

    from hil import analysis

    path = Path(runs["fig15"][0])
    fast = analysis.load(path)
    with open(path, "rb") as fh:
        slow = analysis._load_stream(path, fh, path.stat().st_size, None)
    assert fast.buses.keys() == slow.buses.keys()
    for bus, frames in slow.buses.items():
        assert frames.keys() == fast.buses[bus].keys()
        for fid, fr in frames.items():
            got = fast.buses[bus][fid]
            assert np.array_equal(got.t, fr.t) and np.array_equal(got.data, fr.data)
            assert (got.is_fd, got.is_ext) == (fr.is_fd, fr.is_ext)


def test_a_log_cut_short_still_inspects(runs, tmp_path):
    src = Path(runs["fig15"][0]).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src[: len(src) // 2])  # as if the recorder was killed half way
    rep = inspect_json(str(cut))
    assert any("ends early" in w for w in rep["warnings"]), rep["warnings"]
    assert 0 < rep["cycles"] < runs["fig15"][1]["cycles"]
    assert rep["frames"]["corrupt"] == 0
