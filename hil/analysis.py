"""Every figure of a run from its MCAP alone (`hil inspect`).

The log carries its own DBC files, config and URDF as attachments, so nothing here
reads the repo. Raw frames (`/can/<bus>`) are loaded into numpy arrays per frame ID and
decoded vectorized over the DBC's layouts (little-endian integer and IEEE float signals);
E2E counters and CRCs are checked on every control frame.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.protocol.codec import crc8_j1850
from hil.errors import HilError

WINDOW_S = 0.010  # bus-load window, as CANoe's and canbusload's peak load


# --------------------------------------------------------------- loading
@dataclass
class Frames:
    """All frames of one ID on one bus, in log order."""

    t: np.ndarray  # ns
    data: np.ndarray  # (n, length) uint8
    is_fd: bool
    is_ext: bool


@dataclass
class Log:
    path: Path
    meta: dict[str, str]
    stats: dict[str, dict]
    attachments: dict[str, bytes]
    events: list[dict]
    buses: dict[str, dict[int, Frames]] = field(default_factory=dict)
    truncated: str = ""


def _frames_from_packed(messages: list[tuple[str, memoryview]]) -> dict[str, dict[int, Frames]]:
    """The `hil-packed-v2` messages of all buses, (bus, payload) in log order, into per-id arrays:
    each allocated once, at its full size, and filled message by message, the payloads (views
    into the decompressed chunks) let go as they are copied. Empties `messages`."""
    out, blocks, sizes = _packed_blocks(messages)
    ts = {k: np.empty(n, np.int64) for k, (n, _w, _f) in sizes.items()}
    # zeros: a block narrower than its id's widest is padded with zero bytes
    datas = {k: np.zeros((n, w), np.uint8) for k, (n, w, _f) in sizes.items()}
    filled = dict.fromkeys(sizes, 0)
    for i in range(len(blocks)):
        for k, t, data in blocks[i]:
            a = filled[k]
            ts[k][a:a + len(t)] = t
            datas[k][a:a + len(t), :data.shape[1]] = data
            filled[k] = a + len(t)
        blocks[i] = None  # its views go: a chunk is freed once all its messages are copied
    for (bus, fid), (_n, _w, f) in sizes.items():
        t, data = ts.pop((bus, fid)), datas.pop((bus, fid))
        if len(t) > 1 and np.any(t[1:] < t[:-1]):  # batches of one id are in order; be safe anyway
            order = np.argsort(t, kind="stable")
            t, data = t[order], data[order]
        out[bus][fid] = Frames(t, data, bool(f & 2), bool(f & 1))
    return out


def _packed_blocks(messages: list[tuple[str, memoryview]]) -> tuple[dict, list[list], dict]:
    """The blocks of each packed message, ((bus, id), t view, data view), and per (bus, id) the
    frames, widest payload and first block's flags; `messages` is emptied (the views hold the
    chunks)."""
    out: dict[str, dict[int, Frames]] = {}
    blocks: list[list] = []
    sizes: dict[tuple[str, int], list] = {}
    for i, (bus, buf) in enumerate(messages):
        messages[i] = None
        out.setdefault(bus, {})
        if buf[:4] != b"HPK2":
            raise HilError("unknown /hil/packed layout (expected hil-packed-v2)")
        (nblocks,) = struct.unpack_from("<I", buf, 4)
        o = 8
        mine = []
        for _ in range(nblocks):
            fid, flags, length, n = struct.unpack_from("<IBBI", buf, o)
            o += 10
            t = np.frombuffer(buf, "<i8", n, o)
            o += 8 * n
            data = np.frombuffer(buf, "u1", n * length, o).reshape(n, length)
            o += n * length
            mine.append(((bus, fid), t, data))
            size = sizes.setdefault((bus, fid), [0, length, flags])
            size[0] += n
            size[1] = max(size[1], length)
        blocks.append(mine)
    messages.clear()
    return out, blocks, sizes


def _indexed_messages(fh, summary, topics: list[str], progress=None):
    """(topic, log_time, data) of the messages on `topics`, found through the chunk and
    message indexes: only those records are parsed, not the whole chunk (the mcap library's
    `iter_messages` parses every record of every chunk it opens). Chunks and indexes are read
    with the library's own readers and decompression; `data` is a memoryview into the
    decompressed chunk (no copy)."""
    import io

    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import ReadDataStream, get_chunk_data_stream

    ids = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in topics}
    size = fh.seek(0, io.SEEK_END)
    todo = [ci for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
            if any(cid in ids for cid in ci.message_index_offsets)]
    if hasattr(os, "posix_fadvise"):
        # ask the kernel for exactly these chunks and their indexes up front: a disk reads
        # them while the first ones are decompressed, and nothing else (readahead would)
        os.posix_fadvise(fh.fileno(), 0, 0, os.POSIX_FADV_RANDOM)
        for ci in todo:
            os.posix_fadvise(fh.fileno(), ci.chunk_start_offset, ci.chunk_length + ci.message_index_length,
                             os.POSIX_FADV_WILLNEED)
    for ci in todo:
        fh.seek(ci.chunk_start_offset + 1 + 8)  # opcode and record length
        chunk = Chunk.read(ReadDataStream(fh))
        offsets = []
        for cid, off in ci.message_index_offsets.items():  # the indexes follow the chunk
            if cid in ids:
                fh.seek(off + 1 + 8)
                offsets += [o for _t, o in MessageIndex.read(ReadDataStream(fh)).records]
        data_stream, _n = get_chunk_data_stream(chunk)
        buf = memoryview(data_stream._stream.getvalue())  # the decompressed bytes themselves
        for o in sorted(offsets):
            # a Message record, read in place (MCAP spec): opcode, u64 record length, u16
            # channel id, u32 sequence, u64 log time, u64 publish time, then the data
            length, channel_id, _seq, log_time = struct.unpack_from("<QHIQ", buf, o + 1)
            yield ids[channel_id], log_time, buf[o + 31:o + 9 + length]
        if progress is not None:
            progress(ci.chunk_start_offset, size)


def _summary(fh):
    """The summary section of an MCAP file (mcap's `Summary`), or None when it has none. Read as
    the library's `SeekingReader.get_summary` does, with its record readers, but in one read and
    with the chunk indexes (thousands in a long log) unpacked by struct, not field by field.
    Raises as the library does on a file without a valid footer (one cut short)."""
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.reader import FOOTER_SIZE, MAGIC_SIZE
    from mcap.records import AttachmentIndex, Channel, ChunkIndex, Footer, MetadataIndex, Schema, Statistics
    from mcap.stream_reader import StreamReader, read_magic
    from mcap.summary import Summary

    fh.seek(0)
    read_magic(ReadDataStream(fh))
    end = fh.seek(-(FOOTER_SIZE + MAGIC_SIZE), io.SEEK_END)
    footer = next(StreamReader(fh, skip_magic=True).records)
    if not isinstance(footer, Footer):
        raise HilError("no MCAP footer")
    if footer.summary_start == 0:
        return None
    fh.seek(footer.summary_start)
    buf = fh.read(end - footer.summary_start)
    summary = Summary()
    readers = {Opcode.CHANNEL: Channel, Opcode.SCHEMA: Schema, Opcode.STATISTICS: Statistics,
               Opcode.ATTACHMENT_INDEX: AttachmentIndex, Opcode.METADATA_INDEX: MetadataIndex}
    o = 0
    while o < len(buf):
        opcode, length = buf[o], int.from_bytes(buf[o + 1:o + 9], "little")
        o += 9
        if opcode == Opcode.CHUNK_INDEX:
            # message start and end time, chunk start offset and length, then the channel ->
            # message index offset map (u32 byte length, u16 + u64 entries), the message index
            # length, the compression (u32 length + string), compressed and uncompressed size
            t0, t1, start, chunk_len, n = struct.unpack_from("<QQQQI", buf, o)
            p = o + 36
            offsets = dict(struct.iter_unpack("<HQ", buf[p:p + n]))
            index_len, n_comp = struct.unpack_from("<QI", buf, p + n)
            p += n + 12
            comp_size, raw_size = struct.unpack_from("<QQ", buf, p + n_comp)
            summary.chunk_indexes.append(ChunkIndex(
                message_start_time=t0, message_end_time=t1, chunk_start_offset=start, chunk_length=chunk_len,
                message_index_offsets=offsets, message_index_length=index_len,
                compression=buf[p:p + n_comp].decode(), compressed_size=comp_size,
                uncompressed_size=raw_size))
        elif opcode in readers:
            rec = readers[opcode].read(ReadDataStream(io.BytesIO(buf[o:o + length])))
            if isinstance(rec, Channel):
                summary.channels[rec.id] = rec
            elif isinstance(rec, Schema):
                summary.schemas[rec.id] = rec
            elif isinstance(rec, Statistics):
                summary.statistics = rec
            elif isinstance(rec, AttachmentIndex):
                summary.attachment_indexes.append(rec)
            else:
                summary.metadata_indexes.append(rec)
        o += length
    return summary


def _indexed_record(fh, offset: int):
    """The record at `offset` (an attachment or metadata index's), read by the library."""
    from mcap.stream_reader import StreamReader

    fh.seek(offset)
    return next(StreamReader(fh, skip_magic=True).records)


def load(path: Path, progress: Callable[[int, int], None] | None = None) -> Log:
    """Read a bench log. Complete logs are read through their index: only the columnar
    `/hil/packed/<bus>` channels (numpy, no per-frame JSON) and the events. A log cut short
    (the recorder was killed, so there is no index) is streamed once, record by record, from
    the raw `/can/<bus>` channels up to its last complete chunk, with a warning."""
    if not path.is_file():
        raise HilError(f"{path}: no such file")
    size = path.stat().st_size
    with open(path, "rb") as fh:
        try:
            summary = _summary(fh)
        except Exception:
            summary = None
        if summary is None or not summary.chunk_indexes:
            fh.seek(0)
            return _load_stream(path, fh, size, progress)
        topics = {c.topic for c in summary.channels.values()}
        # the columnar channel, when the layout is one this version reads; else the raw JSON
        packed = sorted(c.topic for c in summary.channels.values()
                        if c.topic.startswith("/hil/packed/") and c.message_encoding == "hil-packed-v2")
        meta, stats, att = {}, {}, {}
        for mi in summary.metadata_indexes:
            m = _indexed_record(fh, mi.offset)
            if m.name == "hil.run":
                meta = dict(m.metadata)
            elif m.name == "hil.stats":
                stats = {k: json.loads(v) for k, v in m.metadata.items()}
        for ai in summary.attachment_indexes:
            a = _indexed_record(fh, ai.offset)
            att[a.name] = bytes(a.data)
        if not meta:
            raise HilError(f"{path}: not a bench log (no hil.run metadata)")
        events: list[dict] = []
        packed_msgs: list[tuple[str, memoryview]] = []
        raw: dict[str, dict[int, list]] = {}
        want = ["/hil/events", *(packed or [t for t in topics if t.startswith("/can/")])]
        for topic, log_time, data in _indexed_messages(fh, summary, want, progress):
            if topic == "/hil/events":
                events.append({"t": log_time, **json.loads(bytes(data))})
            elif packed:
                packed_msgs.append((topic.rsplit("/", 1)[1], data))  # a view into its chunk
            else:
                _add_raw(raw, topic, log_time, bytes(data))
    events.sort(key=lambda e: e["t"])
    log = Log(path, meta, stats, att, events)
    if packed:
        log.buses = _frames_from_packed(packed_msgs)
    else:
        log.buses = _frames_from_rows(raw)
    return log


def _add_raw(raw: dict, topic: str, log_time: int, data: bytes) -> None:
    d = json.loads(data)
    raw.setdefault(topic[5:], {}).setdefault(d["id"], []).append(
        (log_time, bytes(d["data"]), d["is_fd"], d["is_extended"]))


def _frames_from_rows(raw: dict[str, dict[int, list]]) -> dict[str, dict[int, Frames]]:
    out: dict[str, dict[int, Frames]] = {}
    for bus, by_id in raw.items():
        out[bus] = {}
        for fid, rows in by_id.items():
            rows.sort(key=lambda r: r[0])
            n = max(len(r[1]) for r in rows)
            data = np.zeros((len(rows), n), dtype=np.uint8)
            for i, r in enumerate(rows):
                data[i, : len(r[1])] = np.frombuffer(r[1], dtype=np.uint8)
            out[bus][fid] = Frames(np.array([r[0] for r in rows], dtype=np.int64), data, rows[0][2], rows[0][3])
    return out


def _load_stream(path: Path, fh, size: int, progress) -> Log:
    """Every record once, in file order: the path for logs without an index (cut short)."""
    from mcap.records import Attachment, Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    raw: dict[str, dict[int, list]] = {}
    meta: dict[str, str] = {}
    stats: dict[str, dict] = {}
    att: dict[str, bytes] = {}
    events: list[dict] = []
    topics: dict[int, str] = {}
    truncated = ""
    n_msgs, last_t = 0, 0
    try:
        for rec in StreamReader(fh, emit_chunks=False).records:
            if isinstance(rec, Message):
                topic = topics.get(rec.channel_id, "")
                n_msgs += 1
                last_t = max(last_t, rec.log_time)
                if topic.startswith("/can/"):
                    _add_raw(raw, topic, rec.log_time, rec.data)
                elif topic == "/hil/events":
                    events.append({"t": rec.log_time, **json.loads(rec.data)})
                if progress is not None and n_msgs % 4096 == 0:
                    progress(fh.tell(), size)
            elif isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Metadata):
                if rec.name == "hil.run":
                    meta = dict(rec.metadata)
                elif rec.name == "hil.stats":
                    stats = {k: json.loads(v) for k, v in rec.metadata.items()}
            elif isinstance(rec, Attachment):
                att[rec.name] = bytes(rec.data)
    except Exception as exc:  # the mcap library raises several types on a cut-short file
        if not raw and not meta:
            raise HilError(f"{path}: not a readable bench log ({exc.__class__.__name__}: {exc})") from None
        truncated = (f"log ends early after {n_msgs} messages, at log time {last_t / 1e9:.6f} s "
                     f"({exc.__class__.__name__}); the figures cover what is there")
    if not truncated and meta and not stats:
        truncated = "log has no hil.stats: the recorder did not finalize it; the figures cover what is there"
    if not meta and not raw:
        raise HilError(f"{path}: not a bench log (no hil.run metadata and no /can channels)")
    log = Log(path, meta, stats, att, events, truncated=truncated)
    log.buses = _frames_from_rows(raw)
    return log


# ---------------------------------------------------------- vectorized decode
def paired(*counters: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Cycles present in every stream (unwrapped 8-bit counters) and each stream's indices of them;
    of a cycle seen twice (a duplicated frame) the first frame is used."""
    return paired_cycles(*(unwrap(c) for c in counters))


def paired_cycles(*cycles: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """`paired` of already unwrapped counters."""
    firsts = [first_of_each(k) for k in cycles]
    common = firsts[0][0]
    for uk, _ in firsts[1:]:
        if _is_range(common) and _is_range(uk):
            common = np.arange(max(common[0], uk[0]), min(common[-1], uk[-1]) + 1, dtype=np.int64)
        else:
            common = np.intersect1d(common, uk, assume_unique=True)
    idx = []
    for uk, first in firsts:
        at = common - uk[0] if _is_range(uk) else np.searchsorted(uk, common)
        idx.append(at if first is None else first[at])
    return common, idx


def first_of_each(k: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """np.unique(k, return_index=True), without its sort when k is strictly increasing (a stream
    with no duplicated or reordered frame: nearly always); the index is then None (k itself)."""
    if _increasing(k):
        return k, None
    return np.unique(k, return_index=True)


def _increasing(k: np.ndarray) -> bool:
    """Strictly increasing."""
    return len(k) < 2 or bool(np.all(k[1:] > k[:-1]))


def _is_range(u: np.ndarray) -> bool:
    """A sorted unique array with no gap: lo, lo + 1, ..., hi."""
    return len(u) > 0 and int(u[-1]) - int(u[0]) == len(u) - 1


def group_slot(db, base: str, j: int, first: str) -> tuple[str, int] | None:
    """Where joint j sits in a grouped message: (message name, slot). Slot i of group g is
    joint g * size + i, size the number of `first`_* slots in the (attached) DBC."""
    tmpl = next((m for m in db.messages if m.name.startswith(base + "_G")), None) if db else None
    size = sum(1 for s in tmpl.signals if s.name.startswith(first + "_")) if tmpl else 0
    if size == 0:
        return None
    g, i = divmod(j, size)
    return f"{base}_G{g}", i


def slot_signals(sig: Signals, i: int) -> Signals:
    """One slot's signals of a grouped message, suffixes removed, with the frame's Counter (a
    view of `sig`: the two share what is decoded)."""
    names = {k[: -len(f"_{i}")]: k for k in sig if k.endswith(f"_{i}")}
    names["Counter"] = "Counter"
    return sig.renamed(names)


def decode_signal(frames: Frames, sig) -> np.ndarray:
    """One cantools signal over every frame, vectorized. Little-endian (Intel) layouts."""
    if sig.byte_order != "little_endian":
        raise HilError(f"signal {sig.name}: big-endian layouts are not supported by the vector decoder")
    b0 = sig.start // 8
    aligned = {(8, False): "u1", (8, True): "i1", (16, False): "<u2", (16, True): "<i2",
               (32, False): "<u4", (32, True): "<i4"}
    code = ("<f4" if sig.length == 32 else "<f8") if sig.is_float else aligned.get((sig.length, sig.is_signed))
    if code and sig.start % 8 == 0 and b0 + sig.length // 8 <= frames.data.shape[1]:
        # byte-aligned: read the column bytes in place as the integer (or float) type
        v = np.multiply(_field(frames.data, b0, code), sig.scale, dtype=float)  # as astype(float) * scale
        v += sig.offset
        return v
    if not sig.is_float and sig.start // 8 == (sig.start + sig.length - 1) // 8 and not sig.is_signed:
        # a flag within one byte
        return ((frames.data[:, b0] >> (sig.start % 8)) & ((1 << sig.length) - 1)).astype(float) * sig.scale \
            + sig.offset
    nbytes = (sig.start % 8 + sig.length + 7) // 8
    chunk = np.zeros((len(frames.t), 8), dtype=np.uint8)
    avail = min(nbytes, frames.data.shape[1] - b0)
    chunk[:, :avail] = frames.data[:, b0:b0 + avail]
    raw = chunk.view("<u8")[:, 0]
    if sig.is_float:
        if sig.length != 32:
            return chunk[:, :8].view("<f8")[:, 0].astype(float)
        return (raw & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.float32).astype(float) * sig.scale + sig.offset
    v = (raw >> np.uint64(sig.start % 8)) & np.uint64((1 << sig.length) - 1)
    v = v.astype(np.int64)
    if sig.is_signed:
        v = np.where(v >= (1 << (sig.length - 1)), v - (1 << sig.length), v)
    return v * sig.scale + sig.offset


def _field(data: np.ndarray, offset: int, code: str) -> np.ndarray:
    """The bytes at `offset` of every row of `data` (n, width) as one `code` value each: a strided
    view, not a copy of the column."""
    if data.strides[-1] != 1:
        data = np.ascontiguousarray(data)
    dt = np.dtype({"names": ["v"], "formats": [code], "offsets": [offset], "itemsize": data.shape[1]})
    return data.view(dt)[:, 0]["v"]


class Signals(Mapping):
    """A message's signals over its frames, by name, each decoded on first use and then kept: the
    figures read a few signals of each message, several times over."""

    def __init__(self, frames: Frames, signals: dict, _decoded: dict | None = None,
                 cycle_ns: int | None = None):
        self.frames = frames
        self.cycle_ns = cycle_ns  # the frames' nominal spacing where cycles follow the wall clock
        self._sigs = signals
        self._decoded = {} if _decoded is None else _decoded  # by DBC name; shared by `renamed` views

    def __getitem__(self, name: str) -> np.ndarray:
        sig = self._sigs[name]
        if sig.name not in self._decoded:
            self._decoded[sig.name] = decode_signal(self.frames, sig)
        return self._decoded[sig.name]

    def __contains__(self, name: object) -> bool:
        return name in self._sigs

    def __iter__(self):
        return iter(self._sigs)

    def __len__(self) -> int:
        return len(self._sigs)

    def renamed(self, names: dict[str, str]) -> Signals:
        """A view with signal `names[k]` under the name k."""
        return Signals(self.frames, {k: self._sigs[v] for k, v in names.items()}, self._decoded, self.cycle_ns)

    @property
    def cycle(self) -> np.ndarray:
        """The frames' E2E counters unwrapped to cycle numbers (`unwrap`), computed once."""
        key = ("unwrap", self._sigs["Counter"].name)  # a tuple: never a signal's name
        if key not in self._decoded:
            self._decoded[key] = unwrap(self["Counter"], self.frames.t, self.cycle_ns)
        return self._decoded[key]


def decode_all(frames: Frames, msg, cycle_ns: int | None = None) -> Signals:
    """Every signal of `msg` over `frames` (each decoded when first read); `cycle_ns` as in `unwrap`."""
    return Signals(frames, {s.name: s for s in msg.signals}, cycle_ns=cycle_ns)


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


def crc_ok(frames: Frames, frame_id: int, crc_byte: int) -> np.ndarray:
    """The E2E CRC of every frame of one id, checked two columns a step (vectorized)."""
    s0 = 0xFF
    for b in frame_id.to_bytes(4, "little"):  # the same for every frame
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


def unwrap(counter: np.ndarray, t: np.ndarray | None = None, cycle_ns: int | None = None) -> np.ndarray:
    """Cycle index from an 8-bit counter (steps of 1..128 forward).

    With the frames' times and their nominal spacing (realtime logs, whose cycles follow the
    wall clock), a gap of more than 128 lost frames is resolved too: each step gets the
    multiple of 256 that brings it closest to the elapsed time over the spacing."""
    out = np.empty(len(counter), np.int64)
    if len(out) == 0:
        return out
    c0 = int(counter[0])
    # the steps, as integers, straight into the output (no integer copy of the counter first),
    # each mod 256 into -127..128: (d + 127) & 255 is (d + 127) mod 256; then summed in place
    d = out[1:]
    np.subtract(counter[1:], counter[:-1], out=d, dtype=np.int64, casting="unsafe")
    d += 127
    d &= 255
    d -= 127
    if t is not None and cycle_ns:
        d += 256 * np.maximum(np.rint((np.diff(t) / cycle_ns - d) / 256), 0).astype(np.int64)
    np.cumsum(d, out=d)
    d += c0
    out[0] = c0
    return out


# ---------------------------------------------------------- bus load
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


# ---------------------------------------------------------- cycle times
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


# ---------------------------------------------------------- DOB against G(s)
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


def dob_vs_g(k_hat: np.ndarray, hat: np.ndarray, k_true: np.ndarray, true: np.ndarray, g: float | None,
             period: float) -> dict:
    """tau_dis_hat against the first-order G(s) = g / (s + g) applied to the true tau_dis: lag
    (cross-correlation peak), 1/g, and the rms error against G(s) discretized at the log's
    period, both as a ZOH (step invariant) and as a first-order hold (ramp invariant: exact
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
        max_lag = max(20, int(np.ceil(10 * exp_cycles))) if exp_cycles else 50
        lag, peak, at_limit = xcorr_lag(xt, yh, max_lag)
        out["lag_ms"] = lag * period * 1e3
        out["lag_xcorr_peak"] = peak
        if at_limit:
            out["lag_at_search_limit"] = True
    if g:
        gT = g * period
        a = float(np.exp(-gT))
        out["g_rad_s"] = float(g)
        out["expected_lag_ms"] = 1e3 / g
        u = np.zeros(len(xt))
        u[1:] = (1 - a) * xt[:-1]
        zoh = first_order(u, a, yh[0])
        b0, b1 = (gT + a - 1) / gT, (1 - a - gT * a) / gT
        u[1:] = b0 * xt[1:] + b1 * xt[:-1]
        foh = first_order(u, a, yh[0])
        # compared on the cycles both streams really have (no interpolated samples)
        real = has_hat & has_true
        out["rms_error_vs_G_nm"] = float(np.sqrt(np.mean((yh - zoh)[real] ** 2)))
        out["rms_error_vs_G_foh_nm"] = float(np.sqrt(np.mean((yh - foh)[real] ** 2)))
    return out


def _median(x: np.ndarray) -> float:
    """np.median of a non-empty integer array, from a sort: np.median's partition can take 50x
    longer on periodic data (sample steps that repeat a pattern, as in a long log)."""
    s = np.sort(x)
    return float(np.mean(s[(len(s) - 1) // 2:len(s) // 2 + 1]))


def _on_grid(grid: np.ndarray, k: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """v (one value per cycle k) on every cycle of `grid` (within k's range), interpolated where k
    has none, and whether k has each."""
    if len(k) > 1 and _increasing(k) and _is_range(k):
        # every cycle once, in order: v itself (np.interp returns v exactly at its own points)
        return v[grid[0] - k[0]:grid[-1] - k[0] + 1], np.ones(len(grid), bool)
    o = np.argsort(k, kind="stable")
    return np.interp(grid, k[o], v[o]), np.isin(grid, k)


def _stats_ms(x_ns: np.ndarray, keys=("p50", "p99", "max")) -> dict[str, float]:
    if len(x_ns) == 0:
        return {k: 0.0 for k in keys}
    x = x_ns / 1e6
    pk = [k for k in keys if k not in ("mean", "max")]
    # all percentiles from one partition of x (the same values as one np.percentile call each)
    pct = dict(zip(pk, np.percentile(x, [float(k[1:]) for k in pk]))) if pk else {}
    return {k: float(np.mean(x)) if k == "mean" else float(np.max(x)) if k == "max" else float(pct[k])
            for k in keys}


# ---------------------------------------------------------- the report
def inspect_log(path: Path, progress: Callable[[int, int], None] | None = None) -> dict:
    """The whole report. `progress(done, total)` is called while the file is read (bytes)."""
    import cantools

    log = load(path, progress)
    warnings = []
    if log.truncated:
        warnings.append(log.truncated)
    dbs = {}
    for bus, att in (("control", "control.dbc"), ("drive", "drive.dbc")):
        if att in log.attachments:
            dbs[bus] = cantools.database.load_string(log.attachments[att].decode(), database_format="dbc")
        else:
            warnings.append(f"no {att} attachment: {bus} frames are counted but not decoded")
    meta = log.meta
    realtime = meta.get("mode") == "realtime"
    period = float(meta.get("period_s", "0.001"))
    joints = json.loads(meta.get("joints", "[]"))
    bus_cfg = json.loads(meta.get("buses", "{}"))

    cache: dict[tuple[str, str], tuple[Frames, Signals] | None] = {}

    def decoded(bus: str, name: str) -> tuple[Frames, Signals] | None:
        """`name`'s frames and signals; frames that fail their E2E CRC are left out, so a corrupt
        frame never reaches timing, deviation or the DOB figures. Kept per message: signals
        are decoded when first read, so only those the figures use are held."""
        if (bus, name) not in cache:
            cache[bus, name] = _good_frames(bus, name)
        return cache[bus, name]

    def _good_frames(bus: str, name: str) -> tuple[Frames, Signals] | None:
        db = dbs.get(bus)
        try:
            m = db.get_message_by_name(name) if db is not None else None
        except KeyError:
            return None
        fr = log.buses.get(bus, {}).get(m.frame_id) if m is not None else None
        if fr is not None and bus == "control" and m.frame_id in good and not good[m.frame_id].all():
            ok = good[m.frame_id]
            fr = Frames(fr.t[ok], fr.data[ok], fr.is_fd, fr.is_ext)
        if fr is None or not len(fr.t):
            return None
        return fr, decode_all(fr, m, int(m.cycle_time * 1e6) if realtime and m.cycle_time else None)

    # integrity on control frames (E2E)
    per_msg = {}
    totals = {"lost": 0, "duplicated": 0, "out_of_order": 0, "corrupt": 0}
    good: dict[int, np.ndarray] = {}
    for m in dbs["control"].messages if "control" in dbs else []:
        fr = log.buses.get("control", {}).get(m.frame_id)
        if fr is None:
            continue
        sigs = {s.name: s for s in m.signals}
        ok = crc_ok(fr, m.frame_id, sigs["CRC"].start // 8) if "CRC" in sigs else np.ones(len(fr.t), bool)
        good[m.frame_id] = ok
        d = decoded("control", m.name)
        seq = d[1].cycle if d is not None and "Counter" in sigs else np.array([], np.int64)
        c = sequence_check(seq) if not m.name.startswith("NodeStatus") else \
            {"lost": 0, "duplicated": 0, "out_of_order": 0}
        c["corrupt"] = int(np.sum(~ok))
        # a frame that fails its CRC arrived: it is corrupt, not lost, though its counter
        # (untrusted) leaves a gap among the good ones
        c["lost"] = max(0, c["lost"] - c["corrupt"])
        c["frames"] = int(len(fr.t))
        per_msg[m.name] = c
        for k in totals:
            totals[k] += c[k]

    # the sample instants: the SimTick (or axis 0's encoder frame without an emulator)
    # the sample instant of cycle k: the first axis's encoder estimate k on the drive bus (the
    # emulator sends one per axis per cycle, as a drive does; this works without the emulator)
    encs = sorted(m.frame_id for m in dbs["drive"].messages
                  if m.name.endswith("Get_Encoder_Estimates")) if "drive" in dbs else []
    enc = log.buses.get("drive", {}).get(encs[0]) if encs else None
    t_sample = enc.t if enc is not None else np.array([], dtype=np.int64)
    cycles = int(len(t_sample))

    # bus load, over the bench's own time: frame i of the run belongs to the cycle of the
    # last sample before it, so a lockstep run is loaded as if it ran at 1/T
    buses = {}
    t_all = [fr.t for b in log.buses.values() for fr in b.values()]
    t_min = min((int(t.min()) for t in t_all if len(t)), default=0)
    t_max = max((int(t.max()) for t in t_all if len(t)), default=0)
    wall = max((t_max - t_min) / 1e9, 1e-9)
    win_cycles = max(1, int(round(WINDOW_S / period)))

    t_end = int(t_sample[-1] + _median(np.diff(t_sample))) if cycles > 1 else t_max

    win_start = t_sample[::win_cycles]  # the first sample of each window

    def windows(t: np.ndarray) -> np.ndarray:
        """The 10 ms window of each frame in the load, in order: frames before the first or
        after the last cycle (bring-up and shut-down traffic, paced by the wall clock) are not
        part of it. A frame's window is that of the last sample before it."""
        if not cycles:
            return ((t - t_min) / 1e9 / WINDOW_S).astype(int)
        # t is in order (`load` sorts each id's frames): find where each window starts in t,
        # rather than each frame among the samples
        bounds = np.append(np.searchsorted(t, win_start), np.searchsorted(t, t_end, side="right"))
        return np.repeat(np.arange(len(win_start)), np.diff(bounds))

    # cycle times (the DBC's GenMsgCycleTime) of every message on both buses, over the run
    # (bring-up and shut-down are paced by the wall clock and have no cycle). In lockstep a
    # control frame's cycle is its E2E counter's: the servos wait for AccRef(k) on sample k+1,
    # so AccRef(k), MonitorJoint(k) and JointState(k) often arrive after sample k+1 (a third of
    # the cycles in a fig15 run), which the sample mapping would count as 2-cycle gaps.
    # NodeStatus counts heartbeats, not cycles, and drive frames have no counter: those are
    # mapped by the sample (drive frames of cycle k are in before sample k+1 in lockstep).
    # A frame that fails its E2E CRC is not a reception here (a receiver discards it).
    lockstep = meta.get("mode") == "lockstep"
    ct_total = 0
    for bus, db in dbs.items():
        for m in db.messages:
            fr = log.buses.get(bus, {}).get(m.frame_id)
            if not m.cycle_time or fr is None or not len(fr.t):
                continue
            d = decoded(bus, m.name)  # without the frames that fail their CRC
            t = d[0].t if d is not None else fr.t[:0]
            if cycles:  # the frames from the first sample to t_end (t is in order, as `load` sorts it)
                t = t[np.searchsorted(t, t_sample[0]):np.searchsorted(t, t_end, side="right")]
            k = None
            has_counter = any(sg.name == "Counter" for sg in m.signals)
            if lockstep and bus == "control" and has_counter and not m.name.startswith("NodeStatus"):
                k = d[1].cycle if d is not None else np.array([], np.int64)
            v = cycle_time_violations(t, m.cycle_time, lockstep, t_sample, period, k)
            key = m.name if bus == "control" or m.name not in per_msg else f"{bus}_{m.name}"
            entry = per_msg.setdefault(key, {"frames": int(len(fr.t))})
            entry["cycle_time_ms"] = m.cycle_time
            entry["cycle_time_violations"] = v
            ct_total += v

    dur = cycles * period if cycles else wall
    for bus, by_id in log.buses.items():
        bc = bus_cfg.get(bus, {})
        nominal = int(bc.get("bitrate") or 1_000_000)
        data_rate = bc.get("data_bitrate")
        n_win = int(dur / (win_cycles * period)) + 1 if cycles else int(wall / WINDOW_S) + 1
        load_w = np.zeros(n_win)
        load_x = np.zeros(n_win)
        bits_total = bits_total_x = 0.0
        per = {}
        nframes = 0
        for fid, fr in by_id.items():
            bits = frame_bits(fr.data.shape[1], fr.is_fd, fr.is_ext, nominal, data_rate)
            plain = frame_bits(fr.data.shape[1], fr.is_fd, fr.is_ext, nominal, data_rate, stuffing="none")
            # exact stuffing on the first STUFF_SAMPLE frames of the id, their mean for all
            sample = fr.data[:STUFF_SAMPLE]
            arb_s, data_s = stuff_bits_exact(fid, sample, fr.is_fd, fr.is_ext)
            stuff = arb_s + data_s
            exact = float(np.mean(_with_stuff_bits(fr.data.shape[1], fr.is_fd, fr.is_ext, nominal, data_rate,
                                                   arb_s, data_s)))
            idx = windows(fr.t)
            w = np.minimum(idx, n_win - 1)
            np.add.at(load_w, w, bits)
            np.add.at(load_x, w, exact)
            bits_total += bits * len(idx)
            bits_total_x += exact * len(idx)
            nframes += len(fr.t)
            name = next((m.name for m in dbs[bus].messages if m.frame_id == fid), hex(fid)) if bus in dbs else hex(fid)
            per[name] = {"frames": int(len(fr.t)), "bits_worst": bits, "bits_no_stuffing": plain,
                         "load_pct": 100.0 * bits * len(idx) / dur / nominal,
                         "bits_exact": exact, "stuff_bits_mean": float(np.mean(stuff)),
                         "stuff_bits_max": int(np.max(stuff)), "stuffing_sampled": int(len(sample)),
                         "load_exact_pct": 100.0 * exact * len(idx) / dur / nominal}
        load_pct = 100.0 * bits_total / dur / nominal
        full = load_w[:-1] if len(load_w) > 1 else load_w  # the last window is partial
        peak = float(100.0 * full.max() / (win_cycles * period * nominal)) if n_win else 0.0
        full_x = load_x[:-1] if len(load_x) > 1 else load_x
        buses[bus] = {"frames": nframes, "load_pct": load_pct, "peak_load_pct": peak,
                      "load_exact_pct": 100.0 * bits_total_x / dur / nominal,
                      "peak_load_exact_pct": float(100.0 * full_x.max() / (win_cycles * period * nominal))
                      if n_win else 0.0,
                      "stuffing_sample_frames": STUFF_SAMPLE,
                      "stuffing": f"load_pct/peak_load_pct: worst-case stuffing (canbusload); *_exact: the "
                                  f"real bit stream's stuff bits, the mean of the first {STUFF_SAMPLE} "
                                  "frames of each id (bits_exact) applied to all its frames",
                      "bitrate": nominal, "data_bitrate": data_rate, "messages": per,
                      "kernel_dropped": int(log.stats.get(bus, {}).get("kernel_dropped", 0)),
                      "unrecorded_at_stop": int(log.stats.get(bus, {}).get("unrecorded_at_stop", 0)),
                      "over_capacity": peak > 100.0}
        if buses[bus]["unrecorded_at_stop"]:
            warnings.append(f"{bus} bus: {buses[bus]['unrecorded_at_stop']} frames were still queued when the "
                            "recorder stopped (it lagged behind the bus); they are not in the log")
        if peak > 100.0:
            warnings.append(f"{bus} bus would be over 100 % on real hardware (peak {peak:.0f} % in 10 ms "
                            "windows); vcan and udp hide this")

    # timing
    period_ns = np.diff(t_sample)
    timing = {"period_ms": _stats_ms(period_ns, ("mean", "p99", "max")),
              "jitter_ms": float(np.std(period_ns) / 1e6) if len(period_ns) else 0.0}
    # Frames are matched to their cycle by their E2E counters, not by their position, so a
    # skipped or late cycle in realtime never shifts the pairing.
    def by_cycle(name: str) -> np.ndarray:
        """Receive time (ns) of `name`'s frame of each cycle; NaN where there is none."""
        out = np.full(cycles, np.nan)
        d = decoded("control", name)
        if d is None or not cycles:
            return out
        k = d[1].cycle
        ok = (k >= 0) & (k < cycles)
        out[k[ok]] = d[0].t[ok]
        return out

    ts = t_sample.astype(float)
    node_lat = {}
    js_t = [by_cycle(f"JointState_J{j}") for j in range(len(joints))]
    acc_t = [by_cycle(f"AccRef_J{j}") for j in range(len(joints))]
    for j, t in enumerate(js_t):
        node_lat[f"servo{j}"] = _stats_ms((t - ts)[~np.isnan(t)])
    misses = 0
    if acc_t and cycles:
        last_acc = np.max(np.stack(acc_t), axis=0)  # NaN when any joint's AccRef is missing
        loop = last_acc - ts
        timing["loop_latency_ms"] = _stats_ms(loop[~np.isnan(loop)])
        ctl = last_acc - np.max(np.stack(js_t), axis=0)
        node_lat["controller"] = _stats_ms(ctl[~np.isnan(ctl)])
        if meta.get("mode") == "realtime":
            # cycle k misses when AccRef(k) is not in before sample k+1 (the servos then run
            # on a stale AccRef), or never comes
            nxt = np.append(ts[1:], ts[-1] + period * 1e9)
            misses = int(np.sum(np.isnan(last_acc) | (last_acc > nxt)))
    else:
        timing["loop_latency_ms"] = _stats_ms(np.array([]))
    timing["deadline_misses"] = misses
    timing["node_latency_ms"] = node_lat

    def joint_of_group(base: str, j: int, first: str) -> tuple[Frames, dict] | None:
        where = group_slot(dbs.get("control"), base, j, first)
        d = decoded("control", where[0]) if where else None
        return (d[0], slot_signals(d[1], where[1])) if d else None

    # deviation
    dev_joint = {}
    for j, name in enumerate(joints):
        js = decoded("control", f"JointState_J{j}")
        mon = joint_of_group("MonitorJoint", j, "QCmd")
        if js is None or mon is None:
            continue
        common, (iq, im) = paired_cycles(js[1].cycle, mon[1].cycle)
        if not len(common):
            warnings.append(f"joint {name}: no cycle has both JointState and MonitorJoint; no deviation")
            continue
        e = mon[1]["QCmd"][im] - js[1]["Q"][iq]
        ed = mon[1]["QdCmd"][im] - js[1]["Qd"][iq]
        dev_joint[name] = {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(np.max(np.abs(e))),
                           "final": float(abs(e[-1])), "vel_rms": float(np.sqrt(np.mean(ed ** 2))),
                           "vel_max": float(np.max(np.abs(ed)))}
    deviation: dict = {"joint": dev_joint}
    task = decoded("control", "MonitorTask")
    if task is not None and "robot.urdf" in log.attachments and joints:
        deviation["task"] = _task_deviation(log, task, decoded, joints, meta)
    elif task is not None:
        warnings.append("no robot.urdf attachment: task-space deviation skipped")

    # DOB estimate against ground truth, and against G(s) = g / (s + g) applied to it
    dob = {}
    g_of = _joint_g(log, len(joints))
    for j, name in enumerate(joints):
        js = decoded("control", f"JointState_J{j}")
        tr = joint_of_group("SimTruth", j, "QTrue")
        if js is None or tr is None:
            continue
        common, (iq, it) = paired_cycles(js[1].cycle, tr[1].cycle)
        if not len(common):
            continue
        kq, kt = js[1].cycle, tr[1].cycle
        err = js[1]["TauDisHat"][iq] - tr[1]["TauDis"][it]
        dob[name] = {"rms_error_nm": float(np.sqrt(np.mean(err ** 2))),
                     "max_error_nm": float(np.max(np.abs(err))),
                     "tau_dis_rms_nm": float(np.sqrt(np.mean(tr[1]["TauDis"][it] ** 2)))}
        dob[name].update(dob_vs_g(kq, js[1]["TauDisHat"], kt, tr[1]["TauDis"], g_of[j], period))

    return {
        "log": str(path),
        "cycles": cycles,
        "duration_s": dur,
        "wall_s": wall,
        "run": {k: (json.loads(v) if k in ("versions", "buses", "limits", "joints") else v)
                for k, v in meta.items()},
        "buses": buses,
        "timing": {**timing, "cycle_time_violations": ct_total},
        "frames": {**totals, "kernel_dropped": sum(b["kernel_dropped"] for b in buses.values()),
                   "unrecorded_at_stop": sum(b["unrecorded_at_stop"] for b in buses.values()),
                   "per_message": per_msg},
        "deviation": deviation,
        "dob": dob,
        "events": [{k: v for k, v in e.items() if k != "t"} for e in log.events],
        "warnings": warnings,
    }


def _joint_g(log: Log, n: int) -> list[float | None]:
    """Each joint's DOB bandwidth g (rad/s) from the attached config (joints[i].g)."""
    out: list[float | None] = [None] * n
    if "config.yaml" not in log.attachments:
        return out
    import yaml

    try:
        cfg_joints = yaml.safe_load(log.attachments["config.yaml"]).get("joints") or []
        for i, jc in enumerate(cfg_joints[:n]):
            g = jc.get("g") if isinstance(jc, dict) else None
            out[i] = float(g) if g else None
    except (yaml.YAMLError, AttributeError, TypeError, ValueError):
        pass
    return out


def tool_states(model, data, fid: int, Q: np.ndarray, Qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool position x = L(q) and velocity J_aco(q) q_dot (eq. 10-11) for every row of Q, Qd."""
    import pinocchio as pin

    X = np.zeros((len(Q), 3))
    V = np.zeros((len(Q), 3))
    for i in range(len(Q)):
        pin.forwardKinematics(model, data, Q[i])
        pin.updateFramePlacements(model, data)
        X[i] = data.oMf[fid].translation
        V[i] = pin.computeFrameJacobian(model, data, Q[i], fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3] @ Qd[i]
    return X, V


def _task_deviation(log: Log, task, decoded, joints: list[str], meta: dict) -> dict:
    import pinocchio as pin

    model = pin.buildModelFromXML(log.attachments["robot.urdf"].decode())
    data = model.createData()
    cfg_tool = "tool0"
    if "config.yaml" in log.attachments:
        import yaml

        cfg_tool = yaml.safe_load(log.attachments["config.yaml"])["robot"]["tool_frame"]
    fid = model.getFrameId(cfg_tool)
    js = [decoded("control", f"JointState_J{j}") for j in range(len(joints))]
    _common, (it, *ij) = paired_cycles(task[1].cycle, *[x[1].cycle for x in js])
    Q = np.stack([x[1]["Q"][i] for x, i in zip(js, ij)], axis=1)
    Qd = np.stack([x[1]["Qd"][i] for x, i in zip(js, ij)], axis=1)
    X, V = tool_states(model, data, fid, Q, Qd)
    Xc = np.stack([task[1][k][it] for k in ("XCmd", "YCmd", "ZCmd")], axis=1)
    Vc = np.stack([task[1][k][it] for k in ("XdCmd", "YdCmd", "ZdCmd")], axis=1)
    ep = np.linalg.norm(Xc - X, axis=1)
    ev = np.linalg.norm(Vc - V, axis=1)
    return {"pos_rms_m": float(np.sqrt(np.mean(ep ** 2))), "pos_max_m": float(ep.max()),
            "pos_final_m": float(ep[-1]), "vel_rms_mps": float(np.sqrt(np.mean(ev ** 2))),
            "vel_max_mps": float(ev.max()), "cmd_speed_max_mps": float(np.linalg.norm(Vc, axis=1).max()),
            "singular_cycles": int(np.sum(task[1]["Singular"][it] > 0))}


def render_text(r: dict) -> str:
    from io import StringIO

    from rich.console import Console
    from rich.table import Table

    buf = StringIO()
    con = Console(file=buf, width=110, force_terminal=False)
    run = r["run"]
    con.print(f"[bold]{r['log']}[/bold]")
    con.print(f"scenario {run.get('scenario')}  mode {run.get('mode')}  dob {run.get('dob')}  seed {run.get('seed')}  "
              f"cycles {r['cycles']}  duration {r['duration_s']:.3f} s (wall {r['wall_s']:.2f} s)")
    t = Table(title="timing (ms)")
    for c in ("figure", "p50/mean", "p99", "max"):
        t.add_column(c)
    p = r["timing"]["period_ms"]
    t.add_row("period", f"{p['mean']:.4f}", f"{p['p99']:.4f}", f"{p['max']:.4f}")
    ll = r["timing"]["loop_latency_ms"]
    t.add_row("loop latency sample->AccRef", f"{ll['p50']:.4f}", f"{ll['p99']:.4f}", f"{ll['max']:.4f}")
    for node, s in r["timing"]["node_latency_ms"].items():
        t.add_row(f"{node} latency", f"{s['p50']:.4f}", f"{s['p99']:.4f}", f"{s['max']:.4f}")
    con.print(t)
    con.print(f"deadline misses {r['timing']['deadline_misses']}   jitter {r['timing']['jitter_ms']:.4f} ms   "
              f"cycle-time violations {r['timing'].get('cycle_time_violations', 0)}")
    bad = {k: v["cycle_time_violations"] for k, v in r["frames"].get("per_message", {}).items()
           if v.get("cycle_time_violations")}
    if bad:
        con.print("  " + ", ".join(f"{k} {v}" for k, v in sorted(bad.items(), key=lambda kv: -kv[1])[:8])
                  + (" ..." if len(bad) > 8 else ""))
    b = Table(title="buses (load: worst-case stuffing, as canbusload; exact: the frames' own stuff bits)")
    for c in ("bus", "frames", "load %", "peak 10 ms %", "exact load %", "exact peak %", "kernel drops"):
        b.add_column(c)
    for name, s in r["buses"].items():
        b.add_row(name, str(s["frames"]), f"{s['load_pct']:.1f}", f"{s['peak_load_pct']:.1f}",
                  f"{s.get('load_exact_pct', 0.0):.1f}", f"{s.get('peak_load_exact_pct', 0.0):.1f}",
                  str(s["kernel_dropped"]))
    con.print(b)
    f = r["frames"]
    con.print(f"frames: lost {f['lost']}  duplicated {f['duplicated']}  out of order {f['out_of_order']}  "
              f"corrupt {f['corrupt']}")
    d = Table(title="joint deviation q_cmd - q (rad)")
    for c in ("joint", "rms", "max", "final"):
        d.add_column(c)
    for name, s in r["deviation"]["joint"].items():
        d.add_row(name, f"{s['rms']:.3e}", f"{s['max']:.3e}", f"{s['final']:.3e}")
    con.print(d)
    if "task" in r["deviation"]:
        tk = r["deviation"]["task"]
        con.print(f"task: pos rms {tk['pos_rms_m']:.3e} m  max {tk['pos_max_m']:.3e} m  "
                  f"vel max {tk['vel_max_mps']:.4f} m/s  (peak command speed {tk['cmd_speed_max_mps']:.3f} m/s)")
    for name, s in r["dob"].items():
        line = f"dob {name}: tau_dis_hat - tau_dis rms {s['rms_error_nm']:.3f} Nm (tau_dis rms {s['tau_dis_rms_nm']:.2f} Nm)"
        if "rms_error_vs_G_nm" in s:
            line += f"; vs G(s) tau_dis rms {s['rms_error_vs_G_nm']:.3f} Nm"
        if "lag_ms" in s:
            line += f"; lag {s['lag_ms']:.2f} ms"
            if "expected_lag_ms" in s:
                line += f" (1/g {s['expected_lag_ms']:.2f} ms)"
        con.print(line)
    for w in r["warnings"]:
        con.print(f"[yellow]warning:[/yellow] {w}")
    return buf.getvalue()
