"""Worst-case response-time analysis (RTA) of a bus's periodic frame set: pure, no files, no buses.

The analysis is the revised one of R. I. Davis, A. Burns, R. J. Bril and J. J. Lukkien,
"Controller Area Network (CAN) schedulability analysis: Refuted, revisited and revised",
Real-Time Systems 35:239-272 (2007), Section 4 ("Revised analysis"). CAN is non-preemptive
fixed-priority scheduling: the lowest arbitration ID wins, a frame on the wire finishes. For
frame m with transmission time C_m, period T_m, queuing jitter J_m and deadline D_m:

    B_m  = max C_k over the lower-priority frames lp(m) (and `extra_blocking_s`, below)
    t_m  = B_m + sum_{k in hep(m)} ceil((t_m + J_k) / T_k) C_k         level-m busy period
    Q_m  = ceil((t_m + J_m) / T_m)                                      instances in it
    w(q) = B_m + q C_m + sum_{k in hp(m)} ceil((w(q) + J_k + tau_bit) / T_k) C_k,  q = 0..Q_m-1
    R(q) = J_m + w(q) - q T_m + C_m,           R_m = max_q R(q),       ok = R_m <= D_m

(tau_bit: the nominal bit time; a higher-priority frame queued up to one bit after m's start of
frame still wins arbitration.) The original analysis (Tindell et al. 1994) took q = 0 only,
which Davis et al. show is optimistic. The busy period converges only while the utilization of
hep(m) is below 1; past that R_m is unbounded (`None`, ok False). Every time is a `Fraction`,
so the ceilings are exact (floats are taken to 1 ns).

`extra_blocking_s` stands for frames outside the periodic set that may be on the wire when m is
queued (a client's command, an RTR answer): B_m is at least their longest C ("the bus's own
largest frame"). The bench's drive bus has them (CANSimple commands and requests, any time);
its control bus has none while the cycles run.

Priority (`arbitration_bits`): the arbitration field as it goes on the wire, compared bit by bit,
dominant (0) winning: base ID, then RTR/RRS (0) and IDE (0) for an 11-bit frame, SRR (1), IDE (1),
the 18-bit extension and RTR/RRS for a 29-bit one. Hence 11-bit frames win over 29-bit frames of
the same base ID (at the SRR bit), and otherwise the order is (base ID, extended, low 18 bits).

Transmission times with worst-case bit stuffing (`worst_case_bits`, intermission included):
- classic CAN, Davis et al. (2007) eq. (1)-(2): C = (g + 8s + 13 + floor((g + 8s - 1) / 4)) tau_bit,
  g = 34 (11-bit ID) or 54 (29-bit ID), s <= 8 payload bytes: 135 and 160 bits at s = 8;
- CAN FD, derived from the ISO 11898-1:2015 frame format with the field sizes of the Linux
  kernel's `include/linux/can/length.h` (`can_frame_bits`, V. Mailhol 2023, which quotes ISO
  11898-1:2015 clauses 10.4.2.6 and 10.5) and the stuffing rules as Vector's CAN FD e-learning
  states them ("Bit stuffing for CAN FD"): dynamic stuffing from SOF to the last data bit, a
  stuff bit after 5 equal bits, the stuff bit starting the next run, so at most one after source
  bits 5, 9, 13, ...; none after the last data bit, which the first fixed stuff bit replaces
  (ISO 11898-1:2015 10.5: "there shall be only the fixed stuff bit"); then the CRC field at fixed
  stuffing: stuff count (4 bits), CRC-17 (<= 16 bytes) or CRC-21 (above), 6 or 7 fixed stuff bits.
  Payloads go out padded to the next FD length (12, 16, 20, 24, 32, 48, 64). The two phases
  are kept apart:

      a     = 17 (SOF, 11-bit ID, RRS, IDE, FDF, res, BRS) or 36 (SOF, base ID, SRR, IDE, 18-bit
              ID, RRS, FDF, res, BRS): the arbitration phase up to the BRS sample point
      L     = a + 5 + 8n (ESI, DLC, data): the dynamically stuffed bits
      S     = floor((L - 2) / 4) stuff bits in all, of which floor((a - 2) / 4) (3 or 8) come
              before the bit-rate switch (a stuff bit after BRS goes out at the data rate)
      nominal = a + floor((a - 2) / 4) + 13  (CRC delimiter, ACK, ACK delimiter, EOF, 3-bit intermission)
      data    = 5 + 8n + S - floor((a - 2) / 4) + 4 + CRC + (6 | 7)
      C       = nominal tau_bit + data tau_data   (all at tau_bit without BRS)

  The greedy worst case (stuff bits at 5, 9, 13, ...) reaches both the most stuff bits before the
  switch and the most in all, so it is the worst case for any pair of bit rates. The BRS bit and
  the CRC delimiter, which ISO splits between the phases at their sample points, are counted
  whole at the nominal rate (an upper bound). At one bit rate this gives 712 bits for a 64-byte
  FD frame with an 11-bit ID, the kernel's figure, and 735 with a 29-bit ID where the kernel has
  736: it lets a dynamic stuff bit follow the last data bit, which ISO 11898-1:2015 10.5 replaces.

Builders: `bench_frame_sets` makes each bus's set of a bench run from the resolved DBCs (the
message's `GenMsgCycleTime`) and the run's settings, as docs/architecture.md's frame tables and
"the cycle" describe it; `frames_from_spec` from a `BenchSpec`, `frames_from_view` from a log
(its attached DBCs, config and run metadata). `rta_figures(view)` is `buses.<bus>.rta` of
`hil inspect --json`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

from hil.logfile.names import bus_kind
from hil.protocol.counters import STATUS_EVERY_CYCLES  # controller and servo NodeStatus

BASIS = "Davis et al. 2007 revised RTA, worst-case stuffing"
_NS = 10 ** 9  # floats are taken as fractions to 1 ns
_MAX_STEPS = 1_000_000  # a guard on the fixed-point iterations (they converge while the load is below 1)


def _exact(x) -> Fraction:
    return x if isinstance(x, Fraction) else Fraction(x).limit_denominator(_NS)


@dataclass(frozen=True)
class PeriodicFrame:
    """One frame of the set: queued every T_s (up to J_s late), due D_s after it is queued
    (None: D = T). `payload` in bytes (FD lengths in between go out padded); `C_s`, where given,
    is the transmission time instead of the worst-case bit count (a published example's C)."""

    name: str
    id: int
    T_s: float | Fraction
    payload: int = 8
    extended: bool = False
    fd: bool = False
    brs: bool = False
    J_s: float | Fraction = 0.0
    D_s: float | Fraction | None = None
    sim_only: bool = False
    C_s: float | Fraction | None = None


@dataclass(frozen=True)
class FrameRTA:
    name: str
    id: int
    extended: bool
    sim_only: bool
    C: Fraction  # s
    T: Fraction
    D: Fraction
    J: Fraction
    B: Fraction
    R: Fraction | None  # worst case over the busy period; None: unbounded (no busy period)
    R_q: tuple[Fraction, ...]  # R(q) of each instance of the busy period (R_q[0]: the original analysis)
    ok: bool

    @property
    def C_s(self) -> float:
        return float(self.C)

    @property
    def R_s(self) -> float:
        return float(self.R) if self.R is not None else math.inf


@dataclass(frozen=True)
class BusRTA:
    frames: list[FrameRTA]  # in priority order, highest first
    utilization: float  # sum C / T
    schedulable: bool  # every frame ok and utilization < 1
    schedulable_without_sim: bool  # the same without the sim-only frames (analysed again)
    bitrate: int
    data_bitrate: int | None

    def frame(self, name: str) -> FrameRTA:
        return next(f for f in self.frames if f.name == name)


@dataclass
class BusSet:
    """A bus's periodic frames and rates, as `analyse_set` takes them."""

    frames: list[PeriodicFrame]
    bitrate: int
    data_bitrate: int | None = None
    extra_blocking_s: float | Fraction = 0.0


# ---------------------------------------------------------------- frames on the wire
def worst_case_bits(n_bytes: int, extended: bool = False, fd: bool = False, brs: bool = False) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one data frame with worst-case bit
    stuffing, the 3-bit intermission included (see the module docstring). Classic frames and
    FD frames without BRS have every bit at the nominal rate."""
    if n_bytes < 0:
        raise ValueError(f"payload of {n_bytes} bytes")
    if not fd:
        s = min(n_bytes, 8)
        g = 54 if extended else 34
        return g + 8 * s + 13 + (g + 8 * s - 1) // 4, 0
    from hil.analysis.busload import fd_wire_length  # here: busload's numpy is no part of `hil up`

    n = fd_wire_length(n_bytes)
    a = 36 if extended else 17
    dyn = a + 5 + 8 * n
    stuff_all, stuff_arb = (dyn - 2) // 4, (a - 2) // 4
    crc = 17 if n <= 16 else 21
    fixed = 1 + (4 + crc) // 4
    nominal = a + stuff_arb + 13
    data = 5 + 8 * n + (stuff_all - stuff_arb) + 4 + crc + fixed
    return (nominal, data) if brs else (nominal + data, 0)


def transmission_time(n_bytes: int, extended: bool, fd: bool, brs: bool, bitrate: int,
                      data_bitrate: int | None = None) -> Fraction:
    """C of one frame in seconds: nominal bits at `bitrate`, data-phase bits at `data_bitrate`
    (the nominal rate where there is none)."""
    nominal, data = worst_case_bits(n_bytes, extended, fd, brs)
    return Fraction(nominal, int(bitrate)) + Fraction(data, int(data_bitrate or bitrate))


def _bits(value: int, width: int) -> tuple[int, ...]:
    return tuple((value >> i) & 1 for i in range(width - 1, -1, -1))


def arbitration_bits(frame_id: int, extended: bool, remote: bool = False) -> tuple[int, ...]:
    """The arbitration field after SOF as it goes on the wire (0 dominant): 11-bit ID, RTR/RRS,
    IDE; or base ID, SRR, IDE, 18-bit ID, RTR/RRS. The smaller tuple wins arbitration."""
    rtr = int(remote)
    if not extended:
        if not 0 <= frame_id < 1 << 11:
            raise ValueError(f"11-bit ID out of range: 0x{frame_id:X}")
        return (*_bits(frame_id, 11), rtr, 0)
    if not 0 <= frame_id < 1 << 29:
        raise ValueError(f"29-bit ID out of range: 0x{frame_id:X}")
    return (*_bits(frame_id >> 18, 11), 1, 1, *_bits(frame_id & 0x3FFFF, 18), rtr)


def id_text(frame_id: int, extended: bool) -> str:
    return f"0x{frame_id:08X}" if extended else f"0x{frame_id:03X}"


# ---------------------------------------------------------------- the analysis
def _fixed_point(f, x: Fraction) -> Fraction | None:
    for _ in range(_MAX_STEPS):
        nxt = f(x)
        if nxt == x:
            return x
        x = nxt
    return None


def _ceil(a: Fraction, b: Fraction) -> int:
    return -((-a.numerator * b.denominator) // (a.denominator * b.numerator))


def analyse(frames: list[PeriodicFrame], bitrate: int, data_bitrate: int | None = None,
            extra_blocking_s: float | Fraction = 0.0) -> BusRTA:
    """The revised RTA of one bus's frame set (Davis et al. 2007, module docstring)."""
    keys = [arbitration_bits(f.id, f.extended) for f in frames]
    if len(set(keys)) != len(keys):
        seen: dict = {}
        dup = next(f for f, k in zip(frames, keys) if seen.setdefault(k, f) is not f)
        raise ValueError(f"{dup.name}: arbitration ID {id_text(dup.id, dup.extended)} twice on one bus")
    order = sorted(range(len(frames)), key=keys.__getitem__)
    fs = [frames[i] for i in order]
    tau = Fraction(1, int(bitrate))
    C = [transmission_time(f.payload, f.extended, f.fd, f.brs, bitrate, data_bitrate) if f.C_s is None
         else _exact(f.C_s) for f in fs]
    T = [_exact(f.T_s) for f in fs]
    J = [_exact(f.J_s) for f in fs]
    D = [T[i] if f.D_s is None else _exact(f.D_s) for i, f in enumerate(fs)]
    if any(t <= 0 for t in T):
        raise ValueError("every period must be > 0")
    extra = _exact(extra_blocking_s)
    util = [c / t for c, t in zip(C, T)]
    out = []
    for m, f in enumerate(fs):
        B = max([*C[m + 1:], extra])
        R, Rq = _response(m, B, C, T, J, tau, sum(util[: m + 1]))
        out.append(FrameRTA(f.name, f.id, f.extended, f.sim_only, C[m], T[m], D[m], J[m], B, R, Rq,
                            R is not None and R <= D[m]))
    u = sum(util)
    sched = all(r.ok for r in out) and u < 1
    real = [f for f in frames if not f.sim_only]
    if len(real) == len(frames):
        without = sched
    else:
        without = analyse(real, bitrate, data_bitrate, extra).schedulable if real else True
    return BusRTA(out, float(u), sched, without, int(bitrate), data_bitrate)


def _response(m, B, C, T, J, tau, u_hep) -> tuple[Fraction | None, tuple[Fraction, ...]]:
    if u_hep >= 1:
        return None, ()
    hep = range(m + 1)
    t = _fixed_point(lambda t: B + sum(_ceil(t + J[k], T[k]) * C[k] for k in hep), C[m])
    if t is None:
        return None, ()
    Q = _ceil(t + J[m], T[m])
    Rq, w = [], B
    for q in range(Q):
        base = B + q * C[m]
        w = _fixed_point(lambda w, base=base: base + sum(_ceil(w + J[k] + tau, T[k]) * C[k] for k in range(m)),
                         max(w, base))
        if w is None:
            return None, tuple(Rq)
        Rq.append(J[m] + w - q * T[m] + C[m])
    return max(Rq), tuple(Rq)


def analyse_set(s: BusSet) -> BusRTA:
    return analyse(s.frames, s.bitrate, s.data_bitrate, s.extra_blocking_s)


# ---------------------------------------------------------------- the bench's frame sets


def _cycle_period(msg, period_s: Fraction) -> Fraction:
    """A frame locked to the bench's cycle: its DBC GenMsgCycleTime (ms) is at the default period
    of 1 ms, so it goes every GenMsgCycleTime cycles."""
    return Fraction(msg.cycle_time or 1) * period_s


def _frame(msg, T: Fraction, sim_only: bool = False) -> PeriodicFrame:
    return PeriodicFrame(msg.name, msg.frame_id, T, msg.length, msg.is_extended_frame, msg.is_fd, msg.is_fd,
                         sim_only=sim_only)


def control_frames(db, period_s, *, reference: str = "AccRef", joint_space: bool = True,
                   task_path: bool = False, n_joints: int | None = None) -> list[PeriodicFrame]:
    """The control bus's frames of a run (docs/architecture.md, "Control bus" and "the cycle"):
    JointState_J* (servos) and `reference`_J* (AccRef, or TorqueRef under a torque law) every
    cycle; MonitorJoint_G* every cycle in joint space, MonitorTask in task space or on a task path;
    NodeStatus of the controller and of each servo every 10th cycle, the recorder's (0x721) every
    10 ms of its own clock (its GenMsgCycleTime); SimTruth_G* and SimTick (the emulator's, sim-only)
    every cycle. The emulator's NodeStatus (0x720) is resolved but not sent."""
    from hil.protocol.codec import NODE_CONTROLLER, NODE_RECORDER, servo_node

    P = _exact(period_s)
    names = {m.name for m in db.messages}
    if n_joints is None:
        n_joints = sum(1 for n in names if n.startswith("JointState_J"))
    status_cycle = {f"NodeStatus_{NODE_CONTROLLER}", *(f"NodeStatus_{servo_node(j)}" for j in range(n_joints))}
    out = []
    for m in db.messages:
        base = m.name.split("_", 1)[0]
        if base in ("JointState", reference) or (base == "MonitorJoint" and joint_space) \
                or (m.name == "MonitorTask" and (not joint_space or task_path)):
            out.append(_frame(m, _cycle_period(m, P)))
        elif m.name in status_cycle:
            out.append(_frame(m, STATUS_EVERY_CYCLES * P))
        elif m.name == f"NodeStatus_{NODE_RECORDER}":
            out.append(_frame(m, Fraction(m.cycle_time or 10, 1000)))
        elif "emulator" in m.senders and m.cycle_time:  # SimTruth_G*, SimTick
            out.append(_frame(m, _cycle_period(m, P), sim_only=True))
    return out


def drive_frames(db, period_s, heartbeat_period_s=0.01) -> list[PeriodicFrame]:
    """The drive bus's frames of a run (docs/architecture.md, "Drive bus"): per axis
    Get_Encoder_Estimates (drive -> servo) and Set_Input_Torque (servo -> drive) every cycle, and
    the Heartbeat every round(heartbeat_period_s / period_s) cycles."""
    P = _exact(period_s)
    hb_cycles = max(1, round(float(_exact(heartbeat_period_s) / P)))
    out = []
    for m in db.messages:
        if m.name.endswith(("_Get_Encoder_Estimates", "_Set_Input_Torque")):
            out.append(_frame(m, _cycle_period(m, P)))
        elif m.name.endswith("_Heartbeat"):
            out.append(_frame(m, hb_cycles * P))
    return out


def _largest_frame(db, bitrate: int, data_bitrate: int | None) -> Fraction:
    return max((transmission_time(m.length, m.is_extended_frame, m.is_fd, m.is_fd, bitrate, data_bitrate)
                for m in db.messages), default=Fraction(0))


def bench_frame_sets(dbs: dict, rates: dict[str, tuple[int, int | None]], *, period_s, heartbeat_period_s=0.01,
                     reference: str = "AccRef", joint_space: bool = True, task_path: bool = False,
                     n_joints: int | None = None) -> dict[str, BusSet]:
    """Each real bus's set (`dbs`: bus -> resolved cantools database; `rates`: bus -> (bitrate,
    data_bitrate)). Every bus but the control buses (control, control<N>) is a drive bus; each
    gets `extra_blocking_s` = its longest DBC frame: a CANSimple command or request may be on the
    wire at any time. A control bus carries nothing else."""
    out = {}
    for bus, db in dbs.items():
        if db is None:
            continue
        br, dr = rates.get(bus, (1_000_000, None))
        if bus_kind(bus) == "control":
            out[bus] = BusSet(control_frames(db, period_s, reference=reference, joint_space=joint_space,
                                             task_path=task_path, n_joints=n_joints), br, dr)
        else:
            out[bus] = BusSet(drive_frames(db, period_s, heartbeat_period_s), br, dr, _largest_frame(db, br, dr))
    return out


def frames_from_spec(spec) -> dict[str, BusSet]:
    """The sets of the run a `hil.runtime.spec.BenchSpec` describes (its codecs' resolved DBCs)."""
    from hil.config import TORQUE_LAWS

    cfg = spec.cfg
    rates = {name: (b.bitrate, b.data_bitrate) for name, b in spec.buses.items()}
    return bench_frame_sets({b: spec.codecs[b].db for b in [*spec.control_buses, *spec.drive_buses]}, rates, period_s=cfg.period_s,
                            heartbeat_period_s=cfg.emulator.heartbeat_period_s,
                            reference="TorqueRef" if cfg.control.law in TORQUE_LAWS else "AccRef",
                            joint_space=cfg.control.space == "joint",
                            task_path=cfg.trajectory.kind == "task_path", n_joints=cfg.n_joints)


def frames_from_view(view) -> dict[str, BusSet]:
    """The sets of a logged run, from the MCAP alone: the attached DBCs, the attached config
    (heartbeat period, trajectory kind; their defaults without it) and `hil.run`."""
    import yaml

    from hil.logfile import CONFIG_YAML

    raw = view.log.attachments.get(CONFIG_YAML)
    cfg = (yaml.safe_load(raw) or {}) if raw is not None else {}
    rates = {bus: (int(bc.get("bitrate") or 1_000_000), bc.get("data_bitrate")) for bus, bc in view.bus_cfg.items()}
    space = view.meta.get("control_space") or (cfg.get("control") or {}).get("space", "joint")
    return bench_frame_sets({b: view.dbs[b] for b in [*view.control_buses, *view.drive_buses]}, rates, period_s=view.period,
                            heartbeat_period_s=float((cfg.get("emulator") or {}).get("heartbeat_period_s", 0.01)),
                            reference=view.reference, joint_space=space == "joint",
                            task_path=(cfg.get("trajectory") or {}).get("kind") == "task_path",
                            n_joints=len(view.joints) or None)


# ---------------------------------------------------------------- the report
def rta_json(r: BusRTA) -> dict:
    """`buses.<bus>.rta`: times in us (C, R, B) and ms (T, D), to the ns."""
    return {"schedulable": r.schedulable, "frames_late": sum(not f.ok for f in r.frames),
            "schedulable_without_sim": r.schedulable_without_sim,
            "utilization": round(r.utilization, 4), "basis": BASIS,
            "frames": {f.name: {"id": id_text(f.id, f.extended), "C_us": round(float(f.C) * 1e6, 3),
                                "T_ms": round(float(f.T) * 1e3, 6), "D_ms": round(float(f.D) * 1e3, 6),
                                "R_us": round(float(f.R) * 1e6, 3) if f.R is not None else None,
                                "B_us": round(float(f.B) * 1e6, 3), "ok": f.ok, "sim_only": f.sim_only}
                       for f in r.frames}}


def rta_figures(view) -> dict[str, dict]:
    """`buses.<bus>.rta` of every bus whose DBC the log has."""
    return {bus: rta_json(analyse_set(s)) for bus, s in frames_from_view(view).items()}


def add_rta(view, buses: dict[str, dict]) -> None:
    """Put `rta` into each bus's figures of `bus_load` (the buses the log carried)."""
    for bus, rta in rta_figures(view).items():
        if bus in buses:
            buses[bus]["rta"] = rta


def verdict_line(bus: str, rta: dict) -> str:
    """One line of a bus's response-time analysis: the verdict, the frames over their deadline."""
    late = [(n, f) for n, f in rta["frames"].items() if not f["ok"]]

    def over(name: str, f: dict) -> str:
        r = "unbounded" if f["R_us"] is None else f"{f['R_us'] / 1e3:.2f} ms"
        return f"{name} R {r} > D {f['D_ms']:g} ms"

    verdict = "schedulable" if rta["schedulable"] else f"NOT schedulable ({len(late)} frame(s) over their deadline)"
    worst = ", ".join(over(n, f) for n, f in late[:3]) + (" ..." if len(late) > 3 else "")
    sim = "" if rta["schedulable"] == rta["schedulable_without_sim"] else (
        f"; without the sim-only frames {'schedulable' if rta['schedulable_without_sim'] else 'not schedulable'}")
    return (f"{bus} bus, worst case (RTA): {verdict}, utilization {100 * rta['utilization']:.1f} %"
            + (f": {worst}" if worst else "") + sim)


@dataclass(frozen=True)
class PlanVerdict:
    """`hil up`'s word on a run's bus plan before it starts (the sim channel is no real bus)."""

    summary: str  # one line: each real bus's worst-case utilization and verdict
    late: list[str]  # one line a real bus the worst case cannot carry (its `verdict_line`)


def plan_verdict(spec) -> PlanVerdict:
    parts, late = [], []
    for bus, frames in frames_from_spec(spec).items():
        r = analyse_set(frames)
        parts.append(f"{bus} {100 * r.utilization:.0f} % {'schedulable' if r.schedulable else 'NOT schedulable'}")
        if not r.schedulable:
            late.append(verdict_line(bus, rta_json(r)) + f" (hil inspect: buses.{bus}.rta)")
    return PlanVerdict("buses, worst case (RTA): " + ", ".join(parts), late)


REMEDIES = ("split the plan: drives onto another drive bus (joints[].drive_bus, buses.drive<N>), servos onto "
            "another control bus (joints[].control_bus, buses.control<N>); or raise the bus's bitrate or "
            "data_bitrate, or period_s")
