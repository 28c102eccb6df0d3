"""`hil export`: a log's raw frames (`/can/<bus>`) in the formats other CAN tools read.

Every format is written by python-can's own writer, never by hand:

========  ======================  ==============================================================
format    writer                  what survives (and the timestamp precision the format keeps)
========  ======================  ==============================================================
candump   can.CanutilsLogWriter   `candump -L` lines for can-utils (canplayer, log2asc, ...):
                                  absolute time to 1 us; id, extended, FD, BRS, data; the
                                  interface name per bus (see `interface_names`).
asc       can.ASCWriter           Vector ASCII for CANoe/CANalyzer: time relative to the first
                                  frame to 1 us (the absolute start, in the `Begin Triggerblock`
                                  line, only to 1 ms, local time); id, extended, FD, BRS, data;
                                  channel 1 = control, 2 = drive.
blf       can.BLFWriter           Vector binary: ns offsets from a start truncated to 1 ms (UTC),
                                  read back as float seconds (about 0.25 us at today's epoch);
                                  id, extended, FD, BRS, data; channels as for asc.
csv       can.CSVWriter           python-can's CSV: the float timestamp exactly (repr); id,
                                  extended, dlc, data. No FD/BRS flag and no channel: python-can's
                                  CSV has no column for them.
========  ======================  ==============================================================

The MCAP is streamed (`iter_messages(log_time_order=True)`), so memory does not grow with the
log. The MCAP has no BRS bit: FD frames are marked BRS on a bus whose recorded configuration
has a data bitrate (the control bus, 1/5 Mbit/s), which is how the bench sends them.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

from hil.errors import HilError

FORMATS = ("candump", "asc", "blf", "csv")
# DESIGN.md: the default SocketCAN interfaces of the two buses
DEFAULT_INTERFACES = {"control": "vcan0", "drive": "vcan1"}
BUS_ORDER = ("control", "drive")
_IFNAME = re.compile(r"^[A-Za-z][A-Za-z0-9_.\-]{0,14}$")  # a Linux interface name (IFNAMSIZ 16)
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_PROGRESS_MIN = 20_000  # frames; shorter exports finish before a bar is worth drawing


def _writer(fmt: str, out: Path):
    import can

    if fmt == "candump":
        return can.CanutilsLogWriter(out)
    if fmt == "asc":
        return can.ASCWriter(out)
    if fmt == "blf":
        return can.BLFWriter(out)
    if fmt == "csv":
        return can.CSVWriter(out)
    raise HilError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")


def interface_names(buses_meta: dict) -> dict[str, str]:
    """The candump interface name of each bus: the SocketCAN interface the bus ran on, else the
    DESIGN's default (vcan0 for control, vcan1 for drive), so `canplayer` replays a log onto the
    interfaces a bench would use without a mapping. A udp bus's channel is a multicast group,
    not an interface, and gets the default."""
    names: dict[str, str] = {}
    extra = 2
    for bus in sorted(buses_meta, key=_bus_rank):
        b = buses_meta.get(bus) or {}
        chan = str(b.get("channel") or "")
        if b.get("backend") == "socketcan" and _IFNAME.match(chan):
            names[bus] = chan
        elif bus in DEFAULT_INTERFACES:
            names[bus] = DEFAULT_INTERFACES[bus]
        else:
            names[bus] = f"vcan{extra}"
            extra += 1
    return names


def _bus_rank(bus: str) -> tuple[int, str]:
    return (BUS_ORDER.index(bus) if bus in BUS_ORDER else len(BUS_ORDER), bus)


def _open_checked(log: Path):
    if not log.exists():
        raise HilError(f"{log}: no such file")
    if not log.is_file():
        raise HilError(f"{log}: not a file")
    fh = open(log, "rb")  # noqa: SIM115 - the caller closes it (with ...)
    if fh.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
        fh.close()
        raise HilError(f"{log}: not an MCAP file")
    fh.seek(0)
    return fh


def _run_buses(reader) -> dict:
    try:
        for m in reader.iter_metadata():
            if m.name == "hil.run" and "buses" in m.metadata:
                return json.loads(m.metadata["buses"])
    except Exception:  # noqa: BLE001, S110 - a log cut short, metadata unreadable: use the defaults
        pass
    return {}


def export_log(log: Path, fmt: str, out: Path, bus: str = "all") -> int:
    """Write the raw frames of `bus` (control, drive or all, merged in receive-time order) of the
    MCAP `log` to `out` in `fmt` (candump, asc, blf, csv). Returns the number of frames written.

    A log cut short (a killed recorder: no summary section) is exported as far as it reads; then
    a HilError says how many frames were written."""
    from mcap.reader import NonSeekingReader, make_reader

    log, out = Path(log), Path(out)
    if fmt not in FORMATS:
        raise HilError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    with _open_checked(log) as fh:
        reader = make_reader(fh)
        try:
            summary = reader.get_summary()
        except Exception:  # noqa: BLE001 - no footer: the recorder did not finalize the file
            summary = None
        if summary is not None:
            can_topics = {c.topic[5:]: c for c in summary.channels.values() if c.topic.startswith("/can/")}
            buses_meta = _run_buses(reader)
            present = sorted(can_topics, key=_bus_rank)
        else:
            fh.seek(0)
            buses_meta = _run_buses(NonSeekingReader(fh))
            present = sorted(buses_meta, key=_bus_rank) or list(BUS_ORDER)
            can_topics = {}
        if not present:
            raise HilError(f"{log}: no raw CAN channels (/can/<bus>) in this MCAP; not a bench log?")
        if bus == "all":
            selected = present
        elif bus in present:
            selected = [bus]
        else:
            raise HilError(f"--bus {bus}: this log has {', '.join(present)} (or all)")
        topics = [f"/can/{b}" for b in selected]
        total = None
        if summary is not None and summary.statistics is not None:
            counts = summary.statistics.channel_message_counts
            total = sum(counts.get(can_topics[b].id, 0) for b in selected)

        ifnames = interface_names({b: buses_meta.get(b, {}) for b in set(present) | set(buses_meta)})
        index = {b: i for i, b in enumerate(sorted(set(present) | set(buses_meta), key=_bus_rank))}
        brs = {b: _brs(buses_meta.get(b)) for b in present}

        def channel_of(b: str):
            # candump: the interface name; asc/blf: 0-based numbers (written as 1, 2, ...)
            return ifnames[b] if fmt == "candump" else index[b]

        if summary is not None:
            messages = reader.iter_messages(topics=topics, log_time_order=True)
        else:  # mcap would sort the whole file in memory here: reorder in a bounded window instead
            fh.seek(0)
            messages = _reordered(NonSeekingReader(fh).iter_messages(topics=topics, log_time_order=False))

        out.parent.mkdir(parents=True, exist_ok=True)
        try:
            writer = _writer(fmt, out)
        except OSError as exc:
            raise HilError(f"{out}: cannot write ({exc.strerror or exc})") from None
        n = 0
        cut: str | None = None
        with _progress(total, out) as advance:
            try:
                try:
                    for _sch, ch, msg in messages:
                        b = ch.topic[5:]
                        writer.on_message_received(_frame(log, msg, channel_of(b), brs.get(b, True)))
                        n += 1
                        if n % 4096 == 0:
                            advance(n)
                except HilError:
                    raise
                except Exception as exc:  # noqa: BLE001 - mcap's EndOfFile/McapError, struct/lz4 errors
                    if summary is not None and not _is_truncation(exc):
                        raise HilError(f"{log}: unreadable MCAP ({exc.__class__.__name__}: {exc})") from None
                    cut = f"{exc.__class__.__module__}.{exc.__class__.__name__}: {exc}"
            finally:
                writer.stop()
            advance(n)
    if cut is not None:
        raise HilError(f"{log}: log ends early ({cut}); exported the {n} frames before the cut to {out}")
    return n


def _frame(log: Path, msg, channel, brs: bool):
    """The python-can Message of one `/can/<bus>` record (JSON {id, is_extended, is_fd, dlc, data})."""
    import can

    try:
        d = json.loads(msg.data)
        data = bytes(d["data"])
        is_fd = bool(d["is_fd"])
        return can.Message(timestamp=msg.log_time / 1e9, arbitration_id=int(d["id"]),
                           is_extended_id=bool(d["is_extended"]), is_fd=is_fd, bitrate_switch=is_fd and brs,
                           is_rx=True, dlc=len(data), data=data, channel=channel)
    except (ValueError, KeyError, TypeError) as exc:
        raise HilError(f"{log}: a /can record at {msg.log_time} ns is not the bench's raw-frame JSON "
                       f"({exc.__class__.__name__}: {exc})") from None


REORDER_WINDOW = 65536  # frames


def _reordered(messages, window: int = REORDER_WINDOW):
    """Messages in log_time order, given a stream that is in order but for displacements shorter
    than `window` messages (the recorder writes frames as it receives them from two buses).
    Frames still held when the stream breaks off are yielded before the error propagates."""
    import heapq

    heap: list = []
    seq = 0
    try:
        for item in messages:
            heapq.heappush(heap, (item[2].log_time, seq, item))
            seq += 1
            if len(heap) > window:
                yield heapq.heappop(heap)[2]
    except GeneratorExit:
        raise
    except Exception:
        while heap:
            yield heapq.heappop(heap)[2]
        raise
    while heap:
        yield heapq.heappop(heap)[2]


def _is_truncation(exc: Exception) -> bool:
    import struct
    import zlib

    from mcap.exceptions import EndOfFile, McapError

    return isinstance(exc, (EndOfFile, McapError, struct.error, zlib.error, EOFError))


def _brs(meta: dict | None) -> bool:
    """FD frames are sent with bit-rate switch on a bus that has a data bitrate; a bus without
    recorded configuration is assumed to be the bench's (BRS, as the control bus)."""
    if not meta:
        return True
    dr, nr = meta.get("data_bitrate"), meta.get("bitrate")
    return bool(dr) and (not nr or dr != nr)


class _progress:
    """A rich progress bar on stderr for long exports; nothing when stderr is not a terminal."""

    def __init__(self, total: int | None, out: Path):
        self.total, self.out = total, out
        self._p = None

    def __enter__(self) -> Callable[[int], None]:
        if self.total is not None and self.total >= _PROGRESS_MIN and sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._p = Progress(TextColumn("export {task.description}"), BarColumn(), MofNCompleteColumn(),
                               TimeRemainingColumn(), console=Console(stderr=True), transient=True)
            self._p.start()
            task = self._p.add_task(self.out.name, total=self.total)
            return lambda n: self._p.update(task, completed=n)
        return lambda n: None

    def __exit__(self, *exc) -> None:
        if self._p is not None:
            self._p.stop()

