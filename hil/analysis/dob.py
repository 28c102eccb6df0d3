"""The DOB estimate against ground truth and against G(s) = g / (s + g) applied to it."""

from __future__ import annotations

import numpy as np

from firmware_sim.dob import DobParams
from hil.analysis.pairing import _increasing, _is_range


def first_order(u: np.ndarray, a: float, y0: float) -> np.ndarray:
    """y[0] = y0, y[k] = a y[k-1] + u[k]: a first-order recursion in blocks of 64 (numpy
    matrix products inside a block, one scalar carry per block), not one Python step a sample."""
    n = len(u)
    if n == 0:
        return np.zeros(0)
    z = np.asarray(u[1:], dtype=float)
    B = 64
    nb = -(-len(z) // B)
    Z = np.zeros(nb * B)
    Z[: len(z)] = z
    Z = Z.reshape(nb, B)
    i = np.arange(B)
    L = np.where(i[:, None] >= i[None, :], a ** np.maximum(i[:, None] - i[None, :], 0), 0.0)
    local = np.empty((nb, B))
    # in products of 32 to 63 rows (the last takes the rest): OpenBLAS computes these on this
    # thread (a threaded call leaves its workers spinning on the other CPUs long after), and
    # with the kernels of the whole product (not its small-matrix ones), so the same numbers
    starts = range(0, 32 * max(1, nb // 32), 32)
    for r, e in zip(starts, [*starts[1:], nb]):
        np.matmul(Z[r:e], L.T, out=local[r:e])
    carry = np.empty(nb)
    c, aB = float(y0), a ** B
    for b, last in enumerate(local[:, -1].tolist()):  # Python floats: the same arithmetic, faster
        carry[b] = c
        c = aB * c + last
    y = local + carry[:, None] * a ** (i + 1)[None, :]
    return np.concatenate([[float(y0)], y.ravel()[: len(z)]])


def xcorr_lag(x: np.ndarray, y: np.ndarray, max_lag: int) -> tuple[float, float, bool]:
    """Lag of y behind x in samples: the peak of their normalized cross-correlation over
    |lag| <= max_lag, refined by a parabola through the peak and its neighbours. Returns (lag,
    peak correlation, True when the peak sits at the search limit)."""
    n = len(x)
    max_lag = max(1, min(max_lag, n // 4))
    x = x - x.mean()
    y = y - y.mean()
    cx = np.concatenate([[0.0], np.cumsum(x * x)])
    cy = np.concatenate([[0.0], np.cumsum(y * y)])
    lags = np.arange(-max_lag, max_lag + 1)
    r = np.empty(len(lags))
    for i, L in enumerate(lags):
        if L >= 0:
            num, ex, ey = x[: n - L] @ y[L:], cx[n - L], cy[n] - cy[L]
        else:
            num, ex, ey = x[-L:] @ y[: n + L], cx[n] - cx[-L], cy[n + L]
        r[i] = num / np.sqrt(ex * ey) if ex > 0 and ey > 0 else 0.0
    p = int(np.argmax(r))
    lag = float(lags[p])
    if 0 < p < len(r) - 1:
        den = r[p - 1] - 2 * r[p] + r[p + 1]
        if den < 0:
            lag += 0.5 * (r[p - 1] - r[p + 1]) / den
    return lag, float(r[p]), p in (0, len(r) - 1)


def lowband_lag(x: np.ndarray, y: np.ndarray, period: float, w_max: float,
                max_lag: int) -> tuple[float, float, bool]:
    """`xcorr_lag` of x and y with everything at and above w_max (rad/s) taken out of both
    (zero phase: their FFTs cut). Broadband noise that x and y share (the estimate's own noise,
    which a closed loop feeds back into the true disturbance a period later) then no longer
    decides the peak; the signals' own content, where G's delay is its 1/g, does."""
    w = np.fft.rfftfreq(len(x), period) * 2 * np.pi
    keep = w < w_max
    low = [np.fft.irfft(np.fft.rfft(v - v.mean()) * keep, len(v)) for v in (x, y)]
    return xcorr_lag(low[0], low[1], max_lag)


def dob_vs_g(k_hat: np.ndarray, hat: np.ndarray, k_true: np.ndarray, true: np.ndarray, g: float | None,
             period: float) -> dict:
    """tau_dis_hat against the first-order G(s) = g / (s + g) applied to the true tau_dis: lag
    (`lowband_lag`, below g/5; the full-band cross-correlation's beside it), 1/g, and the rms
    error against G(s) discretized at the log's period, both as a ZOH (step invariant) and as a first-order hold (ramp invariant: exact
    for a tau_dis linear within each period). Both series are put on one cycle grid (a
    missing cycle is interpolated) over the cycles they share."""
    out: dict = {}
    lo, hi = max(k_hat.min(), k_true.min()), min(k_hat.max(), k_true.max())
    if hi - lo < 8:
        return out
    grid = np.arange(lo, hi + 1)
    yh, has_hat = _on_grid(grid, k_hat, hat)
    xt, has_true = _on_grid(grid, k_true, true)
    exp_cycles = 1.0 / (g * period) if g else None
    if np.std(xt) > 1e-4 and np.std(yh) > 1e-4:  # above the signals' 1e-5 Nm resolution
        # the lag: the cross-correlation of both below g/5, where G's delay is its 1/g; the
        # full-band one beside it, which the estimate's own noise, fed back into tau_dis
        # through the current and the inertia error, can pull to a period of lead
        max_lag = max(20, int(np.ceil(10 * exp_cycles))) if exp_cycles else 50
        lag, peak, at_limit = lowband_lag(xt, yh, period, (g or 700.0) / 5, max_lag)
        out["lag_ms"] = lag * period * 1e3
        out["lag_xcorr_peak"] = peak
        if at_limit:
            out["lag_at_search_limit"] = True
        out["lag_fullband_ms"] = xcorr_lag(xt, yh, max_lag)[0] * period * 1e3
    if g:
        dp = DobParams(1.0, 1.0, g, period)  # the servo's own discretization: unit J_n and K_tn
        a, (b0, b1) = dp.a, dp.foh
        out["g_rad_s"] = float(g)
        out["expected_lag_ms"] = 1e3 / g
        u = np.zeros(len(xt))
        u[1:] = (1 - a) * xt[:-1]
        zoh = first_order(u, a, yh[0])
        u[1:] = b0 * xt[1:] + b1 * xt[:-1]
        foh = first_order(u, a, yh[0])
        # compared on the cycles both streams really have (no interpolated samples)
        real = has_hat & has_true
        out["rms_error_vs_G_nm"] = float(np.sqrt(np.mean((yh - zoh)[real] ** 2)))
        out["rms_error_vs_G_foh_nm"] = float(np.sqrt(np.mean((yh - foh)[real] ** 2)))
    return out


def _on_grid(grid: np.ndarray, k: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """v (one value per cycle k) on every cycle of `grid` (within k's range), interpolated where k
    has none, and whether k has each."""
    if len(k) > 1 and _increasing(k) and _is_range(k):
        # every cycle once, in order: v itself (np.interp returns v exactly at its own points)
        return v[grid[0] - k[0]:grid[-1] - k[0] + 1], np.ones(len(grid), bool)
    o = np.argsort(k, kind="stable")
    return np.interp(grid, k[o], v[o]), np.isin(grid, k)




def joint_g(log, n: int) -> list[float | None]:
    """Each joint's DOB bandwidth g (rad/s) from the attached config (joints[i].g)."""
    from hil.logfile import CONFIG_YAML

    out: list[float | None] = [None] * n
    if CONFIG_YAML not in log.attachments:
        return out
    import yaml

    try:
        cfg_joints = yaml.safe_load(log.attachments[CONFIG_YAML]).get("joints") or []
        for i, jc in enumerate(cfg_joints[:n]):
            g = jc.get("g") if isinstance(jc, dict) else None
            out[i] = float(g) if g else None
    except (yaml.YAMLError, AttributeError, TypeError, ValueError):
        pass
    return out


def dob_series(view, j: int):
    """Joint j's DOB estimate and true disturbance over the cycles both have: (cycles, tau_dis,
    tau_dis_hat, and the two streams' own cycles and values), or None without ground truth."""
    from hil.analysis.pairing import paired_cycles

    js = view.decoded("control", f"JointState_J{j}")
    tr = view.grouped("SimTruth", j, "QTrue")
    if js is None or tr is None:
        return None
    common, (iq, it) = paired_cycles(js[1].cycle, tr[1].cycle)
    return common, tr[1]["TauDis"][it], js[1]["TauDisHat"][iq], (js[1].cycle, js[1]["TauDisHat"],
                                                                  tr[1].cycle, tr[1]["TauDis"])


def dob_figures(view) -> dict:
    """tau_dis_hat against the emulator's true tau_dis, per joint with ground truth."""
    dob = {}
    g_of = joint_g(view.log, len(view.joints))
    for j, name in enumerate(view.joints):
        s = dob_series(view, j)
        if s is None or not len(s[0]):
            continue
        _k, tau, hat, (kq, hat_all, kt, tau_all) = s
        err = hat - tau
        dob[name] = {"rms_error_nm": float(np.sqrt(np.mean(err ** 2))),
                     "max_error_nm": float(np.max(np.abs(err))),
                     "tau_dis_rms_nm": float(np.sqrt(np.mean(tau ** 2)))}
        dob[name].update(dob_vs_g(kq, hat_all, kt, tau_all, g_of[j], view.period))
    return dob
