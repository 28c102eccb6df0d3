"""The emulator's disturbance inputs, as pure functions of the run's time: the waveforms of
`emulator.disturbances` (per-joint torques) and `emulator.forces` (tool-frame forces). Random
ones draw everything from the run's seed when built, so a run is reproducible."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from hil.config import Waveform

NOISE_LINES = 64  # sines across a noise band


def waveform(wf: Waveform, rng: np.random.Generator) -> Callable[[float], float]:
    """w(t) of `wf` (see `hil.config.Waveform`): 0 outside [start_s, stop_s)."""
    a, t0, t1, w = wf.amplitude, wf.start_s, wf.stop_s, list(wf.w_rad_s)
    if wf.kind == "step":
        def shape(_tau: float) -> float:
            return a
    elif wf.kind == "sine":
        def shape(tau: float) -> float:
            return a * math.sin(w[0] * tau)
    elif wf.kind == "chirp":
        w0, rate = w[0], (w[1] - w[0]) / (t1 - t0)  # instantaneous frequency w0 + rate tau

        def shape(tau: float) -> float:
            return a * math.sin(w0 * tau + 0.5 * rate * tau * tau)
    else:  # a sum of sines: multisine (Schroeder phases), or noise (seeded random phases)
        if wf.kind == "multisine":
            n = len(w)
            lines = np.asarray(w, float)
            phases = -math.pi * np.arange(1, n + 1) * np.arange(n) / n
            amps = np.full(n, a)
        else:
            lines = np.linspace(w[0], w[1], NOISE_LINES)
            phases = rng.uniform(0.0, 2.0 * math.pi, NOISE_LINES)
            amps = np.full(NOISE_LINES, a * math.sqrt(2.0 / NOISE_LINES))  # RMS a

        def shape(tau: float) -> float:
            return float(amps @ np.sin(lines * tau + phases))

    def at(t: float) -> float:
        return shape(t - t0) if t0 <= t < t1 else 0.0
    return at


class Disturbances:
    """Every configured disturbance, summed: `torque(t)` per joint (N m, joint side) and
    `forces(t)`, the tool-frame forces as (vector, frame) pairs."""

    def __init__(self, emulator_cfg, n: int, seed: int):
        rng = np.random.default_rng([seed, 0xD15])  # its own stream: other seeded terms stay as they were
        self.n = n
        self._torques = [(d.joint, waveform(d, rng)) for d in emulator_cfg.disturbances]
        self._forces = [(np.asarray(f.force, float), f.frame, waveform(f, rng)) for f in emulator_cfg.forces]
        self.any_torque, self.any_force = bool(self._torques), bool(self._forces)

    def torque(self, t: float) -> np.ndarray:
        tau = np.zeros(self.n)
        for j, w in self._torques:
            tau[j] += w(t)
        return tau

    def forces(self, t: float) -> list[tuple[np.ndarray, str]]:
        return [(f * s, frame) for f, frame, w in self._forces if (s := w(t)) != 0.0]
