"""Bus plans as a robot would have them: several drive buses, a split control bus, and the
emulator's sim-only frames on a channel of their own. Each bus's frames stay on it, in both
engines, and the log says which bus carried what (read with the `mcap` library and cantools,
not our reader)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import cantools
import pytest
import yaml
from mcap.reader import make_reader

from hil import config
from hil.errors import BusError, ConfigError
from hil.runtime.spec import BenchSpec
from tests.conftest import inspect_json, up_log

SIM_IDS = {0x1FFF0000, 0x1FFF0100}  # dbc/sim.dbc: SimTruth_G0, SimTick


def split_plan(tmp_path: Path) -> Path:
    """paper-fig15 with shoulder and elbow on a second control bus (and, as by default, the
    elbow's drive on a second drive bus)."""
    cfg, _ = config.load("paper-fig15")
    joints = [j.model_dump(mode="json") for j in cfg.joints]
    joints[1]["control_bus"] = joints[2]["control_bus"] = "control1"
    doc = {"extends": "paper-fig15", "name": "fig15-split", "duration_s": 0.4, "joints": joints,
           "buses": {"control1": {"channel": "vcan3", "udp_port": 43123, "data_bitrate": 5_000_000}}}
    path = tmp_path / "fig15-split.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_the_default_arm_puts_two_drives_on_a_bus():
    cfg, _ = config.load("paper-fig15")
    assert cfg.bus_plan() == ["control", "drive", "drive1"]
    assert [j.drive_bus for j in cfg.joints] == ["drive", "drive", "drive1"]
    sp = BenchSpec.build(cfg, {"*": "udp"})
    assert list(sp.buses) == ["control", "drive", "drive1", "sim"]
    assert {m.name for m in sp.drive_db("drive1").messages} == {m.name for m in sp.drive.db.messages
                                                              if m.name.startswith("Axis2_")}
    assert list(BenchSpec.build(cfg, {"*": "udp"}, sim=False).buses) == ["control", "drive", "drive1"]


@pytest.mark.parametrize("edit, where", [
    (lambda d: d["buses"].update(contrl={"channel": "vcan5", "udp_port": 43130}), "buses.contrl"),
    (lambda d: d["buses"].update(drive2={"channel": "vcan1", "udp_port": 43130}), "buses.drive2.channel"),
    (lambda d: d["buses"].update(drive2={"channel": "vcan5", "udp_port": 43121}), "buses.drive2.udp_port"),
    (lambda d: d["joints"][0].update(drive_bus="drive7"), "joints[0].drive_bus"),
    (lambda d: d["joints"][0].update(control_bus="drive1"), "joints[0].control_bus"),
])
def test_a_bad_bus_plan_is_one_error_naming_the_key(edit, where):
    d = config.load("paper-fig15")[0].model_dump(mode="json")
    edit(d)
    with pytest.raises(ConfigError) as e:
        config.from_dict(d)
    assert where in str(e.value) and "\n" not in str(e.value)


def test_bus_option_names_one_bus_or_all():
    cfg, _ = config.load("paper-fig15")
    sp = BenchSpec.build(cfg, {"*": "udp", "drive1": "udp::45555"})
    assert sp.buses["drive1"].port == 45555 and sp.buses["drive"].port == cfg.buses.drive.udp_port
    assert sp.buses["sim"].backend == "udp"  # a backend for every bus, the sim channel too
    real = BenchSpec.build(cfg, {"*": "socketcan:can0"}).buses  # an interface: the real buses only
    assert {n for n, rb in real.items() if rb.channel == "can0"} == {"control", "drive", "drive1"}
    with pytest.raises(BusError, match="this run's buses are control, drive, drive1, sim"):
        BenchSpec.build(cfg, {"drive9": "udp"})


def test_cores_listen_and_send_on_their_own_buses(tmp_path):
    from hil.controller.core import ControllerCore
    from hil.emulator.core import EmulatorCore
    from hil.servo.core import ServoCore

    cfg, _ = config.load(str(split_plan(tmp_path)))
    sp = BenchSpec.build(cfg, {"*": "udp"}, lockstep=True)
    cc, dc = sp.control, sp.drive
    assert set(ServoCore(sp, 0).subscriptions) == {"drive", "control"}
    assert set(ServoCore(sp, 2).subscriptions) == {"drive1", "control1"}
    emu = EmulatorCore(sp).subscriptions
    assert {i >> 5 for i in emu["drive"]} == {0, 1} and {i >> 5 for i in emu["drive1"]} == {2}
    ctl = ControllerCore(sp).subscriptions
    assert ctl == {"control": [cc.message("JointState_J0").frame_id],
                   "control1": [cc.message(f"JointState_J{j}").frame_id for j in (1, 2)]}
    # each control bus's DBC: its servos' frames and the controller's heartbeat; the monitoring,
    # emulator and recorder frames on `control`
    names = {b: {m.name for m in sp.control_db(b).messages} for b in sp.control_buses}
    assert {"AccRef_J0", "JointState_J0", "MonitorJoint_G0", "NodeStatus_0", "NodeStatus_1", "NodeStatus_33"} \
        <= names["control"] and not any(n.endswith(("_J1", "_J2")) for n in names["control"])
    assert {"AccRef_J1", "AccRef_J2", "JointState_J2", "NodeStatus_0", "NodeStatus_3"} <= names["control1"]
    assert "MonitorJoint_G0" not in names["control1"] and "NodeStatus_33" not in names["control1"]
    assert dc  # one drive codec encodes for every bus: node ids are unique across the robot


def _bus_frames(path: Path) -> tuple[dict[str, set[int]], dict[str, cantools.database.Database]]:
    ids: dict[str, set[int]] = defaultdict(set)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _, ch, msg in reader.iter_messages():
            if ch.topic.startswith("/can/"):
                ids[ch.topic[5:]].add(json.loads(msg.data)["id"])
        fh.seek(0)
        dbs = {a.name[:-4]: cantools.database.load_string(a.data.decode(), database_format="dbc")
               for a in make_reader(fh).iter_attachments() if a.name.endswith(".dbc")}
    return ids, dbs


@pytest.mark.parametrize("engine", ["inproc", "processes"])
def test_each_bus_carries_its_own_frames_and_its_dbc_says_so(tmp_path, engine):
    plan = split_plan(tmp_path)
    args = ["--engine", "inproc"] if engine == "inproc" else ["--bus", "udp"]
    log = up_log(tmp_path / "out", str(plan), "--lockstep", *args, timeout=300)
    ids, dbs = _bus_frames(log)
    assert set(ids) == set(dbs) == {"control", "control1", "drive", "drive1", "sim"}
    for bus, seen in ids.items():  # every frame a bus carried is one of its DBC's messages
        assert seen <= {m.frame_id for m in dbs[bus].messages}, bus
    assert {i >> 5 for i in ids["drive"]} == {0, 1} and {i >> 5 for i in ids["drive1"]} == {2}
    assert ids["sim"] == SIM_IDS and not ids["control"] & SIM_IDS
    rep = inspect_json(str(log))
    assert set(rep["buses"]) == {"control", "control1", "drive", "drive1"}  # the sim channel is no real bus
    assert rep["sim"]["frames"] == 2 * rep["cycles"]
    assert all(b["rta"]["schedulable"] for b in rep["buses"].values())
    assert rep["frames"]["lost"] == 0 and set(rep["deviation"]["joint"]) == {"base_yaw", "shoulder", "elbow"}
    assert max(j["max"] for j in rep["deviation"]["joint"].values()) < 1e-3


ONE_DRIVE_BUS = """extends: paper-fig15
name: one-drive-bus
duration_s: 0.3
joints:
  - {name: base_yaw, node_id: 0, J_n: 1.2, tau_max: 60.0}
  - {name: shoulder, node_id: 1, J_n: 1.5, tau_max: 80.0}
  - {name: elbow, node_id: 2, J_n: 0.6, tau_max: 40.0}
"""  # three drives on one 1 Mbit/s bus: 85 % worst case, and the last axis's frames too late


def test_an_overloaded_plan_is_refused_and_on_the_wire_model_misses_its_deadlines(tmp_path):
    from hil.analysis import load
    from hil.analysis.rta import transmission_time
    from tests.conftest import run_hil

    plan = tmp_path / "one.yaml"
    plan.write_text(ONE_DRIVE_BUS)
    r = run_hil("up", str(plan), "--engine", "inproc", "--wire", "--out", str(tmp_path / "refused"))
    assert r.returncode == 2 and "the bus plan cannot meet its deadlines: drive bus" in r.stderr
    assert not (tmp_path / "refused").exists() or not any((tmp_path / "refused").iterdir())
    over = up_log(tmp_path / "over", str(plan), "--engine", "inproc", "--wire", "--force")
    fits = up_log(tmp_path / "fits", "paper-fig15", "--engine", "inproc", "--wire", "--duration", "0.3")
    bad, good = inspect_json(str(over)), inspect_json(str(fits))
    assert bad["timing"]["basis"] == good["timing"]["basis"] == "virtual-wire"
    assert bad["run"]["mode"] == "realtime" and bad["run"]["wire_model"] == "true"
    assert bad["timing"]["deadline_misses"] > bad["cycles"] / 2  # the wire alone makes them late
    assert good["timing"]["deadline_misses"] == 0 and good["frames"]["lost"] == 0
    assert max(j["max"] for j in good["deviation"]["joint"].values()) < 1e-3
    # on the wire, frames follow each other: each frame's end comes at least its own
    # worst-case transmission time after the previous frame's end on the same bus
    log = load(over)
    for bus, by_id in log.buses.items():
        if bus == "sim":
            continue  # no real bus: delivered at once
        rate = bad["buses"][bus]
        ends = sorted((int(t), len(fr.data[0]), fr.is_fd, fr.is_ext) for fid, fr in by_id.items() for t in fr.t
                      if fid != 0x721)  # the recorder's own heartbeat: written by the recorder, on no wire
        for (t0, *_), (t1, n, fd, ext) in zip(ends, ends[1:]):
            c = transmission_time(n, ext, fd, fd, rate["bitrate"], rate["data_bitrate"])
            assert t1 - t0 >= c * 10**9 - 500, (bus, t0, t1)  # log times are float seconds: 0.24 us apart here


def _babble_plan(tmp_path: Path, **buses) -> tuple[Path, dict]:
    """fault-babble, short: its babble (the emulator's frames of ID 0x000) within the run."""
    cfg, _ = config.load("fault-babble")
    babble = next(f for f in cfg.faults if f.kind == "babble")
    doc = {"extends": "fault-babble", "name": "babble-wire", "duration_s": 1.3, "limits": [],
           "buses": {bus: {**cfg.buses.all()[bus].model_dump(mode="json"), **kw} for bus, kw in buses.items()}}
    path = tmp_path / "babble-wire.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path, {"offered": babble.frames_per_cycle * round(babble.duration_s / cfg.period_s)}


def test_on_the_wire_model_a_full_transmit_queue_refuses_what_it_cannot_hold(tmp_path):
    """A babbler offers 40 frames a cycle; its queue holds txqueuelen (10), the rest are refused,
    counted, and never on the bus: on the log (read with the mcap library) the babble's frames
    and the refused ones add up to what it offered. `hil up` says so and names the setting."""
    from tests.conftest import run_hil

    plan, babble = _babble_plan(tmp_path)
    r = run_hil("up", str(plan), "--engine", "inproc", "--wire", "--out", str(tmp_path / "run"))
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stderr.splitlines() if "transmit queues were full" in ln)
    assert "a longer queue may help (buses.control.txqueuelen)" in line
    log = Path(r.stdout.strip().splitlines()[-1])
    with open(log, "rb") as fh:
        on_bus = sum(json.loads(m.data)["id"] == 0x000
                     for _, _, m in make_reader(fh).iter_messages(topics=["/can/control"]))
        fh.seek(0)
        events = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/hil/events"])]
    refused = [e for e in events if e["event"] == "tx_refused" and e["node"] == "emulator"]
    assert 0 < on_bus < babble["offered"]
    assert on_bus + refused[-1]["ids"]["0x0"] == babble["offered"]
    rep = inspect_json(str(log))
    assert rep["frames"]["refused"] == rep["buses"]["control"]["refused"] >= refused[-1]["frames"]
    assert f"control {rep['frames']['refused']}" in line


def test_on_the_wire_model_a_sender_refused_every_frame_faults_and_every_axis_ends_idle(tmp_path):
    """With queues of 40, the babbler keeps the control bus busy for good (40 frames take longer
    than a period): the other senders' queues fill and stay full, and the first refused every
    frame for TX_STALL_S faults, naming the bus and its setting; the axes end IDLE."""
    from tests.conftest import run_hil

    plan, _ = _babble_plan(tmp_path, control={"txqueuelen": 40})
    r = run_hil("up", str(plan), "--engine", "inproc", "--wire", "--out", str(tmp_path / "run"))
    assert r.returncode != 0
    assert "the control bus refused every frame for 10" in r.stderr, r.stderr
    assert "buses.control.txqueuelen, 40 frames" in r.stderr
    log = next((tmp_path / "run").glob("*.mcap"))
    f = inspect_json(str(log))["faults"]
    assert "the control bus refused every frame" in f["reason"], f
    assert f["safe_ms"] and all(v is not None for v in f["safe_ms"].values()), f  # every axis ended IDLE
