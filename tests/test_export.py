"""`hil export`: a real log's raw frames through python-can's writers and back through its readers.

What each format keeps, and so what is compared (the MCAP log_time is an integer ns; python-can
carries time as float seconds, which at today's epoch resolves about 0.24 us):

- candump (can.CanutilsLogWriter, `candump -L`): absolute time printed to 1 us (`%f` of the float
  seconds, so the text equals f"{log_time / 1e9:f}"); id, extended, FD, BRS, data; interface
  names vcan0 (control) and vcan1 (drive) on the udp backend.
- asc (can.ASCWriter): time relative to the first frame to 1 us; the absolute start only to the
  ms in `Begin Triggerblock` (floored); id, extended, FD, BRS, data; channel 1 control, 2 drive.
- blf (can.BLFWriter): ns offsets from a start truncated to 1 ms; back as float seconds, so
  within 1 us of the MCAP's ns; id, extended, FD, BRS, data; channels as asc.
- csv (can.CSVWriter): repr() of the float seconds, so exactly log_time / 1e9; id, extended,
  dlc, data. No FD/BRS flags and no channel: python-can's CSV format has no column for them.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from hil.errors import HilError
from hil.tools.export import FORMATS, export_log, interface_names
from tests.conftest import run_hil, up_log

pytestmark = pytest.mark.multiprocess

IFACE = {"control": "vcan0", "drive": "vcan1", "drive1": "vcan2", "sim": "vcansim"}
CHAN = {"control": 0, "drive": 1, "drive1": 2, "sim": 3}  # python-can's 0-based channel numbers (written as 1..4)
US = 1e-6


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    return up_log(tmp_path_factory.mktemp("export"), "paper-fig15", "--lockstep", "--bus", "udp", "--duration", "0.3")


@pytest.fixture(scope="module")
def raw(log) -> list[tuple[str, int, dict]]:
    """The MCAP's raw frames, (bus, log_time ns, frame), in log-time order, read independently."""
    with open(log, "rb") as fh:
        reader = make_reader(fh)
        rows = [(ch.topic[5:], m.log_time, json.loads(m.data))
                for _s, ch, m in reader.iter_messages(log_time_order=True) if ch.topic.startswith("/can/")]
    # the fixture must exercise both kinds of frame: FD (with > 8 bytes) on control and the sim
    # channel, classic on the drive buses
    assert {b for b, _, d in rows} == set(IFACE) and {b for b, _, d in rows if d["is_fd"]} == {"control", "sim"}
    assert any(len(d["data"]) > 8 for _, _, d in rows)
    assert any(b == "drive" and not d["is_fd"] for b, _, d in rows)
    assert all(d["dlc"] == len(d["data"]) for _, _, d in rows)
    return rows


@pytest.fixture(scope="module")
def exported(log, raw, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("out")
    paths = {}
    for fmt in FORMATS:
        p = out / f"run.{'log' if fmt == 'candump' else fmt}"
        assert export_log(log, fmt, p) == len(raw)
        paths[fmt] = p
    return paths


def read(fmt: str, path: Path, **kw) -> list[can.Message]:
    cls = {"candump": can.CanutilsLogReader, "asc": can.ASCReader, "blf": can.BLFReader, "csv": can.CSVReader}[fmt]
    with cls(path, **kw) as r:
        return list(r)


def _key(m: can.Message, fd: bool, channel) -> tuple:
    return (m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc,
            (m.is_fd, m.bitrate_switch) if fd else None, m.channel if channel is not None else None)


def _want(bus: str, d: dict, fd: bool, channel) -> tuple:
    return (d["id"], d["is_extended"], bytes(d["data"]), len(d["data"]),
            (d["is_fd"], d["is_fd"]) if fd else None,  # BRS on the FD bus
            channel[bus] if channel is not None else None)


def assert_frames(msgs: list[can.Message], raw, *, fd: bool = True, channel=None) -> list:
    """The frames read back are the MCAP's, in receive-time order. Frames received in the same
    nanosecond have no order of their own, so each such group is compared as a set. Returns
    `raw` in the order of `msgs`, for the callers' further checks frame by frame."""
    assert len(msgs) == len(raw)
    out, i = [], 0
    while i < len(raw):
        j = i
        while j < len(raw) and raw[j][1] == raw[i][1]:
            j += 1
        group = list(raw[i:j])
        for k in range(i, j):
            got = _key(msgs[k], fd, channel)
            match = [g for g in group if _want(g[0], g[2], fd, channel) == got]
            assert match, (f"frame {k}", got, [_want(g[0], g[2], fd, channel) for g in group])
            group.remove(match[0])
            out.append(match[0])
        i = j
    return out


def test_candump(exported, raw):
    msgs = read("candump", exported["candump"])
    raw = assert_frames(msgs, raw, channel=IFACE)
    for m, (_b, t, _d) in zip(msgs, raw):
        assert abs(m.timestamp - t / 1e9) <= US
    lines = exported["candump"].read_text().splitlines()
    assert len(lines) == len(raw)
    fd_line = re.compile(r"^\((\d{10}\.\d{6})\) (\w+) ([0-9A-F]{3}|[0-9A-F]{8})##1([0-9A-F]{2})*( [RT])?$")
    classic_line = re.compile(r"^\((\d{10}\.\d{6})\) (\w+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]{2}){0,8}( [RT])?$")
    assert any(d["is_extended"] for _b, _t, d in raw)  # the bench's extended frames: 8 hex digits
    for ln, (bus, t, d) in zip(lines, raw):
        m = (fd_line if d["is_fd"] else classic_line).match(ln)
        assert m, ln
        assert m.group(1) == f"{t / 1e9:f}" and m.group(2) == IFACE[bus]  # 1 us, as candump prints it
        assert int(m.group(3), 16) == d["id"] and len(m.group(3)) == (8 if d["is_extended"] else 3)
        assert ln.split()[2].split("#")[-1].removeprefix("1" if d["is_fd"] else "") == bytes(d["data"]).hex().upper()


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils' log2asc is not installed")
def test_candump_accepted_by_can_utils(exported, raw, tmp_path):
    out = tmp_path / "l2a.asc"
    r = subprocess.run(["log2asc", "-I", str(exported["candump"]), "-O", str(out), *IFACE.values()],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    msgs = read("asc", out)  # log2asc numbers the interfaces in argument order: vcan0 -> 1, vcan1 -> 2, ...
    raw = assert_frames(msgs, raw, channel=CHAN)
    t0 = raw[0][1]
    for m, (_b, t, _d) in zip(msgs, raw):
        assert abs(m.timestamp - (t - t0) / 1e9) <= 2 * US


def test_asc(exported, raw):
    msgs = read("asc", exported["asc"])  # relative to the first frame
    raw = assert_frames(msgs, raw, channel=CHAN)
    t0 = raw[0][1]
    for m, (_b, t, _d) in zip(msgs, raw):
        assert abs(m.timestamp - (t - t0) / 1e9) <= US
    # absolute: the Begin Triggerblock start is only kept to the second here. python-can's
    # ASCWriter writes the milliseconds unpadded (".19" for 19 ms), which its reader takes
    # as 190 ms, so below 100 ms the sub-second part is wrong by design of that library
    first = read("asc", exported["asc"], relative_timestamp=False)[0]
    assert -1.0 <= first.timestamp - t0 / 1e9 <= 1.0
    text = exported["asc"].read_text()
    assert text.startswith("date ") and "Begin Triggerblock" in text and text.rstrip().endswith("End TriggerBlock")


def test_blf(exported, raw):
    msgs = read("blf", exported["blf"])
    raw = assert_frames(msgs, raw, channel=CHAN)
    for m, (_b, t, _d) in zip(msgs, raw):
        assert abs(m.timestamp - t / 1e9) <= US


def test_csv(exported, raw):
    msgs = read("csv", exported["csv"])
    raw = assert_frames(msgs, raw, fd=False)
    for m, (_b, t, _d) in zip(msgs, raw):
        assert m.timestamp == t / 1e9  # repr() of the float: exact
    assert not any(m.is_fd for m in msgs)  # the format has no FD column (see the module docstring)


def test_one_bus(log, raw, tmp_path):
    for bus in ("control", "drive"):
        p = tmp_path / f"{bus}.log"
        mine = [r for r in raw if r[0] == bus]
        assert export_log(log, "candump", p, bus) == len(mine)
        msgs = read("candump", p)
        assert_frames(msgs, mine, channel=IFACE)


def test_cli(log, raw, tmp_path):
    out = tmp_path / "cli.blf"
    r = run_hil("export", str(log), "--format", "blf", "--out", str(out), "--bus", "drive")
    assert r.returncode == 0, r.stderr
    n = sum(1 for b, _, _ in raw if b == "drive")
    assert r.stderr.strip() == f"hil export: {n} frames -> {out}"  # no progress bar: stderr is no TTY
    assert len(read("blf", out)) == n
    r = run_hil("export", str(log), "--format", "trc", "--out", str(tmp_path / "x.trc"))
    assert r.returncode == 2 and all(f in r.stderr for f in FORMATS) and len(r.stderr.strip().splitlines()) == 1


def test_errors(log, tmp_path):
    with pytest.raises(HilError) as ei:
        export_log(log, "mf4", tmp_path / "x")
    assert all(f in str(ei.value) for f in FORMATS) and "\n" not in str(ei.value)
    with pytest.raises(HilError, match="no such file"):
        export_log(tmp_path / "nope.mcap", "csv", tmp_path / "x.csv")
    notmcap = tmp_path / "notes.mcap"
    notmcap.write_text("hello\n")
    with pytest.raises(HilError, match="not an MCAP"):
        export_log(notmcap, "csv", tmp_path / "x.csv")
    with pytest.raises(HilError, match="control, drive"):
        export_log(log, "csv", tmp_path / "x.csv", bus="chassis")


def test_log_cut_short(log, raw, tmp_path):
    """A recorder killed mid-run leaves no summary: export what reads, then say so."""
    cut = tmp_path / "cut.mcap"
    with open(log, "rb") as fh:  # cut inside the last chunk: the ones before it are whole, whatever their sizes
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2
    cut.write_bytes(log.read_bytes()[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2])
    out = tmp_path / "cut.log"
    with pytest.raises(HilError, match="ends early") as ei:
        export_log(cut, "candump", out)
    assert "\n" not in str(ei.value)
    msgs = read("candump", out)
    assert 0 < len(msgs) < len(raw)
    known = {(t // 1000, d["id"], bytes(d["data"])) for _b, t, d in raw}
    stamps = [m.timestamp for m in msgs]
    assert stamps == sorted(stamps)
    assert all((round(m.timestamp * 1e6), m.arbitration_id, bytes(m.data)) in known
               or (round(m.timestamp * 1e6) - 1, m.arbitration_id, bytes(m.data)) in known for m in msgs)


def test_interface_names():
    assert interface_names({"control": {"backend": "udp", "channel": "239.74.163.10"},
                            "drive": {"backend": "udp", "channel": "239.74.163.11"},
                            "drive1": {"backend": "udp", "channel": "239.74.163.12"},
                            "sim": {"backend": "udp", "channel": "239.74.163.9"}}) == IFACE
    # a further bus gets the next vcan the others leave free
    assert interface_names({"control": {"backend": "udp"}, "drive2": {"backend": "udp"},
                            "drive3": {"backend": "socketcan", "channel": "vcan3"}})["drive2"] == "vcan4"
    assert interface_names({"control": {"backend": "socketcan", "channel": "can3"},
                            "drive": {"backend": "socketcan", "channel": "vcan7"}}) == {"control": "can3",
                                                                                         "drive": "vcan7"}
    assert interface_names({}) == {}


def test_export_reports_its_progress(log, raw, tmp_path):
    seen = []
    assert export_log(log, "csv", tmp_path / "p.csv", progress=lambda n, total: seen.append((n, total))) == len(raw)
    assert seen[-1] == (len(raw), len(raw))


def test_progress_is_a_bar_on_a_tty_and_lines_when_piped(monkeypatch):
    import hil.cli as cli

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    fake = Tty()
    monkeypatch.setattr(sys, "stderr", fake)
    with cli._Progress("hil export: x.log", "frames") as progress:
        progress(10, 100)
    assert fake.getvalue()  # rich drew a bar
    monkeypatch.setattr(cli, "PROGRESS_S", 0.0)
    piped = io.StringIO()
    monkeypatch.setattr(sys, "stderr", piped)
    with cli._Progress("hil export: x.log", "frames") as progress:
        progress(25, 100)
        progress(100, 100)  # done: the command's own last line says so
    lines = piped.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil export: x.log: 25/100 frames,") and "ETA" in lines[0]