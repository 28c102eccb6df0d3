"""Every shipped fault-<kind> scenario passes its own limits, which encode the response the
bench must give: `hil up fault-<kind> --lockstep --check`, as CI runs it, on the processes
engine (and, for the kinds it can run, on the in-process engine)."""

from __future__ import annotations

import pytest

from hil import config
from tests.conftest import run_hil

pytestmark = pytest.mark.multiprocess

FAULTS = [n for n in config.scenario_names() if n.startswith("fault-")]
KINDS = set(config.Fault.model_fields["kind"].annotation.__args__)  # every kind the schema has


def test_every_fault_kind_has_a_scenario():
    kinds = {f.kind for n in FAULTS for f in config.load(n)[0].faults}
    assert kinds == KINDS


@pytest.mark.parametrize("scenario", FAULTS)
def test_fault_scenario_passes_its_limits(tmp_path, scenario):
    r = run_hil("up", scenario, "--lockstep", "--bus", "udp", "--check", "--out", str(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr
    assert "0 failed" in r.stderr and "Traceback" not in r.stderr

def _kill_cycle(log: str) -> int:
    import json

    from mcap.reader import make_reader

    with open(log, "rb") as fh:
        events = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/hil/events"])]
    (kill,) = [e for e in events if e["event"] == "fault_injected"]
    return kill["cycle"]


def test_a_kill_lands_at_its_cycle_every_time(tmp_path):
    """fault-kill's at_s is on the run's clock: the servo crashes at that cycle of its own, in
    every run however fast the machine, inside the move its description names."""
    cfg = config.load("fault-kill")[0]
    at = cfg.faults[0].start_cycle(cfg.period_s)
    move = cfg.trajectory.dwell_s / cfg.period_s, (cfg.trajectory.dwell_s + cfg.trajectory.move_s) / cfg.period_s
    cycles = []
    for i in range(2):
        r = run_hil("up", "fault-kill", "--lockstep", "--bus", "udp", "--out", str(tmp_path / str(i)), timeout=300)
        assert r.returncode == 0, r.stderr
        cycles.append(_kill_cycle(r.stdout.strip().splitlines()[-1]))
    assert cycles == [at, at] and move[0] < at < move[1], (cycles, at, move)


@pytest.mark.parametrize("scenario", [n for n in FAULTS if all(f.kind != "kill" for f in config.load(n)[0].faults)])
def test_fault_scenario_passes_on_the_in_process_engine(tmp_path, scenario):
    r = run_hil("up", scenario, "--engine", "inproc", "--check", "--out", str(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr
