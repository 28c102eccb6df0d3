"""The disturbance sensitivity of eq. (17): the sampled loop's theory in its limits, the line
fit, and the measurement on both engines (`hil up paper-eq17 --check`, whose limits hold the
measured gain within 1 dB of the discrete theory up to 100 rad/s and 3 dB above)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil.analysis.sensitivity import discrete_response, eq17_response, line_amplitudes
from tests.conftest import inspect_json, run_hil, up_log

J, G, K1, K2 = 1.5, 700.0, 90.0, 2000.0


def db(x) -> float:
    return 20 * math.log10(abs(x))


@pytest.mark.parametrize("dob", [True, False])
def test_the_sampled_loop_tends_to_eq17_as_the_period_shrinks(dob):
    """The sampled loop's departure from eq. (17) is its hold and delay: it shrinks with T, ten
    times for a ten times shorter period (the PLL kept as fast relative to T as the bench's)."""
    def gap(w: float, T: float) -> complex:
        return discrete_response(w, J, G, K1, K2, T, 4, 0.5 / (T / 4), dob) / \
            eq17_response(np.array([w]), J, G, K1, K2, dob)[0]
    for w in (1.0, 10.0, 100.0, 300.0):
        coarse, fine = abs(gap(w, 1e-5) - 1), abs(gap(w, 1e-6) - 1)
        assert fine < 1e-3, w
        assert coarse == pytest.approx(10 * fine, rel=0.15) or coarse < 1e-5, (w, coarse, fine)


def test_the_bench_loop_sits_above_eq17_by_its_hold_and_delay():
    """At T = 1 ms the hold and the one-period delay cost stiffness: a few dB above eq. (17) at
    low frequencies, as a simulation of the loop outside the bench found (2.8 dB at 1-10 rad/s);
    the DOB still rejects a low-frequency disturbance by its (1 - G) slope, 20 dB a decade."""
    lo = [db(discrete_response(w, J, G, K1, K2, 1e-3, 4, 2000.0)) - db(eq17_response(np.array([w]), J, G, K1, K2)[0])
          for w in (1.0, 3.0, 10.0)]
    assert all(2.5 < d < 3.2 for d in lo), lo
    slope = db(discrete_response(10.0, J, G, K1, K2, 1e-3, 4, 2000.0)) - \
        db(discrete_response(1.0, J, G, K1, K2, 1e-3, 4, 2000.0))
    assert slope == pytest.approx(20.0, abs=0.5)
    # without the DOB the joint is a PD loop: flat, J K2 at low frequencies
    pd = discrete_response(1.0, J, G, K1, K2, 1e-3, 4, 2000.0, dob=False)
    assert db(pd) == pytest.approx(db(1 / (J * K2)), abs=0.3)


def test_line_amplitudes_recover_each_line():
    t = np.arange(0, 6.5, 1e-3)
    w = np.array([1.3, 7.0, 250.0])
    amp = np.array([2.0, 0.5j, -1 + 1j])
    x = sum((a * np.exp(1j * wi * t)).real for a, wi in zip(amp, w)) + 0.3
    np.testing.assert_allclose(line_amplitudes(t, x, w), amp, atol=1e-9)


def _check(r, name: str) -> dict:
    assert r.returncode == 0, r.stdout + r.stderr
    rep = inspect_json(r.stdout.strip().splitlines()[-1])
    rows = rep["sensitivity"]
    assert set(rows) == {"base_yaw", "shoulder", "elbow"}
    for joint, lines in rows.items():
        assert len(lines) == 13 and lines[0]["w_rad_s"] < 3 and lines[-1]["w_rad_s"] > 290, (name, joint)
        for x in lines:
            assert set(x) == {"w_rad_s", "measured_db", "theory_discrete_db", "theory_eq17_db", "error_db"}
            assert x["error_db"] == pytest.approx(x["measured_db"] - x["theory_discrete_db"])
            assert x["theory_discrete_db"] > x["theory_eq17_db"]  # the sampled loop is softer
    return rep


@pytest.mark.multiprocess
def test_paper_eq17_on_the_processes_engine(tmp_path):
    r = run_hil("up", "paper-eq17", "--lockstep", "--bus", "udp", "--check", "--out", str(tmp_path), timeout=600)
    _check(r, "processes")


def test_paper_eq17_on_the_in_process_engine(tmp_path):
    r = run_hil("up", "paper-eq17", "--engine", "inproc", "--check", "--out", str(tmp_path), timeout=600)
    rep = _check(r, "inproc")
    assert json.dumps(rep["sensitivity_fit"])  # the limits' figures are there
    assert rep["timing"]["basis"] == "virtual"
    # with a disturbance from outside the loop, the DOB lags it by G's 1/g (1.43 ms), the
    # discrete G's a little less
    for name, d in rep["dob"].items():
        assert d["lag_ms"] == pytest.approx(d["expected_lag_ms"], rel=0.2), (name, d)
    from hil.tools.plot import plot_log

    written, _skipped = plot_log(Path(rep["log"]), tmp_path / "plots")
    assert any(p.name.endswith("-sensitivity.png") and p.stat().st_size > 50_000 for p in written)


def test_a_run_without_sine_excitation_has_no_sensitivity(tmp_path):
    rep = inspect_json(str(up_log(tmp_path, "paper-fig15", "--engine", "inproc", "--duration", "0.3")))
    assert "sensitivity" not in rep and "sensitivity_fit" not in rep
