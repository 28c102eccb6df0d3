"""Two benches on one host: they never talk to each other. Each run has its own E2E data ID
(CRC'd with every control frame, never sent), so another run's frames fail the check and are
counted as corrupt, never applied; and `hil up` refuses, with one line, a bus that another
`hil up` holds or that already carries traffic.

Both benches must share one network namespace to be able to collide: each test runs a small
Python driver inside one `unshare -n` namespace (conftest's `netns_prefix`)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hil.errors import DecodeError
from tests.conftest import inspect_json, netns_prefix

pytestmark = [pytest.mark.multiprocess,
              pytest.mark.skipif(not netns_prefix(), reason="needs unshare -n: both benches must share a "
                                 "private network namespace")]

UP = [sys.executable, "-m", "hil.cli", "up", "paper-fig15", "--duration", "0.5"]
REFUSAL = "is in use"


def in_one_netns(driver: str, timeout: float = 240) -> dict:
    """Run a Python driver (its last stdout line is JSON) inside one private network namespace."""
    code = textwrap.dedent(driver)
    r = subprocess.run([*netns_prefix(), sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=timeout, start_new_session=True, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _together(argvs: list[list[str]]) -> list[dict]:
    return in_one_netns(f"""
        import json, subprocess
        ps = [subprocess.Popen(a, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for a in {argvs!r}]
        out = []
        for p in ps:
            o, e = p.communicate(timeout=200)
            out.append({{"rc": p.returncode, "out": o, "err": e}})
        print(json.dumps(out))
    """)


def assert_clean(run: dict, lockstep: bool = True) -> dict:
    """A run that completed with no foreign frame in its log (none corrupt; lockstep: none lost)."""
    assert run["rc"] == 0, run["err"]
    report = inspect_json(run["out"].strip().splitlines()[-1])
    assert report["frames"]["corrupt"] == 0, report["frames"]
    if lockstep:
        assert report["cycles"] == 500 and report["frames"]["lost"] == 0, report["frames"]
    return report


def assert_refused(run: dict) -> str:
    errors = [ln for ln in run["err"].splitlines() if ln.startswith("hil: error:")]
    assert run["rc"] == 2 and len(errors) == 1 and REFUSAL in errors[0], run["err"]
    assert "Traceback" not in run["err"] and "--bus control=udp:" in errors[0]
    return errors[0]


@pytest.mark.parametrize("mode", [["--lockstep"], []], ids=["lockstep", "realtime"])
def test_two_benches_started_at_once_never_talk_to_each_other(tmp_path, mode):
    runs = _together([[*UP, *mode, "--bus", "udp", "--out", str(tmp_path / f"b{i}")] for i in range(2)])
    ok = [r for r in runs if r["rc"] == 0]
    assert ok, f"both failed: {[r['err'] for r in runs]}"  # never both
    for r in runs:
        if r["rc"] == 0:
            assert_clean(r, lockstep=bool(mode))
        else:
            line = assert_refused(r)
            assert "control bus udp:239.74.163.10:43120 is in use" in line
    if len(ok) == 2:  # both ran (one started after the other's end): each its own data ID
        ids = {inspect_json(r["out"].strip().splitlines()[-1])["run"]["data_id"] for r in ok}
        assert len(ids) == 2


def test_benches_on_their_own_groups_and_ports_both_complete(tmp_path):
    other = ["--bus", "control=udp:239.74.163.20:45120", "--bus", "drive=udp:239.74.163.21:45121",
             "--bus", "drive1=udp:239.74.163.22:45122", "--bus", "sim=udp:239.74.163.23:45123"]
    runs = _together([[*UP, "--lockstep", "--bus", "udp", "--out", str(tmp_path / "a")],
                      [*UP, "--lockstep", *other, "--out", str(tmp_path / "b")]])
    reports = [assert_clean(r) for r in runs]
    assert reports[0]["run"]["data_id"] != reports[1]["run"]["data_id"]
    assert "udp:239.74.163.20:45120" in runs[1]["err"]  # the nodes were handed the port, not just the group


def test_a_bus_that_carries_traffic_is_refused_in_one_line(tmp_path):
    """A node nobody's `hil up` started (here: NodeStatus heartbeats every 10 ms) is heard."""
    res = in_one_netns(f"""
        import json, subprocess, threading, time
        import can
        stop, talking = threading.Event(), threading.Event()
        def talk():
            bus = can.Bus(interface="hil_udp", channel="239.74.163.10", port=43120, fd=True)
            while not stop.is_set():
                bus.send(can.Message(arbitration_id=0x701, data=bytes(12), is_fd=True))
                talking.set()
                time.sleep(0.01)  # the heartbeat's period, not a wait
            bus.shutdown()
        t = threading.Thread(target=talk)
        t.start()
        assert talking.wait(60)
        r = subprocess.run({[*UP, "--lockstep", "--bus", "udp", "--out", str(tmp_path / "x")]!r},
                           capture_output=True, text=True, timeout=120)
        stop.set()
        t.join()
        print(json.dumps({{"rc": r.returncode, "out": r.stdout, "err": r.stderr}}))
    """)
    line = assert_refused(res)
    assert line == ("hil: error: control bus udp:239.74.163.10:43120 is in use (heard frame 0x701 within 0.3 s "
                    "before starting); stop that bench or choose another group:port, e.g. "
                    "--bus control=udp:239.74.163.10:43122")
    assert not (tmp_path / "x").exists() or not list((tmp_path / "x").iterdir())  # nothing started


def _per_id(path: str, codec) -> tuple[dict[tuple[str, int], list[bytes]], int]:
    """The log's frames per (topic, id), without heartbeats; control frames that fail `codec`'s
    E2E check are counted and left out."""
    frames, foreign = defaultdict(list), 0
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(topics=["/can/control", "/can/drive"], log_time_order=True):
            d = json.loads(msg.data)
            fid, data = d["id"], bytes(d["data"])
            if ch.topic == "/can/drive" and fid & 0x1F == 0x01 or ch.topic == "/can/control" and \
                    0x700 <= fid < 0x740:
                continue  # heartbeats: they tick on the wall clock
            if ch.topic == "/can/control":
                try:
                    codec.check(fid, data)
                except DecodeError:
                    foreign += 1
                    continue
            frames[(ch.topic, fid)].append(data)
    return frames, foreign


def test_another_runs_frames_during_a_run_are_counted_corrupt_never_applied(tmp_path):
    """A talker that the start-up checks cannot see (it starts after them) floods the control
    bus with another run's AccRef and JointState frames, every counter value, valid but for the
    data ID. The run's own frames are exactly those of the same run without it (lockstep, the
    same seed and data ID, on the in-process engine): nothing foreign was applied."""
    from hil.protocol.codec import ControlCodec, resolve_control_db

    data_id, foreign_id = 0x1A2B, 0x1A2B ^ 0x5A5A
    common = ["--lockstep", "--seed", "7", "--data-id", hex(data_id)]
    res = in_one_netns(f"""
        import json, subprocess, threading
        import can
        from hil.protocol.codec import ControlCodec, resolve_control_db
        from hil.transport.bus import to_message
        cc = ControlCodec(resolve_control_db(3), data_id={foreign_id})
        stop = threading.Event()
        sent = [0]
        def flood():
            bus = can.Bus(interface="hil_udp", channel="239.74.163.10", port=43120, fd=True)
            k = 0
            while not stop.wait(0.0005):
                for j in range(3):
                    bus.send(to_message(cc.acc_ref(j, 400.0, counter=k)))  # as another bench sends them
                    bus.send(to_message(cc.joint_state(j, counter=k, Q=1.0, Qd=2.0)))
                sent[0] += 6
                k = (k + 1) & 0xFF
            bus.shutdown()
        p = subprocess.Popen({[*UP, *common, "--bus", "udp", "--out", str(tmp_path / "flooded")]!r},
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        err = []
        t = threading.Thread(target=flood)
        for line in p.stderr:  # the start line is printed once the bus checks have passed
            err.append(line)
            if "cycles of" in line:
                t.start()
                break
        out, rest = p.communicate(timeout=200)
        stop.set()
        if t.is_alive():
            t.join()
        print(json.dumps({{"rc": p.returncode, "out": out, "err": "".join(err) + rest, "sent": sent[0]}}))
    """)
    assert res["rc"] == 0, res["err"]
    assert res["sent"] > 1000
    ref = subprocess.run([sys.executable, "-m", "hil.cli", "up", "paper-fig15", "--duration", "0.5", *common,
                          "--engine", "inproc", "--out", str(tmp_path / "ref")], capture_output=True, text=True,
                         timeout=200)
    assert ref.returncode == 0, ref.stderr
    cc = ControlCodec(resolve_control_db(3), data_id=data_id)
    flooded_log, ref_log = res["out"].strip().splitlines()[-1], ref.stdout.strip().splitlines()[-1]
    flooded, foreign = _per_id(flooded_log, cc)
    expected, none = _per_id(ref_log, cc)
    assert none == 0 and foreign > 1000  # the recorder saw the flood
    assert set(flooded) == set(expected)
    for key in sorted(expected):
        assert flooded[key] == expected[key], key
    report = inspect_json(flooded_log)  # `hil inspect` counts them as corrupt, with the log's data ID
    assert report["run"]["data_id"] == "0x1A2B" and report["frames"]["corrupt"] == foreign
