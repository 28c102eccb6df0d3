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

The MCAP is read by `hil.logfile.load` (the columnar frames, the same as `/can/<bus>`), as
`hil inspect` reads it, and the frames are merged in receive-time order. The raw JSON has no BRS bit: FD frames are marked BRS on a bus whose recorded configuration
has a data bitrate (the control bus, 1/5 Mbit/s), which is how the bench sends them.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

from hil.errors import HilError
from hil.logfile import frames_in_order

FORMATS = ("candump", "asc", "blf", "csv")
BUS_ORDER = ("control", "drive")


def _default_interfaces() -> dict[str, str]:
    """The config's default SocketCAN interface of each bus (DESIGN.md: vcan0 control, vcan1
    drive; then vcan2 drive1, vcansim the sim channel)."""
    from hil.config import BusesConfig

    return {name: b.channel for name, b in BusesConfig().all().items()}
_IFNAME = re.compile(r"^[A-Za-z][A-Za-z0-9_.\-]{0,14}$")  # a Linux interface name (IFNAMSIZ 16)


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
    config's default (vcan0 control, vcan1 drive, vcan2 drive1, vcansim the sim channel; a further
    bus the next free vcanN), so `canplayer` replays a log onto the interfaces a bench would use
    without a mapping. A udp bus's channel is a multicast group, not an interface, and gets the
    default."""
    names: dict[str, str] = {}
    defaults = _default_interfaces()
    taken = {str((b or {}).get("channel")) for b in buses_meta.values()} | set(defaults.values())
    extra = 0
    for bus in sorted(buses_meta, key=_bus_rank):
        b = buses_meta.get(bus) or {}
        chan = str(b.get("channel") or "")
        if b.get("backend") == "socketcan" and _IFNAME.match(chan):
            names[bus] = chan
        elif bus in defaults:
            names[bus] = defaults[bus]
        else:
            while f"vcan{extra}" in taken:
                extra += 1
            names[bus] = f"vcan{extra}"
            taken.add(names[bus])
    return names


def _bus_rank(bus: str) -> tuple[int, int, str]:
    """control, drive, drive1, drive2, ..., then any other name."""
    if bus in BUS_ORDER:
        return BUS_ORDER.index(bus), 0, bus
    n = bus[5:]
    return (1, int(n), bus) if bus.startswith("drive") and n.isdigit() else (len(BUS_ORDER), 0, bus)


def export_log(log: Path, fmt: str, out: Path, bus: str = "all",
               progress: Callable[[int, int], None] | None = None) -> int:
    """Write the raw frames of `bus` (control, drive or all, merged in receive-time order) of the
    MCAP `log` to `out` in `fmt` (candump, asc, blf, csv). Returns the number of frames written;
    `progress(done, total)` is told every few thousand frames.

    The log is read by `hil.logfile.load`, as `hil inspect` reads it. A log cut short (a killed
    recorder: no summary section) or with damaged chunks is exported as far as it reads; then a
    HilError says how many frames were written."""
    from hil.logfile import load

    log, out = Path(log), Path(out)
    if fmt not in FORMATS:
        raise HilError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    run = load(log)
    try:
        buses_meta = json.loads(run.meta.get("buses", "{}"))
    except ValueError:
        buses_meta = {}
    present = sorted(run.buses, key=_bus_rank)
    if not present:
        raise HilError(f"{log}: no raw CAN frames in this MCAP; not a bench log?")
    if bus == "all":
        selected = present
    elif bus in present:
        selected = [bus]
    else:
        raise HilError(f"--bus {bus}: this log has {', '.join(present)} (or all)")
    total = sum(len(fr.t) for b in selected for fr in run.buses[b].values())

    ifnames = interface_names({b: buses_meta.get(b, {}) for b in set(present) | set(buses_meta)})
    index = {b: i for i, b in enumerate(sorted(set(present) | set(buses_meta), key=_bus_rank))}
    brs = {b: _brs(buses_meta.get(b)) for b in present}
    # candump: the interface name; asc/blf: 0-based numbers (written as 1, 2, ...)
    channel = {b: ifnames[b] if fmt == "candump" else index[b] for b in selected}

    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        writer = _writer(fmt, out)
    except OSError as exc:
        raise HilError(f"{out}: cannot write ({exc.strerror or exc})") from None
    n = 0
    advance = progress or (lambda _n, _total: None)
    try:
        for b, t, fid, is_ext, is_fd, data in frames_in_order(run, selected):
            writer.on_message_received(_frame(t, fid, is_ext, is_fd, data, channel[b], brs.get(b, True)))
            n += 1
            if n % 4096 == 0:
                advance(n, total)
    finally:
        writer.stop()
    advance(n, total)
    if run.truncated:
        raise HilError(f"{log}: log ends early ({run.truncated}); exported the {n} frames before the cut to {out}")
    if run.damaged:
        raise HilError(f"{log}: {len(run.damaged)} damaged chunk(s) (see hil inspect); exported the {n} "
                       f"frames of the rest to {out}")
    return n


def _frame(t: int, fid: int, is_ext: bool, is_fd: bool, data: bytes, channel, brs: bool):
    """The python-can Message of one raw frame."""
    import can

    return can.Message(timestamp=t / 1e9, arbitration_id=fid, is_extended_id=is_ext, is_fd=is_fd,
                       bitrate_switch=is_fd and brs, is_rx=True, dlc=len(data), data=data, channel=channel)


def _brs(meta: dict | None) -> bool:
    """FD frames are sent with bit-rate switch on a bus that has a data bitrate; a bus without
    recorded configuration is assumed to be the bench's (BRS, as the control bus)."""
    if not meta:
        return True
    dr, nr = meta.get("data_bitrate"), meta.get("bitrate")
    return bool(dr) and (not nr or dr != nr)
