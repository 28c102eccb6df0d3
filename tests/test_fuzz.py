"""Random frames on the control bus during a lockstep run (a bad cable, a misconfigured node), and
error frames on a drive bus (a CAN controller's reports of bus errors): the run completes, the
log reads, every odd frame is counted, and nothing of it is applied (the drive bus carries
exactly what a clean run with the same data ID carries)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from tests.conftest import drive_payloads, inspect_json, netns_prefix
from tests.test_crosstalk import in_one_netns

pytestmark = [pytest.mark.multiprocess,
              pytest.mark.skipif(not netns_prefix(), reason="needs unshare -n: the fuzzer and the bench must "
                                 "share a private network namespace")]

DATA_ID = "0x5A17"
UP = [sys.executable, "-m", "hil.cli", "up", "paper-fig15", "--lockstep", "--bus", "udp", "--duration", "2",
      "--data-id", DATA_ID]

# Sends FRAMES random frames onto the control bus once the bench is up: a third on the bench's
# own IDs (the resolved control DBC's), the rest on random 11- and 29-bit IDs, at random FD
# lengths with random payloads. It tallies, as the bench's E2E rule sees them, what it sent:
# malformed (a known ID at another length), corrupt (its length, a CRC that fails) and unknown.
# Every 40th frame it also sends an error frame on the drive bus, its class bits those of
# CAN_ERR_TX_TIMEOUT | CAN_ERR_ACK (0x021: where an ID would be, drive node 1's Heartbeat).
FUZZER = """
    import json, random, subprocess, sys, threading, time
    import can
    from hil.errors import DecodeError
    from hil.protocol.codec import ControlCodec, parse_data_id, resolve_control_db

    cc = ControlCodec(resolve_control_db(3), parse_data_id({data_id!r}))
    known = [m.frame_id for m in cc.db.messages]
    ext = {{m.frame_id for m in cc.db.messages if m.is_extended_frame}}
    p = subprocess.Popen({argv!r}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err, up = [], threading.Event()
    def read_err():
        for line in p.stderr:
            err.append(line)
            if "nodes up" in line:
                up.set()
        up.set()
    threading.Thread(target=read_err, daemon=True).start()
    sent = {{"malformed": 0, "corrupt": 0, "unknown": 0, "applied": 0, "error_frames": 0}}
    fuzzing_ended_first = False
    if {fuzz!r} and up.wait(180) and p.poll() is None:
        rng = random.Random(19)
        bus = can.Bus(interface="hil_udp", channel="239.74.163.10", port=43120, fd=True)
        drive = can.Bus(interface="hil_udp", channel="239.74.163.11", port=43121)
        for i in range({frames}):
            if rng.random() < 1 / 3:
                fid = rng.choice(known)
            elif rng.random() < 0.2:
                fid = rng.randrange(1 << 29)
            else:
                fid = rng.randrange(1 << 11)
            is_ext = fid in ext or fid >= 1 << 11
            data = bytes(rng.randrange(256) for _ in range(rng.choice(can.util.CAN_FD_DLC)))
            bus.send(can.Message(arbitration_id=fid, is_extended_id=is_ext, is_fd=True, data=data))
            kind = cc.kind_of(fid, len(data))
            if kind == "message":
                try:
                    cc.check(fid, data)
                    sent["applied"] += 1
                except DecodeError:
                    kind = "corrupt"
            if kind != "message":
                sent[kind] += 1
            if i % 40 == 0:  # data[6..7]: the error counters, here a count of our own
                drive.send(can.Message(arbitration_id=0x021, is_error_frame=True, is_extended_id=False,
                                       data=bytes([0, 0, 0, 0, 0, 0, sent["error_frames"], 0x80])))
                sent["error_frames"] += 1
            if i % 2:
                time.sleep(0.001)
        bus.shutdown()
        drive.shutdown()
        fuzzing_ended_first = p.poll() is None
    out, _ = p.communicate(timeout=300)
    print(json.dumps({{"rc": p.returncode, "out": out, "err": "".join(err), "sent": sent,
                      "fuzzing_ended_first": fuzzing_ended_first}}))
"""


def _run(out: Path, fuzz: bool) -> dict:
    res = in_one_netns(FUZZER.format(data_id=DATA_ID, argv=[*UP, "--out", str(out)], fuzz=fuzz, frames=1200),
                       timeout=400)
    assert res["rc"] == 0, res["err"]
    res["log"] = res["out"].strip().splitlines()[-1]
    return res


def test_random_frames_on_the_control_bus_are_counted_and_never_applied(tmp_path):
    fuzzed = _run(tmp_path / "fuzzed", True)
    assert fuzzed["fuzzing_ended_first"], "the run ended before the fuzzer: its frames are not all in the log"
    sent = fuzzed["sent"]
    assert sent["malformed"] > 100 and sent["corrupt"] > 10 and sent["unknown"] > 300, sent
    assert sent["applied"] == 0, "a random frame passed the E2E check: change the fuzzer's seed"
    clean = _run(tmp_path / "clean", False)

    rep, ref = inspect_json(fuzzed["log"]), inspect_json(clean["log"])
    assert rep["cycles"] == 2000
    # every frame the fuzzer sent is in the log, counted as what it is
    f = rep["frames"]
    assert (f["malformed"], f["corrupt"], f["unknown_id"]) == \
        (sent["malformed"], sent["corrupt"], sent["unknown"])
    assert sum(rep["buses"]["control"]["malformed"].values()) == sent["malformed"]
    assert f["lost"] == 0 and ref["frames"]["malformed"] == ref["frames"]["corrupt"] == 0
    # the error frames are counted as such, on their bus, and never logged as a frame (a Heartbeat)
    assert f["error_frames"] == rep["buses"]["drive"]["error_frames"] == sent["error_frames"] == 30
    classes = rep["buses"]["drive"]["error_classes"]  # from the log's /hil/errors/drive, per class
    assert {k: n for k, n in classes.items() if n} == {"tx_timeout": 30, "no_ack": 30} and classes["bus_off"] == 0
    assert ref["frames"]["error_frames"] == 0
    # and logged apart, each with its class bits named and its data, read by the mcap library
    from mcap.reader import make_reader

    with open(fuzzed["log"], "rb") as fh:
        msgs = [(ch.topic, msg.log_time, msg.data) for _, ch, msg in make_reader(fh).iter_messages()]
    errs = [(topic, t, json.loads(data)) for topic, t, data in msgs if topic.startswith("/hil/errors/")]
    assert {topic for topic, _, _ in errs} == {"/hil/errors/drive"}, errs[:3]
    assert [e for _, _, e in errs] == [{"can_id": 0x021, "classes": ["tx_timeout", "no_ack"],
                                        "data": [0, 0, 0, 0, 0, 0, i, 0x80]} for i in range(30)]
    times = [t for _, t, _ in errs]
    frames = [t for topic, t, _ in msgs if topic == "/can/drive"]  # on the frames' clock, among them
    assert times == sorted(times) and min(frames) < times[0] and times[-1] < max(frames), times
    # the figures are those of the clean run: nothing malformed was decoded
    assert rep["deviation"] == ref["deviation"]
    assert rep["dob"] == ref["dob"]
    # and nothing of it was applied: the drive bus is the clean run's, per ID
    assert drive_payloads(Path(fuzzed["log"])) == drive_payloads(Path(clean["log"]))
    # hil check reads it and judges it on the limits alone: the scenario's `frames.corrupt == 0`
    # fails, nothing else does
    from tests.conftest import run_hil

    r = run_hil("check", fuzzed["log"], timeout=120)
    failed = [ln for ln in r.stdout.splitlines() if ln.startswith("FAIL")]
    assert r.returncode == 1 and len(failed) == 1 and failed[0].startswith("FAIL frames.corrupt"), r.stdout
    assert "Traceback" not in r.stderr
    # and a CI gate on the error classes: no bus-off anywhere holds, no missing ACK does not
    gate = tmp_path / "errors.yaml"
    gate.write_text('- {key: "buses.*.error_classes.bus_off", op: "==", value: 0}\n'
                    '- {key: "buses.drive.error_classes.no_ack", op: "==", value: 0}\n')
    r = run_hil("check", fuzzed["log"], "--limits", str(gate), timeout=120)
    failed = [ln for ln in r.stdout.splitlines() if ln.startswith("FAIL")]
    assert r.returncode == 1 and len(failed) == 1 and "buses.drive.error_classes.no_ack" in failed[0], r.stdout
    assert "30" in failed[0], failed
