"""The log reader on damaged logs: random truncations, flipped bytes, and well-formed MCAP files
holding odd records. Whatever the file holds, reading it gives a report or one clean line
(HilError); it never crashes, and `hil inspect` never prints a traceback."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from hil.analysis import inspect_log
from hil.errors import HilError
from tests.conftest import up_log


@pytest.fixture(scope="module")
def real_log(tmp_path_factory) -> Path:
    """A short real run with odd frames in it (the in-process engine: no bus needed)."""
    return up_log(tmp_path_factory.mktemp("reader"), "paper-fig15", "--engine", "inproc", "--duration", "0.3")


def read(path: Path) -> dict | None:
    """The report, or None where the reader refused the file in one line."""
    try:
        return inspect_log(path)
    except HilError as err:
        assert "\n" not in str(err), str(err)
        return None


def test_random_truncations_and_flipped_bytes(real_log, tmp_path):
    src = real_log.read_bytes()
    rng = random.Random(7)
    reports = 0
    for i in range(24):
        data = bytearray(src)
        if i % 3 == 0:
            data = data[: rng.randrange(len(data))]
        else:
            for _ in range(rng.choice([1, 4, 64])):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        if i % 3 == 2:
            data = data[: rng.randrange(len(data) // 2, len(data))]
        bad = tmp_path / f"bad{i}.mcap"
        bad.write_bytes(bytes(data))
        rep = read(bad)
        reports += rep is not None
    assert reports >= 12  # most damaged logs still give their figures


def rewrite(src: Path, dst: Path, extra, packed: bool = True) -> None:
    """`src` copied record by record into a new MCAP, with `extra(writer, channels)` adding
    records before the summary is written; without the /hil/packed channels if not `packed`
    (as older logs are, or a reader falls back to: the frames then come from /can/<bus>)."""
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        w = Writer(fo)
        w.start()
        summary = r.get_summary()
        for sid, sc in summary.schemas.items():
            w.register_schema(sc.name, sc.encoding, sc.data)
        chans = {}
        for cid, ch in summary.channels.items():
            if not packed and ch.topic.startswith("/hil/packed/"):
                continue
            chans[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, ch.schema_id, ch.metadata)
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for _, ch, msg in r.iter_messages():
            if not packed and ch.topic.startswith("/hil/packed/"):
                continue
            w.add_message(chans[ch.topic], msg.log_time, msg.data, msg.publish_time)
        extra(w, chans)
        w.finish()


ODD = {
    "bad event JSON": lambda w, c: w.add_message(c["/hil/events"], 1, b"{not json", 1),
    "event not an object": lambda w, c: w.add_message(c["/hil/events"], 1, b"[1, 2]", 1),
    "raw frame not JSON": lambda w, c: w.add_message(c["/can/control"], 1, b"\xff\x00", 1),
    "raw frame without fields": lambda w, c: w.add_message(c["/can/drive"], 1, b'{"id": 5}', 1),
    "raw frame with a huge id": lambda w, c: w.add_message(
        c["/can/drive"], 1, json.dumps({"id": 1 << 40, "is_fd": False, "is_extended": True, "dlc": 1,
                                        "data": [1]}).encode(), 1),
    "packed: bad magic": lambda w, c: w.add_message(c["/hil/packed/control"], 1, b"XXXX\x01\x00\x00\x00", 1),
    "packed: a block longer than the message": lambda w, c: w.add_message(
        c["/hil/packed/drive"], 1,
        b"HPK2\x01\x00\x00\x00" + bytes([0x29, 0, 0, 0, 0, 8]) + b"\xff\xff\xff\x0f", 1),
    "packed: frames of a known id at odd lengths": lambda w, c: w.add_message(
        c["/hil/packed/control"], 1, b"HPK2\x02\x00\x00\x00"
        + bytes([0x20, 1, 0, 0, 6, 3]) + b"\x01\x00\x00\x00" + (10).to_bytes(8, "little") + bytes(3)
        + bytes([0x20, 1, 0, 0, 6, 64]) + b"\x01\x00\x00\x00" + (11).to_bytes(8, "little") + bytes(64), 1),
}


@pytest.mark.parametrize("kind", list(ODD))
def test_odd_records_in_a_well_formed_file(real_log, tmp_path, kind):
    dst = tmp_path / "odd.mcap"
    rewrite(real_log, dst, ODD[kind], packed=not kind.startswith("raw"))
    ref = read(real_log)
    rep = read(dst)
    assert rep is not None, kind  # one odd record never makes the whole log unreadable
    assert rep["cycles"] == ref["cycles"] and rep["deviation"] == ref["deviation"], kind
    if kind.startswith("packed: frames"):
        assert rep["frames"]["malformed"] == 2
        assert rep["buses"]["control"]["malformed"] == {"JointState_J0": 2}
    else:
        assert rep["integrity"]["unparsed_messages"], kind
        assert any("do not parse" in w for w in rep["warnings"]), rep["warnings"]


def test_hil_inspect_never_prints_a_traceback(real_log, tmp_path):
    src = real_log.read_bytes()
    rng = random.Random(3)
    for i in range(4):
        data = bytearray(src)
        for _ in range(16):
            data[rng.randrange(len(data))] = rng.randrange(256)
        bad = tmp_path / f"b{i}.mcap"
        bad.write_bytes(bytes(data[: len(data) - i * 997]))
        r = subprocess.run([sys.executable, "-m", "hil.cli", "inspect", "--json", str(bad)],
                           capture_output=True, text=True, timeout=120)
        assert "Traceback" not in r.stderr, r.stderr
        assert r.returncode in (0, 2), r.stderr
        if r.returncode == 0:
            json.loads(r.stdout)
        else:
            assert len(r.stderr.strip().splitlines()) == 1, r.stderr
