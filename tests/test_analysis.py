"""`hil inspect` figures against hand-built logs with known answers (no bench processes).

Each log is made of frames the bench's own codecs encode, written by its own recorder, with
faults planted by hand: a dropped frame (counter gap), a flipped payload byte (E2E CRC), a
duplicated and a reordered frame, a late AccRef, a dropped NodeStatus. Joint trajectories and
disturbances are analytic, so the deviation and DOB figures have closed-form answers.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from hil import analysis
from hil.analysis import (
    can_bitstream,
    counter_check,
    frame_bits,
    frame_bits_exact,
    inspect_log,
    stuff_bits_exact,
)

T = 1e-3  # the scenario's period
N = 1000  # cycles of the main logs: two periods of the 2 Hz trajectory
A, W = 0.5, 2 * math.pi * 2.0  # q_cmd = A sin(W t)
T0 = 0.010  # q = A sin(W t - PHI) with PHI = 2 W T0: |q_cmd - q| peaks exactly at t = T0 (a sample)
PHI = 2 * W * T0
G = 700.0  # the scenario's DOB bandwidth (config.yaml joints[i].g)
LSB_Q = 1e-6  # JointState.Q and MonitorJoint.QCmd resolution (rad)


# ------------------------------------------------------------------ log builder
def q_cmd(t):
    return A * np.sin(W * t)


def q_true(t):
    return A * np.sin(W * t - PHI)


def tau_true(t):
    """A slow disturbance (gravity-like offset plus 2 and 5 Hz terms), Nm."""
    return 5.0 + 10.0 * np.sin(2 * math.pi * 2.0 * t) + 4.0 * np.sin(2 * math.pi * 5.0 * t + 0.4)


def tau_g_continuous(t, g=G):
    """G(s) = g / (s + g) applied to tau_true, in steady state (analytic: gain and phase per term)."""
    out = 5.0
    for amp, f, ph in ((10.0, 2.0, 0.0), (4.0, 5.0, 0.4)):
        w = 2 * math.pi * f
        out = out + amp * g / math.hypot(g, w) * np.sin(w * t + ph - math.atan2(w, g))
    return out


def tau_g_zoh(x, g=G, period=T):
    """G(s) discretized as a ZOH at the period, by plain recursion (independent of the module)."""
    a = math.exp(-g * period)
    y = np.empty(len(x))
    y[0] = x[0]
    for k in range(1, len(x)):
        y[k] = a * y[k - 1] + (1 - a) * x[k - 1]
    return y


def node_status_period() -> int:
    """NodeStatus's cycle time in the DBC, in 1 ms cycles: the hand-built logs send it at that rate."""
    import cantools

    from dbc import CONTROL_DBC

    return cantools.database.load_file(str(CONTROL_DBC)).get_message_by_name("NodeStatus").cycle_time


def build(path: Path, n: int = N, realtime: bool = False, truth: bool = True, node_status_every: int | None = None,
          edit=None, unrecorded: int = 0, events: tuple[tuple[str, dict], ...] = ()) -> list[dict]:
    """Write a 3-joint paper-fig15 log of n cycles; `edit(frames)` may change the frame list
    (each a dict with t (ns), bus, msg, name, k) before it is recorded in time order."""
    node_status_every = node_status_every or node_status_period()
    from hil import config
    from hil.runtime.spec import BenchSpec
    from hil.recorder.writer import MCAPRecorder, run_attachments, run_metadata

    cfg, _ = config.load("paper-fig15")
    cfg.duration_s = n * T
    spec = BenchSpec.build(cfg, {"*": "udp"}, lockstep=not realtime)
    cc, dc, sc = spec.control, spec.drive, spec.sim_codec
    t0 = 1_700_000_000_000_000_000
    tk = np.arange(n) * T
    q_c = [q_cmd(tk), 0.2 * np.sin(W * tk), np.full(n, 0.3)]
    q = [q_true(tk), 0.2 * np.sin(W * tk) - 1e-4, np.full(n, 0.3)]
    tau = [tau_true(tk), tau_true(tk), np.full(n, -2.0)]
    hat = [tau_g_continuous(tk), tau_g_zoh(tau_true(tk)), np.full(n, -2.0)]
    frames: list[dict] = []

    def add(dt_us: float, bus: str, msg, name: str, k: int) -> None:
        frames.append({"t": t0 + k * 1_000_000 + int(dt_us * 1000), "bus": bus, "msg": msg, "name": name, "k": k})

    for k in range(n):
        for j in range(3):
            add(10 * j, spec.drive_bus(j), dc.encoder_estimates(j, float(q[j][k]) * 15.9, 0.1), f"Axis{j}_Get_Encoder_Estimates", k)
        if k % 10 == 0:
            for j in range(3):
                add(40 + 10 * j, spec.drive_bus(j), dc.heartbeat(j, 0, 8), f"Axis{j}_Heartbeat", k)
        for j in range(3):
            add(100 + 30 * j, spec.drive_bus(j), dc.set_input_torque(j, 0.01), f"Axis{j}_Set_Input_Torque", k)
            add(110 + 30 * j, "control", cc.joint_state(j, k, Q=float(q[j][k]), Qd=0.0,
                                                        TauDisHat=float(hat[j][k]), Iq=0.1), f"JointState_J{j}", k)
        for j in range(3):
            add(400 + 10 * j, "control", cc.acc_ref(j, 0.5, k), f"AccRef_J{j}", k)
        for m in cc.grouped("MonitorJoint", k, QCmd=[float(x[k]) for x in q_c], QdCmd=[0.0] * 3):
            add(440, "control", m, "MonitorJoint_G0", k)
        if truth:
            for m in sc.grouped("SimTruth", k, QTrue=[float(x[k]) for x in q], QdTrue=[0.0] * 3,
                                TauDis=[float(x[k]) for x in tau]):
                add(600, "sim", m, "SimTruth_G0", k)
            add(620, "sim", sc.encode("SimTick", {"Cycle": k, "Applied": 7}, k), "SimTick", k)
        if k % node_status_every == 0:
            add(700, "control", cc.node_status(0, 1, 1, k, 0, 0, k // node_status_every), "NodeStatus_0", k)
    if edit is not None:
        edit(frames)
    rec = MCAPRecorder(path, spec.codecs, run_metadata(spec), run_attachments(spec))
    for f in sorted(frames, key=lambda f: f["t"]):  # receive order is time order
        f["msg"].timestamp = f["t"] / 1e9
        rec.record(f["bus"], f["msg"])
    for name, fields in events:
        rec.event(name, **fields)
    rec.stats["drive"].unrecorded_at_stop = unrecorded  # as a lagging recorder counts them at its stop
    rec.stop()
    return frames


def find(frames: list[dict], name: str, k: int) -> dict:
    return next(f for f in frames if f["name"] == name and f["k"] == k)


CORRUPT_K = 300  # JointState_J0 of this cycle gets a flipped byte


def plant_faults(frames: list[dict]) -> None:
    from hil import config
    from hil.runtime.spec import BenchSpec

    frames.remove(find(frames, "AccRef_J1", 200))  # a counter gap
    bad = find(frames, "JointState_J0", CORRUPT_K)["msg"]
    bad.data[3] ^= 0x40  # Q's top byte: +-1073 rad if anyone used it; the E2E CRC now fails
    frames.remove(find(frames, "NodeStatus_0", 30 * node_status_period()))  # a gap of two cycle times
    cfg, _ = config.load("paper-fig15")
    cc = BenchSpec.build(cfg, {"*": "udp"}).control
    dup = find(frames, "JointState_J2", 100)
    frames.append({**dup, "t": dup["t"] + 5_000, "msg": cc.joint_state(2, 100, Q=0.3, Qd=0.0, TauDisHat=-2.0, Iq=0.1)})
    a, b = find(frames, "AccRef_J2", 400), find(frames, "AccRef_J2", 401)
    a["t"], b["t"] = b["t"], a["t"]  # cycle 401's AccRef arrives first


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "clean.mcap"
    frames = build(path)
    return path, frames, inspect_log(path)


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "faulty.mcap"
    build(path, edit=plant_faults)
    return inspect_log(path)


@pytest.fixture(scope="module")
def realtime(tmp_path_factory):
    """Realtime mode: cycle 300's AccRef_J0 arrives 0.2 ms after sample 301; NodeStatus 300 dropped."""

    def late(frames):
        find(frames, "AccRef_J0", 300)["t"] += 1_000_000 - 200_000  # from +0.4 ms to +1.2 ms
        frames.remove(find(frames, "NodeStatus_0", 30 * node_status_period()))

    path = tmp_path_factory.mktemp("logs") / "realtime.mcap"
    build(path, realtime=True, edit=late)
    return inspect_log(path)


# ------------------------------------------------------------------ integrity
def test_the_text_report_names_the_periods_a_realtime_emulator_did_not_run(tmp_path):
    from hil.analysis.text import render_text

    path = tmp_path / "stalled.mcap"
    build(path, n=100, realtime=True, events=(
        ("skipped", {"node": "emulator", "cycle": 20, "count": 2}), ("skipped", {"node": "emulator", "cycle": 50,
                                                                               "count": 3}),
        ("slipped", {"node": "emulator", "cycle": 80, "count": 4, "shift_s": 0.004})))
    text = render_text(inspect_log(path), width=200)
    assert "emulator: 5 periods skipped after stalls" in text and "4 slipped" in text
    build(path, n=100, realtime=True)
    assert "periods skipped" not in render_text(inspect_log(path), width=200)


def test_clean_log_has_no_faults(clean):
    r = clean[2]
    assert r["cycles"] == N and r["duration_s"] == pytest.approx(N * T)
    assert r["run"]["mode"] == "lockstep"
    f = r["frames"]
    assert (f["lost"], f["duplicated"], f["out_of_order"], f["corrupt"]) == (0, 0, 0, 0)
    assert r["timing"]["cycle_time_violations"] == 0 and r["timing"]["deadline_misses"] == 0
    # every message with a DBC cycle time has an entry, drive-bus messages too
    pm = f["per_message"]
    assert pm["Axis0_Heartbeat"] == {"frames": N // 10, "cycle_time_ms": 10, "cycle_time_violations": 0}
    assert pm["Axis2_Set_Input_Torque"]["cycle_time_ms"] == 1
    assert pm["NodeStatus_0"]["cycle_time_ms"] == node_status_period() and pm["AccRef_J0"]["frames"] == N


def test_counter_gap_is_one_lost_frame(faulty):
    f = faulty["frames"]
    assert f["lost"] == 1
    assert f["per_message"]["AccRef_J1"]["lost"] == 1 and f["per_message"]["AccRef_J1"]["frames"] == N - 1
    assert all(v.get("lost", 0) == 0 for k, v in f["per_message"].items() if k != "AccRef_J1")


def test_corrupt_frame_is_counted_and_not_used(faulty):
    f = faulty["frames"]
    assert f["corrupt"] == 1 and f["per_message"]["JointState_J0"]["corrupt"] == 1
    assert f["per_message"]["JointState_J0"]["lost"] == 0  # it arrived; it is corrupt, not lost
    # the deviation of joint 0 is the analytic one over the other cycles: the corrupt Q
    # (off by 1073 rad) never enters it
    k = np.array([i for i in range(N) if i != CORRUPT_K])
    e = q_cmd(k * T) - q_true(k * T)
    d = faulty["deviation"]["joint"]["base_yaw"]
    assert d["max"] == pytest.approx(np.max(np.abs(e)), abs=1.5 * LSB_Q)
    assert d["rms"] == pytest.approx(np.sqrt(np.mean(e ** 2)), abs=1.5 * LSB_Q)
    assert faulty["timing"]["node_latency_ms"]["servo0"]["max"] < 1.0


def test_duplicated_and_out_of_order_frames(faulty):
    pm = faulty["frames"]["per_message"]
    assert (pm["JointState_J2"]["duplicated"], pm["JointState_J2"]["lost"], pm["JointState_J2"]["out_of_order"]) == (1, 0, 0)
    # 399 401 400 402: one frame out of order, nothing lost, nothing duplicated
    assert (pm["AccRef_J2"]["out_of_order"], pm["AccRef_J2"]["lost"], pm["AccRef_J2"]["duplicated"]) == (1, 0, 0)
    assert faulty["frames"]["duplicated"] == 1 and faulty["frames"]["out_of_order"] == 1


def test_counter_check_by_hand():
    c = np.array
    assert counter_check(c([5, 6, 7, 8])) == {"lost": 0, "duplicated": 0, "out_of_order": 0}
    assert counter_check(c([5, 6, 8, 9])) == {"lost": 1, "duplicated": 0, "out_of_order": 0}
    assert counter_check(c([5, 7, 6, 8])) == {"lost": 0, "duplicated": 0, "out_of_order": 1}
    assert counter_check(c([5, 6, 6, 7])) == {"lost": 0, "duplicated": 1, "out_of_order": 0}
    assert counter_check(c([254, 255, 0, 2])) == {"lost": 1, "duplicated": 0, "out_of_order": 0}  # wraps


# ------------------------------------------------------------------ timing
def test_late_accref_is_one_deadline_miss(realtime):
    assert realtime["run"]["mode"] == "realtime"
    assert realtime["timing"]["deadline_misses"] == 1
    assert realtime["frames"]["lost"] == 0


def test_cycle_time_violations_realtime(realtime):
    pm = realtime["frames"]["per_message"]
    # NodeStatus_0 at its cycle time with one missing: one gap of twice it (> 1.5 x)
    assert pm["NodeStatus_0"]["cycle_time_violations"] == 1
    # the late AccRef_J0 leaves a 1.8 ms gap before it (> 1.5 ms) and 0.2 ms after it
    assert pm["AccRef_J0"]["cycle_time_violations"] == 1
    assert realtime["timing"]["cycle_time_violations"] == 2


def test_cycle_time_violations_lockstep(faulty):
    pm = faulty["frames"]["per_message"]
    assert pm["NodeStatus_0"]["cycle_time_violations"] == 1  # two cycle times without one
    assert pm["AccRef_J1"]["cycle_time_violations"] == 1  # the counter gap: 2 cycles > 1
    assert pm["JointState_J0"]["cycle_time_violations"] == 1  # the corrupt frame is no reception
    assert pm["AccRef_J2"]["cycle_time_violations"] == 0  # reordered, but every cycle has one
    assert pm["JointState_J2"]["cycle_time_violations"] == 0  # a duplicate is no gap
    assert faulty["timing"]["cycle_time_violations"] == 3


def test_cycle_time_violations_unit():
    ts = np.array([0, 1_000_000, 2_000_000, 5_000_000])  # samples at 0, 1, 2, 5 ms
    t = np.array([100, 1_100_000, 5_100_000])  # cycles 0, 1, 5 (bench time)
    assert analysis.cycle_time_violations(t, 1, True, ts, 1e-3) == 1
    assert analysis.cycle_time_violations(t, 1, False, ts, 1e-3) == 1  # 4 ms > 1.5 ms
    assert analysis.cycle_time_violations(np.array([0, 1_400_000, 2_900_000]), 1, False, ts, 1e-3) == 0
    assert analysis.cycle_time_violations(t, 1, True, ts, 1e-3, cycle=np.array([7, 8, 9])) == 0


# ------------------------------------------------------------------ deviation
def test_deviation_against_the_analytic_trajectory(clean):
    # e(t) = A sin(Wt) - A sin(Wt - PHI) = 2 A sin(PHI/2) cos(Wt - PHI/2): over whole periods
    # its rms is 2 A sin(PHI/2) / sqrt(2), its peak 2 A sin(PHI/2) (at t = T0, a sample)
    amp = 2 * A * math.sin(PHI / 2)
    d = clean[2]["deviation"]["joint"]["base_yaw"]
    assert d["rms"] == pytest.approx(amp / math.sqrt(2), abs=1.5 * LSB_Q)
    assert d["max"] == pytest.approx(amp, abs=1.5 * LSB_Q)
    assert d["final"] == pytest.approx(abs(amp * math.cos(W * (N - 1) * T - PHI / 2)), abs=1.5 * LSB_Q)
    s = clean[2]["deviation"]["joint"]["shoulder"]
    assert s["rms"] == pytest.approx(1e-4, abs=1.5 * LSB_Q) and s["final"] == pytest.approx(1e-4, abs=1.5 * LSB_Q)


# ------------------------------------------------------------------ bus load
def test_worst_case_bits_as_canbusload():
    assert frame_bits(8, False, False, 1_000_000, None) == 8 * 8 + 44 + (34 + 64 - 1) // 4 == 132
    assert frame_bits(4, False, False, 1_000_000, None) == 4 * 8 + 44 + (34 + 32 - 1) // 4 == 92
    assert frame_bits(8, False, True, 1_000_000, None) == 8 * 8 + 64 + (54 + 64 - 1) // 4 == 157
    assert frame_bits(8, False, False, 1_000_000, None, stuffing="none") == 108
    # CAN FD, 8 bytes, 11-bit id, 1/5 Mbit/s: arbitration SOF..BRS 17 + (17-1)//4 = 21 nominal;
    # data phase ESI+DLC+data 69 + (69-1)//4 = 86, stuff count 4, CRC-17, 6 fixed stuff bits
    # = 113 at 5 Mbit/s = 22.6; tail (CRC delimiter, ACK, ACK delimiter, EOF) 10
    assert frame_bits(8, True, False, 1_000_000, 5_000_000) == pytest.approx(21 + 22.6 + 10)
    # 20-byte FD frame: CRC-21 and 7 fixed stuff bits; a 13-byte payload goes out as 16
    assert frame_bits(20, True, False, 1e6, 1e6, "none") == 17 + (5 + 160 + 4 + 21 + 7) + 10
    assert frame_bits(13, True, False, 1e6, 1e6, "none") == frame_bits(16, True, False, 1e6, 1e6, "none")


def test_load_pct_of_a_known_log(clean):
    _, frames, r = clean
    drive = r["buses"]["drive"]
    # the drive bus carries axes 0 and 1 (axis 2 is on drive1): per cycle 2 encoder estimates
    # (8 bytes, 132 bits) and 2 torques (as long as the DBC lays them out: 4 bytes are 92 bits,
    # 8 bytes 132); every 10th cycle 2 heartbeats (8 bytes): bits per 1 ms over 1 Mbit/s
    assert drive["frames"] == N * 4 + N // 10 * 2 and r["buses"]["drive1"]["frames"] == N * 2 + N // 10
    torque = len(find(frames, "Axis0_Set_Input_Torque", 0)["msg"].data)
    assert drive["load_pct"] == pytest.approx(100 * (2 * 132 + 2 * frame_bits(torque, False, False, 10**6, None)
                                                     + 2 * 132 / 10) * 1e3 / 1e6)
    assert drive["messages"]["Axis0_Get_Encoder_Estimates"]["bits_worst"] == 132
    # exact: every frame's own bit stream (the reference), all frames (fewer than the sample)
    bits = [can_bitstream(f["msg"].arbitration_id, bytes(f["msg"].data)).nominal_equivalent(1_000_000, None)
            for f in frames if f["bus"] == "drive"]
    assert drive["load_exact_pct"] == pytest.approx(100 * sum(bits) / (N * T) / 1e6, rel=1e-12)
    assert drive["load_exact_pct"] < drive["load_pct"]
    assert drive["stuffing_sample_frames"] == analysis.STUFF_SAMPLE
    enc = drive["messages"]["Axis0_Get_Encoder_Estimates"]
    assert enc["stuffing_sampled"] == N and 108 <= enc["bits_exact"] <= 132
    ctl = r["buses"]["control"]
    cbits = [can_bitstream(f["msg"].arbitration_id, bytes(f["msg"].data), True, f["msg"].is_extended_id)
             .nominal_equivalent(1_000_000, 5_000_000) for f in frames if f["bus"] == "control"]
    assert ctl["load_exact_pct"] == pytest.approx(100 * sum(cbits) / (N * T) / 1e6, rel=1e-12)


def test_exact_stuffing_of_an_all_zero_frame():
    # Classic 11-bit id 0, DLC 8, data 8 x 0x00. Unstuffed: SOF 0, id 00000000000, RTR 0, IDE 0,
    # r0 0 (15 zeros), DLC 1000, 64 data zeros, CRC-15 = 0x145B = 001010001011011.
    # - the first 15 zeros: a stuff bit (1) after the 5th, 10th and 15th: 3
    # - that last stuff 1 and the DLC's 1 make a run of two 1s: none
    # - DLC 000 + 64 data zeros = 67 zeros: one after every 5th, 67 // 5 = 13, 2 zeros left over
    # - the CRC starts 00 (run 4 with those two), then 1010001011011: no run of 5: none
    # 3 + 13 = 16 stuff bits; 44 + 64 + 16 = 124 bits
    fb = can_bitstream(0, bytes(8))
    assert fb.crc == 0x145B == _crc15_by_hand([0] * 15 + [1, 0, 0, 0] + [0] * 64)
    assert fb.dynamic_stuff == 16 and len(fb.bits) == 124
    assert fb.nominal_equivalent(1_000_000, None) == 124
    arb, data = stuff_bits_exact(0, np.zeros((3, 8), np.uint8), False, False)
    assert list(arb) == [16, 16, 16] and list(data) == [0, 0, 0]


def test_a_frame_without_runs_of_five_has_no_stuff_bits():
    # id 0x155, data cc cc d2 69 4b 4b 69 96: SOF..CRC (CRC-15 0x2E4B) never has 5 equal bits
    data = bytes.fromhex("ccccd2694b4b6996")
    raw = [0] + _b(0x155, 11) + [0, 0, 0] + _b(8, 4) + [b for x in data for b in _b(x, 8)]
    crc = _crc15_by_hand(raw)
    assert crc == 0x2E4B and _longest_run(raw + _b(crc, 15)) < 5
    fb = can_bitstream(0x155, data)
    assert fb.dynamic_stuff == 0 and len(fb.bits) == 108 == frame_bits(8, False, False, 1e6, None, "none")
    assert stuff_bits_exact(0x155, np.frombuffer(data, np.uint8)[None, :], False, False)[0][0] == 0
    # CAN FD: id 0x555, 8 x 0x55: SOF..data alternate, no dynamic stuff bits; the frame is then
    # exactly frame_bits without stuffing (stuff count and CRC field are fixed-stuffed)
    fd = can_bitstream(0x555, bytes([0x55] * 8), is_fd=True)
    assert fd.dynamic_stuff == 0 and fd.fixed_stuff == 6
    assert fd.nominal_equivalent(1_000_000, 5_000_000) == pytest.approx(
        frame_bits(8, True, False, 1_000_000, 5_000_000, "none"))


def test_vectorized_stuffing_equals_the_reference():
    rng = np.random.default_rng(7)
    for is_fd, is_ext, nb, fid in [(False, False, 8, 0x009), (False, True, 8, 0x1ABCDE0), (False, False, 4, 0x00E),
                                   (False, False, 0, 0x002), (True, False, 20, 0x120), (True, False, 64, 0x140),
                                   (True, True, 64, 0x1FFF0000), (True, True, 8, 0x1FFF0100), (True, False, 12, 0x700)]:
        # random payloads and payloads with long runs (0x00 / 0xFF / nibbles)
        data = np.concatenate([rng.integers(0, 256, (40, nb), dtype=np.uint8),
                               rng.choice(np.array([0, 255, 15, 240], np.uint8), (40, nb))])
        arb, dat = stuff_bits_exact(fid, data, is_fd, is_ext)
        ex = frame_bits_exact(fid, data, is_fd, is_ext, 1_000_000, 5_000_000 if is_fd else None)
        for row, a, d, e in zip(data, arb, dat, ex):
            fb = can_bitstream(fid, bytes(row), is_fd, is_ext)
            assert a + d == fb.dynamic_stuff
            assert e == pytest.approx(fb.nominal_equivalent(1_000_000, 5_000_000 if is_fd else None))
            stuffed = fb.bits[: fb.arb_bits + fb.data_bits]
            if not is_fd:
                assert _longest_run(stuffed) <= 5  # the stuffed region never has 6 equal bits
            assert fb.nominal_equivalent(1e6, 1e6) <= frame_bits(len(row), is_fd, is_ext, 1e6, 1e6)


# ------------------------------------------------------------------ DOB
def test_dob_lag_against_g(clean):
    dob = clean[2]["dob"]
    # joint 0: tau_dis_hat = G(s) tau_dis in continuous time; G's delay at 2 and 5 Hz is
    # atan(w/g)/w = 1.4284 / 1.4270 ms, its low-frequency group delay 1/g = 1.4286 ms
    d = dob["base_yaw"]
    assert d["expected_lag_ms"] == pytest.approx(1e3 / G)
    assert d["lag_ms"] == pytest.approx(1e3 / G, abs=0.02)
    assert d["lag_xcorr_peak"] > 0.999 and "lag_at_search_limit" not in d
    assert d["rms_error_vs_G_foh_nm"] < 0.01  # ramp invariant: near exact for a smooth tau_dis
    # the ZOH reads the input one hold late: about T/2 behind the continuous G(s)
    assert 0.02 < d["rms_error_vs_G_nm"] < 0.2
    # joint 1: tau_dis_hat is exactly the ZOH-discretized G(s) of tau_dis (quantized to 1e-5 Nm)
    s = dob["shoulder"]
    assert s["rms_error_vs_G_nm"] < 1e-5
    # whose low-frequency delay is that of (1 - a) z^-1 / (1 - a z^-1), a = exp(-gT):
    # 1 + a / (1 - a) = 1 / (1 - a) samples = 1.987 ms at gT = 0.7 (1/g + T/2 only for gT << 1)
    assert s["lag_ms"] == pytest.approx(1e3 * T / (1 - math.exp(-G * T)), abs=0.02)
    # joint 2: a constant disturbance has no lag to measure; the rest is there
    e = dob["elbow"]
    assert "lag_ms" not in e and e["rms_error_nm"] < 1e-5 and e["rms_error_vs_G_nm"] < 1e-5


def test_no_simtruth_no_dob(tmp_path):
    path = tmp_path / "notruth.mcap"
    build(path, n=100, truth=False)
    r = inspect_log(path)
    assert r["dob"] == {} and r["cycles"] == 100
    assert set(r["deviation"]["joint"]) == {"base_yaw", "shoulder", "elbow"}


def test_first_order_recursion():
    rng = np.random.default_rng(3)
    u = rng.normal(size=1000)
    y = np.empty(1000)
    y[0] = 2.0
    for k in range(1, 1000):
        y[k] = 0.5 * y[k - 1] + u[k]
    assert np.max(np.abs(analysis.first_order(u, 0.5, 2.0) - y)) < 1e-12


def test_xcorr_lag_subsample():
    t = np.arange(3000) * 1e-3
    x = np.sin(2 * math.pi * 3 * t) + 0.5 * np.sin(2 * math.pi * 7 * t)
    y = np.sin(2 * math.pi * 3 * (t - 2.3e-3)) + 0.5 * np.sin(2 * math.pi * 7 * (t - 2.3e-3))
    lag, peak, at_limit = analysis.xcorr_lag(x, y, 20)
    assert lag == pytest.approx(2.3, abs=0.01) and peak > 0.999 and not at_limit


# ------------------------------------------------------------------ fast paths, against plain numpy
def test_pairing_and_counters_against_np_unique():
    """The in-order fast paths of unwrap, paired and counter_check give np.unique's answers."""
    rng = np.random.default_rng(5)

    def unwrap_ref(c):
        d = np.diff(c.astype(np.int64)) % 256
        return np.concatenate([[int(c[0])], int(c[0]) + np.cumsum(np.where(d > 128, d - 256, d))])

    for trial in range(300):
        n = rng.integers(10, 300)
        steps = rng.choice([1, 1, 1, 1, 0, 2, -1, 128], n) if trial % 2 else np.ones(n, int)
        c = ((np.cumsum(steps) + rng.integers(0, 256)) % 256).astype(float)
        k = unwrap_ref(c)
        assert np.array_equal(analysis.unwrap(c), k)
        other = np.delete(c, rng.integers(0, len(c), 3)) if trial % 3 else c
        common, idx = analysis.paired(c, other)
        ref = np.intersect1d(k, unwrap_ref(other))
        assert np.array_equal(common, ref)
        for cc, i in zip((c, other), idx):
            uk, first = np.unique(unwrap_ref(cc), return_index=True)
            assert np.array_equal(i, first[np.searchsorted(uk, ref)])
        _, first = np.unique(k, return_index=True)
        assert counter_check(c)["duplicated"] == len(k) - len(first)
        assert counter_check(c)["lost"] == int(k.max() - k.min() + 1 - len(first))


def test_crc_two_bytes_a_step_against_the_codec():
    from hil.protocol.codec import crc8_j1850

    rng = np.random.default_rng(6)
    for width in (2, 8, 12, 20, 63, 64):
        data = rng.integers(0, 256, (300, width), dtype=np.uint8)
        good = rng.random(300) < 0.5
        for row in range(300):  # the right CRC, or one bit off
            crc = crc8_j1850((0x140).to_bytes(4, "little") + bytes(data[row, :-1]))
            data[row, -1] = crc if good[row] else crc ^ 1
        fr = analysis.Frames(np.arange(300), data, True, False)
        assert np.array_equal(analysis.crc_ok(fr, 0x140, width - 1), good)


def test_blocked_first_order_is_the_recursion():
    """first_order (blocked matrix products) is y[k] = a y[k-1] + u[k], y[0] = y0, at every
    length around its block and piece boundaries."""
    rng = np.random.default_rng(7)
    a = 0.5
    for n in (1, 2, 64, 65, 64 * 32 + 1, 64 * 65 + 1, 64 * 147 + 19, 64 * 200):
        u = rng.normal(size=n)
        y = np.empty(n)
        y[0] = 0.25
        for k in range(1, n):
            y[k] = a * y[k - 1] + u[k]
        assert np.allclose(analysis.first_order(u, a, 0.25), y, rtol=1e-12, atol=1e-12), n


def test_summary_as_the_mcap_reader_reads_it(clean):
    from mcap.reader import make_reader

    with open(clean[0], "rb") as fh:
        ours = analysis._summary(fh)
        fh.seek(0)
        lib = make_reader(fh).get_summary()
    assert ours.chunk_indexes == lib.chunk_indexes and ours.channels == lib.channels
    assert ours.metadata_indexes == lib.metadata_indexes and ours.attachment_indexes == lib.attachment_indexes
    assert ours.statistics == lib.statistics and ours.schemas == lib.schemas


def test_median_and_percentiles_as_numpy():
    x = np.tile(np.array([999936, 999936, 1000192, 999936]), 1001)[:-1]  # periodic steps, odd length
    assert analysis._median(x) == float(np.median(x)) and analysis._median(x[:-1]) == float(np.median(x[:-1]))
    y = np.random.default_rng(8).normal(size=1001) * 1e6
    s = analysis._stats_ms(y, ("mean", "p50", "p99", "max"))
    assert s == {"mean": float(np.mean(y / 1e6)), "p50": float(np.percentile(y / 1e6, 50)),
                 "p99": float(np.percentile(y / 1e6, 99)), "max": float(np.max(y / 1e6))}


# ------------------------------------------------------------------ helpers
def _b(v: int, n: int) -> list[int]:
    return [(v >> i) & 1 for i in range(n - 1, -1, -1)]


def _crc15_by_hand(bits: list[int]) -> int:
    """CRC-15/CAN bit by bit: x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1, init 0."""
    crc = 0
    for b in bits:
        nxt = b ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _longest_run(bits: list[int]) -> int:
    best = run = 1
    for a, b in itertools.pairwise(bits):
        run = run + 1 if a == b else 1
        best = max(best, run)
    return best


def test_frames_left_unrecorded_at_stop_are_reported(tmp_path, clean):
    """A recorder that lagged counts what it could not take at its stop; inspect reports it."""
    assert clean[2]["frames"]["unrecorded_at_stop"] == 0
    path = tmp_path / "lagged.mcap"
    build(path, n=200, unrecorded=7)
    r = inspect_log(path)
    assert r["buses"]["drive"]["unrecorded_at_stop"] == 7 and r["frames"]["unrecorded_at_stop"] == 7
    assert any("7 frames were still queued" in w for w in r["warnings"])


def test_frames_held_up_longer_than_the_counter_spans_are_late_not_lost(tmp_path):
    """A bus blocked for 300 ms (a babbling node, on the wire model or a real CAN bus): every
    JointState_J1 from cycle 200 on waits in its sender's queue, then the backlog drains at 10
    frames a millisecond until it has caught up. Nothing was lost, though the 8-bit counter
    cannot tell a 300 ms wait from 256 lost frames: the draining backlog after it does."""
    def held_up(frames):
        t_free = frames[0]["t"] + 500 * 1_000_000  # the bus is free again at cycle 500
        for f in frames:
            if f["name"] == "JointState_J1" and f["k"] >= 200:
                f["t"] = max(f["t"], t_free + (f["k"] - 200) * 100_000)

    path = tmp_path / "held_up.mcap"
    build(path, realtime=True, edit=held_up)
    js = inspect_log(path)["frames"]["per_message"]["JointState_J1"]
    assert (js["lost"], js["out_of_order"], js["duplicated"], js["frames"]) == (0, 0, 0, N)


def test_a_realtime_gap_its_sender_declared_is_not_sent_and_not_lost(tmp_path):
    """Realtime nodes skip frames by design (acting on the freshest input) and say so
    (`not_sent` events; the emulator's `skipped` periods have no sim frames): those gaps are
    `not_sent`; a gap nobody declared, in the same message, is still a loss."""
    def gaps(frames):
        frames[:] = [f for f in frames if not (
            (f["name"] == "JointState_J0" and (100 <= f["k"] < 103 or f["k"] == 300))
            or (f["name"] in ("SimTick", "SimTruth_G0") and 200 <= f["k"] < 204))]

    path = tmp_path / "declared.mcap"
    build(path, realtime=True, edit=gaps, events=(
        ("not_sent", {"node": "servo0", "message": "JointState_J0", "ranges": [[100, 3]]}),
        ("skipped", {"node": "emulator", "cycle": 200, "count": 4}),
        ("not_sent", {"node": "servo1", "message": "JointState_J1"})))  # no ranges: declares nothing
    f = inspect_log(path)["frames"]
    pm = f["per_message"]
    assert (pm["JointState_J0"]["lost"], pm["JointState_J0"]["not_sent"]) == (1, 3)
    for sim in ("SimTick", "SimTruth_G0"):
        assert (pm[sim]["lost"], pm[sim]["not_sent"]) == (0, 4)
    assert (pm["JointState_J1"]["lost"], pm["JointState_J1"]["not_sent"]) == (0, 0)
    assert (f["lost"], f["not_sent"]) == (1, 3 + 4 + 4)


def test_a_loss_longer_than_the_counter_is_resolved_by_time_in_realtime(tmp_path):
    """300 AccRef_J1 frames lost in a row: more than the 8-bit counter spans. In a realtime log,
    whose cycles follow the wall clock, the frame times resolve it; the 8-bit gap alone would
    say 300 - 256 = 44."""
    def burst(frames):
        frames[:] = [f for f in frames if not (f["name"] == "AccRef_J1" and 200 <= f["k"] < 500)]

    path = tmp_path / "burst.mcap"
    build(path, realtime=True, edit=burst)
    r = inspect_log(path)
    assert r["frames"]["per_message"]["AccRef_J1"]["lost"] == 300
    assert r["frames"]["per_message"]["AccRef_J0"]["lost"] == 0


def test_frames_a_senders_full_transmit_queue_refused_are_counted_per_bus(tmp_path):
    """`tx_refused` events are cumulative per node and bus: the last (largest) of each counts,
    summed over the nodes; they stay among `lost` (no receiver had them), and a malformed
    record counts nothing."""
    def refused(frames):
        frames[:] = [f for f in frames if not (f["name"] == "AccRef_J0" and 50 <= f["k"] < 52)]

    path = tmp_path / "refused.mcap"
    build(path, edit=refused, events=(
        ("tx_refused", {"node": "controller", "bus": "control", "frames": 1, "ids": {"0x101": 1}}),
        ("tx_refused", {"node": "controller", "bus": "control", "frames": 2, "ids": {"0x101": 2}}),
        ("tx_refused", {"node": "servo1", "bus": "control", "frames": 3, "ids": {"0x111": 3}}),
        ("tx_refused", {"node": "servo1", "bus": "drive", "frames": "many"})))
    r = inspect_log(path)
    assert r["frames"]["refused"] == 5
    assert (r["buses"]["control"]["refused"], r["buses"]["drive"]["refused"]) == (5, 0)
    assert r["frames"]["per_message"]["AccRef_J0"]["lost"] == 2
