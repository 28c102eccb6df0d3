"""The recorder: every frame on every bus into one MCAP file (the layout is a public
contract, see DESIGN.md):

- `/can/<bus>`: one message per raw frame {id, is_extended, is_fd, dlc, data};
  log_time is the receive timestamp (the kernel's where the backend gives one);
- `/dbc/<bus>/<Message>`: the decoded signals of every frame the DBC knows, with units
  in the JSON schema, so Foxglove plots them directly; frames failing the E2E check
  are recorded raw, counted, and not decoded;
- `/hil/events`: start, stop, faults and mode changes;
- metadata `hil.run` (versions, backends, mode, period, seed, config hash) and, at the
  end, `hil.stats` (frames per bus, corrupt frames, kernel drop counts);
- attachments: the resolved DBC files, the resolved config and the URDF.

`MCAPRecorder` is a `can.Listener`. The file is finalized on every stop path.
"""

from __future__ import annotations

import json
import math
import os
import platform
import select
import struct
import sys
import time
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import can
import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from hil import __version__
from hil import config as config_mod
from hil.bench import BenchSpec
from hil.codec import NODE_RECORDER, _Codec, dbc_text
from hil.errors import DecodeError
from hil.runtime import Node

RAW_SCHEMA = {
    "type": "object",
    "title": "hil.CanFrame",
    "properties": {
        "id": {"type": "integer", "description": "arbitration id"},
        "is_extended": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "dlc": {"type": "integer", "description": "payload length in bytes"},
        "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
    },
}
EVENT_SCHEMA = {
    "type": "object",
    "title": "hil.Event",
    "properties": {"event": {"type": "string"}, "node": {"type": "string"}, "cycle": {"type": "integer"},
                   "message": {"type": "string"}},
}


def _json_template(msg) -> tuple[tuple[str, ...], str]:
    """A %-format for one message's decoded JSON: each value printed at its DBC resolution,
    so 0.199996 rad is written as such and not as 0.19999599999999998 (and fast)."""
    names, parts = [], []
    for s in msg.signals:
        if s.is_float:
            fmt = "%r"
        elif s.scale == int(s.scale) and s.offset == int(s.offset):
            fmt = "%d"
        else:
            e = -math.log10(abs(s.scale))
            exact = abs(e - round(e)) < 1e-9  # a power of ten: its decimals say it all
            fmt = "%%.%df" % max(0, math.ceil(e - 1e-9) + (0 if exact else 2))
        names.append(s.name)
        parts.append(f'"{s.name}":{fmt}')
    return tuple(names), "{" + ",".join(parts) + "}"


def _signal_schema(msg) -> dict:
    props = {}
    for s in msg.signals:
        p = {"type": "number"}
        if s.unit:
            p["description"] = s.unit
            p["unit"] = s.unit
        props[s.name] = p
    return {"type": "object", "title": f"dbc.{msg.name}", "properties": props}


BYTE_TEXT = [str(b) for b in range(256)]  # a byte's JSON text, looked up: 2x faster than str() each

PACKED_ENCODING = "hil-packed-v2"
PACKED_LAYOUT = (
    "hil-packed-v2, all little-endian: magic 'HPK2', u32 number of blocks, then per block (one "
    "frame id): u32 id, u8 flags (bit0 extended, bit1 FD, bit2 BRS), u8 payload length L, "
    "u32 count n, int64 log_time_ns[n], u8 payload[n * L]. Within a block frames are in "
    "receive order. The same frames as /can/<bus>, batched by id so analysis maps them "
    "straight into numpy arrays instead of parsing JSON per frame.")
PACKED_BATCH = 65536  # large: a batch fills (most of) a chunk, so analysis opens few chunks


class PackedBatch:
    """A bus's frames gathered, per frame id, for the columnar `/hil/packed/<bus>` channel."""

    def __init__(self):
        self.blocks: dict[tuple[int, int, int], tuple[array, bytearray]] = {}
        self.n = 0
        self.t_last = 0

    def add(self, t: int, frame_id: int, flags: int, data: bytes) -> None:
        key = (frame_id, flags, len(data))
        block = self.blocks.get(key)
        if block is None:
            block = self.blocks[key] = (array("q"), bytearray())
        block[0].append(t)
        block[1].extend(data)
        self.n += 1
        self.t_last = t

    def take(self) -> tuple[int, bytes]:
        parts = [b"HPK2", struct.pack("<I", len(self.blocks))]
        for (fid, flags, length), (ts, payload) in self.blocks.items():
            parts += [struct.pack("<IBBI", fid, flags, length, len(ts)), ts.tobytes(), bytes(payload)]
        out = (self.t_last, b"".join(parts))
        self.__init__()
        return out


@dataclass
class BusStats:
    frames: int = 0
    corrupt: int = 0
    unknown: int = 0
    kernel_dropped: int = 0
    unrecorded_at_stop: int = 0  # still queued when the final drain ended (a lagging recorder)


def frame_of(msg: can.Message) -> tuple[int, int, bool, bool, bool, bytes]:
    """A can.Message as `record_frame` takes it: (receive time ns, id, extended, FD, BRS, data);
    a message without a receive time is stamped now."""
    t = int(msg.timestamp * 1e9) if msg.timestamp else time.time_ns()
    return t, msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch, bytes(msg.data)


class MCAPRecorder(can.Listener):
    """Writes raw and decoded frames of several buses, and events, into one MCAP.

    The writer is the Foxglove SDK's (Rust): about 1 us a message, against 5 us for the
    pure-Python `mcap` writer, which matters at 20 frames a cycle and two messages a frame.
    Chunks are LZ4-compressed with CRCs, 1 MiB each, so a killed recorder loses at most
    the open chunk and the rest of the file stays readable.
    """

    def __init__(self, path: Path, codecs: dict[str, _Codec], metadata: dict[str, str],
                 attachments: dict[str, tuple[str, bytes]]):
        self.path = path
        self._ctx = foxglove.Context()
        self._w = foxglove.open_mcap(str(path), allow_overwrite=True, context=self._ctx,
                                     writer_options=MCAPWriteOptions(
                                         compression=MCAPCompression.Lz4, chunk_size=1024 * 1024,
                                         profile="", compression_threads=0))
        self.codecs = codecs
        self.stats = {name: BusStats() for name in codecs}
        raw_schema = self._schema("hil.CanFrame", RAW_SCHEMA)
        self._raw = {name: self._channel(f"/can/{name}", raw_schema) for name in codecs}
        packed_schema = foxglove.Schema(name="hil.PackedFrames", encoding=PACKED_ENCODING,
                                        data=PACKED_LAYOUT.encode())
        self._packed = {name: foxglove.Channel(f"/hil/packed/{name}", schema=packed_schema,
                                               message_encoding=PACKED_ENCODING, context=self._ctx).base
                        for name in codecs}
        self._batch = {name: PackedBatch() for name in codecs}
        self._ev = self._channel("/hil/events", self._schema("hil.Event", EVENT_SCHEMA))
        self._dec: dict[tuple[str, int], tuple[object, str, int | None]] = {}
        for name, c in codecs.items():
            for m in c.db.messages:
                names, tmpl = _json_template(m)
                self._dec[(name, m.frame_id)] = (
                    self._channel(f"/dbc/{name}/{m.name}", self._schema(f"dbc.{m.name}", _signal_schema(m))),
                    tmpl, names.index("Cycle") if m.name == "SimTick" else None)  # SimTick: lockstep progress
        self._raw_head: dict[tuple, str] = {}  # the raw JSON up to the data, per kind of frame
        self._w.write_metadata("hil.run", metadata)
        now = time.time_ns()
        for fname, (media, data) in attachments.items():
            self._w.attach(log_time=now, create_time=now, name=fname, media_type=media, data=data)
        self._closed = False
        self.last_tick: int | None = None

    @staticmethod
    def _schema(name: str, schema: dict) -> foxglove.Schema:
        return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())

    def _channel(self, topic: str, schema: foxglove.Schema):
        # the SDK's native channel: log(bytes, log_time=...) without the Python wrapper's checks
        return foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._ctx).base

    def record(self, bus_name: str, msg: can.Message) -> None:
        self.record_frame(bus_name, *frame_of(msg))

    def record_frame(self, bus_name: str, t: int, frame_id: int, is_extended: bool, is_fd: bool, brs: bool,
                     data: bytes) -> None:
        """One frame received at `t` (ns): raw, packed and, when the DBC knows it and it passes
        its checks, decoded."""
        st = self.stats[bus_name]
        st.frames += 1
        batch = self._batch[bus_name]
        batch.add(t, frame_id, is_extended | is_fd << 1 | brs << 2, data)
        if batch.n >= PACKED_BATCH:
            self._flush_packed(bus_name)
        key = (bus_name, frame_id, is_extended, is_fd, len(data))
        head = self._raw_head.get(key)
        if head is None:
            head = self._raw_head[key] = '{"id":%d,"is_extended":%s,"is_fd":%s,"dlc":%d,"data":[' % (
                frame_id, "true" if is_extended else "false", "true" if is_fd else "false", len(data))
        self._raw[bus_name].log((head + ",".join([BYTE_TEXT[b] for b in data]) + "]}").encode(), log_time=t)
        try:
            lay = self.codecs[bus_name].check(frame_id, data)
        except DecodeError as exc:
            if "unknown frame id" in str(exc):
                st.unknown += 1
            else:
                st.corrupt += 1
            return
        values = lay.fast.values(data)
        chan, tmpl, tick_at = self._dec[(bus_name, frame_id)]
        chan.log((tmpl % values).encode(), log_time=t)
        if tick_at is not None:
            self.last_tick = int(values[tick_at])

    def _flush_packed(self, bus_name: str) -> None:
        if self._batch[bus_name].n:
            t_last, payload = self._batch[bus_name].take()
            self._packed[bus_name].log(payload, log_time=t_last)

    def on_message_received(self, msg: can.Message) -> None:  # can.Listener
        self.record(msg.channel if msg.channel in self.stats else next(iter(self.stats)), msg)

    def event(self, event: str, **fields) -> None:
        if not self._closed:
            self._ev.log(json.dumps({"event": event, **fields}).encode(), log_time=time.time_ns())

    def stop(self) -> None:  # can.Listener; finalizes the file, safe to call twice
        if self._closed:
            return
        self._closed = True
        for name in self._batch:
            self._flush_packed(name)
        self._w.write_metadata("hil.stats", {name: json.dumps(vars(st)) for name, st in self.stats.items()})
        self._w.close()


def run_metadata(spec: BenchSpec, extra: dict | None = None) -> dict[str, str]:
    import cantools
    import mcap
    import pinocchio

    cfg = spec.cfg
    meta = {
        "hil_version": __version__,
        "versions": json.dumps({"hil": __version__, "python": platform.python_version(),
                                "python-can": can.__version__, "cantools": cantools.__version__,
                                "pinocchio": pinocchio.__version__, "mcap": mcap.__version__}),
        "mode": "lockstep" if spec.lockstep else "realtime",
        "period_s": repr(cfg.period_s),
        "cycles": str(cfg.cycles),
        "seed": str(cfg.seed),
        "scenario": cfg.name,
        "config_hash": cfg.digest(),
        "dob": str(spec.dob).lower(),
        "joints": json.dumps([j.name for j in cfg.joints]),
        "control_space": cfg.control.space,
        "buses": json.dumps({n: {"backend": b.backend, "channel": b.channel, "fd": b.fd,
                                 "bitrate": b.bitrate, "data_bitrate": b.data_bitrate}
                             for n, b in spec.buses.items()}),
        "limits": json.dumps([lim.model_dump() for lim in cfg.limits]),
    }
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return meta


def run_attachments(spec: BenchSpec) -> dict[str, tuple[str, bytes]]:
    import yaml

    cfg = spec.cfg
    return {
        "control.dbc": ("text/x-dbc", dbc_text(spec.control.db).encode()),
        "drive.dbc": ("text/x-dbc", dbc_text(spec.drive.db).encode()),
        "config.yaml": ("application/yaml", yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False).encode()),
        "robot.urdf": ("application/xml", config_mod.urdf_path(cfg).read_bytes()),
    }


BATCH_S = 0.002
POLL_MAX = 512  # frames per bus and poll: a starved recorder still beats within the timeout
RCVBUF = 64 * 1024 * 1024  # per bus: about 14 s of the control bus (832 B a frame queued) if starved
DRAIN_S = 1.0  # after stop, until the buses are quiet and at most this long (real drives never are)
BACKLOG_S = 3.0  # or this long while a backlog from the run is still being worked through
COUNT_S = 0.2  # then at most this long counting the frames left unrecorded


def queued_frames(bus: can.BusABC, limit: int) -> list[tuple[int, int, bool, bool, bool, bytes]]:
    """Up to `limit` frames already queued, as `LoopbackUdpBus.recv_frames` gives them: in bulk
    where the backend can (hil_udp), else one can.Message at a time."""
    bulk = getattr(bus, "recv_frames", None)
    if bulk is not None:
        return bulk(limit)
    out = []
    while len(out) < limit:
        msg = bus.recv(timeout=0.0)
        if msg is None:
            break
        out.append(frame_of(msg))
    return out


class RecorderNode(Node):
    """The recorder process. Reads both buses (and events on stdin) until stopped, then
    drains what the kernel still holds and finalizes the file."""

    name = "recorder"

    def __init__(self, spec: BenchSpec, path: Path, events_in: IO[str] | None = None, **kw):
        super().__init__(**kw)
        self.spec, self.path = spec, path
        self.events_in = events_in
        self._events_buf = b""
        self.rec: MCAPRecorder | None = None

    def configure(self) -> None:
        # Off the control loop's CPU: the recorder runs only when a core would idle
        # (SCHED_IDLE; nice 19 where that is refused). It is off the critical path, the
        # kernel buffers (RCVBUF a bus) absorb its lag, lockstep backpressure bounds it, and a
        # kernel drop would still be counted (SO_RXQ_OVFL) and reported. With --rt the loop's
        # SCHED_FIFO nodes preempt it anyway, and SCHED_IDLE would let any other busy process
        # on the machine starve it: it stays a normal process then (see hil.rt).
        if not self.rt:
            try:
                os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            except (OSError, AttributeError):
                try:
                    os.nice(19)
                except OSError:
                    pass
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # a large queue: under --rt the loop's SCHED_FIFO nodes come first, and on a loaded
        # machine the recorder can fall seconds behind before it catches up
        self.bus = {name: self.spec.open(name, rcvbuf=RCVBUF) for name in ("control", "drive")}
        self._buses += list(self.bus.values())
        self.rec = MCAPRecorder(self.path, {"control": self.spec.control, "drive": self.spec.drive},
                                run_metadata(self.spec, self.spec.extra), run_attachments(self.spec))
        self.rec.event("start", node="recorder", message=str(self.path))
        self.status_counter = 0
        self._fds = {b.fileno(): (name, b) for name, b in self.bus.items()}

    def _poll(self, timeout: float) -> int:
        fds = list(self._fds)
        if self.events_in is not None:
            fds.append(self.events_in.fileno())
        ready, _, _ = select.select(fds, [], [], timeout)
        n = 0
        for fd in ready:
            if fd in self._fds:
                name, b = self._fds[fd]
                # bounded, so a recorder that falls behind still beats its heartbeat; what
                # it cannot take stays queued (and a kernel drop would be counted)
                frames = queued_frames(b, POLL_MAX)
                record = self.rec.record_frame
                for frame in frames:
                    record(name, *frame)
                n += len(frames)
            else:
                self._read_events()
        return n

    def _read_events(self) -> None:
        """Every event line the supervisor has written so far. Read from the raw pipe, not with
        readline(): a buffered reader would keep lines that select() then never reports, and
        at stop they would be lost."""
        chunk = os.read(self.events_in.fileno(), 65536)
        if not chunk:
            self.events_in = None
        *lines, self._events_buf = (self._events_buf + chunk).split(b"\n")
        for line in lines:
            try:
                ev = json.loads(line)
                self.rec.event(ev.pop("event", "event"), **ev)
            except (ValueError, AttributeError):
                pass

    def _progress(self) -> None:
        """NodeStatus with the last SimTick cycle recorded: lockstep backpressure for the emulator."""
        self.status_counter += 1
        tick = self.rec.last_tick if self.rec.last_tick is not None else 0
        msg = self.spec.control.node_status(NODE_RECORDER, 4, 1, tick, 0, 0, self.status_counter)
        self.bus["control"].send(msg)
        # a socket does not receive its own frames: record this one as sent, so the log holds
        # every frame on the bus (candump, beside the bench, sees it too)
        msg.timestamp = time.time()
        self.rec.record("control", msg)

    def run(self) -> None:
        t_beat = 0.0
        while not self.stop:
            # Poll on a timer, never block on the buses: a frame that wakes a sleeping reader
            # makes its sender pay for the wake-up (20-50 us on this VM, in the control loop).
            # Frames wait in the kernel meanwhile, with their kernel timestamps.
            if self._poll(0.0) < POLL_MAX:  # caught up: let the next batch gather
                time.sleep(BATCH_S)
            now = self.clock.now()
            if now - t_beat >= 0.01:  # NodeStatus every 10 ms, as the DBC's cycle time says
                t_beat = now
                self._progress()
                frames = {n: s.frames for n, s in self.rec.stats.items()}
                self.status.beat(state="recording", cycle=self.rec.last_tick or 0, frames=frames)
        # drain what the kernel still holds: until the buses are quiet, and at most DRAIN_S,
        # since real drives keep streaming after the bench stops; longer (BACKLOG_S) while
        # polls still come back full, a backlog of the run itself
        t0 = self.clock.now()
        quiet, backlog = 0, True
        while quiet < 3 and self.clock.now() < t0 + (BACKLOG_S if backlog else DRAIN_S):
            n = self._poll(0.02)
            quiet, backlog = (quiet + 1 if n == 0 else 0), n >= POLL_MAX
        # what a lagging recorder could not take in time is counted, never silently lost
        t_end = self.clock.now() + COUNT_S
        for name, b in self.bus.items():
            while self.clock.now() < t_end and (left := len(queued_frames(b, 256))):
                self.rec.stats[name].unrecorded_at_stop += left

    def deactivate(self) -> None:
        if self.rec is not None:
            for name, b in self.bus.items():
                self.rec.stats[name].kernel_dropped = int(getattr(b, "rx_dropped", 0))
            self.rec.event("stop", node="recorder")
            self.rec.stop()
            self.status.event("finalized", path=str(self.path),
                              frames={n: s.frames for n, s in self.rec.stats.items()},
                              corrupt={n: s.corrupt for n, s in self.rec.stats.items()})


def _stdin_or_none() -> IO[str] | None:
    return None if sys.stdin is None or sys.stdin.isatty() else sys.stdin
