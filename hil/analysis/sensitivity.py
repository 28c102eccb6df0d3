"""The disturbance sensitivity of eq. (17), measured and against theory.

Eq. (17): q_cmd - q = (s^2 + K1 s + K2)^-1 J_n^-1 (1 - G(s)) tau_dis, G = g / (s + g). It holds
for any tau_dis, since tau_dis is *defined* by eq. (3) as K_tn i_q - J_n q_ddot: the joint is a
double integrator J_n driven by K_tn i_q - tau_dis, whatever the arm does.

The bench is a sampled loop, and parts from eq. (17) where the paper's continuous analysis
does not see it (`discrete_response`, derived from the loop as built, not from its code):

- the drive holds K_tn i_q over each period (ZOH into J_n s^2), while tau_dis acts continuously;
- the encoder is read every substep by the drive's PLL (ODrive's: kp = 2 bw, ki = bw^2, at
  T / pll_steps), whose position and velocity at the sample are q and q_dot of JointState(k);
- the DOB as discretized (ZOH on the current path, FOH on the velocity path, pole exp(-gT));
- the servo applies AccRef(k-1) at sample k (the controller answers JointState(k) with
  AccRef(k), which the servo takes at k+1): one period of delay in the position loop.

The hold and the delay add about half a period and a period of lag to a loop whose
bandwidth (K1 = 90 1/s) is not far below 1/T, so the discrete loop sits above eq. (17) by a
few dB at low frequencies. `hil inspect` reports both, per excited frequency, and the
measured gain: from SimTruth's true tau_dis to q_cmd - q at the excited frequencies (a
least-squares fit of each line over the window after the excitation has settled).
"""

from __future__ import annotations

import math

import numpy as np

SETTLE_S = 0.5  # after the excitation starts, before the window: the loop's transients (poles at 40, 50, g)


def eq17_response(w: np.ndarray, J_n: float, g: float, K1: float, K2: float, dob: bool = True) -> np.ndarray:
    """(q_cmd - q) / tau_dis of eq. (17) at w (rad/s); without the DOB, G = 0."""
    s = 1j * np.asarray(w, float)
    one_minus_g = s / (s + g) if dob else 1.0
    return one_minus_g / (J_n * (s * s + K1 * s + K2))


def discrete_response(w: float, J_n: float, g: float, K1: float, K2: float, T: float, pll_steps: int,
                      pll_bw: float, dob: bool = True) -> complex:
    """(q_cmd - q) / tau_dis of the sampled loop at w, in steady state (see the module docstring).

    Phasors at the samples (x_k = X z^k, z = e^{jwT}); tau_dis(t) = e^{jwt}. Unknowns: the plant's
    sampled position Q and velocity V under the held input U = K_tn i_q, the DOB's filter output
    Y, the PLL's position P and velocity Vm at the sample (JointState's q, q_dot).
    - plant, ZOH part: (z - 1) V = T U / J, (z - 1) Q = T V + T^2 U / (2 J); the continuous part
      of tau_dis adds Qt e^{jw t} with Qt = -1 / (J (jw)^2); within the period at t_k + theta T the
      position is Q + theta T V + (theta T)^2 U / (2 J) + Qt e^{jw theta T};
    - PLL, per substep n: pos' = pos + dt vel, err = x_n - pos', pos = pos' + kp err, vel += ki err
      (kp = 2 bw dt, ki = bw^2 dt), reading x at the end of each substep; over a period,
      S(k+1) = A^m S(k) + sum_i A^(m-i) B x_i;
    - DOB: Y (z - a) = (1 - a) U + J g (b0 z + b1) Vm, tau_hat = Y - J g Vm;
    - servo and controller: U = J z^-1 R + tau_hat, R = -K1 Vm - K2 P (holding a pose).
    Returns -P (q_cmd - q at the sample, q_cmd fixed)."""
    J, z, m = J_n, complex(math.cos(w * T), math.sin(w * T)), pll_steps
    dt = T / m
    kp, ki = 2.0 * pll_bw * dt, pll_bw * pll_bw * dt
    A = np.array([[1 - kp, (1 - kp) * dt], [-ki, 1 - ki * dt]], complex)
    B = np.array([kp, ki], complex)
    gT = g * T
    a = math.exp(-gT)
    b0, b1 = (gT + a - 1) / gT, (1 - a - gT * a) / gT
    Qt = -1.0 / (J * (1j * w) ** 2)
    # the PLL state at the sample, as a linear map of (Q, V, U) plus the continuous part
    M = np.linalg.inv(z * np.eye(2) - np.linalg.matrix_power(A, m))
    coef = np.zeros((2, 3), complex)  # columns: Q, V, U
    rhs_t = np.zeros(2, complex)
    for i in range(1, m + 1):
        th = i / m
        Ai = np.linalg.matrix_power(A, m - i) @ B
        coef += np.outer(Ai, [1.0, th * T, (th * T) ** 2 / (2 * J)])
        rhs_t += Ai * Qt * complex(math.cos(w * th * T), math.sin(w * th * T))
    coef, rhs_t = M @ coef, M @ rhs_t
    # unknowns x = [Q, V, U, Y, P, Vm]
    E = np.zeros((6, 6), complex)
    rhs = np.zeros(6, complex)
    E[0, [1, 2]] = [z - 1, -T / J]
    E[1, [0, 1, 2]] = [z - 1, -T, -T * T / (2 * J)]
    E[2, [0, 1, 2]], E[2, 4], rhs[2] = -coef[0], 1.0, rhs_t[0]
    E[3, [0, 1, 2]], E[3, 5], rhs[3] = -coef[1], 1.0, rhs_t[1]
    Jg = J * g
    if dob:
        E[4, [2, 3, 4, 5]] = [1.0, -1.0, J * K2 / z, J * K1 / z + Jg]
        E[5, [2, 3, 5]] = [-(1 - a), z - a, -Jg * (b0 * z + b1)]
    else:
        E[4, [2, 4, 5]] = [1.0, J * K2 / z, J * K1 / z]
        E[5, 3] = 1.0
    x = np.linalg.solve(E, rhs)
    return complex(-x[4])


def line_amplitudes(t: np.ndarray, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The complex amplitude of x at each frequency w (x ~ Re(sum X_i e^{j w_i t}) + c), by least squares."""
    cols = [np.ones_like(t)]
    for wi in w:
        cols += [np.cos(wi * t), np.sin(wi * t)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, axis=1), x, rcond=None)
    return coef[1::2] - 1j * coef[2::2]


def excitation(cfg: dict, j: int, names: list[str]) -> tuple[list[float], float] | None:
    """The sine and multisine lines on joint j (rad/s), and when the last of them starts (s)."""
    lines, start = [], 0.0
    for d in (cfg.get("emulator") or {}).get("disturbances") or []:
        joint = d.get("joint")
        if (joint == j or joint == names[j]) and d.get("kind") in ("sine", "multisine"):
            lines += [float(w) for w in d.get("w_rad_s") or []]
            start = max(start, float(d.get("start_s", 0.0)))
    return (sorted(set(lines)), start) if lines else None


def run_config(view) -> dict | None:
    """The run's attached config (config.yaml), as a mapping; None without one."""
    import yaml

    from hil.logfile import CONFIG_YAML

    raw = view.log.attachments.get(CONFIG_YAML)
    return (yaml.safe_load(raw) or {}) if raw is not None else None


def theory(cfg: dict, j: int, w: np.ndarray, period: float, dob: bool) -> tuple[np.ndarray, np.ndarray]:
    """Joint j's (q_cmd - q) / tau_dis at w: the sampled loop's (`discrete_response`) and eq.
    (17)'s, with the gains, g, J_n, PLL steps and bandwidth of the run's config `cfg`."""
    ctl, emu = cfg.get("control") or {}, cfg.get("emulator") or {}
    jc = (cfg.get("joints") or [{}] * (j + 1))[j]
    J_n, g = float(jc["J_n"]), float(jc.get("g", 700.0))
    K1, K2 = float(ctl.get("K1", 90.0)), float(ctl.get("K2", 2000.0))
    pll_steps = int(emu.get("pll_substeps") or emu.get("substeps", 4))
    disc = np.array([discrete_response(float(x), J_n, g, K1, K2, period, pll_steps,
                                       float(emu.get("pll_bandwidth", 2000.0)), dob) for x in w])
    return disc, eq17_response(w, J_n, g, K1, K2, dob)


def sensitivity_figures(view) -> dict | None:
    """`sensitivity.<joint>`: per excited frequency, w_rad_s, measured_db, theory_discrete_db,
    theory_eq17_db and error_db (measured - discrete); None for a run without sine or
    multisine excitation, or without ground truth."""
    from hil.analysis.deviation import joint_series
    from hil.analysis.pairing import paired_cycles

    cfg = run_config(view)
    if cfg is None:
        return None
    T, dob = view.period, view.meta.get("dob", "true") == "true"
    out = {}
    for j, name in enumerate(view.joints):
        exc = excitation(cfg, j, view.joints)
        s = joint_series(view, j)
        truth = view.grouped("SimTruth", j, "QTrue")
        if exc is None or s is None or truth is None:
            continue
        w, start = np.array(exc[0]), exc[1]
        k, qc, q, _qdc, _qd = s
        common, (ie, it) = paired_cycles(k, truth[1].cycle)
        t = common * T
        win = t >= start + SETTLE_S
        if win.sum() < 100:
            continue
        e = (qc - q)[ie][win]
        tau = truth[1]["TauDis"][it][win]
        ratio = line_amplitudes(t[win], e, w) / line_amplitudes(t[win], tau, w)
        disc, eq17 = theory(cfg, j, w, T, dob)
        rows = []
        for wi, r, d, th17 in zip(w, ratio, disc, eq17):
            m_db, d_db = 20 * math.log10(abs(r)), 20 * math.log10(abs(d))
            rows.append({"w_rad_s": float(wi), "measured_db": m_db, "theory_discrete_db": d_db,
                         "theory_eq17_db": 20 * math.log10(abs(th17)), "error_db": m_db - d_db})
        out[name] = rows
    return out or None


def sensitivity_fit(sens: dict) -> dict:
    """Per joint, the largest |error_db| up to 100 rad/s and above it (for limits)."""
    out = {}
    for name, rows in sens.items():
        lo = [abs(r["error_db"]) for r in rows if r["w_rad_s"] <= 100.0]
        hi = [abs(r["error_db"]) for r in rows if r["w_rad_s"] > 100.0]
        out[name] = {"max_error_db_to_100": max(lo, default=0.0), "max_error_db_above_100": max(hi, default=0.0)}
    return out
