"""Bus load: the bit time of each frame as canbusload counts it (worst-case stuffing), and the
exact bit stream of a frame with its own stuff bits (ISO 11898-1:2015)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.logfile.names import errors_topic
from hil.protocol.frame import ERROR_CLASSES


def error_class_counts(errors) -> dict[str, int]:
    """How many of a bus's error frames, (t_ns, class bits, data) each, report each class, every
    class in linux/can/error.h's order (a frame may report several; a gate reads a zero)."""
    return {name: sum(1 for _, bits, _ in errors if bits & bit) for bit, name in ERROR_CLASSES.items()}


def frame_bits(n_bytes: int, is_fd: bool, is_ext: bool, nominal: int, data_rate: int | None,
               stuffing: str = "worst") -> float:
    """Bit time of one frame in nominal-bit equivalents, counted as can-utils' canbusload does.

    Classic CAN: 8n + 44 bits (11-bit id; 8n + 64 for 29-bit), plus worst-case stuffing
    (34 + 8n - 1) // 4 ((54 + 8n - 1) // 4) over the stuffable part. The 3-bit intermission
    is not counted, as in canbusload. CAN FD: the arbitration phase and the frame tail at
    the nominal rate, the data phase (ESI, DLC, data, stuff count, CRC-17/21 with its fixed
    stuff bits) at the data rate.
    """
    if not is_fd:
        base, stuffable = (64, 54) if is_ext else (44, 34)
        bits = 8 * n_bytes + base
        return float(bits + ((stuffable + 8 * n_bytes - 1) // 4 if stuffing == "worst" else 0))
    n_bytes = fd_wire_length(n_bytes)  # a payload between FD lengths goes out padded
    # SOF, base id, RRS, IDE, FDF, res, BRS; extended: SOF, base id, SRR, IDE, 18-bit id, RRS,
    # FDF, res, BRS (ISO 11898-1:2015)
    arb = 17 if not is_ext else 36
    arb += (arb - 1) // 4 if stuffing == "worst" else 0
    crc_len = 17 if n_bytes <= 16 else 21
    data_bits = 1 + 4 + 8 * n_bytes  # ESI, DLC, data
    data_bits += (data_bits - 1) // 4 if stuffing == "worst" else 0
    # stuff count (3-bit Gray code + parity), CRC, and the fixed stuff bits: one before the
    # stuff count and one after every 4th bit of stuff count and CRC (6 with CRC-17, 7 with CRC-21)
    data_bits += 4 + crc_len + (crc_len + 4) // 4 + 1
    tail = 1 + 1 + 1 + 7  # CRC delimiter, ACK, ACK delimiter, EOF at the nominal rate
    return arb + tail + data_bits * nominal / (data_rate or nominal)


# ---------------------------------------------------------- exact bit stuffing
# The real bit stream of a data frame, as ISO 11898-1:2015 lays it out, and the stuff bits a
# transmitter inserts into it (a complement after 5 equal bits):
# - classic CAN: dynamic stuffing over SOF..CRC-15 (poly 0x4599, init 0, over the unstuffed
#   SOF..data bits). The CRC value decides the stuffing of the CRC field, so it is computed.
# - CAN FD: dynamic stuffing over SOF..data; the CRC field (stuff count: 3-bit Gray code +
#   even parity, then CRC-17 for <= 16 data bytes or CRC-21 above) is fixed-stuffed: one
#   complement bit before the stuff count and after every 4th bit (6 bits with CRC-17, 7 with
#   CRC-21), and a dynamic stuff bit that the last data bits would trigger is replaced by the
#   first fixed one. So the length of an FD frame is exact whatever its CRC value: the count
#   needs no FD CRC. `can_bitstream` still computes it (init 1 << (L-1), over the dynamically
#   stuffed SOF..data bits and the 4-bit stuff count, fixed stuff bits excluded) so that the
#   stream it returns is the one on the wire; only its CRC bits would change if a controller
#   computed the FD CRC differently, never the bit count.
# Phases: the arbitration phase (SOF..BRS, with the stuff bits inserted before BRS ends) and
# the tail (CRC delimiter, ACK, ACK delimiter, EOF) at the nominal rate, the rest (ESI..CRC) at
# the data rate, as `frame_bits` counts them. The bench sets BRS on every FD frame. Payloads
# that are not a CAN FD length go on the wire padded with 0x00 to the next one.
STUFF_SAMPLE = 2000  # exact stuffing is computed on up to this many frames of each id
_FD_LENS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_CRC15, _CRC17, _CRC21 = 0x4599, 0x1685B, 0x102899


def fd_wire_length(n_bytes: int) -> int:
    """The CAN FD payload length a frame of `n_bytes` goes out with (the next valid DLC)."""
    return next(n for n in _FD_LENS if n >= n_bytes) if n_bytes <= 64 else 64


def _bits(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def _header_bits(frame_id: int, n_bytes: int, is_fd: bool, is_ext: bool, brs: bool = True) -> tuple[list[int], int]:
    """SOF..DLC, unstuffed, and the index of the BRS bit (the last nominal-rate bit; -1 for classic)."""
    b = [0]  # SOF, dominant
    if is_ext:
        b += _bits(frame_id >> 18, 11) + [1, 1] + _bits(frame_id & 0x3FFFF, 18)  # SRR, IDE recessive
    else:
        b += _bits(frame_id, 11)
    if is_fd:
        if not is_ext:
            b += [0, 0]  # RRS, IDE
        else:
            b += [0]  # RRS
        b += [1, 0]  # FDF, res
        brs_at = len(b)
        b += [int(brs), 0]  # BRS, ESI (error active)
        b += _bits(_FD_LENS.index(fd_wire_length(n_bytes)), 4)
        return b, brs_at
    b += [0, 0, 0]  # RTR, IDE, r0 (base) or RTR, r1, r0 (extended: SRR and IDE are above)
    b += _bits(min(n_bytes, 8), 4)
    return b, -1


def _crc_bits(bits, poly: int, width: int, init: int = 0) -> int:
    crc, top, mask = init, 1 << (width - 1), (1 << width) - 1
    for bit in bits:
        fb = bool(crc & top) ^ bool(bit)
        crc = (crc << 1) & mask
        if fb:
            crc ^= poly
    return crc


def _stuff_step(state: int, bit: int) -> tuple[int, int]:
    """One bit through the stuffing rule. state = last bit * 5 + run length (0..4); returns
    (new state, 1 if a stuff bit follows this bit)."""
    prev, run = divmod(state, 5)
    run = run + 1 if bit == prev else 1
    if run == 5:
        return (1 - bit) * 5 + 1, 1  # the complement starts the next run
    return bit * 5 + run, 0


_STUFF_IDLE = 5  # before SOF: recessive, no run yet


def _stuff_tables() -> tuple[np.ndarray, ...]:
    t1s, t1c = np.zeros((10, 2), np.uint8), np.zeros((10, 2), np.uint8)
    t8s, t8c = np.zeros((10, 256), np.uint8), np.zeros((10, 256), np.uint8)
    for s in range(10):
        for b in (0, 1):
            t1s[s, b], t1c[s, b] = _stuff_step(s, b)
        for byte in range(256):
            st, c = s, 0
            for bit in _bits(byte, 8):
                st, k = _stuff_step(st, bit)
                c += k
            t8s[s, byte], t8c[s, byte] = st, c
    return t1s, t1c, t8s, t8c


_T1S, _T1C, _T8S, _T8C = _stuff_tables()


def _crc15_table() -> np.ndarray:
    t = np.zeros(256, np.uint16)
    for i in range(256):
        r = i << 7
        for _ in range(8):
            r = ((r << 1) ^ _CRC15) if r & 0x4000 else (r << 1)
        t[i] = r & 0x7FFF
    return t


_CRC15_T = _crc15_table()


def _stuff_scan(bits: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stuff bits of each row of `bits` (n, m), from each row's state: 8 bits a step (tables)."""
    n, m = bits.shape
    count = np.zeros(n, np.int64)
    m8 = m // 8
    if m8:
        packed = np.packbits(bits[:, : m8 * 8], axis=1)
        for c in range(m8):
            col = packed[:, c]
            count += _T8C[state, col]
            state = _T8S[state, col]
    for j in range(m8 * 8, m):
        col = bits[:, j]
        count += _T1C[state, col]
        state = _T1S[state, col]
    return count, state


def _scalar_scan(bits: list[int], state: int) -> tuple[int, int]:
    c = 0
    for b in bits:
        state, k = _stuff_step(state, b)
        c += k
    return c, state


@dataclass
class CanBits:
    """One data frame on the wire: every bit from SOF to the end of EOF, stuff bits included."""

    bits: list[int]
    arb_bits: int  # at the nominal rate: SOF..BRS (FD) or SOF..CRC (classic), with stuff bits
    data_bits: int  # at the data rate: ESI..CRC with stuff bits (FD only; 0 for classic)
    tail_bits: int  # CRC delimiter, ACK, ACK delimiter, EOF
    dynamic_stuff: int
    fixed_stuff: int
    crc: int

    def nominal_equivalent(self, nominal: int, data_rate: int | None) -> float:
        return self.arb_bits + self.tail_bits + self.data_bits * nominal / (data_rate or nominal)


def can_bitstream(frame_id: int, data: bytes, is_fd: bool = False, is_ext: bool = False,
                  brs: bool = True) -> CanBits:
    """The exact bit stream of one data frame (pure Python; the reference for `stuff_bits_exact`)."""
    data = bytes(data)
    if is_fd:
        data = data + bytes(fd_wire_length(len(data)) - len(data))
    head, brs_at = _header_bits(frame_id, len(data), is_fd, is_ext, brs)
    raw = head + [b for byte in data for b in _bits(byte, 8)]
    out, state, dyn, n_arb = [], _STUFF_IDLE, 0, 0
    if not is_fd:
        crc = _crc_bits(raw, _CRC15, 15)
        region = raw + _bits(crc, 15)
        for b in region:
            out.append(b)
            state, k = _stuff_step(state, b)
            if k:
                out.append(1 - b)
                dyn += 1
        arb = len(out)
        out += [1, 0, 1] + [1] * 7  # CRC delimiter, ACK (acknowledged), ACK delimiter, EOF
        return CanBits(out, arb, 0, 10, dyn, 0, crc)
    for i, b in enumerate(raw):
        out.append(b)
        state, k = _stuff_step(state, b)
        if k and i < len(raw) - 1:  # the fixed stuff bit replaces one after the last data bit
            out.append(1 - b)
            dyn += 1
        if i == brs_at:
            n_arb = len(out) - (1 if k and i < len(raw) - 1 else 0)  # a stuff bit after BRS is fast
    gray = (dyn % 8) ^ ((dyn % 8) >> 1)
    sbc = _bits(gray, 3) + [gray.bit_count() & 1]  # even parity
    width, poly = (17, _CRC17) if len(data) <= 16 else (21, _CRC21)
    crc = _crc_bits(out + sbc, poly, width, init=1 << (width - 1))
    field = sbc + _bits(crc, width)
    fixed = 0
    for i, b in enumerate(field):
        if i % 4 == 0:
            out.append(1 - out[-1])  # fixed stuff bit: the complement of the bit before it
            fixed += 1
        out.append(b)
    data_bits = len(out) - n_arb
    out += [1, 0, 1] + [1] * 7
    return CanBits(out, n_arb, data_bits, 10, dyn, fixed, crc)


def stuff_bits_exact(frame_id: int, data: np.ndarray, is_fd: bool, is_ext: bool) -> tuple[np.ndarray, np.ndarray]:
    """Dynamic stuff bits of every frame (rows of `data`, one id), vectorized: (nominal-phase,
    data-phase) counts per frame. Classic frames have all theirs in the nominal phase."""
    data = np.asarray(data, dtype=np.uint8)
    n, nb = data.shape
    if is_fd and fd_wire_length(nb) != nb:
        data = np.pad(data, ((0, 0), (0, fd_wire_length(nb) - nb)))
        nb = data.shape[1]
    head, brs_at = _header_bits(frame_id, nb, is_fd, is_ext)
    body = np.unpackbits(data, axis=1) if nb else np.zeros((n, 0), np.uint8)
    if not is_fd:
        crc = np.full(n, _crc_bits(head, _CRC15, 15), np.uint16)  # the header is the same for all
        for c in range(nb):
            crc = ((crc << 8) & 0x7FFF) ^ _CRC15_T[((crc >> 7) ^ data[:, c]) & 0xFF]
        crc_bits = ((crc[:, None] >> np.arange(14, -1, -1, dtype=np.uint16)) & 1).astype(np.uint8)
        c0, s0 = _scalar_scan(head, _STUFF_IDLE)
        cnt, _ = _stuff_scan(np.concatenate([body, crc_bits], axis=1), np.full(n, s0, np.uint8))
        return cnt + c0, np.zeros(n, np.int64)
    # FD: nominal phase = stuff bits after bits before BRS; the bit after the last data bit is
    # the fixed stuff bit, never a dynamic one
    arb_c, s = _scalar_scan(head[:brs_at], _STUFF_IDLE)
    region = np.concatenate([np.broadcast_to(np.array(head[brs_at:], np.uint8), (n, len(head) - brs_at)), body], axis=1)
    cnt, _ = _stuff_scan(region[:, :-1], np.full(n, s, np.uint8))
    return np.full(n, arb_c, np.int64), cnt


def frame_bits_exact(frame_id: int, data: np.ndarray, is_fd: bool, is_ext: bool, nominal: int,
                     data_rate: int | None) -> np.ndarray:
    """Bit time of each frame (rows of `data`) in nominal-bit equivalents with its exact
    stuffing: `frame_bits` without stuffing plus the frame's own stuff bits."""
    nb = np.asarray(data).shape[1]
    arb_s, data_s = stuff_bits_exact(frame_id, data, is_fd, is_ext)
    return _with_stuff_bits(nb, is_fd, is_ext, nominal, data_rate, arb_s, data_s)


def _with_stuff_bits(n_bytes: int, is_fd: bool, is_ext: bool, nominal: int, data_rate: int | None,
                     arb_s: np.ndarray, data_s: np.ndarray) -> np.ndarray:
    """`frame_bits` without stuffing plus the given stuff bits (nominal-phase, data-phase)."""
    base = frame_bits(n_bytes, is_fd, is_ext, nominal, data_rate, stuffing="none")
    return base + arb_s + data_s * (nominal / (data_rate or nominal) if is_fd else 1.0)




def wire_parts(view, bus: str):
    """(label, id, frames) for every kind of frame a bus carried, each part of one payload length:
    everything on the wire counts in the load, malformed and unknown frames included. Labels:
    the message's name, "<name> requests", "malformed" or "unknown IDs"."""
    for fid, kinds in view.kinds.get(bus, {}).items():
        for kind, fr in kinds.items():
            name = view.message_name(bus, fid)
            label = {"message": name, "request": f"{name} requests", "malformed": "malformed",
                     "unknown": "unknown IDs"}[kind]
            for part in fr.by_length().values():
                yield label, fid, part


def _merge_load(a: dict, b: dict) -> dict:
    """Two parts' per-message figures as one: counts and loads add, bits are frame-weighted means."""
    n = a["frames"] + b["frames"]
    out = {k: a[k] + b[k] for k in ("frames", "load_pct", "load_exact_pct", "stuffing_sampled")}
    for k in ("bits_worst", "bits_no_stuffing", "bits_exact", "stuff_bits_mean"):
        out[k] = (a[k] * a["frames"] + b[k] * b["frames"]) / n if n else 0.0
    out["stuff_bits_max"] = max(a["stuff_bits_max"], b["stuff_bits_max"])
    return out


def bus_load(view, warnings: list[str]) -> dict[str, dict]:
    """Load per bus at the configured bitrates, over the bench's own time (`CycleClock`): mean
    and peak in 10 ms windows, with worst-case stuffing (canbusload) and with the frames' own
    stuff bits (the first STUFF_SAMPLE frames of each id, their mean applied to all)."""
    log, clock, period = view.log, view.clock, view.period
    dur, n_win, win_cycles = clock.duration, clock.n_windows, clock.win_cycles
    buses = {}
    for bus in log.buses:
        bc = view.bus_cfg.get(bus, {})
        nominal = int(bc.get("bitrate") or 1_000_000)
        data_rate = bc.get("data_bitrate")
        load_w = np.zeros(n_win)
        load_x = np.zeros(n_win)
        bits_total = bits_total_x = 0.0
        per: dict[str, dict] = {}
        nframes = 0
        for name, fid, fr in wire_parts(view, bus):
            width = fr.data.shape[1]
            bits = frame_bits(width, fr.is_fd, fr.is_ext, nominal, data_rate)
            plain = frame_bits(width, fr.is_fd, fr.is_ext, nominal, data_rate, stuffing="none")
            sample = fr.data[:STUFF_SAMPLE]
            arb_s, data_s = stuff_bits_exact(fid, sample, fr.is_fd, fr.is_ext)
            stuff = arb_s + data_s
            exact = float(np.mean(_with_stuff_bits(width, fr.is_fd, fr.is_ext, nominal, data_rate,
                                                   arb_s, data_s)))
            w = clock.windows(fr.t)
            np.add.at(load_w, w, bits)
            np.add.at(load_x, w, exact)
            bits_total += bits * len(w)
            bits_total_x += exact * len(w)
            nframes += len(fr.t)
            fig = {"frames": int(len(fr.t)), "bits_worst": bits, "bits_no_stuffing": plain,
                   "load_pct": 100.0 * bits * len(w) / dur / nominal,
                   "bits_exact": exact, "stuff_bits_mean": float(np.mean(stuff)),
                   "stuff_bits_max": int(np.max(stuff)), "stuffing_sampled": int(len(sample)),
                   "load_exact_pct": 100.0 * exact * len(w) / dur / nominal}
            per[name] = _merge_load(per[name], fig) if name in per else fig
        load_pct = 100.0 * bits_total / dur / nominal
        full = load_w[:-1] if len(load_w) > 1 else load_w  # the last window is partial
        peak = float(100.0 * full.max() / (win_cycles * period * nominal)) if n_win else 0.0
        full_x = load_x[:-1] if len(load_x) > 1 else load_x
        odd = view.odd_frames.get(bus, {})
        buses[bus] = {"frames": nframes, "load_pct": load_pct, "peak_load_pct": peak,
                      "load_exact_pct": 100.0 * bits_total_x / dur / nominal,
                      "peak_load_exact_pct": float(100.0 * full_x.max() / (win_cycles * period * nominal))
                      if n_win else 0.0,
                      "stuffing_sample_frames": STUFF_SAMPLE,
                      "stuffing": f"load_pct/peak_load_pct: worst-case stuffing (canbusload); *_exact: the "
                                  f"real bit stream's stuff bits, the mean of the first {STUFF_SAMPLE} "
                                  "frames of each id (bits_exact) applied to all its frames",
                      "bitrate": nominal, "data_bitrate": data_rate, "messages": per,
                      "malformed": odd.get("malformed", {}),
                      "unknown_id_frames": odd.get("unknown_id_frames", 0),
                      "unknown_ids": odd.get("unknown_ids", 0),
                      "kernel_dropped": int(log.stats.get(bus, {}).get("kernel_dropped", 0)),
                      "unrecorded_at_stop": int(log.stats.get(bus, {}).get("unrecorded_at_stop", 0)),
                      "error_frames": int(log.stats.get(bus, {}).get("error_frames", 0)),
                      "error_classes": error_class_counts(log.error_frames.get(bus, ())),
                      "over_capacity": peak > 100.0}
        if buses[bus]["unrecorded_at_stop"]:
            warnings.append(f"{bus} bus: {buses[bus]['unrecorded_at_stop']} frames were still queued when the "
                            "recorder stopped (it lagged behind the bus); they are not in the log")
        if buses[bus]["error_frames"]:
            classes = ", ".join(f"{name} {n}" for name, n in buses[bus]["error_classes"].items() if n)
            warnings.append(f"{bus} bus: {buses[bus]['error_frames']} error frames (its CAN controllers' reports "
                            "of bus errors: no ACK, bit or stuff errors, error passive, bus off"
                            f"{'; ' + classes if classes else ''}); counted, not logged as frames, each on "
                            f"{errors_topic(bus)}")
        if peak > 100.0:
            warnings.append(f"{bus} bus would be over 100 % on real hardware (peak {peak:.0f} % in 10 ms "
                            "windows); vcan and udp hide this")
    return buses


def window_loads(view, bits_of) -> dict[str, dict[str, np.ndarray]]:
    """Per bus and label (`wire_parts`), the bits in each full 10 ms window (as `bus_load`
    windows them; the last, partial window left out), `bits_of(frames, nominal, data_rate)`
    bits a frame."""
    clock = view.clock
    n_win = clock.n_windows
    n_full = n_win - 1 if n_win > 1 else n_win
    out: dict[str, dict] = {}
    for bus in view.log.buses:
        bc = view.bus_cfg.get(bus, {})
        nominal = int(bc.get("bitrate") or 1_000_000)
        data_rate = bc.get("data_bitrate")
        out[bus] = {}
        for name, _fid, fr in wire_parts(view, bus):
            acc = out[bus].setdefault(name, np.zeros(n_win))
            np.add.at(acc, clock.windows(fr.t), bits_of(fr, nominal, data_rate))
        out[bus] = {name: acc[:n_full] for name, acc in out[bus].items()}
    return out
