"""The wire model in virtual time (`hil.bench.wire`): frame lengths counted by hand (Davis et al.
2007 eq. (1)-(2)), arbitration and non-preemption worked out on paper, and periodic frame sets
whose worst response times the response-time analysis (`hil.analysis.rta`, itself checked
against Davis et al.'s published example in tests/test_rta.py) bounds, and reaches where the
analysis is exact."""

from __future__ import annotations

import math
import random
from fractions import Fraction as F
from types import SimpleNamespace

import can
import pytest

from hil.analysis.rta import PeriodicFrame, analyse, transmission_time, worst_case_bits
from hil.bench.wire import Wire, WireSet

US, MS = F(1, 10 ** 6), F(1, 1000)


def msg(fid, n=8, ext=False, fd=False, brs=False, **kw):
    return can.Message(arbitration_id=fid, data=bytes(n), is_extended_id=ext, is_fd=fd, bitrate_switch=brs,
                       **kw)


def one(wire, t, frame):
    """The end time of `frame` queued alone on an idle wire at t."""
    wire.queue(t, frame)
    (end, f), = wire.deliver(t + 1)
    assert f is frame
    return end


# --------------------------------------------------------------- 1. frame lengths
def test_classic_frame_times_by_hand():
    """Davis et al. (2007) eq. (1)-(2) for s = 8: SOF 1, ID 11, RTR, IDE, r0, DLC 4, data 64, CRC 15
    = 98 stuffable bits, floor(97 / 4) = 24 stuff bits, then CRC delimiter, ACK slot and delimiter,
    EOF 7, intermission 3 = 13: 135 bits. 29-bit: + SRR, IDE, 18 ID bits, r1 = 118 stuffable,
    floor(117 / 4) = 29 stuff bits: 160 bits."""
    std, ext = 98 + 97 // 4 + 13, 118 + 117 // 4 + 13
    assert (std, ext) == (135, 160)
    for bitrate in (1_000_000, 500_000):
        bit = F(1, bitrate)
        for t0 in (F(0), F(7, 4) * MS, 0.25):  # any queue time on an idle wire
            assert one(Wire(bitrate), t0, msg(0x123)) == F(t0) + std * bit
            assert one(Wire(bitrate), t0, msg(0x123, ext=True)) == F(t0) + ext * bit
    assert one(Wire(1_000_000), 0, msg(0x123)) == 135 * US
    assert one(Wire(500_000), 0, msg(0x123, ext=True)) == 320 * US
    # fewer bytes: 55 + 10 s bits (Davis); a remote frame carries no data field
    assert one(Wire(1_000_000), 0, msg(0x10, 2)) == 75 * US
    rtr = can.Message(arbitration_id=0x10, is_remote_frame=True, dlc=8, is_extended_id=False)
    assert one(Wire(1_000_000), 0, rtr) == 55 * US
    # any object with the fields a can.Message has
    bare = SimpleNamespace(arbitration_id=0x10, is_extended_id=False, is_fd=False, bitrate_switch=False,
                           dlc=8)
    assert one(Wire(1_000_000), 0, bare) == 135 * US


def test_the_end_time_includes_the_intermission():
    """A frame queued while the wire is busy starts at the end of the last one's intermission,
    which the 135 bits include: back to back, every 135 us, never 138."""
    w = Wire(1_000_000)
    w.queue(0, msg(0x200))
    w.queue(134 * US, msg(0x201))  # during the first frame's intermission
    w.queue(135 * US, msg(0x202))  # at its end
    assert [e for e, _ in w.deliver(1)] == [135 * US, 270 * US, 405 * US]
    w.queue(2, msg(0x100))  # an idle wire: SOF at once
    assert w.next_delivery() == 2 + 135 * US


# --------------------------------------------------------------- 2. arbitration
def test_same_instant_goes_in_id_order():
    w = Wire(1_000_000)
    for fid in (0x300, 0x100, 0x7FF, 0x200, 0x000):
        w.queue(0, msg(fid))
    out = w.deliver(1)
    assert [f.arbitration_id for _, f in out] == [0x000, 0x100, 0x200, 0x300, 0x7FF]
    assert [e for e, _ in out] == [k * 135 * US for k in range(1, 6)]


def test_no_preemption():
    """A lower ID queued while a higher ID is on the wire waits for its end."""
    w = Wire(1_000_000)
    w.queue(0, msg(0x700))
    w.queue(10 * US, msg(0x001))
    w.queue(20 * US, msg(0x002))
    out = w.deliver(1)
    assert [(e, f.arbitration_id) for e, f in out] == [(135 * US, 0x700), (270 * US, 0x001),
                                                       (405 * US, 0x002)]
    assert w.stats[(0x001, False)].max == 260 * US


def test_one_bit_time_after_sof_still_competes():
    """rta's tau_bit: a frame queued less than one bit time after a start of frame still takes part
    in its arbitration (the lower ID wins it); at one bit time it is too late."""
    w = Wire(1_000_000)
    w.queue(0, msg(0x200))
    assert w.next_delivery() == 135 * US  # provisional ...
    w.queue(F(1, 2) * US, msg(0x100))  # ... until time passes the first bit
    out = w.deliver(1)
    assert [(e, f.arbitration_id) for e, f in out] == [(135 * US, 0x100), (270 * US, 0x200)]
    # also once the wire's time has passed the SOF (by less than a bit): the SOF is not yet decided
    w = Wire(1_000_000)
    w.queue(0, msg(0x200))
    assert w.deliver(F(1, 5) * US) == [] and w.busy == F(1, 5) * US
    w.queue(F(1, 2) * US, msg(0x100))
    assert [f.arbitration_id for _, f in w.deliver(1)] == [0x100, 0x200]
    w = Wire(1_000_000)
    w.queue(0, msg(0x200))
    w.queue(1 * US, msg(0x100))
    assert [f.arbitration_id for _, f in w.deliver(1)] == [0x200, 0x100]
    # the same at the SOF that follows a busy wire: queued within a bit of the end of 0x300's frame
    w = Wire(1_000_000)
    w.queue(0, msg(0x300))
    w.queue(1 * US, msg(0x200))
    w.queue(135 * US + F(999, 1000) * US, msg(0x100))
    assert [f.arbitration_id for _, f in w.deliver(1)] == [0x300, 0x100, 0x200]


def test_standard_beats_extended_of_the_same_base_id():
    w = Wire(1_000_000)
    w.queue(0, msg(0x100 << 18, ext=True))
    w.queue(0, msg(0x100))
    w.queue(0, msg((0x0FF << 18) | 0x3FFFF, ext=True))  # a lower base ID wins over both
    out = w.deliver(1)
    assert [(f.arbitration_id, f.is_extended_id) for _, f in out] == [((0x0FF << 18) | 0x3FFFF, True),
                                                                      (0x100, False), (0x100 << 18, True)]
    assert [e for e, _ in out] == [160 * US, 295 * US, 455 * US]


def test_one_id_is_first_in_first_out_and_time_only_moves_forward():
    w = Wire(1_000_000)
    a, b = msg(0x10), msg(0x10)
    w.queue(5 * US, a)
    w.queue(5 * US, b)
    assert w.deliver(140 * US) == [(140 * US, a)] and w.pending == 1
    assert w.deliver(274 * US) == [] and w.next_delivery() == 275 * US
    with pytest.raises(ValueError, match="before the wire's time"):
        w.queue(200 * US, msg(0x1))
    assert w.deliver(275 * US) == [(275 * US, b)] and w.next_delivery() is None


# --------------------------------------------------------------- 3. periodic sets against the RTA
def frame_of(p: PeriodicFrame) -> can.Message:
    return msg(p.id, p.payload, p.extended, p.fd, p.brs)


def run_periodic(frames, bitrate, data_bitrate, horizon, blocker=None):
    """Every frame queued at 0, T, 2T, ... below `horizon` (the critical instant, then periodic),
    and `blocker` (a frame) just early enough, one bit before 0, to win the wire before them."""
    w = Wire(bitrate, data_bitrate)
    if blocker is not None:
        w.queue(-F(1, bitrate), blocker)
    for p in frames:
        for n in range(math.ceil(F(horizon) / F(p.T_s))):
            w.queue(n * F(p.T_s), frame_of(p))
    w.deliver(horizon + 1)
    assert w.pending == 0
    return w


def worst_by_name(w, frames):
    return {p.name: w.stats[(p.id, p.extended)].max for p in frames}


def worst_at_critical_instants(frames, bitrate, data_bitrate):
    """Each frame's worst response over the hyperperiod, with the largest lower-priority frame on
    the wire at 0 (the frame's own critical instant, as the RTA's B_m assumes)."""
    r = analyse(frames, bitrate, data_bitrate)
    by_name = {p.name: p for p in frames}
    H = math.lcm(*(int(F(p.T_s) * 10 ** 9) for p in frames)) * F(1, 10 ** 9)
    worst = {}
    for m, fm in enumerate(r.frames):
        lp = r.frames[m + 1:]
        big = max(lp, key=lambda f: f.C, default=None)
        w = run_periodic(frames, bitrate, data_bitrate, H, frame_of(by_name[big.name]) if big else None)
        worst[fm.name] = w.stats[(fm.id, fm.extended)].max
    return r, worst


SET = [PeriodicFrame("hi", 0x010, MS), PeriodicFrame("fd", 0x080, 2 * MS, 32, fd=True, brs=True),
       PeriodicFrame("ext", 0x100 << 18, F(5, 2) * MS, 8, extended=True),
       PeriodicFrame("std", 0x100, 5 * MS, 4), PeriodicFrame("lo", 0x700, F(5, 2) * MS),
       PeriodicFrame("fdx", 0x1ABCDE, 10 * MS, 64, True, True, True),
       PeriodicFrame("small", 0x7F0, 10 * MS, 0)]


def test_periodic_set_stays_within_the_rta():
    r, worst = worst_at_critical_instants(SET, 500_000, 2_000_000)
    tau = F(1, 500_000)
    assert 0.7 < r.utilization < 1 and all(f.R is not None for f in r.frames)
    for f in r.frames:
        assert worst[f.name] <= f.R, (f.name, worst[f.name], f.R)
    # the highest frame (the 29-bit FD one: base ID 6) is exactly its C and the blocking the wire
    # realised: the largest lower frame, started one bit before it was queued
    top = r.frames[0]
    assert top.name == "fdx" and top.B == max(f.C for f in r.frames[1:])
    assert worst["fdx"] == top.C + (top.B - tau) == top.R - tau
    # this set's critical instants reach every bound but for that bit (the lowest frame, never
    # blocked, its bound): the RTA's miss of "hi" (R 1043 us > D 1 ms) is one on the wire too
    assert all(worst[f.name] == f.R - tau for f in r.frames[:-1]) and worst["small"] == r.frames[-1].R
    assert not r.frame("hi").ok and worst["hi"] > r.frame("hi").D
    # and without the blocker, all released at 0 then periodically: within R too
    w = run_periodic(SET, 500_000, 2_000_000, 10 * MS)
    assert all(worst_by_name(w, SET)[f.name] <= f.R for f in r.frames)


def test_davis_example_with_real_frames_reaches_the_revised_bound():
    """Davis et al. (2007) Section 3's example with real 8-byte frames at 125 kbit/s (C = 135 bits
    = 1.08 ms, periods scaled by C: 2.5 C, 3.5 C, 3.5 C): the second instance of the lowest frame
    is pushed through by the first's non-preemptive transmission and takes 3.5 C, the revised
    analysis's R (the original analysis's R(0) = 3 C is optimistic). On the wire that instance
    loses at t = 5 C to the third instance of the highest frame, queued at that very SOF. A and B
    reach their R (2 C, 3 C: blocking C included) but for the bit the blocker started early."""
    C, tau = F(135, 125_000), F(1, 125_000)
    frames = [PeriodicFrame("A", 0x100, F(5, 2) * C), PeriodicFrame("B", 0x101, F(7, 2) * C),
              PeriodicFrame("C", 0x102, F(7, 2) * C)]
    r = analyse(frames, 125_000)
    assert r.frame("C").R_q == (3 * C, F(7, 2) * C) and r.frame("C").R == F(7, 2) * C
    # all queued at 0, then periodically, over the hyperperiod lcm(2.5, 3.5) C: C's second instance
    w = run_periodic(frames, 125_000, None, F(35, 2) * C)
    assert worst_by_name(w, frames)["C"] == F(7, 2) * C
    _, worst = worst_at_critical_instants(frames, 125_000, None)
    assert worst == {"A": 2 * C - tau, "B": 3 * C - tau, "C": F(7, 2) * C}


def random_set(rng):
    """2 to 12 frames, classic and FD, 11- and 29-bit, no jitter, loaded to between 0.4 and 0.95,
    periods whose hyperperiod is 20 ms."""
    bitrate, data_rate = rng.choice((500_000, 1_000_000)), rng.choice((2_000_000, 5_000_000))
    periods = [F(p, 10) * MS for p in (10, 20, 25, 40, 50, 100, 200)]
    target, frames, ids = rng.uniform(0.4, 0.95), [], set()
    while len(frames) < 12 and (len(frames) < 2 or analyse(frames, bitrate, data_rate).utilization < target):
        ext, fd = rng.random() < 0.3, rng.random() < 0.5
        fid = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        if (fid, ext) not in ids:
            ids.add((fid, ext))
            n = rng.choice((0, 4, 8, 12, 20, 32, 64)) if fd else rng.randrange(9)
            brs = fd and rng.random() < 0.8
            frames.append(PeriodicFrame(f"f{len(frames)}", fid, rng.choice(periods), n, ext, fd, brs))
    while len(frames) > 2 and analyse(frames, bitrate, data_rate).utilization >= 0.97:
        frames.pop()
    return frames, bitrate, data_rate


def test_random_sets_stay_within_the_rta():
    rng = random.Random(7)
    checked = close = 0
    for _ in range(25):
        frames, br, dr = random_set(rng)
        r, worst = worst_at_critical_instants(frames, br, dr)
        if r.utilization >= 1:
            continue
        tau = F(1, br)
        for f in r.frames:
            assert worst[f.name] <= f.R, (f.name, worst[f.name], f.R)
            checked += 1
            close += worst[f.name] >= f.R - tau  # the bound is reached but for the blocker's bit
        assert worst[r.frames[0].name] == r.frames[0].C + max(r.frames[0].B - tau, 0)
    assert checked > 50 and close >= 0.6 * checked, (close, checked)


# --------------------------------------------------------------- 4. overload
def test_overload_backlog_grows_without_bound():
    """Three 135 us frames every 400 us: 405 us of work every 400 us (utilization 1.0125). Queued
    period by period as an engine would, the wire never falls idle and the lowest frame's k-th
    instance (queued at 400 k us) can end no earlier than all the work queued by then,
    (k + 1) 405 us: its response grows by at least 5 us a period, past its 400 us period for good
    (a deadline miss a lockstep run must show), while the RTA bounds the top frame."""
    T = 400 * US
    frames = [PeriodicFrame(f"m{i}", 0x10 + i, T) for i in range(3)]
    r = analyse(frames, 1_000_000)
    assert r.utilization > 1 and r.frames[2].R is None and r.frames[0].R == 270 * US
    w, ends, K = Wire(1_000_000), [], 400
    for k in range(K):
        ends += [e for e, f in w.deliver(k * T) if f.arbitration_id == 0x12]
        for i in range(3):
            w.queue(k * T, msg(0x10 + i))
        assert w.busy == k * T  # never idle
    ends += [e for e, f in w.deliver(K * T * 2) if f.arbitration_id == 0x12]
    resp = [e - k * T for k, e in enumerate(ends)]
    assert len(resp) == K and all(x >= 405 * US + k * 5 * US for k, x in enumerate(resp))
    # the response keeps growing while the frames keep coming (the last ones drain when they stop)
    first, second = max(resp[: K // 2]), max(resp[K // 2:])
    assert second > first + 100 * US and second >= 405 * US + (K - 1) * 5 * US > 5 * T
    assert w.stats[(0x12, False)].max == second
    assert w.stats[(0x10, False)].max <= r.frames[0].R
    assert w.busy == K * 3 * 135 * US


# --------------------------------------------------------------- 5. CAN FD
@pytest.mark.parametrize("n", [0, 8, 17, 20, 64])
@pytest.mark.parametrize("ext", [False, True])
def test_fd_times_are_the_rta_transmission_times(n, ext):
    rates = ((True, 5_000_000), (True, 2_000_000), (False, 5_000_000), (True, None), (True, 3_000_000))
    for brs, data_rate in rates:  # 3 Mbit/s: a data bit of 333 1/3 ns
        w = Wire(1_000_000, data_rate)
        C = transmission_time(n, ext, True, brs, 1_000_000, data_rate)
        assert one(Wire(1_000_000, data_rate), 0, msg(0x55, n, ext, fd=True, brs=brs)) == C
        w.queue(0, msg(0x56, n, ext, fd=True, brs=brs))
        assert w.next_delivery() == C and [e for e, _ in w.deliver(w.next_delivery())] == [C]
        # back to back: the end handed back as it came is exact, on a bit grid finer than the ns too
        w.queue(C, msg(0x55, n, ext, fd=True, brs=brs))
        w.queue(C, msg(0x54, n, ext, fd=True, brs=brs))
        assert w.next_delivery() == 2 * C
        assert [e for e, _ in w.deliver(w.next_delivery())] == [2 * C]
        assert [e for e, _ in w.deliver(3 * C)] == [3 * C]


def test_fd_times_by_published_counts():
    """The bit counts tests/test_rta.py checks against the Linux kernel's can_frame_bits: 712 bits
    for a 64-byte FD frame, 11-bit ID, at one rate; with BRS 33 nominal and 679 data bits."""
    assert worst_case_bits(64, False, True, True) == (33, 679)
    assert one(Wire(1_000_000), 0, msg(0x55, 64, fd=True)) == 712 * US
    assert one(Wire(1_000_000, 5_000_000), 0, msg(0x55, 64, fd=True, brs=True)) == 33 * US + F(679, 5) * US
    assert one(Wire(1_000_000), 0, msg(0x55, 64, fd=True, brs=True)) == 712 * US  # no data rate: nominal


# --------------------------------------------------------------- statistics and the set of buses
def test_statistics_and_utilisation():
    w = Wire(1_000_000)
    for k in range(10):
        w.queue(k * MS, msg(0x20))
        w.queue(k * MS, msg(0x10, 2))
    w.deliver(10 * MS)
    s, hi = w.stats[(0x20, False)], w.stats[(0x10, False)]
    assert (s.count, s.max, s.mean) == (10, (75 + 135) * US, (75 + 135) * US)
    assert (hi.count, hi.max, hi.mean) == (10, 75 * US, 75 * US)
    assert w.busy == 10 * 210 * US and w.busy / (10 * MS) == F(21, 100)  # utilisation over [0, 10 ms]
    w.queue(10 * MS, msg(0x20))
    w.deliver(10 * MS + 50 * US)  # a frame on the wire: its first 50 us count
    assert w.busy == 10 * 210 * US + 50 * US
    assert Wire(1_000_000).stats == {} and w.stats[(0x20, False)].count == 10


def test_wire_set_merges_the_buses_in_time_order():
    ws = WireSet.of({"control": (1_000_000, 5_000_000), "drive": (500_000, None)})
    ws.queue(0, "drive", msg(0x1))
    ws.queue(0, "control", msg(0x2))
    ws.queue(0, "control", msg(0x3))
    assert ws.next_delivery() == 135 * US
    out = ws.deliver(1)
    assert [(e, b, f.arbitration_id) for e, b, f in out] == [
        (135 * US, "control", 0x2), (270 * US, "control", 0x3), (270 * US, "drive", 0x1)]
    assert ws.next_delivery() is None
