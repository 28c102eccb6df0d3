"""Every shipped scenario (hil/scenarios/*.yaml) loads by name, and its robot fits it.

Fast unit tests, no bus: the config validates, the URDF loads with Pinocchio with exactly the
configured joints in order, the tool frame exists, and the trajectory stays inside the URDF's
joint limits.
"""

from __future__ import annotations

from importlib import resources

import numpy as np
import pinocchio as pin
import pytest

from hil import config
from hil.config import JointPTP
from hil.kinematics import check_robot

SHIPPED = sorted(p.name[:-5] for p in (resources.files("hil") / "scenarios").iterdir()
                 if p.name.endswith(".yaml"))


def test_scenarios_are_shipped():
    assert SHIPPED == config.scenario_names()
    assert {"paper-fig15", "paper-fig16", "dual-arm12"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_scenario_loads_by_name(name):
    cfg, text = config.load(name)
    assert cfg.name == name, "a scenario's name: is its file name"
    assert cfg.description.strip(), "a shipped scenario says what it shows"
    assert text.strip() and cfg.limits, "a shipped scenario has limits for `hil check`"


@pytest.mark.parametrize("name", SHIPPED)
def test_scenario_urdf_loads_with_the_configured_joints(name):
    cfg, _ = config.load(name)
    model = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))
    assert [model.names[i] for i in range(1, model.njoints)] == [j.name for j in cfg.joints]
    assert model.nq == model.nv == cfg.n_joints
    assert model.existFrame(cfg.robot.tool_frame), cfg.robot.tool_frame
    check_robot(cfg)  # what `hil up` checks before it starts a process


@pytest.mark.parametrize("name", SHIPPED)
def test_scenario_trajectory_within_urdf_limits(name):
    cfg, _ = config.load(name)
    model = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))
    tr = cfg.trajectory
    points = tr.points if isinstance(tr, JointPTP) else [tr.start_q]
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for p in points:
        q = np.array(p)
        assert np.all(q >= lo) and np.all(q <= hi), (p, lo.tolist(), hi.tolist())


def test_dual_arm12_moves_twelve_joints_on_node_ids_0_to_11():
    cfg, _ = config.load("dual-arm12")
    assert cfg.n_joints == 12
    assert sorted(j.node_id for j in cfg.joints) == list(range(12))
    a, b = (np.array(p) for p in cfg.trajectory.points[:2])
    assert np.all(np.abs(b - a) > 0.1), "every joint moves"
    model = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))
    assert all(inertia.mass > 0 for inertia in model.inertias[1:]), "every moving link has mass"
    assert all(np.all(np.linalg.eigvalsh(inertia.inertia) > 0) for inertia in model.inertias[1:])
    # the servo's torque limit covers gravity at the start, with the unknown payload left aside
    g = pin.computeGeneralizedGravity(model, model.createData(), a)
    assert np.all(np.abs(g) < 0.5 * np.array([j.tau_max for j in cfg.joints]))


def test_realtime_250hz_is_fig15_at_4_ms_and_meets_its_limits(tmp_path):
    """The slower realtime scenario is Fig. 15 at T = 4 ms, and its physics hold at that period
    (the encoder PLL stable at its substeps, the DOB loops settled): its own `--check` passes,
    here on the in-process engine, which does not depend on the machine's speed."""
    from tests.conftest import run_hil

    fig15, _ = config.load("paper-fig15")
    cfg, _ = config.load("realtime-250hz")
    assert cfg.period_s == 0.004 and cfg.trajectory == fig15.trajectory and cfg.limits == fig15.limits
    r = run_hil("up", "realtime-250hz", "--engine", "inproc", "--check", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
