"""A stock ODrive client (ODrive's DBC and cantools only, `tests/odrive_client.py`) against a
stand-alone `hil node emulator --free-run`, over the udp backend in a private network
namespace: the emulated drives pass for ODrives. Also: a stand-alone emulator ends at the end
of its `--duration`."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil import config
from hil.runtime.spec import BenchSpec
from tests.conftest import WAIT_READY_SH, netns_prefix
from tests.odrive_client import check

pytestmark = [pytest.mark.multiprocess,
              pytest.mark.skipif(not netns_prefix(), reason="needs unshare -n: the drive and its client "
                                 "must share a private network namespace")]

# the scenario as it ships: a free-running emulator at 1 kHz
SCENARIO = "extends: paper-fig15\n"
CFG, _ = config.load("paper-fig15")
DRIVE = BenchSpec.build(CFG, {"*": "udp"}).buses["drive"]  # its group and port
CLIENT = Path(__file__).with_name("odrive_client.py")

SCRIPT = textwrap.dedent("""
    set -u
    {py} -m hil.cli node emulator {out}/odrive.yaml --bus drive=udp:{group}:{port} --free-run > {out}/emu.out 2>&1 &
    EMU=$!
    trap 'kill $EMU 2>/dev/null; wait $EMU 2>/dev/null' EXIT
    wait_ready {out}/emu.out $EMU
    {py} {client} hil_udp {group} {port} > {out}/client.json 2> {out}/client.err; echo "client=$?" > {out}/rc
    kill -INT $EMU; wait $EMU; echo "emu=$?" >> {out}/rc
    timeout 20 {py} -m hil.cli node emulator paper-fig15 --bus udp --free-run --duration 1 > {out}/emu2.out 2>&1
    echo "bounded=$?" >> {out}/rc
""")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("odrive")
    (out / "odrive.yaml").write_text(SCENARIO)
    script = WAIT_READY_SH + "\n" + SCRIPT.format(py=sys.executable, out=out, client=CLIENT, group=DRIVE.channel, port=DRIVE.port)
    subprocess.run([*netns_prefix(), "bash", "-c", script], capture_output=True, text=True, timeout=120,
                   start_new_session=True)
    rc = dict(line.split("=") for line in (out / "rc").read_text().split())
    return out, {k: int(v) for k, v in rc.items()}


def test_a_dbc_client_arms_drives_and_reads_an_emulated_axis(run):
    out, rc = run
    assert rc["client"] == 0, (out / "client.err").read_text()
    check(json.loads((out / "client.json").read_text()), config.load(str(out / "odrive.yaml"))[0])


def test_stand_alone_emulator_runs_until_ctrl_c_or_its_duration(run):
    _, rc = run
    assert rc["emu"] == 0  # Ctrl-C: a clean stop
    assert rc["bounded"] == 0  # --duration 1: it ends by itself (timeout would give 124)
