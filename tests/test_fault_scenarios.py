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


@pytest.mark.parametrize("scenario", [n for n in FAULTS if all(f.kind != "kill" for f in config.load(n)[0].faults)])
def test_fault_scenario_passes_on_the_in_process_engine(tmp_path, scenario):
    r = run_hil("up", scenario, "--engine", "inproc", "--check", "--out", str(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr
