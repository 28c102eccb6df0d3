"""Integrity of the control frames: the E2E CRC-8 of every frame (vectorized) and the rolling
counters (lost, duplicated, out-of-order frames)."""

from __future__ import annotations

import numpy as np

from hil.analysis.decode import _field
from hil.analysis.pairing import _increasing, unwrap
from hil.logfile import SIM_BUS, Frames
from hil.logfile.events import not_sent_cycles
from hil.protocol.codec import crc8_j1850, data_id_bytes


def _crc8_table() -> np.ndarray:
    """The byte table of the bench's CRC-8 (SAE J1850), taken from the codec's own function."""
    # crc8_j1850 of one byte b, from init 0xFF, is T[0xFF ^ b] ^ 0xFF: invert that to get T
    table = np.zeros(256, dtype=np.uint8)
    for b in range(256):
        table[0xFF ^ b] = crc8_j1850(bytes([b])) ^ 0xFF
    return table


_CRC_T = _crc8_table()
# two bytes a lookup: for state s and bytes b0, b1 (the little-endian u16 w = b0 | b1 << 8),
# T[T[s ^ b0] ^ b1] = T2[w ^ s]; u16, the state's type, so that `np.take` writes it in place
_CRC_T2 = _CRC_T[_CRC_T[np.arange(65536) & 0xFF] ^ (np.arange(65536) >> 8)].astype(np.uint16)
_CRC_ROWS = 65536  # rows a block: the state and index arrays stay in cache over the columns


def crc_ok(frames: Frames, frame_id: int, crc_byte: int, data_id: int | None = None) -> np.ndarray:
    """The E2E CRC of every frame of one id, checked two columns a step (vectorized). `data_id`:
    the run's E2E data ID (CRC'd ahead of the frame id, never sent); None for a log without one."""
    s0 = 0xFF
    for b in data_id_bytes(data_id) + frame_id.to_bytes(4, "little"):  # the same for every frame
        s0 = int(_CRC_T[s0 ^ b])
    out = np.empty(len(frames.data), bool)
    for r in range(0, len(frames.data), _CRC_ROWS):
        d = frames.data[r:r + _CRC_ROWS]
        crc = np.full(len(d), s0, np.uint16)
        idx = np.empty(len(d), np.uint16)
        for col in range(0, crc_byte - 1, 2):
            np.bitwise_xor(_field(d, col, "<u2"), crc, out=idx)
            np.take(_CRC_T2, idx, out=crc)
        if crc_byte % 2:
            crc = _CRC_T[crc ^ d[:, crc_byte - 1]]
        out[r:r + _CRC_ROWS] = (crc ^ 0xFF) == d[:, crc_byte]
    return out


# ---------------------------------------------------------- integrity
def counter_check(counter: np.ndarray) -> dict[str, int]:
    """Lost, duplicated and out-of-order frames from an 8-bit rolling counter (in receive order).

    The counters are unwrapped to sequence numbers first (steps within +-128), so a frame that
    arrives late is out of order once, not also a gap: 5 7 6 8 is one out-of-order frame and
    nothing lost. Lost: sequence numbers between the first and the highest that never came.
    Duplicated: a sequence number seen before. Out of order: a new sequence number below the
    highest seen before it."""
    return sequence_check(unwrap(counter))


def sequence_check(s: np.ndarray) -> dict[str, int]:
    """`counter_check` of already unwrapped counters."""
    if len(s) < 2:
        return {"lost": 0, "duplicated": 0, "out_of_order": 0}
    if _increasing(s):  # nothing duplicated or out of order
        return {"lost": int(s[-1] - s[0] + 1 - len(s)), "duplicated": 0, "out_of_order": 0}
    _, first = np.unique(s, return_index=True)
    is_first = np.zeros(len(s), bool)
    is_first[first] = True
    prev_max = np.concatenate([[s[0]], np.maximum.accumulate(s)[:-1]])
    ooo = int(np.sum(is_first[1:] & (s[1:] < prev_max[1:])))
    lost = int(s.max() - s.min() + 1 - len(first))
    return {"lost": lost, "duplicated": int(len(s) - len(first)), "out_of_order": ooo}




def declared_gaps(seq: np.ndarray, ranges: list[tuple[int, int]]) -> int:
    """How many of the sequence numbers missing between the first and the highest of `seq`
    fall in the declared (cycle, count) `ranges`."""
    if not ranges or len(seq) < 2:
        return 0
    lo, hi = int(seq.min()), int(seq.max())
    declared = np.unique(np.concatenate([np.arange(max(c, lo), min(c + n, hi + 1)) for c, n in ranges]))
    return len(np.setdiff1d(declared, seq))


def integrity(view) -> tuple[dict[str, dict], dict[str, int]]:
    """Per control message and in total: lost, duplicated, out-of-order and corrupt frames (E2E),
    and per message the malformed ones (a length it never has: neither decoded nor CRC-checked).
    A frame that fails its CRC arrived: it is corrupt, not lost, though its counter (untrusted)
    leaves a gap among the good ones. NodeStatus counts heartbeats, not cycles: not checked.

    Realtime: a gap its sender declared, a frame it chose not to send for a fresher input
    (`NotSent`, and the emulator's skipped periods on the sim channel), is `not_sent`, not
    lost. The declared cycles are the senders' own, which the counters unwrapped from the
    first frame match when the recorder heard each message from its first cycle (a bench run)."""
    per_msg: dict[str, dict] = {}
    totals = {"lost": 0, "not_sent": 0, "duplicated": 0, "out_of_order": 0, "corrupt": 0}
    declared, skipped = not_sent_cycles(view.log.events)
    for bus, m in ((bus, m) for bus in view.e2e_buses for m in view.dbs[bus].messages):
        fr = view.frames(bus, m.frame_id)
        if fr is None:
            continue
        ok = view.crc_mask(m, bus)
        d = view.decoded(bus, m.name)
        has_counter = any(s.name == "Counter" for s in m.signals)
        seq = d[1].cycle if d is not None and has_counter else np.array([], np.int64)
        c = sequence_check(seq) if not m.name.startswith("NodeStatus") else \
            {"lost": 0, "duplicated": 0, "out_of_order": 0}
        c["not_sent"] = declared_gaps(seq, declared.get(m.name, []) + (skipped if bus == SIM_BUS else []))
        c["corrupt"] = int(np.sum(~ok))
        c["lost"] = max(0, c["lost"] - c["not_sent"] - c["corrupt"])
        c["frames"] = int(len(fr.t))
        c["malformed"] = view.odd_frames.get(bus, {}).get("malformed", {}).get(m.name, 0)
        per_msg[m.name] = c
        for k in totals:
            totals[k] += c[k]
    return per_msg, totals
