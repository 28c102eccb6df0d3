"""Timing: statistics in ms, cycle-time violations (CANoe's check), node and loop latency."""

from __future__ import annotations

import numpy as np

from hil.analysis.pairing import median_int as _median  # noqa: F401 - the name tests use
from hil.protocol.codec import NODE_RECORDER


def cycle_time_violations(t: np.ndarray, cycle_ms: float, lockstep: bool, t_sample: np.ndarray,
                          period_s: float, cycle: np.ndarray | None = None) -> int:
    """Receive gaps longer than the DBC cycle time allows, as CANoe's cycle-time check counts
    them. Realtime: intervals over 1.5x the cycle time (receive times). Lockstep (the bench
    runs at whatever rate the CPUs allow, so wall-clock gaps mean nothing): in cycles, a gap of
    more cycles than the cycle time is one violation. A frame's cycle is `cycle` where given
    (the E2E counter's, exact), else that of the last sample before it (`t_sample`)."""
    if not cycle_ms:
        return 0
    if lockstep and (cycle is not None or len(t_sample)):
        k = _sort(cycle) if cycle is not None else np.searchsorted(t_sample, _sort(t), side="right") - 1
        return int(np.sum(np.diff(k) > cycle_ms * 1e-3 / period_s + 1e-9)) if len(k) > 1 else 0
    return int(np.sum(np.diff(_sort(t)) > 1.5 * cycle_ms * 1e6)) if len(t) > 1 else 0


def _sort(x: np.ndarray) -> np.ndarray:
    """np.sort(x), without the sort when x is already in order (receive times and cycles nearly
    always are)."""
    return x if len(x) < 2 or bool(np.all(x[1:] >= x[:-1])) else np.sort(x)




def _stats_ms(x_ns: np.ndarray, keys=("p50", "p99", "max")) -> dict[str, float]:
    if len(x_ns) == 0:
        return {k: 0.0 for k in keys}
    x = x_ns / 1e6
    pk = [k for k in keys if k not in ("mean", "max")]
    # all percentiles from one partition of x (the same values as one np.percentile call each)
    pct = dict(zip(pk, np.percentile(x, [float(k[1:]) for k in pk]))) if pk else {}
    return {k: float(np.mean(x)) if k == "mean" else float(np.max(x)) if k == "max" else float(pct[k])
            for k in keys}




def cycle_time_check(view, per_msg: dict[str, dict]) -> int:
    """Cycle-time violations (the DBC's GenMsgCycleTime) of every message on every bus, over
    the run, added to `per_msg`; returns their total. In lockstep a control frame's cycle is its
    E2E counter's: the servos wait for AccRef(k) on sample k+1, so AccRef(k), MonitorJoint(k)
    and JointState(k) often arrive after sample k+1 (a third of the cycles in a fig15 run),
    which the sample mapping would count as 2-cycle gaps. NodeStatus counts heartbeats, not
    cycles: in lockstep a node's is judged on the cycle it carries (`Cycle`), the recorder's,
    paced by the wall clock by design, not at all. Drive frames have no counter: those are
    mapped by the sample. A frame that fails its E2E CRC is not a reception here (a receiver
    discards it)."""
    clock, lockstep = view.clock, view.lockstep
    controls = view.control_buses
    total = 0
    for bus, db in view.dbs.items():
        for m in db.messages:
            fr = view.frames(bus, m.frame_id)
            if not m.cycle_time or fr is None or not len(fr.t):
                continue
            d = view.decoded(bus, m.name)  # without the frames that fail their CRC
            t = clock.in_run(d[0].t if d is not None else fr.t[:0])
            k = None
            has_counter = any(sg.name == "Counter" for sg in m.signals)
            if lockstep and m.name == f"NodeStatus_{NODE_RECORDER}":
                continue  # the recorder's heartbeat runs on the wall clock by design: no lockstep figure
            if lockstep and bus in controls and m.name.startswith("NodeStatus") and d is not None:
                # a node's heartbeat every 10th of its own cycles: judged on the cycle it carries, not
                # on where lockstep's order puts it among the samples
                k = np.asarray(d[1]["Cycle"], np.int64)[clock.run_slice(d[0].t)]
            elif lockstep and bus in controls and has_counter and not m.name.startswith("NodeStatus"):
                k = d[1].cycle if d is not None else np.array([], np.int64)
            v = cycle_time_violations(t, m.cycle_time, lockstep, clock.t_sample, view.period, k)
            key = m.name if bus in controls or m.name not in per_msg else f"{bus}_{m.name}"
            entry = per_msg.setdefault(key, {"frames": int(len(fr.t))})
            entry["cycle_time_ms"] = m.cycle_time
            entry["cycle_time_violations"] = v
            total += v
    return total


class CycleTimes:
    """When each cycle's frames came in (ns, NaN where missing), paired by E2E counter: the
    sample, each joint's JointState and AccRef. Latencies: servo j, sample -> JointState_Jj;
    controller, last JointState -> last AccRef; loop, sample -> last AccRef of the cycle."""

    def __init__(self, view):
        from hil.analysis.pairing import by_cycle

        self.ts = view.clock.t_sample.astype(float)
        n = len(self.ts)

        def times(name: str) -> np.ndarray:
            d = view.decoded("control", name)
            return by_cycle(d[0].t, d[1].cycle, n) if d is not None else np.full(n, np.nan)

        self.js = [times(f"JointState_J{j}") for j in range(len(view.joints))]
        self.acc = [times(f"{view.reference}_J{j}") for j in range(len(view.joints))]  # AccRef or TorqueRef

    @property
    def has_loop(self) -> bool:
        return bool(self.acc) and len(self.ts) > 0

    @property
    def last_acc(self) -> np.ndarray:
        return np.max(np.stack(self.acc), axis=0)  # NaN when any joint's AccRef is missing

    def servo(self, j: int) -> np.ndarray:
        d = self.js[j] - self.ts
        return d[~np.isnan(d)]

    def loop(self) -> np.ndarray:
        if not self.has_loop:
            return np.array([])
        d = self.last_acc - self.ts
        return d[~np.isnan(d)]

    def controller(self) -> np.ndarray:
        d = self.last_acc - np.max(np.stack(self.js), axis=0)
        return d[~np.isnan(d)]

    def deadline_misses(self, period: float) -> int:
        """Cycle k misses when AccRef(k) is not in before sample k+1 (the servos then run on a
        stale AccRef), or never comes."""
        if not self.has_loop:
            return 0
        last = self.last_acc
        nxt = np.append(self.ts[1:], self.ts[-1] + period * 1e9)
        return int(np.sum(np.isnan(last) | (last > nxt)))


def timing_figures(view) -> dict:
    t_sample = view.clock.t_sample
    period_ns = np.diff(t_sample)
    timing = {"period_ms": _stats_ms(period_ns, ("mean", "p99", "max")),
              "jitter_ms": float(np.std(period_ns) / 1e6) if len(period_ns) else 0.0}
    ct = CycleTimes(view)
    node_lat = {f"servo{j}": _stats_ms(ct.servo(j)) for j in range(len(ct.js))}
    timing["loop_latency_ms"] = _stats_ms(ct.loop())
    if ct.has_loop:
        node_lat["controller"] = _stats_ms(ct.controller())
    timing["deadline_misses"] = ct.deadline_misses(view.period) if view.realtime else 0
    timing["node_latency_ms"] = node_lat
    timing["basis"] = timing_basis(view)
    return timing


def timing_basis(view) -> str:
    """What the times of this log measure: real time, a lockstep run's wall clock (as fast as
    the CPUs allowed: no real-time figure, no deadlines), or the in-process engine's virtual
    time (a fixed hop a frame: nothing measured), or its wire model (the realtime schedule in
    virtual time, every frame's time on its bus at its bit rate, arbitrated)."""
    if view.wire_model:
        return "virtual-wire"
    if view.meta.get("engine") == "inproc":
        return "virtual"
    return "realtime" if view.realtime else "lockstep-wall-clock"
