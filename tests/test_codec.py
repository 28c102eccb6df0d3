"""Exact bytes of the bench's frames, from the DBC layouts, with an independent CRC."""

import struct
import subprocess
import sys

import cantools
import pytest
from crccheck.crc import Crc8SaeJ1850

from hil.protocol.codec import (ControlCodec, DriveCodec, crc8_j1850, dbc_text, resolve_control_db,
                       resolve_drive_db)
from hil.errors import CrcError, DecodeError, EncodeError, ParseError


@pytest.fixture(scope="module")
def cc():
    return ControlCodec(resolve_control_db(3))


@pytest.fixture(scope="module")
def dc():
    return DriveCodec(resolve_drive_db([0, 1, 5]))


def test_crc8_matches_reference_implementation():
    for data in (b"", b"123456789", bytes(range(20)), b"\xff" * 64):
        assert crc8_j1850(data) == Crc8SaeJ1850.calc(data)


def test_acc_ref_bytes(cc):
    m = cc.acc_ref(1, 12.3456, counter=7)
    assert (m.arbitration_id, m.is_fd, m.is_extended_id) == (0x101, True, False)
    payload = struct.pack("<i", 123456) + bytes([0, 0, 7])  # AccRef LSB 1e-4, Hold, pad, Counter
    crc = Crc8SaeJ1850.calc((0x101).to_bytes(4, "little") + payload)
    assert bytes(m.data) == payload + bytes([crc])


def test_joint_state_bytes_and_resolution(cc):
    m = cc.joint_state(2, counter=300, Q=-1.234567, Qd=0.5, TauDisHat=-3.21, Iq=1.5, Saturated=1)
    assert m.arbitration_id == 0x122 and len(m.data) == 20
    expect = struct.pack("<iiii", -1234567, 500000, -321000, 150000) + bytes([0b10, 0, 300 & 0xFF])
    assert bytes(m.data[:19]) == expect
    assert m.data[19] == Crc8SaeJ1850.calc((0x122).to_bytes(4, "little") + expect)
    q_sig = cc.message("JointState_J0").get_signal_by_name("Q")
    assert q_sig.scale <= 1e-6  # position LSB <= 1e-6 rad


def test_decode_round_trip_and_crc_check(cc):
    m = cc.joint_state(0, counter=9, Q=0.25, Qd=-0.125, TauDisHat=2.0, Iq=0.1)
    lay, sig = cc.decode(m.arbitration_id, bytes(m.data))
    assert lay.base == "JointState" and lay.index == 0
    assert sig["Q"] == pytest.approx(0.25) and sig["Counter"] == 9
    bad = bytearray(m.data)
    bad[0] ^= 0x01
    with pytest.raises(CrcError):
        cc.decode(m.arbitration_id, bytes(bad))
    with pytest.raises(DecodeError):
        cc.decode(m.arbitration_id, bytes(m.data[:10]))
    with pytest.raises(DecodeError):
        cc.decode(0x7AB, b"\x00" * 8)


def test_sim_truth_is_in_the_extended_sim_range_and_grouped():
    from hil.protocol.codec import resolve_sim_db

    cc7 = ControlCodec(resolve_sim_db(7))  # the sim channel's frames, not the control bus's
    assert not any(m.name.startswith("Sim") for m in resolve_control_db(7).messages)
    frames = cc7.grouped("SimTruth", 3, QTrue=[0.1 * j for j in range(7)], QdTrue=[0.0] * 7,
                         TauDis=[-1.5 * j for j in range(7)])
    assert [m.arbitration_id for m in frames] == [0x1FFF0000, 0x1FFF0001]  # 5 joints a frame
    assert all(m.is_extended_id and len(m.data) == 64 for m in frames)
    # joint 6 is slot 1 of group 1: QTrue_1 at bytes 4..8, TauDis_1 at bytes 44..48
    assert struct.unpack_from("<i", frames[1].data, 4)[0] == 600000
    assert struct.unpack_from("<i", frames[1].data, 44)[0] == -900000
    lay, sig = cc7.decode(frames[1].arbitration_id, bytes(frames[1].data))
    assert (lay.base, lay.index, sig["Counter"]) == ("SimTruth", 1, 3) and sig["QTrue_2"] == 0.0


def test_odrive_cansimple_bytes(dc):
    m = dc.set_input_torque(5, 0.5)
    assert (m.arbitration_id, m.is_fd, m.is_extended_id) == ((5 << 5) | 0x0E, False, False)
    assert bytes(m.data) == struct.pack("<f", 0.5) + bytes(4)  # ODrive's DBC: 8-byte commands
    m = dc.encoder_estimates(1, 12.5, -3.25)
    assert m.arbitration_id == (1 << 5) | 0x09 and bytes(m.data) == struct.pack("<ff", 12.5, -3.25)
    m = dc.set_axis_state(0, 8)
    assert m.arbitration_id == 0x07 and bytes(m.data) == struct.pack("<I", 8) + bytes(4)
    m = dc.set_controller_mode(1, 1, 1)
    assert m.arbitration_id == 0x2B and bytes(m.data) == struct.pack("<II", 1, 1)
    m = dc.heartbeat(5, 0x800, 1)
    assert m.arbitration_id == 0xA1 and bytes(m.data) == struct.pack("<IBBBx", 0x800, 1, 0, 0)
    assert dc.estop(1).arbitration_id == 0x22 and len(dc.estop(1).data) == 0
    assert dc.clear_errors(1).arbitration_id == 0x38


def test_encode_errors(cc):
    with pytest.raises(EncodeError):
        cc.encode("NoSuchMessage", {})
    with pytest.raises(ParseError):
        resolve_drive_db([1, 1])
    with pytest.raises(ParseError):
        resolve_control_db(0)


def test_resolved_dbc_loads_in_cantools_and_dumps(tmp_path, cc, dc):
    for name, codec in (("control", cc), ("drive", dc)):
        p = tmp_path / f"{name}.dbc"
        p.write_text(dbc_text(codec.db))
        db = cantools.database.load_file(str(p))
        assert {m.name for m in db.messages} == {m.name for m in codec.db.messages}
        r = subprocess.run([sys.executable, "-m", "cantools", "dump", str(p)], capture_output=True, text=True)
        assert r.returncode == 0 and "Messages" in r.stdout
    fd = {m.name: m.is_fd for m in cantools.database.load_file(str(tmp_path / "control.dbc")).messages}
    assert all(fd.values())


def test_shipped_templates_dump():
    for f in ("dbc/control.dbc", "dbc/odrive_cansimple.dbc"):
        r = subprocess.run([sys.executable, "-m", "cantools", "dump", f], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


def test_compiled_layouts_agree_with_cantools(cc, dc):
    """The struct-compiled codec against cantools' own encode/decode, on every message."""
    import random

    from hil.protocol.codec import CompiledLayout

    rnd = random.Random(3)
    for codec in (cc, dc):
        for m in codec.db.messages:
            fast = CompiledLayout(m)
            for _ in range(20):
                vals = {}
                for s in m.signals:
                    if s.is_float:
                        vals[s.name] = rnd.uniform(-1e3, 1e3)
                    else:
                        lo = -(1 << (s.length - 1)) if s.is_signed else 0
                        hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
                        vals[s.name] = rnd.randint(lo, hi) * s.scale + s.offset
                ref = m.encode(vals, scaling=True, strict=False)
                assert bytes(fast.encode(vals)) == ref, m.name
                dec = m.decode(ref, decode_choices=False)
                got = fast.decode(ref)
                for k, v in dec.items():
                    assert got[k] == pytest.approx(v, rel=1e-6, abs=1e-9), (m.name, k)
                # the recorder's tuple form: cantools' values, in the DBC's signal order
                assert fast.values(ref) == pytest.approx([dec[s.name] for s in m.signals], rel=1e-6, abs=1e-9)


def test_out_of_range_values_saturate_instead_of_wrapping(cc):
    lay, sig = cc.decode(*(lambda m: (m.arbitration_id, bytes(m.data)))(cc.acc_ref(0, 1e9, 1)))
    assert sig["AccRef"] == pytest.approx(214748.3647)


# ----------------------------------------------------------------- the run's E2E data ID
def test_data_id_is_crcd_ahead_of_the_frame_id_and_not_sent():
    a = ControlCodec(resolve_control_db(3), data_id=0x1A2B)
    m = a.acc_ref(1, 12.3456, counter=7)
    payload = struct.pack("<i", 123456) + bytes([0, 0, 7])
    crc = Crc8SaeJ1850.calc(bytes([0x2B, 0x1A]) + (0x101).to_bytes(4, "little") + payload)
    assert bytes(m.data) == payload + bytes([crc])  # the same length: the data ID is not in the frame


def test_a_frame_of_another_data_id_fails_the_check():
    a = ControlCodec(resolve_control_db(3), data_id=0x1A2B)
    b = ControlCodec(resolve_control_db(3), data_id=0x1A2C)
    old = ControlCodec(resolve_control_db(3))  # no data ID: the CRC of logs and nodes from before
    frames = [a.acc_ref(0, 1.0, counter=3), a.joint_state(2, counter=4, Q=0.5),
              a.node_status(0, 1, 2, 5, 0, 0, 5), *a.grouped("MonitorJoint", 6, QCmd=[0.1, 0.2, 0.3])]
    for m in frames:
        a.decode(m.arbitration_id, bytes(m.data))  # its own run passes
        for other in (b, old):
            with pytest.raises(CrcError):
                other.check(m.arbitration_id, bytes(m.data))
    m = old.acc_ref(0, 1.0, counter=3)
    with pytest.raises(CrcError):
        a.check(m.arbitration_id, bytes(m.data))


def test_no_data_id_is_the_pre_data_id_crc(cc):
    m = cc.acc_ref(1, 12.3456, counter=7)
    payload = bytes(m.data[:-1])
    assert m.data[-1] == Crc8SaeJ1850.calc((0x101).to_bytes(4, "little") + payload)


def test_data_id_range_and_parsing():
    from hil.protocol.codec import new_data_id, parse_data_id

    assert parse_data_id("0x1A2B") == parse_data_id("6699") == 0x1A2B
    for bad in ("0x10000", "-1", "x"):
        with pytest.raises(ValueError):
            parse_data_id(bad)
    with pytest.raises(ValueError):
        ControlCodec(resolve_control_db(1), data_id=1 << 16)
    assert all(0 <= new_data_id() <= 0xFFFF for _ in range(100))


@pytest.mark.parametrize("data_id", [None, 0x0000, 0xBEEF])
def test_vectorized_log_crc_check_matches_the_codec_for_every_data_id(data_id):
    """`hil inspect`'s CRC check (numpy, two bytes a step) against the codec's, with the data ID."""
    import numpy as np

    from hil.analysis import crc_ok
    from hil.logfile import Frames

    a = ControlCodec(resolve_control_db(3), data_id=data_id)
    b = ControlCodec(resolve_control_db(3), data_id=0x1234)
    rows = [a.joint_state(1, counter=k, Q=0.01 * k) for k in range(20)] + \
           [b.joint_state(1, counter=k, Q=0.01 * k) for k in range(5)]
    data = np.frombuffer(b"".join(bytes(m.data) for m in rows), np.uint8).reshape(len(rows), -1)
    fr = Frames(np.arange(len(rows), dtype=np.int64), data, True, False)
    crc_byte = a.lookup(0x121).crc_byte
    ok = crc_ok(fr, 0x121, crc_byte, data_id)
    assert ok[:20].all() and not ok[20:].any()


def test_an_infinite_value_is_an_encode_error():
    from hil.errors import EncodeError

    cc = ControlCodec(resolve_control_db(3))
    with pytest.raises(EncodeError, match="AccRef_J0"):
        cc.acc_ref(0, float("inf"), 1)
    with pytest.raises(EncodeError, match="JointState_J1"):
        cc.joint_state(1, 2, Q=float("-inf"))
