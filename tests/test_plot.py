"""`hil plot`: the figures of a short lockstep run, and how a log that lacks something degrades."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from hil.logfile import load
from hil.errors import HilError
from hil.analysis.pairing import paired
from hil.tools.plot import RunData, _fk, _Skip, nice_unit, plot_log, render
from tests.conftest import up_log

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def log_path(tmp_path_factory) -> Path:
    """One 0.5 s joint-space run (Fig. 15) for the module."""
    return up_log(tmp_path_factory.mktemp("logs"), "paper-fig15", "--lockstep", "--bus", "udp", "--duration", "0.5")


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
    # the only skips, each said in one line: no task-space path in a joint-space run, and no
    # sensitivity without a sine or multisine disturbance
    assert len(skipped) == 2 and "MonitorTask" in skipped[0] and "multisine" in skipped[1]
    assert not any("\n" in s for s in skipped)


# ------------------------------------------------------------------ degraded logs
def test_missing_control_dbc_keeps_the_bus_load(log_path, tmp_path):
    cut = tmp_path / "no-dbc.mcap"
    copy_without_attachment(log_path, cut, "control.dbc")
    paths, skipped = plot_log(cut, tmp_path / "plots")
    assert [p.name.rsplit("-", 1)[1] for p in paths] == ["busload.png"]
    assert png_size(paths[0])[0] > 800
    assert len(skipped) == 5 and all("control.dbc" in s for s in skipped)


def test_no_simtruth_skips_only_the_dob_figure(log, tmp_path):
    rd = RunData.from_log(log)
    truth = rd.dbs["sim"].get_message_by_name("SimTruth_G0").frame_id
    saved = log.buses["sim"].pop(truth)
    try:
        paths, skipped = render(log, tmp_path)
    finally:
        log.buses["sim"][truth] = saved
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


# ------------------------------------------------------------------ plot agrees with inspect
def test_figures_show_inspects_numbers(log_path, log):
    """The arrays the figures draw give the figures `hil inspect` reports on the same log."""
    import numpy as np

    from hil.analysis import _stats_ms, inspect_log
    from hil.tools.plot import bus_load_windows, fig_joints, latencies

    rep = inspect_log(log_path)
    rd = RunData.from_log(log)
    # joint deviation: the lines of the deviation panels, back in rad
    dev = rep["deviation"]["joint"]
    f, _unit = nice_unit(max(d["max"] for d in dev.values()), "rad")
    fig = fig_joints(rd)
    panels = [ax for ax in fig.get_axes() if ax.get_ylabel().startswith("deviation")]
    assert len(panels) == len(rd.joints) == len(dev)
    for ax, name in zip(panels, rd.joints):
        e = np.asarray(ax.get_lines()[0].get_ydata()) / f
        assert np.max(np.abs(e)) == pytest.approx(dev[name]["max"], rel=1e-12)
        assert np.sqrt(np.mean(e ** 2)) == pytest.approx(dev[name]["rms"], rel=1e-9)
        assert abs(e[-1]) == pytest.approx(dev[name]["final"], rel=1e-12)
    # latencies: the histograms' samples
    node, loop = latencies(rd)
    assert _stats_ms(loop) == pytest.approx(rep["timing"]["loop_latency_ms"])
    for j, name in enumerate(rd.joints):
        assert _stats_ms(node[f"servo{j} ({name})"]) == pytest.approx(rep["timing"]["node_latency_ms"][f"servo{j}"])
    assert _stats_ms(node["controller"]) == pytest.approx(rep["timing"]["node_latency_ms"]["controller"])
    # bus load: the stacked windows' peak is inspect's peak in 10 ms windows
    for bus, d in bus_load_windows(rd).items():
        assert float(np.max(d["total"])) == pytest.approx(rep["buses"][bus]["peak_load_pct"], rel=1e-9)


def test_plot_leaves_out_frames_that_fail_their_crc(log):
    """A JointState frame with a flipped byte is in neither inspect's nor plot's series."""
    import numpy as np

    from hil.analysis.deviation import joint_series

    rd = RunData.from_log(log)
    m = rd.dbs["control"].get_message_by_name("JointState_J0")
    fr = log.buses["control"][m.frame_id]
    saved = fr.data.copy()
    n_good = len(joint_series(rd, 0)[0])
    try:
        fr.data[10, 3] ^= 0x40  # Q's top byte: +-1073 rad if anyone used it; the CRC now fails
        bad = RunData.from_log(log)
        k, qc, q, *_ = joint_series(bad, 0)
        assert len(k) == n_good - 1
        assert np.max(np.abs(qc - q)) < 1.0
        assert bad.decoded("control", "JointState_J0")[0].t.shape[0] == len(fr.t) - 1
    finally:
        fr.data[:] = saved


def test_several_logs_are_overlaid_and_labelled_by_what_differs(log_path, tmp_path):
    """Fig. 15's own comparison: the same run with and without the DOB, on one figure."""
    from hil.tools.plot import plot_logs, run_labels

    nodob = up_log(tmp_path / "nodob", "paper-fig15", "--lockstep", "--bus", "udp", "--duration", "0.5", "--no-dob")
    written, skipped = plot_logs([log_path, nodob], tmp_path / "plots")
    assert not skipped, skipped
    assert sorted(p.name for p in written) == ["compare-joints.png", "compare-task.png"]
    for p in written:
        w, h = png_size(p)
        assert w > 1000 and h > 500
    assert run_labels([RunData(load(log_path)), RunData(load(nodob))]) == ["law=dob", "law=pd"]
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "hil.cli", "plot", str(log_path), str(nodob), "--out",
                        str(tmp_path / "cli")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.split() == [str(tmp_path / "cli" / n) for n in
                                                      ("compare-joints.png", "compare-task.png")], r.stderr
