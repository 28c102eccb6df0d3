"""The response-time analysis (`hil.analysis.rta`) against the outside world: the published example
of Davis et al. (2007), published frame lengths, an independent simulation of the bus, and the
bench's own buses as `hil inspect` measures them."""

from __future__ import annotations

import math
import random
from fractions import Fraction as F

import pytest

from hil.analysis.busload import can_bitstream
from hil.analysis.rta import (
    PeriodicFrame,
    analyse,
    analyse_set,
    arbitration_bits,
    frames_from_spec,
    transmission_time,
    worst_case_bits,
)
from tests.conftest import inspect_json, up_log

MS = F(1, 1000)


# --------------------------------------------------------------- the published example
def test_davis_2007_section_3_example():
    """Davis, Burns, Bril, Lukkien (2007), Real-Time Systems 35:239-272, Section 3 (Table 2, Fig. 3):
    three messages of transmission time 1 ms, periods 2.5, 3.5 and 3.5 ms, priorities A > B > C, on
    a 125 kbit/s bus. The original analysis (Tindell et al.) gives C a worst-case response time of
    3 ms, within its 3.25 ms deadline; the second instance of C in the level-C busy period actually
    takes 3.5 ms (pushed through by the first instance's non-preemptive transmission), and the
    revised analysis gives 3.5 ms: C misses its deadline. A: 2 ms, B: 3 ms under both."""
    frames = [PeriodicFrame("A", 0x100, F(25, 10) * MS, C_s=MS, D_s=F(25, 10) * MS),
              PeriodicFrame("B", 0x101, F(35, 10) * MS, C_s=MS, D_s=F(325, 100) * MS),
              PeriodicFrame("C", 0x102, F(35, 10) * MS, C_s=MS, D_s=F(325, 100) * MS)]
    r = analyse(frames, bitrate=125_000)
    A, B, C = (r.frame(n) for n in "ABC")
    assert (A.R, B.R, C.R) == (2 * MS, 3 * MS, F(35, 10) * MS)
    assert C.R_q == (3 * MS, F(35, 10) * MS)  # R(0) is the original analysis's answer
    assert A.ok and B.ok and not C.ok and not r.schedulable
    assert r.utilization == pytest.approx(1 / 2.5 + 2 / 3.5)
    # and the bus does it: the simulated second instance of C takes the published 3.5 ms
    sim = simulate(r)
    assert sim["C"] == F(35, 10) * MS and sim["A"] == 2 * MS and sim["B"] == 3 * MS


# --------------------------------------------------------------- frame lengths
def test_classic_frame_bits_by_hand():
    """Davis et al. (2007) eq. (1)-(2), counted by hand for s = 8: SOF 1, ID 11, RTR, IDE, r0, DLC 4,
    data 64, CRC 15 = 98 stuffable bits, at most floor(97 / 4) = 24 stuff bits; CRC delimiter, ACK
    slot and delimiter, EOF 7, intermission 3 = 13: 135 bits. 29-bit ID: SOF, base 11, SRR, IDE,
    18, RTR, r1, r0, DLC 4, data 64, CRC 15 = 118 stuffable, floor(117 / 4) = 29, + 13 = 160."""
    assert worst_case_bits(8) == (1 + 11 + 3 + 4 + 64 + 15 + 24 + 13, 0) == (135, 0)
    assert worst_case_bits(8, extended=True) == (1 + 11 + 2 + 18 + 3 + 4 + 64 + 15 + 29 + 13, 0) == (160, 0)
    assert worst_case_bits(0) == (55, 0)  # Davis's 55 + 10 s for 11-bit IDs
    assert all(worst_case_bits(s) == (55 + 10 * s, 0) for s in range(9))
    assert transmission_time(8, False, False, False, 125_000) == F(135 * 8, 10 ** 6)  # 1.08 ms at 125 kbit/s
    assert transmission_time(8, True, False, False, 1_000_000) == F(160, 10 ** 6)


def test_fd_frame_bits_against_the_linux_kernel():
    """At one bit rate, the FD lengths of include/linux/can/length.h (can_frame_bits, worst-case
    stuffing and intermission; its commit message's table): 712 bits for 64 bytes with an 11-bit
    ID. With a 29-bit ID the kernel has 736 and we 735: for that frame the last possible dynamic
    stuff bit would follow the last data bit, where ISO 11898-1:2015 10.5 puts only the fixed stuff
    bit ("there shall not be two consecutive stuff bits")."""
    assert sum(worst_case_bits(64, False, True, False)) == 712
    assert sum(worst_case_bits(64, True, True, False)) == 735
    # the phases: 33 nominal bits (17 + 3 stuff + 13) for an 11-bit ID, 57 (36 + 8 + 13) for 29 bits
    assert worst_case_bits(64, False, True, True) == (33, 679)
    assert worst_case_bits(64, True, True, True) == (57, 678)
    assert worst_case_bits(8, False, True, True) == (33, 114)  # 69 + 18 stuff + 4 + 17 + 6
    assert worst_case_bits(17, False, True, True) == worst_case_bits(20, False, True, True)  # padded, CRC-21
    c = transmission_time(20, False, True, True, 1_000_000, 5_000_000)
    assert c == F(33, 10 ** 6) + F(239, 5 * 10 ** 6)


def test_bounds_hold_for_real_bit_streams():
    """Every frame's own stuff bits (busload's exact stream, ISO 11898-1:2015) stay within the
    worst case, phase by phase; and some frames come close."""
    rng = random.Random(11)
    closest = 0
    for _ in range(400):
        fd, ext = rng.random() < 0.6, rng.random() < 0.4
        fid = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        n = rng.choice((0, 1, 8, 12, 20, 32, 64)) if fd else rng.randrange(9)
        data = bytes(rng.choice((0x00, 0xFF, 0x0F, 0xF0, rng.randrange(256))) for _ in range(n))
        bits = can_bitstream(fid, data, fd, ext)
        nominal, fast = worst_case_bits(n, ext, fd, True)
        if fd:
            assert bits.arb_bits + bits.tail_bits <= nominal - 3 and bits.data_bits <= fast
        else:
            assert bits.arb_bits + bits.tail_bits <= nominal - 3 and fast == 0
        closest = max(closest, bits.arb_bits + bits.tail_bits + bits.data_bits + 3 - nominal - fast)
    assert closest >= -3


def test_arbitration_order():
    """11-bit frames win over 29-bit frames of the same base ID (SRR recessive against RTR/RRS
    dominant); otherwise (base ID, IDE, low 18 bits), as the bits on the wire say."""
    assert arbitration_bits(0x7FF, False) < arbitration_bits(0x7FF << 18, True)
    assert arbitration_bits(0x100, False) < arbitration_bits(0x100 << 18, True) < arbitration_bits(0x101, False)
    rng = random.Random(3)
    pairs = [(rng.randrange(1 << 29), True) if rng.random() < 0.5 else (rng.randrange(1 << 11), False)
             for _ in range(500)]
    rule = sorted(pairs, key=lambda p: (p[0] >> 18, 1, p[0] & 0x3FFFF) if p[1] else (p[0], 0, 0))
    assert sorted(pairs, key=lambda p: arbitration_bits(*p)) == rule
    with pytest.raises(ValueError, match="twice"):
        analyse([PeriodicFrame("a", 5, MS), PeriodicFrame("b", 5, 2 * MS)], 1_000_000)
    r = analyse([PeriodicFrame("ext", 0x100 << 18, MS, extended=True), PeriodicFrame("std", 0x100, MS)], 1_000_000)
    assert [f.name for f in r.frames] == ["std", "ext"]


def test_unbounded_at_full_utilization():
    """At utilization >= 1 the lowest frames' busy periods never end: R is None (inf), not ok,
    while the frames above, whose own load is below 1, keep a bound."""
    fs = [PeriodicFrame(f"m{i}", i, F(405, 10 ** 6)) for i in range(3)]  # 3 x 135 us every 405 us
    r = analyse(fs, 1_000_000)
    assert r.utilization == pytest.approx(1.0) and not r.schedulable
    assert r.frames[2].R is None and r.frames[2].R_s == math.inf and not r.frames[2].ok
    assert r.frames[0].R == F(270, 10 ** 6) and r.frames[1].R == F(405, 10 ** 6)


def test_jitter_by_hand():
    """A (135 us every 1 ms, jitter 100 us) above B (135 us every 300 us): B's busy period is
    B's first instance behind A's. B: R = 135 + 135 = 270 us; A: J + B + C = 100 + 135 + 135."""
    fs = [PeriodicFrame("A", 1, MS, J_s=F(1, 10 ** 4)), PeriodicFrame("B", 2, F(3, 10 ** 4))]
    r = analyse(fs, 1_000_000)
    assert r.frame("A").R == F(370, 10 ** 6) and r.frame("B").R == F(270, 10 ** 6)


# --------------------------------------------------------------- an independent simulation
def simulate(r, horizon=None) -> dict[str, F]:
    """The bus, frame by frame, non-preemptive, the lowest arbitration key winning whenever the bus
    falls idle, worst-case stuffed lengths (r's C). For each frame m on its own: the longest
    lower-priority frame has just won arbitration at t = 0 (B_m), every frame is queued at 0
    (critical instant; its release was J before) and then as early as its jitter allows
    (n T - J), over the hyperperiod. Returns each frame's largest response (finish - release)."""
    frames = r.frames  # priority order
    H = horizon or math.lcm(*(int(f.T * 10 ** 9) for f in frames)) * F(1, 10 ** 9)
    worst = {}
    for m, fm in enumerate(frames):
        t = max((f.C for f in frames[m + 1:]), default=F(0))  # the blocking frame on the wire over [0, B)
        nxt = [0] * len(frames)  # next instance of each frame
        pending: list[tuple[int, int, F]] = []  # (priority, instance, queued at)
        resp = F(0)

        def queued(k, n):
            return F(0) if n == 0 else n * frames[k].T - frames[k].J

        while True:
            for k, f in enumerate(frames):
                while queued(k, nxt[k]) <= t and queued(k, nxt[k]) < H:
                    pending.append((k, nxt[k], queued(k, nxt[k])))
                    nxt[k] += 1
            if not pending:
                later = [queued(k, nxt[k]) for k in range(len(frames)) if queued(k, nxt[k]) < H]
                if not later:
                    break
                t = min(later)
                continue
            pending.sort()
            k, n, _ = pending.pop(0)
            t += frames[k].C
            if k == m:
                release = -frames[k].J if n == 0 else queued(k, n)
                resp = max(resp, t - release)
        worst[fm.name] = resp
    return worst


def random_set(rng: random.Random) -> tuple[list[PeriodicFrame], int, int]:
    """3 to 14 frames, classic and FD, 11- and 29-bit, some with jitter, loaded to a random target
    between 0.5 and 0.97 (periods whose hyperperiod is 20 ms)."""
    bitrate = rng.choice((500_000, 1_000_000))
    data_rate = rng.choice((2_000_000, 5_000_000))
    periods = [F(p, 10) * MS for p in (10, 20, 25, 40, 50, 100, 200)]
    target = rng.uniform(0.5, 0.97)
    frames, ids = [], set()
    while len(frames) < 14 and (len(frames) < 3 or analyse(frames, bitrate, data_rate).utilization < target):
        ext, fd = rng.random() < 0.3, rng.random() < 0.5
        fid = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        if (fid, ext) in ids:
            continue
        ids.add((fid, ext))
        T = rng.choice(periods)
        J = F(rng.randrange(0, 30), 100) * T if rng.random() < 0.3 else F(0)
        n = rng.choice((0, 4, 8, 12, 20, 32, 64)) if fd else rng.randrange(9)
        frames.append(PeriodicFrame(f"f{len(frames)}", fid, T, n, ext, fd, fd and rng.random() < 0.8, J))
    while analyse(frames, bitrate, data_rate).utilization >= 0.97:
        frames.pop(rng.randrange(len(frames)))
    return (frames, bitrate, data_rate) if len(frames) >= 2 else random_set(rng)


def test_simulation_never_exceeds_the_analysis():
    rng = random.Random(2024)
    checked = equal = 0
    for _ in range(60):
        frames, br, dr = random_set(rng)
        r = analyse(frames, br, dr)
        assert r.utilization < 1
        sim = simulate(r)
        top = r.frames[0]
        assert sim[top.name] == top.J + top.B + top.C == top.R  # the highest frame: exactly J + B + C
        for f in r.frames:
            assert f.R is not None and sim[f.name] <= f.R, (f.name, sim[f.name], f.R)
            checked += 1
            equal += sim[f.name] == f.R
    # the critical instant is the worst case: the analysis is reached for most frames (it exceeds the
    # simulation where a higher-priority frame is queued within one bit time of a start of frame)
    assert equal >= 0.8 * checked, (equal, checked)


# --------------------------------------------------------------- the bench's own buses
def axes(*nodes: int) -> set[str]:
    return {f"Axis{n}_{m}" for n in nodes for m in ("Heartbeat", "Get_Encoder_Estimates", "Set_Input_Torque")}


FIG15_DRIVE, FIG15_DRIVE1 = axes(0, 1), axes(2)  # two drives a bus
FIG15_CONTROL = ({f"{m}_J{j}" for m in ("JointState", "AccRef") for j in range(3)} | {"MonitorJoint_G0"}
                 | {f"NodeStatus_{n}" for n in (0, 1, 2, 3, 33)})  # the sim frames are on the sim channel
ONE_DRIVE_BUS = """extends: paper-fig15
joints:
  - {name: base_yaw, node_id: 0, J_n: 1.2, tau_max: 60.0}
  - {name: shoulder, node_id: 1, J_n: 1.5, tau_max: 80.0}
  - {name: elbow, node_id: 2, J_n: 0.6, tau_max: 40.0}
"""  # all three drives on `drive`: more than a 1 Mbit/s bus carries at 1 kHz


@pytest.fixture(scope="module")
def fig15_spec():
    from hil import config
    from hil.runtime.spec import BenchSpec

    cfg, _ = config.load("paper-fig15")
    return BenchSpec.build(cfg, {"*": "udp"})


def test_fig15_frame_sets_from_the_spec(fig15_spec, tmp_path):
    from hil import config
    from hil.runtime.spec import BenchSpec

    sets = frames_from_spec(fig15_spec)
    assert set(sets) == {"control", "drive", "drive1"}  # the real buses: not the sim channel
    drive, drive1, control = sets["drive"], sets["drive1"], sets["control"]
    assert {f.name for f in drive.frames} == FIG15_DRIVE and {f.name for f in drive1.frames} == FIG15_DRIVE1
    assert {f.name for f in control.frames} == FIG15_CONTROL
    T = {f.name: f.T_s for f in drive.frames + drive1.frames + control.frames}
    assert T["Axis0_Set_Input_Torque"] == T["JointState_J2"] == T["Axis2_Get_Encoder_Estimates"] == MS
    assert T["Axis1_Heartbeat"] == T["NodeStatus_2"] == T["NodeStatus_33"] == 10 * MS
    assert not any(f.sim_only for f in control.frames)
    assert all(f.fd and f.brs for f in control.frames) and not any(f.fd for f in drive.frames)
    assert drive.extra_blocking_s == F(135, 10 ** 6)  # an 8-byte CANSimple command at any time
    # per 10 ms: 4 frames every cycle + 2 heartbeats every 10th, 135 bits each at 1 Mbit/s
    assert analyse_set(drive).utilization == pytest.approx((4 + 0.2) * 135e-6 / 1e-3)
    assert analyse_set(drive1).utilization == pytest.approx((2 + 0.1) * 135e-6 / 1e-3)
    assert all(analyse_set(s).schedulable for s in sets.values())
    # all three drives on one bus: 6 frames every cycle + 3 heartbeats every 10th; all frames of a
    # cycle queued at once (the critical instant), the last axis's come too late
    (tmp_path / "one.yaml").write_text(ONE_DRIVE_BUS)
    one = frames_from_spec(BenchSpec.build(config.load(str(tmp_path / "one.yaml"))[0], {"*": "udp"}))
    r = analyse_set(one["drive"])
    assert r.utilization == pytest.approx((6 + 0.3) * 135e-6 / 1e-3)
    assert not r.schedulable and not r.frame("Axis2_Set_Input_Torque").ok and r.frame("Axis0_Heartbeat").ok


def test_fig15_inspect_reports_rta(tmp_path, fig15_spec):
    """A real short run: `hil inspect --json` has buses.<bus>.rta, from the MCAP alone. The drive
    bus's utilization is its measured worst-case-stuffing load (load_pct, canbusload's count) but
    for the 3-bit intermission the RTA counts and canbusload does not: 135 against 132 bits a frame
    (2.3 %). The load counts the frames in the run's bench time, which are the periodic set."""
    log = up_log(tmp_path, "paper-fig15", "--engine", "inproc", "--duration", "0.5", "-q")
    rep = inspect_json(str(log))
    buses = rep["buses"]
    drive, control = buses["drive"], buses["control"]
    assert set(buses) == {"control", "drive", "drive1"} and rep["sim"]["frames"] > 0  # the sim channel apart
    u, load = drive["rta"]["utilization"], drive["load_pct"] / 100
    assert abs(u - load) <= 0.03
    assert u * 132 / 135 == pytest.approx(load, abs=0.002)
    assert drive["rta"]["basis"] == "Davis et al. 2007 revised RTA, worst-case stuffing"
    assert set(drive["rta"]["frames"]) == FIG15_DRIVE and set(buses["drive1"]["rta"]["frames"]) == FIG15_DRIVE1
    # one entry per resolved control message the run sent (every control frame of the log)
    sent = {name for name, fig in control["messages"].items() if fig["frames"] and " " not in name}
    assert set(control["rta"]["frames"]) == sent == FIG15_CONTROL
    e = control["rta"]["frames"]["AccRef_J0"]
    assert e["id"] == "0x100" and not e["sim_only"] and e["T_ms"] == 1.0 and e["D_ms"] == 1.0
    assert all(b["rta"]["frames_late"] == 0 for b in buses.values())
    # the log gives the same analysis as the spec of the same scenario
    spec = {bus: analyse_set(s) for bus, s in frames_from_spec(fig15_spec).items()}
    for bus in ("control", "drive", "drive1"):
        got = buses[bus]["rta"]
        assert got["schedulable"] == spec[bus].schedulable
        assert got["schedulable_without_sim"] == spec[bus].schedulable_without_sim
        assert got["utilization"] == round(spec[bus].utilization, 4)
        for f in spec[bus].frames:
            assert got["frames"][f.name]["R_us"] == pytest.approx(float(f.R) * 1e6, abs=1e-3)
            assert got["frames"][f.name]["C_us"] == pytest.approx(float(f.C) * 1e6, abs=1e-3)


def test_hil_up_refuses_a_bus_plan_the_worst_case_cannot_carry(tmp_path):
    """Before it runs, `hil up` refuses a plan whose frame set misses its deadlines in the worst
    case (the udp backend has no wire timing, so no run would show it), in one line naming each
    bus, its frames at fault and the remedies; `--force` runs it, with one warning a bus. A plan
    that fits runs without a word."""
    import subprocess
    import sys

    from hil import config
    from hil.runtime.spec import BenchSpec

    def up(scenario: str, *extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "hil.cli", "up", scenario, "--engine", "inproc", "--duration",
                               "0.05", "--out", str(tmp_path), *extra], capture_output=True, text=True, timeout=300)

    one = tmp_path / "one.yaml"
    one.write_text(ONE_DRIVE_BUS)
    r = up(str(one))
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1 and not r.stdout, r.stderr
    err = r.stderr
    assert err.startswith("hil: error: the bus plan cannot meet its deadlines: drive bus, worst case (RTA): NOT "
                          "schedulable") and "Axis2_Set_Input_Torque R 2.02 ms > D 1 ms" in err
    assert "joints[].drive_bus" in err and err.rstrip().endswith("--force runs it anyway")
    forced = up(str(one), "--force")
    assert forced.returncode == 0 and "hil: warning: drive bus, worst case (RTA): NOT schedulable" in forced.stderr
    assert "buses.drive.rta" in forced.stderr
    assert "warning" not in up(str(one), "--force", "-q").stderr
    fits = up("paper-fig15")  # two drives a bus
    assert fits.returncode == 0 and "warning" not in fits.stderr
    summary = next(ln for ln in fits.stderr.splitlines() if ln.startswith("hil: buses, worst case (RTA): "))
    want = {bus: analyse_set(s) for bus, s in frames_from_spec(BenchSpec.build(
        config.load("paper-fig15")[0], {"*": "udp"})).items()}
    assert summary.split(": ", 2)[2] == ", ".join(f"{b} {100 * r.utilization:.0f} % schedulable" for b, r in want.items())
    slow = tmp_path / "slow.yaml"
    slow.write_text(ONE_DRIVE_BUS + "period_s: 0.002\nemulator: {substeps: 8}\n")  # 2 ms: the frames fit
    assert up(str(slow)).returncode == 0
