"""The emulator's disturbance inputs (hil/emulator/disturbance.py, the plant's use of them):
waveforms against their formulas and spectra, torques and forces against Pinocchio's own
dynamics, payload changes against the mass matrix, encoder noise against its std dev."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from hil import config
from hil.config import ForceProfile, PayloadChange, TorqueDisturbance, Waveform
from hil.emulator.disturbance import waveform
from hil.errors import ConfigError
from tests.test_emulator import ideal_cfg, make_plant

T = 1e-3


def wf(**kw):
    return waveform(Waveform(**kw), np.random.default_rng(0))


def test_step_and_sine_follow_their_formulas_inside_their_window():
    step = wf(kind="step", amplitude=2.5, start_s=0.1, stop_s=0.2)
    assert [step(t) for t in (0.0999, 0.1, 0.15, 0.2)] == [0.0, 2.5, 2.5, 0.0]
    sine = wf(kind="sine", amplitude=3.0, w_rad_s=[40.0], start_s=0.5)
    for t in (0.5, 0.51, 0.7, 3.0):
        assert sine(t) == pytest.approx(3.0 * math.sin(40.0 * (t - 0.5)))
    assert sine(0.49) == 0.0


def test_multisine_has_each_line_at_its_amplitude():
    w = [10.0, 30.0, 100.0]
    f = wf(kind="multisine", amplitude=0.5, w_rad_s=w)
    t = np.arange(0, 2 * math.pi, T)  # one common period of the three lines (all multiples of 10 rad/s)
    x = np.array([f(ti) for ti in t])
    spec = np.abs(np.fft.rfft(x)) * 2 / len(x)
    bins = np.fft.rfftfreq(len(x), T) * 2 * math.pi
    for wi in w:
        assert spec[np.argmin(abs(bins - wi))] == pytest.approx(0.5, rel=0.02)
    assert np.sqrt(np.mean(x ** 2)) == pytest.approx(0.5 * math.sqrt(1.5), rel=0.02)
    assert np.max(np.abs(x)) < 1.5  # Schroeder phases: well under the 3 x 0.5 the lines could add to


def test_chirp_sweeps_its_instantaneous_frequency():
    f = wf(kind="chirp", amplitude=1.0, w_rad_s=[10.0, 110.0], start_s=1.0, stop_s=3.0)
    t = np.arange(1.0, 3.0, 1e-4)
    x = np.array([f(ti) for ti in t])
    crossings = t[1:][np.diff(np.signbit(x)) != 0]
    w_inst = math.pi / np.diff(crossings)  # half a period between crossings
    mid = (crossings[1:] + crossings[:-1]) / 2
    np.testing.assert_allclose(w_inst, 10.0 + 50.0 * (mid - 1.0), rtol=0.02)
    assert f(3.0) == 0.0 and f(0.99) == 0.0


def test_noise_is_band_limited_seeded_and_of_its_rms():
    cfg = Waveform(kind="noise", amplitude=2.0, w_rad_s=[50.0, 200.0])
    a = waveform(cfg, np.random.default_rng(1))
    b = waveform(cfg, np.random.default_rng(1))
    c = waveform(cfg, np.random.default_rng(2))
    t = np.arange(0, 20.0, T)
    x = np.array([a(ti) for ti in t])
    assert np.array_equal(x, [b(ti) for ti in t])
    assert not np.allclose(x[:100], [c(ti) for ti in t[:100]])
    assert np.sqrt(np.mean(x ** 2)) == pytest.approx(2.0, rel=0.05)
    p = np.abs(np.fft.rfft(x)) ** 2
    w = np.fft.rfftfreq(len(x), T) * 2 * math.pi
    inside = (w >= 45) & (w <= 205)
    assert p[inside].sum() / p.sum() > 0.99


@pytest.mark.parametrize("bad,needle", [
    ({"kind": "sine", "amplitude": 1.0}, "disturbances[0]: expected 1 frequencies in w_rad_s for a sine"),
    ({"kind": "chirp", "amplitude": 1.0, "w_rad_s": [1.0, 2.0]}, "disturbances[0]: expected a finite stop_s"),
    ({"kind": "noise", "amplitude": 1.0, "w_rad_s": [5.0, 2.0], "stop_s": 2.0}, "w_lo < w_hi"),
    ({"kind": "step", "amplitude": 1.0, "start_s": 2.0, "stop_s": 1.0}, "expected stop_s after start_s"),
    ({"kind": "step", "amplitude": 1.0, "joint": "wrist"}, "disturbances[0].joint: expected a joint index"),
])
def test_bad_disturbances_are_one_clear_error(bad, needle):
    d = config.load("paper-fig15")[0].model_dump(mode="json")
    d["emulator"]["disturbances"] = [{"joint": 0, **bad}]
    with pytest.raises(ConfigError) as e:
        config.from_dict(d, "x.yaml")
    assert needle in str(e.value) and "emulator.disturbances" in str(e.value), str(e.value)


def _free_plant(**emulator):
    """The ideal arm, no gravity, every axis enabled, with the given emulator inputs."""
    cfg = ideal_cfg()
    cfg.emulator.gravity = [0.0, 0.0, 0.0]
    for k, v in emulator.items():
        setattr(cfg.emulator, k, v)
    return make_plant(cfg, [0.3, -0.2, 0.9])


def test_a_torque_disturbance_accelerates_the_arm_as_pinocchio_says():
    tau_d = np.array([0.0, 4.0, 0.0])
    p = _free_plant(disturbances=[TorqueDisturbance(kind="step", amplitude=4.0, joint=1)])
    ref = _free_plant()
    q0 = p.q.copy()
    a_ref = pin.aba(ref.model, ref.model.createData(), q0, np.zeros(3), tau_d)
    p.step(np.zeros(3), np.ones(3, bool))
    ref.step(np.zeros(3), np.ones(3, bool))
    np.testing.assert_allclose(p.a, a_ref, rtol=0.02)  # the last substep's, a few ms into the motion
    assert np.allclose(ref.a, 0.0)
    # the truth the recorder logs (eq. 3: K_tn i_q - J_n q_ddot, no command) carries it
    assert p.sample().tau_dis[1] == pytest.approx(-p.J_n[1] * p.a[1])


def test_a_tool_frame_force_turns_with_the_tool():
    f = [0.0, 0.0, 10.0]
    world = _free_plant(forces=[ForceProfile(kind="step", force=f, frame="world")])
    tool = _free_plant(forces=[ForceProfile(kind="step", force=f, frame="tool")])
    m, d = world.model, world.model.createData()
    J = pin.computeFrameJacobian(m, d, world.q, world.tool, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3, :]
    pin.updateFramePlacement(m, d, world.tool)
    R = d.oMf[world.tool].rotation
    np.testing.assert_allclose(world._external(), J.T @ np.array(f), atol=1e-9)
    np.testing.assert_allclose(tool._external(), J.T @ R @ np.array(f), atol=1e-9)
    assert not np.allclose(R, np.eye(3))  # the pose makes the two differ


def test_a_payload_change_changes_the_mass_matrix_at_its_time():
    p = _free_plant(payload_changes=[PayloadChange(at_s=0.005, mass=2.0, com=[0.05, 0, 0])])
    empty = _free_plant()
    M = lambda plant: pin.crba(plant.model, plant.model.createData(), plant.q)  # noqa: E731
    for _ in range(4):
        p.step(np.zeros(3), np.ones(3, bool))
    assert np.allclose(M(p), M(empty))
    p.step(np.zeros(3), np.ones(3, bool))
    p.step(np.zeros(3), np.ones(3, bool))
    assert p.model.inertias[p._carrier].mass == pytest.approx(empty.model.inertias[p._carrier].mass + 2.0)
    assert not np.allclose(M(p), M(empty))


def test_encoder_noise_jitters_the_estimate_by_its_std_dev_and_is_seeded():
    def run(noise, seed=0):
        cfg = ideal_cfg()
        cfg.seed = seed
        for j in cfg.joints:
            j.plant.encoder_noise_counts = noise
        p = make_plant(cfg)
        out = []
        for _ in range(400):
            p.step(np.zeros(3), np.zeros(3, bool))  # braked: the true angle stands still
            out.append(p.sample().pos_rev)
        return np.array(out[100:])
    quiet, noisy = run(0.0), run(20.0)
    assert np.ptp(quiet, axis=0).max() <= 1 / 16384 + 1e-12  # quantization alone
    # in counts: the drive's PLL at its defaults (kp dt = 2 bandwidth dt / substeps = 1) takes
    # each reading whole, so the estimate jitters by the reading's own noise
    sd = noisy.std(axis=0) * 16384
    np.testing.assert_allclose(sd, 20.0, rtol=0.2)
    assert np.array_equal(noisy, run(20.0)) and not np.array_equal(noisy, run(20.0, seed=1))
