"""The one reader of bench logs (`hil inspect`, `plot`, `export` and the benchmarks all load
through `load`).

Complete logs are read through their index: only the columnar `/hil/packed/<bus>` channels
(numpy, no per-frame JSON) and the events are decoded, but every chunk of the file is read,
decompressed and checked against its CRC, so a damaged chunk is named (offset, time range,
channels) whatever it holds, and the rest of the file is still read. A log cut short (the
recorder was killed, so there is no index) is streamed once, record by record, from the raw
`/can/<bus>` channels up to its last complete chunk. Walking and decoding records is the
`mcap` library's (its record readers, decompression and CRC check); only the hot paths (the
summary's chunk indexes, messages found through their index) unpack bytes with struct.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from hil.errors import HilError
from hil.logfile.model import DamagedChunk, Frames, Log
from hil.logfile.names import (
    ERRORS_PREFIX,
    EVENTS_TOPIC,
    PACKED_PREFIX,
    RAW_PREFIX,
    RUN_METADATA,
    STATS_METADATA,
    bus_of,
)
from hil.logfile.packed import PACKED_ENCODING, frames_from_packed

MCAP_MAGIC = b"\x89MCAP0\r\n"
Progress = Callable[[int, int], None]


DEFAULT_LOG_DIR = Path("logs")  # where `hil up` writes, and where commands look with no log named


def resolve_logs(args: list[Path] | None, default_dir: Path = DEFAULT_LOG_DIR) -> list[Path]:
    """The logs a command was given, as users give them: files (a shell glob's matches), a
    directory (every .mcap in it, oldest first), or nothing (the newest .mcap in `default_dir`).
    HilError, in one line, when that finds none."""
    if not args:
        found = sorted(Path(default_dir).glob("*.mcap"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise HilError(f"no log named and none in {default_dir}/: run `hil up` first, or name a log")
        return [found[-1]]
    out: list[Path] = []
    for a in map(Path, args):
        if a.is_dir():
            logs = sorted(a.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
            if not logs:
                raise HilError(f"{a}: a directory with no .mcap log in it")
            out += logs
        else:
            out.append(a)
    return out


def check_file(path: Path) -> int:
    """The size of `path` when it can be a bench log; else a HilError in one line."""
    path = Path(path)
    if not path.exists():
        raise HilError(f"{path}: no such file")
    if not path.is_file():
        raise HilError(f"{path}: not a file")
    size = path.stat().st_size
    if size == 0:
        raise HilError(f"{path}: empty file (0 bytes), not a bench log")
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise HilError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if head != MCAP_MAGIC:
        raise HilError(f"{path}: not an MCAP file")
    return size


def _why(exc: BaseException) -> str:
    """A damaged chunk's reason in a few words."""
    from mcap.stream_reader import CRCValidationError

    if isinstance(exc, CRCValidationError):
        return "CRC mismatch"
    return f"does not decompress ({exc.__class__.__name__})"


def _chunk_messages(fh, ci, chunk, buf: memoryview, ids: dict[int, str]):
    """(topic, log_time, data) of the messages of `ids`' channels in one intact chunk, found
    through the chunk's message indexes and read in place (`data` a view into `buf`, no copy).
    An index that does not point at such a message (the indexes are outside the chunk and carry
    no CRC) falls back to the library walking the chunk's records."""
    from mcap.reader import breakup_chunk
    from mcap.records import Message, MessageIndex
    from mcap.stream_reader import ReadDataStream

    try:
        offsets = []
        for cid, off in ci.message_index_offsets.items():  # the indexes follow the chunk
            if cid in ids:
                fh.seek(off + 1 + 8)
                idx = MessageIndex.read(ReadDataStream(fh))
                if idx.channel_id != cid:
                    raise ValueError("message index of another channel")
                offsets += [o for _t, o in idx.records]
        out = []
        for o in sorted(offsets):
            # a Message record, read in place (MCAP spec): opcode, u64 record length, u16
            # channel id, u32 sequence, u64 log time, u64 publish time, then the data
            length, channel_id, _seq, log_time = struct.unpack_from("<QHIQ", buf, o + 1)
            if buf[o] != 0x05 or channel_id not in ids or o + 9 + length > len(buf) or length < 22:
                raise ValueError("message index does not point at a message")
            out.append((ids[channel_id], log_time, buf[o + 31:o + 9 + length]))
        return out
    except Exception:  # noqa: BLE001 - any damage to the index: read the chunk itself
        return [(ids[r.channel_id], r.log_time, memoryview(r.data)) for r in breakup_chunk(chunk)
                if isinstance(r, Message) and r.channel_id in ids]


def _indexed_messages(fh, summary, topics: list[str], damaged: list[DamagedChunk],
                      progress: Progress | None = None) -> Iterator[tuple[str, int, memoryview]]:
    """(topic, log_time, data) of the messages on `topics`, chunk by chunk in file order. Every
    chunk is read and decompressed with the library's readers and its CRC checked, also those
    without a wanted channel; a chunk that fails is appended to `damaged` and skipped."""
    from mcap.records import Chunk
    from mcap.stream_reader import ReadDataStream, get_chunk_data_stream

    names = {cid: ch.topic for cid, ch in summary.channels.items()}
    ids = {cid: t for cid, t in names.items() if t in topics}
    size = fh.seek(0, io.SEEK_END)
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        try:
            fh.seek(ci.chunk_start_offset + 1 + 8)  # opcode and record length
            chunk = Chunk.read(ReadDataStream(fh))
            data_stream, _n = get_chunk_data_stream(chunk, validate_crc=True)
        except Exception as exc:  # noqa: BLE001 - mcap, lz4 and struct errors alike
            damaged.append(DamagedChunk(ci.chunk_start_offset, ci.message_start_time, ci.message_end_time,
                                        sorted({names.get(c, f"channel {c}") for c in ci.message_index_offsets}),
                                        _why(exc)))
        else:
            if any(cid in ids for cid in ci.message_index_offsets):
                buf = memoryview(data_stream._stream.getvalue())  # the decompressed bytes themselves
                yield from _chunk_messages(fh, ci, chunk, buf, ids)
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


def load(path: Path, progress: Progress | None = None) -> Log:
    """Read a bench log (see the module's docstring). Raises HilError, in one line, for a file
    that is missing, empty, not an MCAP or not a bench log."""
    path = Path(path)
    size = check_file(path)
    with open(path, "rb") as fh:
        try:
            summary = _summary(fh)
        except Exception:  # noqa: BLE001 - no valid footer: a log cut short
            summary = None
        if summary is None or not summary.chunk_indexes:
            fh.seek(0)
            return _load_stream(path, fh, size, progress)
        try:
            return _load_indexed(path, fh, summary, progress)
        except HilError:
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged record outside the chunks
            raise HilError(f"{path}: unreadable MCAP ({exc.__class__.__name__}: {exc})") from None


def _load_indexed(path: Path, fh, summary, progress: Progress | None) -> Log:
    topics = {c.topic for c in summary.channels.values()}
    # the columnar channel, when the layout is one this version reads; else the raw JSON
    packed = sorted(c.topic for c in summary.channels.values()
                    if c.topic.startswith(PACKED_PREFIX) and c.message_encoding == PACKED_ENCODING)
    meta, stats, att = {}, {}, {}
    for mi in summary.metadata_indexes:
        m = _indexed_record(fh, mi.offset)
        if m.name == RUN_METADATA:
            meta = dict(m.metadata)
        elif m.name == STATS_METADATA:
            stats = _stats(m.metadata)
    for ai in summary.attachment_indexes:
        a = _indexed_record(fh, ai.offset)
        att[a.name] = bytes(a.data)
    if not meta:
        raise HilError(f"{path}: not a bench log (no {RUN_METADATA} metadata)")
    events: list[dict] = []
    packed_msgs: list[tuple[str, memoryview]] = []
    raw: dict[str, dict[int, list]] = {}
    damaged: list[DamagedChunk] = []
    want = [EVENTS_TOPIC, *(t for t in topics if t.startswith(ERRORS_PREFIX)),
            *(packed or [t for t in topics if t.startswith(RAW_PREFIX)])]
    unparsed: dict[str, int] = {}
    errors: dict[str, list] = {}
    for topic, log_time, data in _indexed_messages(fh, summary, want, damaged, progress):
        if topic == EVENTS_TOPIC:
            _add_event(events, unparsed, log_time, bytes(data))
        elif topic.startswith(ERRORS_PREFIX):
            _add_error(errors, unparsed, topic, log_time, bytes(data))
        elif packed:
            packed_msgs.append((bus_of(topic), data))  # a view into its chunk
        else:
            _add_raw(raw, unparsed, topic, log_time, bytes(data))
    events.sort(key=lambda e: e["t"])
    log = Log(path, meta, stats, att, events, damaged=damaged,
              t0_ns=min(ci.message_start_time for ci in summary.chunk_indexes), unparsed=unparsed,
              error_frames=errors)
    if not packed:
        log.buses = _frames_from_rows(raw)
        return log
    try:
        log.buses = frames_from_packed(packed_msgs)
    except (HilError, ValueError, struct.error):
        # the columnar copy does not parse: the raw channels, the public contract, hold the same frames
        unparsed[PACKED_PREFIX + "*"] = 1
        for topic, log_time, data in _indexed_messages(fh, summary, [t for t in topics if t.startswith(RAW_PREFIX)],
                                                       [], None):
            _add_raw(raw, unparsed, topic, log_time, bytes(data))
        log.buses = _frames_from_rows(raw)
    return log


def _stats(metadata: dict[str, str]) -> dict[str, dict]:
    """`hil.stats`, per bus; a value that does not parse is left out."""
    out = {}
    for k, v in metadata.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            continue
    return {k: v for k, v in out.items() if isinstance(v, dict)}


def _add_event(events: list, unparsed: dict, log_time: int, data: bytes) -> None:
    try:
        ev = json.loads(data)
        if not isinstance(ev, dict):
            raise ValueError("not an object")
    except ValueError:
        unparsed[EVENTS_TOPIC] = unparsed.get(EVENTS_TOPIC, 0) + 1
        return
    events.append({"t": log_time, **ev})


def _add_error(errors: dict, unparsed: dict, topic: str, log_time: int, data: bytes) -> None:
    """One `/hil/errors/<bus>` error frame; one that is not such a record is counted in
    `unparsed` and skipped."""
    try:
        d = json.loads(data)
        row = (log_time, int(d["can_id"]), bytes(d["data"]))
    except (ValueError, KeyError, TypeError):
        unparsed[topic] = unparsed.get(topic, 0) + 1
        return
    errors.setdefault(bus_of(topic), []).append(row)


def _add_raw(raw: dict, unparsed: dict, topic: str, log_time: int, data: bytes) -> None:
    """One `/can/<bus>` frame; one that is not such a frame is counted in `unparsed` and skipped."""
    try:
        d = json.loads(data)
        row = (log_time, bytes(d["data"]), bool(d["is_fd"]), bool(d["is_extended"]))
        fid = int(d["id"])
        if not 0 <= fid < 1 << 29 or len(row[1]) > 64:
            raise ValueError("not a CAN frame")
    except (ValueError, KeyError, TypeError):
        unparsed[topic] = unparsed.get(topic, 0) + 1
        return
    raw.setdefault(bus_of(topic), {}).setdefault(fid, []).append(row)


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
            lengths = np.array([len(r[1]) for r in rows], np.uint8)
            out[bus][fid] = Frames(np.array([r[0] for r in rows], dtype=np.int64), data, rows[0][2], rows[0][3],
                                   None if np.all(lengths == n) else lengths)
    return out


def _load_stream(path: Path, fh, size: int, progress: Progress | None) -> Log:
    """Every record once, in file order: the path for logs without an index (cut short). Chunks
    are taken whole from the library's stream reader and broken up by it, CRC checked, so a
    damaged chunk is skipped and named, and the walk goes on after it."""
    from mcap.reader import breakup_chunk
    from mcap.records import Attachment, Channel, Chunk, Message, MessageIndex, Metadata
    from mcap.stream_reader import StreamReader

    raw: dict[str, dict[int, list]] = {}
    meta: dict[str, str] = {}
    stats: dict[str, dict] = {}
    att: dict[str, bytes] = {}
    events: list[dict] = []
    errors: dict[str, list] = {}
    topics: dict[int, str] = {}
    damaged: list[DamagedChunk] = []
    unparsed: dict[str, int] = {}
    truncated = ""
    n_msgs, first_t, last_t = 0, 0, 0
    after_damage = False  # the message indexes after a damaged chunk name its channels

    def message(rec) -> None:
        nonlocal n_msgs, first_t, last_t
        topic = topics.get(rec.channel_id, "")
        n_msgs += 1
        first_t = min(first_t, rec.log_time) if first_t else rec.log_time
        last_t = max(last_t, rec.log_time)
        if topic.startswith(RAW_PREFIX):
            _add_raw(raw, unparsed, topic, rec.log_time, rec.data)
        elif topic == EVENTS_TOPIC:
            _add_event(events, unparsed, rec.log_time, rec.data)
        elif topic.startswith(ERRORS_PREFIX):
            _add_error(errors, unparsed, topic, rec.log_time, rec.data)
        if progress is not None and n_msgs % 4096 == 0:
            progress(fh.tell(), size)

    offset = 0
    try:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                at = offset
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:  # noqa: BLE001 - mcap, lz4 and struct errors alike
                    damaged.append(DamagedChunk(at, rec.message_start_time, rec.message_end_time, [], _why(exc)))
                    after_damage = True
                    inner = []
                else:
                    after_damage = False
                for r in inner:
                    if isinstance(r, Channel):
                        topics[r.id] = r.topic
                    elif isinstance(r, Message):
                        message(r)
            elif isinstance(rec, MessageIndex):
                if after_damage and rec.records and rec.channel_id in topics:
                    ch = damaged[-1].channels
                    if topics[rec.channel_id] not in ch:
                        ch.append(topics[rec.channel_id])
                        ch.sort()
            elif isinstance(rec, Message):
                message(rec)
            elif isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Metadata):
                after_damage = False
                if rec.name == RUN_METADATA:
                    meta = dict(rec.metadata)
                elif rec.name == STATS_METADATA:
                    stats = _stats(rec.metadata)
            elif isinstance(rec, Attachment):
                after_damage = False
                att[rec.name] = bytes(rec.data)
            offset = fh.tell()
    except Exception as exc:  # noqa: BLE001 - the mcap library raises several types on a cut-short file
        if not raw and not meta:
            raise HilError(f"{path}: not a readable bench log ({exc.__class__.__name__}: {exc})") from None
        truncated = (f"log ends early after {n_msgs} messages, at log time {last_t / 1e9:.6f} s "
                     f"({exc.__class__.__name__}); the figures cover what is there")
    if not truncated and meta and not stats:
        truncated = "log has no hil.stats: the recorder did not finalize it; the figures cover what is there"
    if not meta and not raw:
        raise HilError(f"{path}: not a bench log (no {RUN_METADATA} metadata and no /can channels)")
    log = Log(path, meta, stats, att, events, truncated=truncated, damaged=damaged, t0_ns=first_t,
              unparsed=unparsed, error_frames=errors)
    log.buses = _frames_from_rows(raw)
    return log


def frames_in_order(log: Log, buses: list[str]) -> Iterator[tuple[str, int, int, bool, bool, bytes]]:  # (bus, t ns, id, ext, FD, data)
    """The frames of `buses`, merged in receive-time order (ties in the order of `buses`, then of
    the ids as the log has them): (bus, log time ns, id, extended, FD, payload)."""
    parts = [(bus, fid, fr) for bus in buses for fid, fr in log.buses.get(bus, {}).items() if len(fr.t)]
    if not parts:
        return
    t = np.concatenate([fr.t for _b, _f, fr in parts])
    part = np.concatenate([np.full(len(fr.t), i, np.int32) for i, (_b, _f, fr) in enumerate(parts)])
    row = np.concatenate([np.arange(len(fr.t)) for _b, _f, fr in parts])
    order = np.argsort(t, kind="stable")
    for i, r, tt in zip(part[order].tolist(), row[order].tolist(), t[order].tolist()):
        bus, fid, fr = parts[i]
        n = fr.data.shape[1] if fr.length is None else int(fr.length[r])
        yield bus, tt, fid, fr.is_ext, fr.is_fd, fr.data[r, :n].tobytes()


def unreadable(path: Path, exc: BaseException) -> HilError:
    """A HilError in one line for an error no reader step foresaw (the CLI shows it without a
    traceback; --debug shows the traceback)."""
    text = str(exc).strip().splitlines()
    return HilError(f"{path}: cannot read the log ({exc.__class__.__name__}{': ' + text[0] if text else ''})")
