"""PNG figures of a run from its MCAP alone (`hil plot LOG --out DIR`).

Six figures, each skipped with a reason when the log cannot support it:

1. joint tracking: q against q_cmd per joint, with q_cmd - q beneath (the paper's Fig. 15);
2. task space: the x-y path, command against forward kinematics of the measured q, with
   |x_cmd - x| and |xd_cmd - xd| over time (Fig. 16); only for task-space runs;
3. disturbance observer: tau_dis_hat against the emulator's true tau_dis (sim only);
4. latency histograms: sample -> JointState per servo, last JointState -> last AccRef for
   the controller, and the loop latency sample -> last AccRef of the cycle;
5. bus load per bus in 10 ms windows, stacked by message family, with the 100 % line;
6. disturbance sensitivity (runs with sine or multisine disturbances): Fig. 8's |G| and
   |1 - G|, and the measured gain from tau_dis to q_cmd - q on the sampled loop's theory
   and on eq. (17).

The figures read the log through `hil.analysis.LogView`, as `hil inspect` does, and take their
series from the same steps (`joint_series`, `task_series`, `dob_series`, `CycleTimes`, the
`CycleClock`'s windows): frames that fail their E2E CRC are left out, frames of one cycle are
paired by their unwrapped counters, and the sample instant of cycle k is the first axis's k-th
encoder estimate on the drive bus. So a figure shows the numbers `hil inspect` reports. Nothing here reads the repo: DBCs, config and URDF come
from the log's attachments. Figures are drawn on `matplotlib.figure.Figure` (Agg, no pyplot
state), so this is safe to call from any thread or process.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from hil.analysis import WINDOW_S, CycleTimes, LogView, frame_bits
from hil.analysis.busload import window_loads
from hil.analysis.deviation import joint_series, task_series
from hil.analysis.dob import dob_series
from hil.dotted import flatten
from hil.errors import HilError
from hil.logfile import CONFIG_YAML, ROBOT_URDF, SIM_BUS, Log, load

DPI = 150
SIM_ONLY = ("SimTruth", "SimTick")  # frames the emulator adds; absent with real drives


class _Skip(Exception):
    """A figure cannot be drawn from this log; the message says why, in one line."""


# ------------------------------------------------------------------ data access
class RunData(LogView):
    """The decoded view of a log that the figures share: `hil inspect`'s (`LogView`), plus the
    scenario's limits and a label."""

    @classmethod
    def from_log(cls, log: Log) -> RunData:
        return cls(log)

    # run metadata
    @property
    def limits(self) -> list[dict]:
        try:
            return json.loads(self.log.meta.get("limits", "[]"))
        except ValueError:
            return []

    def limit(self, key: str) -> float | None:
        """The value of an upper limit (`<=`/`<`) the scenario puts on `key`, if any."""
        for lim in self.limits:
            if lim.get("key") == key and lim.get("op") in ("<=", "<"):
                return float(lim["value"])
        return None

    def label(self) -> str:
        m = self.log.meta
        law = m.get("law") or {"true": "dob", "false": "pd"}.get(m.get("dob", ""), "?")  # older logs: dob only
        return f"{m.get('scenario', self.log.path.stem)} · law {law} · {m.get('mode', '?')}"

    def need_db(self, bus: str, what: str):
        db = self.dbs.get(bus)
        if db is None:
            why = self.why_no_db.get(bus, f"no {bus}.dbc attachment")
            raise _Skip(f"{what}: {why}, {bus} frames cannot be decoded")
        return db

    def msg(self, bus: str, name: str):
        """Frames and decoded signals of one message (without those failing their CRC), or None."""
        return self.decoded(bus, name)

    def samples(self) -> np.ndarray | None:
        """Sample instant of every cycle (ns), None without encoder-estimate frames."""
        ts = self.sample_t()
        return ts if len(ts) else None


def family(name: str) -> str:
    """Message family of a DBC name: JointState_J2 -> JointState, Axis1_Set_Input_Torque ->
    Set_Input_Torque, NodeStatus_32 -> NodeStatus, SimTruth_G0 -> SimTruth."""
    name = re.sub(r"^Axis\d+_", "", name)
    return re.sub(r"_(J|G)?\d+$", "", name)


def nice_unit(max_abs: float, base: str) -> tuple[float, str]:
    """A factor and unit that put `max_abs` (in the SI unit `base`) between about 1 and 1000.
    `base` may carry a denominator ("m/s" gives mm/s, ...): the prefix goes in front."""
    prefixes = [(1.0, ""), (1e3, "m"), (1e6, "µ"), (1e9, "n")]
    for f, p in prefixes:
        if max_abs * f >= 1.0:
            return f, p + base
    return prefixes[-1][0], prefixes[-1][1] + base


# ------------------------------------------------------------------ drawing helpers
def _new_figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=DPI, layout="constrained")


def _finish(fig, rd: RunData, title: str) -> None:
    sub = f"{rd.label()} · {rd.log.path.name}" + (f" — {rd.log.truncated}" if rd.log.truncated else "")
    fig.suptitle(f"{title}\n{sub}", fontsize=12)


def _headroom(ax, frac: float = 0.4) -> None:
    """Room above the data for the legend, so it never sits on the curves."""
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + frac * (hi - lo))


def _limit_line(ax, lim: float | None, f: float, unit: str, base: str) -> None:
    """The scenario's limit as a dotted line, or as a legend note when it is far off the scale."""
    if lim is None:
        return
    top = max(line.get_ydata().max() for line in ax.get_lines() if len(line.get_ydata()))
    if lim * f <= 3 * top:
        ax.axhline(lim * f, color="k", ls=":", lw=1.0, label=f"scenario limit {lim * f:.3g} {unit}")
    else:
        f2, u2 = nice_unit(lim, base)
        ax.plot([], [], " ", label=f"scenario limit {lim * f2:.3g} {u2} (far above)")


def _style(ax) -> None:
    ax.grid(True, alpha=0.35, linewidth=0.6)
    ax.tick_params(labelsize=8)


def _joint_cells(fig, n: int):
    """One subfigure per joint, up to 3 a row."""
    ncols = min(n, 3)
    nrows = (n + ncols - 1) // ncols
    sub = fig.subfigures(nrows, ncols, squeeze=False, wspace=0.02, hspace=0.02)
    return [sub[i // ncols][i % ncols] for i in range(n)]


# ------------------------------------------------------------------ 1. joint tracking
def fig_joints(rd: RunData):
    what = "joint tracking (Fig. 15)"
    rd.need_db("control", what)
    if not rd.joints:
        raise _Skip(f"{what}: the log's metadata names no joints")
    series = []
    for j, name in enumerate(rd.joints):
        if rd.msg("control", f"JointState_J{j}") is None:
            raise _Skip(f"{what}: no JointState_J{j} frames")
        s = joint_series(rd, j)
        if s is None:
            raise _Skip(f"{what}: no MonitorJoint frames (joint commands are only sent in "
                        "joint-space control)")
        k, qc, q, _qdc, _qd = s
        if len(k) == 0:
            raise _Skip(f"{what}: JointState_J{j} and MonitorJoint share no cycle")
        series.append((name, k * rd.period, qc, q))
    emax = max(float(np.max(np.abs(qc - q))) for _, _, qc, q in series)
    f, unit = nice_unit(emax, "rad")

    n = len(series)
    ncols = min(n, 3)
    nrows = (n + ncols - 1) // ncols
    fig = _new_figure(4.6 * ncols, 4.6 * nrows + 0.6)
    dev_axes = []
    for cell, (name, t, qc, q) in zip(_joint_cells(fig, n), series):
        ax, axd = cell.subplots(2, 1, sharex=True, height_ratios=[1.6, 1])
        ax.plot(t, qc, color="0.15", lw=1.0, ls="--", label=r"$q^{cmd}$")
        ax.plot(t, q, color="tab:blue", lw=1.4, alpha=0.85, label=r"$q$")
        ax.set_title(name, fontsize=10)
        ax.set_ylabel("joint angle (rad)", fontsize=9)
        ax.legend(fontsize=8, loc="best")
        e = (qc - q) * f
        axd.plot(t, e, color="tab:red", lw=0.9,
                 label=rf"$e=q^{{cmd}}-q$:  max $|e|$ {np.max(np.abs(e)):.3g} {unit}, final $|e|$ {abs(e[-1]):.3g} {unit}")
        axd.axhline(0.0, color="0.3", lw=0.6)
        axd.set_ylabel(f"deviation ({unit})", fontsize=9)
        axd.set_xlabel("time (s)", fontsize=9)
        axd.legend(fontsize=7, loc="upper right")
        for a in (ax, axd):
            _style(a)
        dev_axes.append(axd)
    m = emax * f or 1.0
    for a in dev_axes:  # one symmetric deviation scale for every joint, room for the legend on top
        a.set_ylim(-1.1 * m, 1.75 * m)
    _finish(fig, rd, "Joint tracking: $q$ against $q^{cmd}$, deviation beneath")
    return fig


# ------------------------------------------------------------------ 2. task space
def _fk(rd: RunData, what: str):
    """(pinocchio, model, data, tool frame id, tool frame name, note) from the attached URDF and
    config.yaml's robot.tool_frame; without config.yaml 'tool0' is assumed, as hil inspect does."""
    import pinocchio as pin

    urdf = rd.log.attachments.get(ROBOT_URDF)
    if urdf is None:
        raise _Skip(f"{what}: no robot.urdf attachment, forward kinematics is impossible")
    try:
        model = pin.buildModelFromXML(urdf.decode())
    except Exception as exc:  # noqa: BLE001 - Pinocchio raises bare RuntimeError/ValueError
        raise _Skip(f"{what}: the robot.urdf attachment does not load in Pinocchio ({exc})") from None
    note = ""
    cfg = rd.log.attachments.get(CONFIG_YAML)
    if cfg is not None:
        import yaml

        try:
            tool = yaml.safe_load(cfg)["robot"]["tool_frame"]
        except Exception:  # noqa: BLE001 - unparsable YAML or a missing key, alike
            raise _Skip(f"{what}: config.yaml attachment has no robot.tool_frame") from None
    else:
        tool, note = "tool0", "no config.yaml attachment: tool frame 'tool0' assumed"
    if not model.existFrame(tool):
        raise _Skip(f"{what}: tool frame {tool!r} is not in the attached URDF")
    if model.nq != len(rd.joints):
        raise _Skip(f"{what}: the URDF has {model.nq} joint coordinates, the log {len(rd.joints)} joints")
    return pin, model, model.createData(), model.getFrameId(tool), tool, note


def fig_task(rd: RunData):
    what = "task-space path (Fig. 16)"
    rd.need_db("control", what)
    task = rd.msg("control", "MonitorTask")
    if task is None:
        raise _Skip(f"{what}: no MonitorTask frames (a joint-space run)")
    js = [rd.msg("control", f"JointState_J{j}") for j in range(len(rd.joints))]
    if not js or any(x is None for x in js):
        raise _Skip(f"{what}: JointState frames missing for some joint")
    from hil.kinematics import Kinematics

    _pin, model, _data, _fid, tool, note = _fk(rd, what)
    k, X, V, Xc, Vc, _singular = task_series(rd, Kinematics(model, tool))
    if len(k) == 0:
        raise _Skip(f"{what}: MonitorTask and JointState share no cycle")
    t = k * rd.period
    ep = np.linalg.norm(Xc - X, axis=1)
    ev = np.linalg.norm(Vc - V, axis=1)

    fp, up = nice_unit(float(ep.max()), "m")
    fv, uv = nice_unit(float(ev.max()), "m/s")

    fig = _new_figure(13.0, 7.2)
    gs = fig.add_gridspec(3, 2, width_ratios=[1, 1.3])
    axp = fig.add_subplot(gs[:, 0])
    axs = fig.add_subplot(gs[0, 1])
    axe = fig.add_subplot(gs[1, 1], sharex=axs)
    axv = fig.add_subplot(gs[2, 1], sharex=axs)

    axp.plot(Xc[:, 0], Xc[:, 1], color="k", ls="--", lw=1.1, label=r"command $x^{cmd}$", zorder=3)
    axp.plot(X[:, 0], X[:, 1], color="tab:blue", lw=2.2, alpha=0.6, label=r"actual $x$ = FK($q$)")
    axp.plot(Xc[0, 0], Xc[0, 1], "o", color="tab:green", ms=7, label="start", zorder=4)
    axp.plot(Xc[-1, 0], Xc[-1, 1], "x", color="tab:red", ms=8, mew=2, label="end", zorder=4)
    axp.set_aspect("equal", adjustable="datalim")
    axp.set_xlabel("x (m)", fontsize=9)
    axp.set_ylabel("y (m)", fontsize=9)
    axp.set_title(f"tool path ({tool}) in the x–y plane\nmax deviation {ep.max() * fp:.3g} {up}: "
                  "the lines coincide at this scale", fontsize=9.5)
    axp.legend(fontsize=8, loc="upper left")

    axs.plot(t, np.linalg.norm(Vc, axis=1), color="k", ls="--", lw=1.0, label=r"command $|\dot x^{cmd}|$")
    axs.plot(t, np.linalg.norm(V, axis=1), color="tab:blue", lw=1.4, alpha=0.6, label=r"actual $|\dot x|$")
    axs.set_ylabel("tool speed (m/s)", fontsize=9)
    axs.set_ylim(bottom=0)
    _headroom(axs, 0.3)
    axs.legend(fontsize=7.5, loc="upper right", ncols=2)

    axe.plot(t, ep * fp, color="tab:red", lw=0.9,
             label=rf"$|x^{{cmd}}-x|$:  max {ep.max() * fp:.3g} {up}, rms {np.sqrt(np.mean(ep ** 2)) * fp:.3g} {up}")
    lim = rd.limit("deviation.task.pos_max_m")
    _limit_line(axe, lim, fp, up, "m")
    axe.set_ylabel(f"position dev. ({up})", fontsize=9)
    axe.set_ylim(bottom=0)
    _headroom(axe, 0.35)
    axe.legend(fontsize=7.5, loc="upper right")

    axv.plot(t, ev * fv, color="tab:purple", lw=0.8,
             label=rf"$|\dot x^{{cmd}}-\dot x|$:  max {ev.max() * fv:.3g} {uv}")
    lim = rd.limit("deviation.task.vel_max_mps")
    _limit_line(axv, lim, fv, uv, "m/s")
    axv.set_ylabel(f"velocity dev. ({uv})", fontsize=9)
    axv.set_xlabel("time (s)", fontsize=9)
    axv.set_ylim(bottom=0)
    _headroom(axv, 0.35)
    axv.legend(fontsize=7.5, loc="upper right", ncols=2)
    for a in (axs, axe):
        a.tick_params(labelbottom=False)
    for a in (axp, axs, axe, axv):
        _style(a)
    if note:
        axp.text(0.01, 0.01, note, transform=axp.transAxes, fontsize=7, color="tab:red")
    _finish(fig, rd, "Task-space tracking: path and deviation")
    return fig


# ------------------------------------------------------------------ 3. DOB estimate
def fig_dob(rd: RunData):
    what = "τ̂_dis against τ_dis"
    rd.need_db("control", what)
    series = []
    for j, name in enumerate(rd.joints):
        if rd.grouped("SimTruth", j, "QTrue") is None:
            raise _Skip(f"{what}: no SimTruth frames (real drives carry no ground truth)")
        if rd.msg("control", f"JointState_J{j}") is None:
            raise _Skip(f"{what}: no JointState_J{j} frames")
        k, tau, hat, _streams = dob_series(rd, j)
        if len(k) == 0:
            raise _Skip(f"{what}: JointState_J{j} and SimTruth share no cycle")
        series.append((name, k * rd.period, tau, hat))
    if not series:
        raise _Skip(f"{what}: the log's metadata names no joints")
    dob_off = rd.log.meta.get("dob") == "false"

    n = len(series)
    ncols = min(n, 3)
    nrows = (n + ncols - 1) // ncols
    fig = _new_figure(4.6 * ncols, (3.4 if dob_off else 4.6) * nrows + 0.6)
    for cell, (name, t, tau, hat) in zip(_joint_cells(fig, n), series):
        if dob_off:  # the estimate is 0 by construction: the error would only repeat -tau_dis
            ax = cell.subplots(1, 1)
            axes = [ax]
        else:
            ax, axe = cell.subplots(2, 1, sharex=True, height_ratios=[1.6, 1])
            axes = [ax, axe]
        ax.plot(t, hat, color="tab:orange", lw=0.9, alpha=0.75,
                label=r"$\hat\tau_{dis}$ (DOB estimate)" + (": DOB off, held at 0" if dob_off else ""))
        ax.plot(t, tau, color="k", lw=0.9, label=r"true $\tau_{dis}$ (emulator)")
        ax.set_title(name, fontsize=10)
        ax.set_ylabel("disturbance torque (Nm)", fontsize=9)
        h, lab = ax.get_legend_handles_labels()
        ax.legend(h[::-1], lab[::-1], fontsize=7.5, loc="upper right")
        _headroom(ax, 0.3)
        if dob_off:
            ax.set_xlabel("time (s)", fontsize=9)
        else:
            err = hat - tau
            axe.plot(t, err, color="tab:red", lw=0.7,
                     label=rf"$e=\hat\tau_{{dis}}-\tau_{{dis}}$:  rms {np.sqrt(np.mean(err ** 2)):.3g} Nm, "
                           rf"max $|e|$ {np.max(np.abs(err)):.3g} Nm")
            axe.axhline(0.0, color="0.3", lw=0.6)
            axe.set_ylabel("estimate error (Nm)", fontsize=9)
            axe.set_xlabel("time (s)", fontsize=9)
            axe.legend(fontsize=7, loc="upper right")
            _headroom(axe, 0.45)
        for a in axes:
            _style(a)
    _finish(fig, rd, r"Disturbance observer: estimate $\hat\tau_{dis}$ against the true $\tau_{dis}$")
    return fig


# ------------------------------------------------------------------ 4. latency
def latencies(rd: RunData, what: str = "latency histograms") -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-node latencies and the loop latency, ns. servo j: sample k -> JointState_Jj(k);
    controller: last JointState(k) -> last AccRef(k); loop: sample k -> last AccRef(k)."""
    rd.need_db("control", what)
    for bus in rd.drive_buses or ["drive"]:
        rd.need_db(bus, what)
    if rd.samples() is None:
        raise _Skip(f"{what}: no encoder-estimate frames on the drive bus (the sample instants)")
    present = [j for j in range(len(rd.joints)) if rd.msg("control", f"JointState_J{j}") is not None]
    if not present and all(rd.msg("control", f"{rd.reference}_J{j}") is None for j in range(len(rd.joints))):
        raise _Skip(f"{what}: no JointState or {rd.reference} frames")
    ct = CycleTimes(rd)  # as hil inspect pairs them
    node = {f"servo{j} ({rd.joints[j]})": ct.servo(j) for j in present}
    loop = ct.loop()
    if ct.has_loop:
        node["controller"] = ct.controller()
    return node, loop


def fig_latency(rd: RunData):
    node, loop = latencies(rd)
    period_ms = rd.period * 1e3
    lockstep = rd.lockstep
    allv = np.concatenate([v for v in node.values()] + [loop]) / 1e6
    hi = float(np.percentile(allv, 99.9)) if len(allv) else 1.0
    hi = max(hi * 1.08, period_ms * 1.1)
    bins = np.linspace(min(0.0, float(allv.min())) if len(allv) else 0.0, hi, 80)

    fig = _new_figure(12.5, 5.2)
    ax1, ax2 = fig.subplots(1, 2, sharex=True)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
              "tab:olive", "tab:cyan"]
    for (name, v), c in zip(node.items(), colors * 3):
        v = v / 1e6
        beyond = int(np.sum(v > hi))
        lab = f"{name}: p50 {np.median(v):.3f}, p99 {np.percentile(v, 99):.3f}, max {v.max():.3f} ms"
        if beyond:
            lab += f"\n    ({beyond} cycle{'s' if beyond > 1 else ''} beyond {hi:.1f} ms not drawn)"
        ax1.hist(v[v <= hi], bins=bins, histtype="step", lw=1.3, color=c, label=lab)
    ax1.set_title("per node: sample → JointState (servos), last JointState → last AccRef (controller)",
                  fontsize=9)
    if len(loop):
        v = loop / 1e6
        ax2.hist(v[v <= hi], bins=bins, color="tab:blue", alpha=0.6,
                 label=f"sample → last AccRef ({len(v)} cycles)")
        for q, ls, nm in ((50, "-", "p50"), (99, "--", "p99")):
            x = float(np.percentile(v, q))
            ax2.axvline(x, color="k", ls=ls, lw=1.0, label=f"{nm} {x:.3f} ms")
        beyond = int(np.sum(v > hi))
        mx = f"max {v.max():.3f} ms" + (f" ({beyond} cycle{'s' if beyond > 1 else ''} beyond the axis, "
                                        "not drawn)" if beyond else "")
        ax2.plot([], [], " ", label=mx)
    else:
        ax2.text(0.5, 0.5, "no AccRef frames", ha="center", va="center", transform=ax2.transAxes)
    ax2.axvline(period_ms, color="tab:red", ls=":", lw=1.4, label=f"period T = {period_ms:g} ms (deadline)")
    ax2.set_title("loop latency: sample → last AccRef of the cycle", fontsize=9)
    for a in (ax1, ax2):
        a.set_yscale("log")
        a.set_xlabel("latency (ms)", fontsize=9)
        a.set_ylabel("cycles (log scale)", fontsize=9)
        a.set_xlim(bins[0], hi)
        a.legend(fontsize=7.5, loc="upper right")
        _style(a)
    title = "Latency from the sample (encoder frame) to each answer"
    if lockstep:
        title += " — lockstep run: process wall-clock times, not real-time figures"
    _finish(fig, rd, title)
    return fig


# ------------------------------------------------------------------ 5. bus load
def bus_load_windows(rd: RunData) -> dict[str, dict]:
    """Load per bus and 10 ms window (%), per message family, windowed as hil inspect does:
    a frame belongs to the cycle of the last sample before it, so a lockstep run is loaded as
    if it ran at 1/T; traffic before the first and after the last cycle is left out."""
    if not rd.log.buses or not any(len(fr.t) for b in rd.log.buses.values() for fr in b.values()):
        raise _Skip("bus load: the log has no CAN frames")
    clock = rd.clock
    win_s = clock.window_s
    basis = "bench time (cycle × T)" if clock.cycles else "wall-clock time (no sample frames to count cycles by)"
    bits = window_loads(rd, lambda fr, nominal, data_rate:
                        frame_bits(fr.data.shape[1], fr.is_fd, fr.is_ext, nominal, data_rate))
    out = {}
    for bus, by_id in sorted(rd.log.buses.items()):
        if bus == SIM_BUS:
            continue  # no real bus: it loads none
        bc = rd.bus_cfg.get(bus, {})
        nominal = int(bc.get("bitrate") or 1_000_000)
        data_rate = bc.get("data_bitrate")
        fams: dict[str, np.ndarray] = {}
        for label, acc in bits[bus].items():
            name = family(label) if bus in rd.codecs else "frames (no DBC)"
            fams[name] = fams[name] + acc if name in fams else acc.copy()
        full = len(next(iter(bits[bus].values()))) if bits[bus] else 0
        # as inspect's peak_load_pct: bits over the window's length in bench time
        fams = {k: 100.0 * v / (clock.win_cycles * rd.period * nominal) if clock.cycles
                else 100.0 * v / (WINDOW_S * nominal) for k, v in fams.items()}
        fams = dict(sorted(fams.items(), key=lambda kv: -kv[1].sum()))
        total = sum(fams.values()) if fams else np.zeros(full)
        out[bus] = {"families": fams, "total": total, "t": (np.arange(full) + 0.5) * win_s,
                    "nominal": nominal, "data_rate": data_rate, "fd": any(fr.is_fd for fr in by_id.values()),
                    "basis": basis, "win_s": win_s}
    return out


def fig_busload(rd: RunData):
    loads = bus_load_windows(rd)
    n = len(loads)
    fig = _new_figure(12.5, 2.9 * n + 1.0)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    cmap = {"JointState": "tab:blue", "AccRef": "tab:orange", "MonitorJoint": "tab:green",
            "MonitorTask": "tab:olive", "NodeStatus": "tab:gray", "SimTruth": "tab:pink",
            "SimTick": "tab:purple", "Set_Input_Torque": "tab:blue", "Get_Encoder_Estimates": "tab:orange",
            "Heartbeat": "tab:gray"}
    extra = iter(["tab:cyan", "tab:brown", "tab:red", "gold", "lightblue", "lightgreen", "salmon"] * 4)
    basis = ""
    for ax, (bus, d) in zip(axes, loads.items()):
        basis = d["basis"]
        labels = [f + (" (sim only)" if f in SIM_ONLY else "") for f in d["families"]]
        colors = [cmap.get(f) or next(extra) for f in d["families"]]
        if d["families"] and len(d["t"]):
            ax.stackplot(d["t"], *d["families"].values(), labels=labels, colors=colors, alpha=0.75, lw=0)
        tot = d["total"]
        mean = float(np.mean(tot)) if len(tot) else 0.0
        peak = float(np.max(tot)) if len(tot) else 0.0
        ax.plot(d["t"], tot, color="k", lw=0.7, label=f"total: mean {mean:.1f} %, peak {peak:.1f} %")
        ax.axhline(100.0, color="tab:red", ls="--", lw=1.3, label="100 % (bus saturated)")
        rate = f"{d['nominal'] / 1e6:g} Mbit/s"
        if d["fd"] and d["data_rate"]:
            rate = f"CAN FD {rate} nominal / {d['data_rate'] / 1e6:g} Mbit/s data"
        else:
            rate = f"classic CAN {rate}"
        warn = "  — OVER CAPACITY on real hardware" if peak > 100 else ""
        ax.set_title(f"{bus} bus: {rate}, worst-case bit stuffing{warn}", fontsize=10,
                     color="tab:red" if warn else "k")
        ax.set_ylabel(f"load per {d['win_s'] * 1e3:g} ms (%)", fontsize=9)
        ax.set_ylim(0, max(110.0, peak * 1.08))
        h, lab = ax.get_legend_handles_labels()
        nf = len(d["families"])
        order = list(range(nf))[::-1] + list(range(nf, len(h)))  # families as stacked, top first
        ax.legend([h[i] for i in order], [lab[i] for i in order], fontsize=7.5, loc="center left",
                  bbox_to_anchor=(1.005, 0.5), frameon=False)
        _style(ax)
    axes[-1].set_xlabel(f"time (s), {basis}", fontsize=9)
    _finish(fig, rd, f"Bus load in {WINDOW_S * 1e3:g} ms windows, stacked by message family")
    return fig


# ------------------------------------------------------------------ 6. sensitivity (eq. 17)
def fig_sensitivity(rd: RunData):
    """Fig. 8's |G| and |1 - G| for each joint's g, and per joint the measured disturbance
    sensitivity (q_cmd - q) / tau_dis at the excited lines on the sampled loop's theory and on
    eq. (17) as printed (`hil.analysis.sensitivity`)."""
    from hil.analysis.sensitivity import run_config, sensitivity_figures, theory

    what = "sensitivity Bode plot (eq. 17, Fig. 8)"
    rd.need_db("control", what)
    sens = sensitivity_figures(rd)
    if not sens:
        raise _Skip(f"{what}: no sine or multisine disturbance with ground truth in this run")
    cfg = run_config(rd)
    dob = rd.meta.get("dob", "true") == "true"
    w = np.logspace(0, np.log10(0.9 * np.pi / rd.period), 300)
    names = list(sens)
    fig = _new_figure(4.6 * max(len(names), 2), 8.4)
    top, bottom = fig.subfigures(2, 1, height_ratios=[1, 1.3])
    ax = top.subplots()
    gs: dict[float, list[str]] = {}  # each distinct g once, with the joints that have it
    for j, name in enumerate(rd.joints):
        gs.setdefault(float((cfg.get("joints") or [{}] * len(rd.joints))[j].get("g", 700.0)), []).append(name)
    for g, who in gs.items():
        G = g / (1j * w + g)
        ax.semilogx(w, 20 * np.log10(abs(G)), lw=1.2, label=f"|G|, g = {g:g} rad/s ({', '.join(who)})")
        ax.semilogx(w, 20 * np.log10(abs(1 - G)), lw=1.2, ls="--", label=f"|1 - G|, g = {g:g} rad/s")
    ax.set_xlabel("w (rad/s)", fontsize=9)
    ax.set_ylabel("gain (dB)", fontsize=9)
    ax.set_title("complementary sensitivity G(s) = g / (s + g) and sensitivity 1 - G (Fig. 8)", fontsize=10)
    ax.legend(fontsize=7, ncol=2, loc="lower left")
    _style(ax)
    for cell, name in zip(bottom.subfigures(1, len(names), squeeze=False)[0], names):
        disc, eq17 = theory(cfg, rd.joints.index(name), w, rd.period, dob)
        a = cell.subplots()
        a.semilogx(w, 20 * np.log10(np.abs(disc)), color="tab:blue", lw=1.3, label="sampled loop (theory)")
        a.semilogx(w, 20 * np.log10(np.abs(eq17)), color="0.4", lw=1.0, ls="--", label="eq. (17) as printed")
        rows = sens[name]
        err = max(abs(r["error_db"]) for r in rows)
        a.semilogx([r["w_rad_s"] for r in rows], [r["measured_db"] for r in rows], "o", color="tab:red", ms=4,
                   label=f"measured (max |error| {err:.2f} dB)")
        a.set_title(name, fontsize=10)
        a.set_xlabel("w (rad/s)", fontsize=9)
        a.set_ylabel("|(q_cmd - q) / tau_dis| (dB rad/N m)", fontsize=8)
        a.legend(fontsize=7, loc="lower right")
        _style(a)
    _finish(fig, rd, "Disturbance sensitivity: measured against theory")
    return fig


# ------------------------------------------------------------------ entry point
FIGURES = (("joints", fig_joints), ("task", fig_task), ("dob", fig_dob), ("latency", fig_latency),
           ("busload", fig_busload), ("sensitivity", fig_sensitivity))


def render(log: Log, out_dir: Path, progress=None) -> tuple[list[Path], list[str]]:
    """Every figure of a loaded log into out_dir; (written PNGs, reasons for the skipped ones)."""
    rd = RunData.from_log(log)
    return _draw(out_dir, [(f"{log.path.stem}-{key}.png", lambda make=make: make(rd)) for key, make in FIGURES],
                 progress)


def _draw(out_dir: Path, figures: list[tuple[str, object]], progress=None) -> tuple[list[Path], list[str]]:
    """Each (file name, make) drawn and saved in out_dir, `progress(name)` told before each;
    (written PNGs, reasons for the skipped ones)."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HilError(f"{out_dir}: cannot create the output directory ({exc.strerror})") from None
    written, skipped = [], []
    for name, make in figures:
        path = out_dir / name
        if progress is not None:
            progress(name)
        try:
            fig = make()
        except _Skip as why:
            skipped.append(str(why))
            continue
        try:
            fig.savefig(path, dpi=DPI)
        except OSError as exc:
            raise HilError(f"{path}: cannot write ({exc.strerror})") from None
        written.append(path)
    return written, skipped


def plot_log(log: Path, out_dir: Path, progress=None) -> tuple[list[Path], list[str]]:
    """`hil plot`: load the MCAP (HilError if it is missing or not a bench log) and render."""
    return render(load(Path(log)), Path(out_dir), progress)


# ------------------------------------------------------------------ several runs
def run_labels(runs: list[RunData]) -> list[str]:
    """Each run's label: the settings in which the runs differ (their attached configs, and
    hil.run's mode and engine), as key=value; a run's file name where none differ."""
    import yaml

    def settings(rd: RunData) -> dict[str, object]:
        try:
            # lists by index ("joints[0].g"): runs differing in one joint's setting differ there
            cfg = flatten(yaml.safe_load(rd.log.attachments.get(CONFIG_YAML, b"{}")) or {}, lists=True)
        except yaml.YAMLError:
            cfg = {}
        cfg.pop("description", None)
        return {**cfg, **{k: rd.meta[k] for k in ("mode", "engine") if k in rd.meta}}

    each = [settings(rd) for rd in runs]
    keys = sorted({k for s in each for k in s if len({repr(x.get(k)) for x in each}) > 1})
    short = {k: k.rsplit(".", 1)[-1] for k in keys}
    short = {k: v if list(short.values()).count(v) == 1 else k for k, v in short.items()}  # unambiguous
    labels = []
    for rd, s in zip(runs, each):
        parts = [f"{short[k]}={s.get(k)}" for k in keys[:4]]
        labels.append(", ".join(parts) + (" …" if len(keys) > 4 else "") if parts else rd.log.path.stem)
    return labels


def fig_compare_joints(runs: list[RunData], labels: list[str]):
    """Each joint's deviation q_cmd - q, every run on one axis (Fig. 15 with and without the DOB)."""
    what = "joint deviation of several runs"
    names = runs[0].joints
    if not names or any(rd.joints != names for rd in runs):
        raise _Skip(f"{what}: the runs' joints differ")
    series = []  # per run, per joint: (t, e)
    for rd in runs:
        per = []
        for j in range(len(names)):
            s = joint_series(rd, j)
            if s is None or not len(s[0]):
                raise _Skip(f"{what}: {rd.log.path.name} has no joint command and state to pair")
            k, qc, q, _qdc, _qd = s
            per.append((k * rd.period, qc - q))
        series.append(per)
    emax = max(float(np.max(np.abs(e))) for per in series for _t, e in per)
    f, unit = nice_unit(emax, "rad")
    many = len(runs) > MANY_RUNS
    fig = _new_figure(4.6 * min(len(names), 3) + (3.2 if many else 0), 3.6 * (-(-len(names) // 3)) + 1.0)
    colors = _run_colors(len(runs))
    for j, cell in enumerate(_joint_cells(fig, len(names))):
        ax = cell.subplots()
        for (t, e), label, c in zip((per[j] for per in series), labels, colors):
            ax.plot(t, e * f, lw=1.0, alpha=0.85, color=c,
                    label=label if many else f"{label}: max {np.max(np.abs(e)) * f:.3g} {unit}")
        ax.axhline(0.0, color="0.3", lw=0.6)
        ax.set_title(names[j], fontsize=10)
        ax.set_xlabel("time (s)", fontsize=9)
        ax.set_ylabel(f"$q^{{cmd}}-q$ ({unit})", fontsize=9)
        if not many:
            ax.legend(fontsize=7, loc="upper right")
        _headroom(ax)
        _style(ax)
    if many:  # one legend for every joint, beside the last
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.suptitle("Joint deviation, runs overlaid\n" + _runs_named(runs), fontsize=11)
    return fig


MANY_RUNS = 6  # more runs than this: one legend beside the axes; over 10, colours from a 20-colour map


def _run_colors(n: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _runs_named(runs: list[RunData]) -> str:
    """The runs' files, or for many, how many and from where."""
    if len(runs) <= 3:
        return " · ".join(rd.log.path.name for rd in runs)
    dirs = {str(rd.log.path.parent) for rd in runs}
    return f"{len(runs)} runs" + (f" in {dirs.pop()}" if len(dirs) == 1 else "")


def fig_compare_task(runs: list[RunData], labels: list[str]):
    """The tool's position deviation |x_cmd - x| of every run, by forward kinematics of each
    log's own URDF (joint-space runs: of their q_cmd)."""
    from hil.analysis.deviation import kinematics

    what = "task-space deviation of several runs"
    fig = _new_figure(8.0, 4.2)
    ax = fig.subplots()
    curves = []
    for rd in runs:
        if ROBOT_URDF not in rd.log.attachments:
            raise _Skip(f"{what}: {rd.log.path.name} has no {ROBOT_URDF} attachment")
        s = task_series(rd, kinematics(rd.log))
        if s is None or not len(s[0]):
            raise _Skip(f"{what}: {rd.log.path.name} has no command and joint states to pair")
        k, X, _V, Xc, _Vc, _sing = s
        curves.append((k * rd.period, np.linalg.norm(Xc - X, axis=1)))
    f, unit = nice_unit(max(float(ep.max()) for _t, ep in curves), "m")
    for (t, ep), label, c in zip(curves, labels, _run_colors(len(runs))):
        ax.plot(t, ep * f, lw=1.0, alpha=0.85, color=c, label=f"{label}: max {ep.max() * f:.3g} {unit}")
    ax.set_xlabel("time (s)", fontsize=9)
    ax.set_ylabel(rf"$|x^{{cmd}}-x|$ ({unit})", fontsize=9)
    if len(runs) > MANY_RUNS:  # beside the axes, not over the curves
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    else:
        ax.legend(fontsize=8, loc="upper right")
    _headroom(ax)
    _style(ax)
    fig.suptitle("Tool position deviation, runs overlaid\n" + _runs_named(runs), fontsize=11)
    return fig


def plot_logs(logs: list[Path], out_dir: Path, progress=None) -> tuple[list[Path], list[str]]:
    """`hil plot A.mcap B.mcap ...`: one log's figures, or, for several, the figures that
    overlay them (compare-joints.png, compare-task.png), each run labelled by its settings;
    `progress(file name)` is told before each figure is drawn."""
    if len(logs) == 1:
        return plot_log(logs[0], out_dir, progress)
    runs = [RunData.from_log(load(Path(p))) for p in logs]
    labels = run_labels(runs)
    return _draw(out_dir, [(f"compare-{key}.png", lambda make=make: make(runs, labels))
                           for key, make in (("joints", fig_compare_joints), ("task", fig_compare_task))], progress)
