"""The swap to external drives: `hil up --no-emulator` against a separately started emulator,
on the udp backend, all in one private network namespace."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil import config
from hil.analysis import load as load_log
from tests.conftest import WAIT_READY_SH, netns_prefix

pytestmark = [pytest.mark.multiprocess,
              pytest.mark.skipif(not netns_prefix(), reason="needs unshare -n: the drives and the bench "
                                 "must share a private network namespace")]

SCRIPT = textwrap.dedent("""
    set -u
    py={py}
    $py -m hil.cli node emulator paper-fig15 --bus udp --duration 20 --free-run > {out}/emu.out 2>&1 &
    EMU=$!
    trap 'kill $EMU 2>/dev/null; wait $EMU 2>/dev/null' EXIT
    wait_ready {out}/emu.out $EMU
    $py -m hil.cli up paper-fig15 --bus udp --no-emulator --enable-torque --duration 1 --out {out}/armed \
        > {out}/armed.out 2> {out}/armed.err; echo "armed=$?" >> {out}/rc
    $py -m hil.cli up paper-fig15 --bus udp --no-emulator --duration 0.5 --out {out}/dry \
        > {out}/dry.out 2> {out}/dry.err; echo "dry=$?" >> {out}/rc
    kill $EMU; wait $EMU 2>/dev/null
    $py -m hil.cli up paper-fig15 --bus udp --no-emulator --enable-torque --duration 0.5 --out {out}/missing \
        > {out}/missing.out 2> {out}/missing.err; echo "missing=$?" >> {out}/rc
    # the drives on drive, the elbow's drive1 wired elsewhere (another udp port)
    $py -m hil.cli node emulator paper-fig15 --bus udp --bus drive1=udp::43199 --duration 20 --free-run \
        > {out}/emu2.out 2>&1 &
    EMU=$!
    wait_ready {out}/emu2.out $EMU
    $py -m hil.cli up paper-fig15 --bus udp --no-emulator --enable-torque --duration 0.5 --out {out}/one_bus \
        > {out}/one_bus.out 2> {out}/one_bus.err; echo "one_bus=$?" >> {out}/rc
""")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("noemu")
    script = WAIT_READY_SH + "\n" + SCRIPT.format(py=sys.executable, out=out)
    r = subprocess.run([*netns_prefix(), "bash", "-c", script], capture_output=True, text=True, timeout=240,
                       start_new_session=True)
    rc = dict(line.split("=") for line in (out / "rc").read_text().split())
    return out, {k: int(v) for k, v in rc.items()}, r


def _drive_frames(out: Path, name: str) -> dict[int, list[bytes]]:
    path = (out / f"{name}.out").read_text().strip().splitlines()[-1]
    log = load_log(Path(path))
    return {fid: [bytes(row) for row in fr.data] for bus, by_id in log.buses.items() if bus.startswith("drive")
            for fid, fr in by_id.items()}


def test_armed_run_against_external_drives_is_clean(runs):
    out, rc, _ = runs
    assert rc["armed"] == 0, (out / "armed.err").read_text()
    frames = _drive_frames(out, "armed")
    torque = [d for fid, rows in frames.items() if fid & 0x1F == 0x0E for d in rows]
    # one torque per axis and servo step; in realtime a servo acts only on the freshest
    # sample, so on a loaded machine it steps on fewer than the 1000 samples
    assert len(torque) >= 3 * 300
    assert sum(1 for d in torque if any(d[:4])) >= 3 * 300  # Input_Torque, the first 4 bytes, not 0
    assert any(fid & 0x1F == 0x07 for fid in frames)  # Set_Axis_State: bring-up and idle at stop


def test_without_enable_torque_no_torque_is_sent(runs):
    out, rc, _ = runs
    assert rc["dry"] == 0, (out / "dry.err").read_text()
    assert "torque disabled" in (out / "dry.err").read_text()
    frames = _drive_frames(out, "dry")
    assert not [fid for fid in frames if fid & 0x1F == 0x0E]  # no Set_Input_Torque at all
    states = [int.from_bytes(d, "little") for fid, rows in frames.items() if fid & 0x1F == 0x07 for d in rows]
    assert 8 not in states  # never asked for CLOSED_LOOP_CONTROL
    assert sum(len(rows) for fid, rows in frames.items() if fid & 0x1F == 0x09) > 3 * 400  # drives streamed


def test_missing_drives_are_named(runs):
    out, rc, _ = runs
    err = (out / "missing.err").read_text()
    assert rc["missing"] != 0
    assert "no heartbeat from drive node ids [0, 1] on drive=udp:" in err and "; [2] on drive1=udp:" in err
    assert "Traceback" not in err


def test_a_drive_bus_without_its_drives_is_named_with_them(runs):
    """Two drive buses, the drives heard on one: the error names the other bus and its drive."""
    out, rc, _ = runs
    err = (out / "one_bus.err").read_text()
    drive1 = config.load("paper-fig15")[0].buses.drive1.udp_port
    assert rc["one_bus"] != 0 and "Traceback" not in err
    assert f"no heartbeat from drive node ids [2] on drive1=udp:239.74.163.12:{drive1} " in err, err
    assert "(seen: [0, 1])" in err, err
