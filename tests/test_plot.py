"""`hil plot`: the figures of a short lockstep run, and how a log that lacks something degrades."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from hil.analysis import load
from hil.errors import HilError
from hil.analysis import paired
from hil.tools.plot import RunData, _fk, _Skip, nice_unit, plot_log, render
from tests.conftest import run_hil

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def log_path(tmp_path_factory) -> Path:
    """One 0.5 s joint-space run (Fig. 15) for the module."""
    out = tmp_path_factory.mktemp("logs")
    r = run_hil("up", "paper-fig15", "--lockstep", "--bus", "udp", "--duration", "0.5", "--out", str(out))
    assert r.returncode == 0, r.stderr
    return Path(r.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def log(log_path):
    return load(log_path)


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_MAGIC and head[12:16] == b"IHDR", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


def copy_without_attachment(src: Path, dst: Path, drop: str) -> None:
    """The same MCAP (schemas, channels, messages, metadata), minus one attachment."""
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        reader = make_reader(fi)
        w = Writer(fo)
        w.start(profile="", library="tests")
        schemas, channels = {}, {}
        for sch, ch, msg in reader.iter_messages(log_time_order=False):
            if sch is not None and sch.id not in schemas:
                schemas[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
            if ch.id not in channels:
                channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                     schemas.get(ch.schema_id, 0), ch.metadata)
            w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for a in reader.iter_attachments():
            if a.name != drop:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()


# ------------------------------------------------------------------ full log
def test_all_figures_of_a_joint_space_run(log_path, tmp_path):
    paths, skipped = plot_log(log_path, tmp_path / "plots")
    names = {p.name.rsplit("-", 1)[1] for p in paths}
    assert names == {"joints.png", "dob.png", "latency.png", "busload.png"}
    for p in paths:
        assert p.parent == tmp_path / "plots" and p.stat().st_size > 20_000
        w, h = png_size(p)
        assert 800 <= w <= 4000 and 400 <= h <= 3000, (p.name, w, h)
    # the only skip: no task-space path in a joint-space run, said in one line
    assert len(skipped) == 1 and "MonitorTask" in skipped[0] and "\n" not in skipped[0]


# ------------------------------------------------------------------ degraded logs
def test_missing_control_dbc_keeps_the_bus_load(log_path, tmp_path):
    cut = tmp_path / "no-dbc.mcap"
    copy_without_attachment(log_path, cut, "control.dbc")
    paths, skipped = plot_log(cut, tmp_path / "plots")
    assert [p.name.rsplit("-", 1)[1] for p in paths] == ["busload.png"]
    assert png_size(paths[0])[0] > 800
    assert len(skipped) == 4 and all("control.dbc" in s for s in skipped)


def test_no_simtruth_skips_only_the_dob_figure(log, tmp_path):
    rd = RunData.from_log(log)
    truth = rd.dbs["control"].get_message_by_name("SimTruth_G0").frame_id
    saved = log.buses["control"].pop(truth)
    try:
        paths, skipped = render(log, tmp_path)
    finally:
        log.buses["control"][truth] = saved
    assert not any(p.name.endswith("-dob.png") for p in paths)
    assert any(p.name.endswith("-joints.png") for p in paths)
    assert any("SimTruth" in s and "ground truth" in s for s in skipped)


def test_forward_kinematics_needs_the_urdf(log):
    _, model, _, _, tool, note = _fk(RunData.from_log(log), "task")
    assert tool == "tool0" and model.nq == 3 and note == ""
    urdf = log.attachments.pop("robot.urdf")
    try:
        with pytest.raises(_Skip, match="no robot.urdf attachment"):
            _fk(RunData.from_log(log), "task")
    finally:
        log.attachments["robot.urdf"] = urdf


# ------------------------------------------------------------------ not a log
def test_missing_file(tmp_path):
    with pytest.raises(HilError, match="no such file"):
        plot_log(tmp_path / "nope.mcap", tmp_path)


def test_not_an_mcap(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file\n" * 10)
    with pytest.raises(HilError) as ei:
        plot_log(bad, tmp_path / "plots")
    assert "\n" not in str(ei.value)


def test_foreign_mcap(tmp_path):
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("/chatter", "json", 0)
        w.add_message(ch, 1, b'{"hello": 1}', 1)
        w.finish()
    with pytest.raises(HilError, match="not a bench log"):
        plot_log(path, tmp_path / "plots")


# ------------------------------------------------------------------ helpers
def test_nice_unit():
    assert nice_unit(2.5e-4, "rad") == (1e6, "µrad")
    assert nice_unit(3.3e-3, "rad") == (1e3, "mrad")
    assert nice_unit(0.9, "m")[1] == "mm" and nice_unit(1.2, "m") == (1.0, "m")
    assert nice_unit(0.0128, "m/s") == (1e3, "mm/s")


def test_paired_counters_wrap_and_gaps():
    import numpy as np

    a = np.arange(600) % 256  # wraps twice
    b = np.delete(a, [3, 300])  # two frames lost
    k, (ia, ib) = paired(a, b)
    assert len(k) == 598 and k[0] == 0 and k[-1] == 599
    assert (a[ia] == b[ib]).all() and 3 not in k and 300 not in k
