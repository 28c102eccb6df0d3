"""The architecture's rules that a test can hold: the node cores are sans-I/O (no sockets, no
clocks, no processes, no files), the protocol's counters and cadence have one home and agree
with the DBC."""

from __future__ import annotations

import ast
from pathlib import Path

import cantools
import pytest

from dbc import CONTROL_DBC
from hil.bench.roles import ROLES as ROLE_NAMES
from hil.protocol import counters

ROOT = Path(__file__).resolve().parents[1]
SANS_IO = ["hil/servo/core.py", "hil/controller/core.py", "hil/emulator/core.py", "hil/recorder/core.py", *sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "firmware_sim").glob("*.py")), "hil/protocol/counters.py",
    "hil/protocol/codec.py", "hil/protocol/cansimple.py", "hil/logfile/events.py"]
IO_MODULES = {"socket", "time", "os", "subprocess", "threading", "select", "selectors", "signal",
              "multiprocessing", "asyncio", "shutil", "tempfile"}


def imported(path: Path, depth: int = 1) -> set[str]:
    """The modules a file imports, lazily too, cut to their first `depth` names: `can`, or
    `hil.servo` with depth 2."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {".".join(a.name.split(".")[:depth]) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(".".join(node.module.split(".")[:depth]))
    return names


@pytest.mark.parametrize("rel", SANS_IO)
def test_a_core_imports_no_clock_socket_process_or_file_module(rel):
    path = ROOT / rel
    bad = imported(path) & IO_MODULES
    assert not bad, f"{rel} imports {sorted(bad)}: cores take frames and time in, frames and events out"
    calls = [n for n in ast.walk(ast.parse(path.read_text()))
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "open"]
    assert not calls, f"{rel} opens a file"


# Run in a fresh interpreter: an audit hook cannot be removed. Import-system reads (modules a
# core imports on first use) are not the core's I/O and are left out.
_OPENS_NOTHING = """
import sys
from pathlib import Path

from hil import config
from hil.runtime.spec import BenchSpec
from hil.controller.core import ControllerCore
from hil.emulator.core import EmulatorCore
from hil.recorder.core import RecorderCore
from hil.recorder.writer import open_log
from hil.servo.core import ServoCore

cfg, _ = config.load(sys.argv[1])
spec = BenchSpec.build(cfg, {"*": "udp"}, lockstep=True).load()
log = open_log(spec, Path(sys.argv[2]))  # the recorder's runner opens its log
seen, on = [], [True]

def hook(event, args):
    if not on[0]:
        return
    if event == "open" and not str(args[0]).endswith((".py", ".pyc", ".so")) or event.startswith(
            ("socket.", "subprocess.", "os.system", "os.exec", "os.fork", "os.mkdir", "os.remove")):
        seen.append((event, str(args)[:100]))

sys.addaudithook(hook)
cores = [EmulatorCore(spec), ControllerCore(spec), *(ServoCore(spec, j) for j in range(cfg.n_joints))]
for core in cores:
    core.poll(0.0)
recorder = RecorderCore(spec, log)
recorder.on_event("probe", {"node": "test"})
for bus, frame in recorder.poll(0.0):
    log.record(bus, frame)
on[0] = False
recorder.finalize()
print(seen)
"""


@pytest.mark.parametrize("scenario", ["paper-fig15", "dual-arm12"])
def test_a_core_built_from_a_loaded_spec_opens_no_file_and_no_socket(scenario, tmp_path):
    """The cores' sans-I/O at run time (the import rules above hold it for their own code):
    built from a loaded spec (the DBCs and the URDF read, `BenchSpec.load`) and polled, the
    emulator, the controller and every servo open no file and no socket, start no process;
    nor does the recorder's, given the log its runner opened."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _OPENS_NOTHING, scenario, str(tmp_path / "run.mcap")],
                       capture_output=True, text=True, timeout=300, check=False, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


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
    from hil.runtime.contract import Core, Served
    from hil.runtime.spec import BenchSpec
    from hil.servo.core import ServoCore

    cfg, _ = config.load("paper-fig15")
    sp = BenchSpec.build(cfg, {"*": "udp"}, lockstep=True)
    for core in (ServoCore(sp, 0), ControllerCore(sp), EmulatorCore(sp)):
        assert isinstance(core, Core) and isinstance(core, Served), type(core).__name__  # the generic runner's too
        assert set(core.subscriptions) <= set(sp.buses) and all(core.subscriptions.values())
        w = core.wait(0.0)  # it waits only on buses it hears
        assert set(w.on) | {t.bus for t in w.take} <= set(core.subscriptions)


def test_each_kind_of_event_has_its_own_name_and_its_record_is_its_fields():
    from hil.logfile import events as ev

    kinds = [v for v in vars(ev).values() if isinstance(v, type) and issubclass(v, ev.Event) and v is not ev.Event]
    assert len({k.name for k in kinds}) == len(kinds) >= 13
    assert ev.FaultInjected("kill", "servo1", 5).fields() == {"kind": "kill", "target": "servo1", "cycle": 5}
    assert ev.FaultInjected("bus_off", "controller", 5, duration_s=0.1).fields()["duration_s"] == 0.1
    assert list(ev.Done(9, 1, 2, 3, 0).fields()) == ["cycle", "late", "skipped", "slipped", "malformed"]


def _hil_imports(path: Path) -> set[str]:
    """The hil packages a module imports: `hil.servo`, `hil.bench`, ..."""
    return {m for m in imported(path, depth=2) if m.startswith("hil.")}


ROLES = {f"hil.{role}" for role in ROLE_NAMES}  # the role registry's, as packages


@pytest.mark.parametrize("rel", sorted(str(p.relative_to(ROOT)) for p in (ROOT / "hil/runtime").glob("*.py")))
def test_the_node_framework_imports_no_role_and_no_bench(rel):
    bad = _hil_imports(ROOT / rel) & (ROLES | {"hil.bench"})
    assert not bad, f"{rel} imports {sorted(bad)}: hil.runtime is what the roles are built on"


@pytest.mark.parametrize("role", sorted(ROLES))
def test_a_role_does_not_import_the_composition_of_a_bench(role):
    for p in sorted((ROOT / role.replace(".", "/")).glob("*.py")):
        assert "hil.bench" not in _hil_imports(p), f"{p.relative_to(ROOT)} imports hil.bench"


FRAME_USERS = ["hil/servo/core.py", "hil/controller/core.py", "hil/emulator/core.py", "hil/recorder/core.py",
               "hil/runtime/outbox.py", "hil/runtime/contract.py", "hil/runtime/faults.py", "hil/protocol/codec.py",
               "hil/protocol/cansimple.py", "hil/protocol/frame.py", "hil/bench/inproc.py", "hil/bench/wire.py"]


@pytest.mark.parametrize("rel", FRAME_USERS)
def test_python_can_is_the_transports_type_not_the_cores(rel):
    assert "can" not in imported(ROOT / rel), f"{rel} imports python-can: its frames are hil.protocol.frame.Frame"


def test_the_spec_describes_the_buses_and_opens_none():
    """A core gets the run described, not the means to open buses: `BenchSpec` takes only the
    resolved addresses from the transport; the runners open (`hil.transport.bus.open_for`)."""
    path = ROOT / "hil/runtime/spec.py"
    used = {n.attr for n in ast.walk(ast.parse(path.read_text()))
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "busmod"}
    assert used <= {"resolve", "ResolvedBus"}, used
    assert "can" not in imported(path)


def test_the_transport_edge_turns_a_frame_into_a_message_and_back():
    """What a core sends goes out as python-can's Message with the same fields (`to_message`),
    and a Message python-can receives (socketcan, pcan, ...) reaches a core as a Frame with the
    same fields (`from_message`)."""
    import can

    from hil.protocol.frame import Frame
    from hil.transport.bus import from_message, to_message

    for kw in ({"is_fd": True, "bitrate_switch": True}, {"is_extended_id": True}, {"is_remote_frame": True, "dlc": 8}):
        kw = {"is_extended_id": False, **kw}  # python-can's default is an extended id, a Frame's a standard one
        data = b"" if kw.get("is_remote_frame") else b"\x01\x02\x03"
        f = Frame(0x123, bytearray(data), timestamp=1.5, **kw)
        m = can.Message(arbitration_id=0x123, data=data, timestamp=1.5, check=False, **kw)
        assert all(getattr(to_message(f), a) == getattr(m, a) for a in Frame.__slots__), kw
        got = from_message(m)
        assert type(got) is Frame and all(getattr(got, a) == getattr(f, a) for a in Frame.__slots__), kw


RUNNERS = ["hil/runtime/lifecycle.py", "hil/servo/node.py", "hil/controller/node.py", "hil/emulator/node.py"]


@pytest.mark.parametrize("rel", RUNNERS)
def test_a_runner_receives_frames_only_through_the_transport_edge(rel):
    """A runner that feeds a core never calls a bus's own `recv` (python-can's Message): it
    receives through `hil.transport.bus.recv_frame`, or a `BusGroup`'s `recv_frame`."""
    calls = [n for n in ast.walk(ast.parse((ROOT / rel).read_text()))
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "recv"]
    assert not calls, f"{rel}:{calls[0].lineno} calls a bus's recv: use recv_frame"
