"""The robot emulator: the true arm, its motors and its ODrive drives. No I/O here.

`Plant` integrates Pinocchio's forward dynamics (ABA) over each period in substeps with
every disturbance of eq. (1): configuration-dependent inertia with a payload the
controller does not know, rotor inertia through the gear (Pinocchio armature),
Coriolis/centrifugal and gravity terms, viscous and Coulomb friction, torque-constant
error and ripple, an optional contact force, torque saturation, and on the sensing side
encoder quantization with the drive's PLL position/velocity estimate (as ODrive's). The
configured inputs (`hil.emulator.disturbance`): per-joint torque disturbances, tool-frame
force profiles, payload changes at given times, and encoder noise.
Semi-implicit (symplectic) Euler keeps the energy of the frictionless arm bounded.

The ODrive axes' CANSimple behaviour lives in `hil.emulator.axis`. A joint whose axis
is not enabled is held by its brake.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from hil.config import Config
from hil.emulator.disturbance import Disturbances

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Sample:
    """What the plant reports at the start of a period."""

    pos_rev: np.ndarray  # drive estimate, motor side
    vel_rev_s: np.ndarray
    q: np.ndarray  # ground truth, joint side
    q_dot: np.ndarray
    tau_dis: np.ndarray  # true tau_dis of eq. (3)/(4): K_tn i_q - J_n q_ddot


@dataclass
class Plant:
    cfg: Config
    model: pin.Model
    q: np.ndarray
    v: np.ndarray = field(init=False)

    def __post_init__(self):
        self.model = pin.Model(self.model)  # its own copy: the true plant's armature, gravity and payload
        cfg, m = self.cfg, self.model
        js = cfg.joints
        self.n = len(js)
        self._reduced: dict[bytes, tuple] = {}  # `_braked_accel`'s index arrays per set of free joints
        self.gear = np.array([j.gear_ratio for j in js])
        self.dirn = np.array([float(j.direction) for j in js])
        self.J_n = np.array([j.J_n for j in js])
        self.visc = np.array([j.plant.viscous for j in js])
        self.coul = np.array([j.plant.coulomb for j in js])
        self.v_eps = np.array([j.plant.coulomb_vel_eps for j in js])
        self.kt_ratio = np.array([j.plant.kt_ratio for j in js])
        self.ripple = np.array([j.plant.ripple for j in js])
        self.ripple_n = np.array([float(j.plant.ripple_per_rev) for j in js])
        self.cpr = np.array([float(j.plant.encoder_cpr) for j in js])
        rng = np.random.default_rng(cfg.seed)  # every random disturbance derives from the seed
        self.ripple_phase = rng.uniform(0.0, TWO_PI, self.n)
        self.enc_offset = rng.uniform(0.0, 1.0, self.n)  # encoder count phase, in counts
        self.tau_lim_motor = np.array([j.plant.torque_limit_motor or j.tau_max / j.gear_ratio for j in js])
        m.armature = np.array([j.plant.rotor_inertia * j.gear_ratio ** 2 for j in js])
        m.gravity.linear = np.asarray(cfg.emulator.gravity, dtype=float)
        self.tool = m.getFrameId(cfg.robot.tool_frame)
        self._carrier = m.frames[self.tool].parentJoint
        self._bare = m.inertias[self._carrier].copy()  # the tool's link without a payload
        self._set_payload(cfg.emulator.payload.mass, cfg.emulator.payload.com)
        self.payload_changes = list(cfg.emulator.payload_changes)
        self.dist = Disturbances(cfg.emulator, self.n, cfg.seed)
        self.enc_noise = np.array([j.plant.encoder_noise_counts for j in js])
        self._noise_rng = np.random.default_rng([cfg.seed, 0xE1C]) if self.enc_noise.any() else None
        self.data = m.createData()
        self.v = np.zeros(self.n)
        self.a = np.zeros(self.n)
        self.substeps = cfg.emulator.substeps
        self.pll_per_substep = cfg.emulator.pll_steps // self.substeps  # the PLL's steps in each substep
        self.T = cfg.period_s
        self.t = 0.0
        # drive-side encoder PLL (ODrive's estimator): kp = 2 bw, ki = kp^2 / 4, run `pll_steps` times a period
        self.pll_kp = 2.0 * cfg.emulator.pll_bandwidth
        self.pll_ki = 0.25 * self.pll_kp ** 2
        self.rev_per_rad = self.dirn * self.gear / TWO_PI  # joint rad -> motor rev
        self._gain = self.dirn * self.gear * self.kt_ratio
        self._ripple_k = TWO_PI * self.ripple_n * self.rev_per_rad
        self._counts_k = self.rev_per_rad * self.cpr
        self.pll_pos = self.encoder_rev()
        self.pll_vel = np.zeros(self.n)
        self.tau_cmd_joint = np.zeros(self.n)  # nominal K_tn i_q of the last period

    def _set_payload(self, mass: float, com) -> None:
        """The payload carried at the tool frame from now on (0 kg: none)."""
        m = self.model
        m.inertias[self._carrier] = self._bare.copy()
        if mass > 0:
            at = m.frames[self.tool].placement.act(np.asarray(com, dtype=float))
            m.inertias[self._carrier] += pin.Inertia.FromSphere(mass, 1e-3).se3Action(pin.SE3(np.eye(3), at))

    def encoder_rev(self) -> np.ndarray:
        """The quantized motor-side encoder reading, in revolutions."""
        return (np.floor(self.q * self._counts_k + self.enc_offset) - self.enc_offset) / self.cpr

    def sample(self) -> Sample:
        return Sample(self.pll_pos.copy(), self.pll_vel.copy(), self.q.copy(), self.v.copy(),
                      self.tau_cmd_joint - self.J_n * self.a)

    def _torque_base(self, motor_cmd: np.ndarray) -> np.ndarray:
        """Saturated setpoint through the gear and the true torque constant (per period)."""
        tau_m = np.minimum(np.maximum(motor_cmd, -self.tau_lim_motor), self.tau_lim_motor)
        return self._gain * tau_m

    def _external(self) -> np.ndarray:
        """Joint torques of the external inputs at this instant: the torque disturbances, and
        the contact and tool-frame forces through the tool's Jacobian (J^T F)."""
        t = self.t
        tau = self.dist.torque(t) if self.dist.any_torque else np.zeros(self.n)
        c = self.cfg.emulator.contact
        forces = [(np.asarray(c.force), "world")] if c is not None and c.t_on <= t < c.t_off else []
        if self.dist.any_force:
            forces += self.dist.forces(t)
        if forces:
            m, d = self.model, self.data
            J = pin.computeFrameJacobian(m, d, self.q, self.tool, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3, :]
            pin.updateFramePlacement(m, d, self.tool)
            R = d.oMf[self.tool].rotation
            for f, frame in forces:
                tau += J.T @ (R @ f if frame == "tool" else f)
        return tau

    def step(self, motor_cmd: np.ndarray, enabled: np.ndarray) -> None:
        """Apply the drives' torque setpoints over one period. Joints not enabled are braked.

        The per-joint terms are computed on Python floats and only Pinocchio gets arrays: for
        a handful of joints one numpy call costs more than its arithmetic, and this runs in
        the emulator's critical path every period (benchmarks/README.md has the figures)."""
        m, d = self.model, self.data
        dt = self.T / self.substeps
        cmd = np.where(enabled, motor_cmd, 0.0)
        self.tau_cmd_joint = self.dirn * self.gear * cmd  # what the nominal model K_tn i_q would give
        free = np.flatnonzero(enabled)
        braked = len(free) < self.n
        simple_q = m.nq == m.nv  # revolute/prismatic only: q integrates as a vector
        external = self.cfg.emulator.contact is not None or self.dist.any_torque or self.dist.any_force
        noise, no_noise = self._noise_rng, [0.0] * self.n
        joints = list(zip(self._torque_base(cmd).tolist(), self.ripple.tolist(), self._ripple_k.tolist(),
                          self.ripple_phase.tolist(), self.visc.tolist(), self.coul.tolist(),
                          (1.0 / self.v_eps).tolist()))
        enc = list(zip(self._counts_k.tolist(), self.enc_offset.tolist(), self.cpr.tolist()))
        r = self.pll_per_substep
        dt_pll = dt / r
        kp, ki = dt_pll * self.pll_kp, dt_pll * self.pll_ki
        pll_pos, pll_vel = self.pll_pos.tolist(), self.pll_vel.tolist()
        q, v = self.q.tolist(), self.v.tolist()
        for _ in range(self.substeps):
            q_start, q_start_list = self.q, q
            while self.payload_changes and self.payload_changes[0].at_s <= self.t:
                change = self.payload_changes.pop(0)
                self._set_payload(change.mass, change.com)
            # motor torque with ripple, 1 + ripple sin(periods per rev * motor angle + phase)
            # (it follows q, so per substep), less viscous and Coulomb friction
            tau = np.array([base * (1.0 + rip * math.sin(rk * qi + ph)) - (visc * vi + coul * math.tanh(vi * inv))
                            for (base, rip, rk, ph, visc, coul, inv), qi, vi in zip(joints, q, v)])
            if external:
                tau += self._external()
            if not braked:
                a = pin.aba(m, d, self.q, self.v, tau)
            else:  # brakes hold the other joints: solve the reduced system exactly
                a = np.zeros(self.n)
                if len(free):
                    a[free] = self._braked_accel(free, tau)
                self.v[~enabled] = 0.0
                v = self.v.tolist()
            v = [vi + dt * ai for vi, ai in zip(v, a.tolist())]
            self.v = np.array(v)
            if simple_q:
                q = [qi + dt * vi for qi, vi in zip(q, v)]
                self.q = np.array(q)
            else:
                self.q = pin.integrate(m, self.q, self.v * dt)
                q = self.q.tolist()
            self.t += dt
            for step in range(1, r + 1):  # the drive's PLL, r steps a substep; q moves at v over it
                if step == r:
                    q_pll = q
                elif simple_q:
                    h = step * dt_pll
                    q_pll = [qi + h * vi for qi, vi in zip(q_start_list, v)]
                else:
                    q_pll = pin.integrate(m, q_start, self.v * (step * dt_pll)).tolist()
                counts_noise = noise.normal(0.0, self.enc_noise) if noise is not None else no_noise
                for i, ((ck, off, cpr), qi, cn) in enumerate(zip(enc, q_pll, counts_noise)):
                    pll_pos[i] += dt_pll * pll_vel[i]
                    err = (math.floor(qi * ck + off + cn) - off) / cpr - pll_pos[i]  # as encoder_rev(), noisy
                    pll_pos[i] += kp * err
                    pll_vel[i] += ki * err
        self.pll_pos, self.pll_vel = np.array(pll_pos), np.array(pll_vel)
        self.a = a

    def _braked_accel(self, free: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """The free joints' accelerations with the others braked (held at rest):
        M_ff a_f = tau_f - b_f, b the bias torques. Runs each substep while an axis is not
        armed (bring-up, or real drives streaming unarmed), so the index arrays are made once
        per set of free joints: numpy's general helpers (triu, ix_) cost more than the solve."""
        key = free.tobytes()
        idx = self._reduced.get(key)
        if idx is None:
            rows, cols = free[:, None], free[None, :]
            idx = self._reduced[key] = (rows, cols, rows <= cols)  # crba fills the upper triangle
        rows, cols, upper = idx
        m, d = self.model, self.data
        M = pin.crba(m, d, self.q)[rows, cols]
        M = np.where(upper, M, M.T)
        b = pin.nonLinearEffects(m, d, self.q, self.v)
        return np.linalg.solve(M, (tau - b)[free])

    def energy(self) -> float:
        """Kinetic (links and rotors) plus potential energy; for checks."""
        m, d = self.model, self.data
        M = pin.crba(m, d, self.q)
        M = np.triu(M) + np.triu(M, 1).T
        return 0.5 * self.v @ M @ self.v + pin.computePotentialEnergy(m, d, self.q)
