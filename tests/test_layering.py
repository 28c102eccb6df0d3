"""The architecture's rules that a test can hold: the node cores are sans-I/O (no sockets, no
clocks, no processes, no files), the protocol's counters and cadence have one home and agree
with the DBC."""

from __future__ import annotations

import ast
from pathlib import Path

import cantools
import pytest

from dbc import CONTROL_DBC
from hil.protocol import counters

ROOT = Path(__file__).resolve().parents[1]
SANS_IO = ["hil/servo/core.py", "hil/controller/core.py", "hil/emulator/core.py", *sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "firmware_sim").glob("*.py")), "hil/protocol/counters.py",
    "hil/protocol/codec.py", "hil/protocol/cansimple.py"]
IO_MODULES = {"socket", "time", "os", "subprocess", "threading", "select", "selectors", "signal",
              "multiprocessing", "asyncio", "shutil", "tempfile"}


def imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("rel", SANS_IO)
def test_a_core_imports_no_clock_socket_process_or_file_module(rel):
    path = ROOT / rel
    bad = imported(path) & IO_MODULES
    assert not bad, f"{rel} imports {sorted(bad)}: cores take frames and time in, frames and events out"
    calls = [n for n in ast.walk(ast.parse(path.read_text()))
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "open"]
    assert not calls, f"{rel} opens a file"


def test_counter_arithmetic():
    assert counters.counter(257) == 1 and counters.ahead(2, 255) == 3
    assert counters.behind(254, 1) and counters.behind(0, 127) and not counters.behind(0, 128)
    assert not counters.behind(5, 5) and not counters.behind(6, 5)


def test_the_status_cadence_is_the_dbcs():
    db = cantools.database.load_file(str(CONTROL_DBC), strict=False)
    cycle_ms = db.get_message_by_name("NodeStatus").cycle_time
    assert cycle_ms == counters.STATUS_PERIOD_S * 1e3 == counters.STATUS_EVERY_CYCLES * 1  # at the 1 ms period


def test_every_core_keeps_the_core_contract():
    from hil import config
    from hil.controller.core import ControllerCore
    from hil.emulator.core import EmulatorCore
    from hil.runtime.contract import Core
    from hil.runtime.spec import BenchSpec
    from hil.servo.core import ServoCore

    cfg, _ = config.load("paper-fig15")
    sp = BenchSpec.build(cfg, {"*": "udp"}, lockstep=True)
    for core in (ServoCore(sp, 0), ControllerCore(sp), EmulatorCore(sp)):
        assert isinstance(core, Core), type(core).__name__
        assert set(core.subscriptions) <= set(sp.buses) and all(core.subscriptions.values())
