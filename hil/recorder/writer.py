"""The recorder: every frame on every bus into one MCAP file (the layout is a public
contract, see DESIGN.md):

- `/can/<bus>`: one message per raw frame {id, is_extended, is_fd, dlc, data};
  log_time is the receive timestamp (the kernel's where the backend gives one);
- `/dbc/<bus>/<Message>`: the decoded signals of every frame the DBC knows, with units
  in the JSON schema, so Foxglove plots them directly; frames failing the E2E check, of
  a length their message refuses, or of an unknown id are recorded raw, counted, and not
  decoded;
- `/hil/events`: start, stop, faults and mode changes;
- metadata `hil.run` (versions, backends, mode, period, seed, config hash) and, at the
  end, `hil.stats` (frames per bus, corrupt frames, kernel drop counts);
- attachments: the resolved DBC files, the resolved config and the URDF.

`MCAPRecorder.record(bus, msg)` takes each frame from its runner (`hil.recorder.core`, fed by
the recorder process `hil.recorder.node` or the in-process engine's forked recorder). The
file is finalized on every stop path.
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import can
import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from hil import __version__
from hil import config as config_mod
from hil.logfile.model import RawFrame
from hil.logfile.names import (
    CONFIG_YAML,
    ERROR_FRAME_SCHEMA,
    EVENT_SCHEMA,
    EVENTS_TOPIC,
    LOCKSTEP,
    RAW_SCHEMA,
    REALTIME,
    ROBOT_URDF,
    RUN_METADATA,
    STATS_METADATA,
    bus_dbc,
    dbc_topic,
    errors_topic,
    packed_topic,
    raw_topic,
)
from hil.logfile.packed import PACKED_BATCH, PACKED_ENCODING, PACKED_LAYOUT, PackedBatch
from hil.protocol.codec import _Codec, crc_ok, dbc_text
from hil.protocol.frame import Frame, error_classes
from hil.runtime.spec import BenchSpec
from hil.transport.bus import stamp_ns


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


@dataclass
class BusStats:
    frames: int = 0
    corrupt: int = 0
    unknown: int = 0  # frames of an id the DBC does not know
    malformed: int = 0  # frames of a known id at a length its message refuses (`kind_of`)
    requests: int = 0  # RTR (or empty) requests for a drive's message: no payload to decode
    kernel_dropped: int = 0
    unrecorded_at_stop: int = 0  # still queued when the final drain ended (a lagging recorder)
    error_frames: int = 0  # the CAN controllers' error reports (socketcan's error frames): counted, logged apart

    def lost(self) -> int:
        """Frames on the bus that are not in the log."""
        return self.kernel_dropped + self.unrecorded_at_stop


def frame_of(msg: Frame) -> RawFrame:
    """A received Frame as `record_frame` takes it; one without a receive time is stamped now."""
    return (stamp_ns(msg.timestamp), msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
            bytes(msg.data))


class MCAPRecorder:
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
        raw_schema = self._schema(RAW_SCHEMA["title"], RAW_SCHEMA)
        self._raw = {name: self._channel(raw_topic(name), raw_schema) for name in codecs}
        packed_schema = foxglove.Schema(name="hil.PackedFrames", encoding=PACKED_ENCODING,
                                        data=PACKED_LAYOUT.encode())
        self._packed = {name: foxglove.Channel(packed_topic(name), schema=packed_schema,
                                               message_encoding=PACKED_ENCODING, context=self._ctx).base
                        for name in codecs}
        self._batch = {name: PackedBatch() for name in codecs}
        self._ev = self._channel(EVENTS_TOPIC, self._schema(EVENT_SCHEMA["title"], EVENT_SCHEMA))
        self._dec: dict[tuple[str, int], tuple[object, str, int | None]] = {}
        for name, c in codecs.items():
            for m in c.db.messages:
                names, tmpl = _json_template(m)
                self._dec[(name, m.frame_id)] = (
                    self._channel(dbc_topic(name, m.name), self._schema(f"dbc.{m.name}", _signal_schema(m))),
                    tmpl, names.index("Cycle") if m.name == "SimTick" else None)  # SimTick: lockstep progress
        self._routes: dict[tuple, tuple] = {}  # per kind of frame: its stats, batch, channels, raw JSON head
        self._errors: dict[str, object] = {}  # per bus with error frames, its channel (made at its first)
        self._w.write_metadata(RUN_METADATA, metadata)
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

    def record(self, bus_name: str, msg: Frame) -> None:
        self.record_frame(bus_name, *frame_of(msg))

    def record_frame(self, bus_name: str, t: int, frame_id: int, is_extended: bool, is_fd: bool, brs: bool,
                     data: bytes) -> None:
        """One frame received at `t` (ns): raw, packed and, when the DBC knows it and it passes
        its checks, decoded."""
        key = (bus_name, frame_id, is_extended, is_fd, brs, len(data))
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = self._route(*key)
        st, batch, (ts, payload), raw_log, head, lay, dec = route
        st.frames += 1
        ts.append(t)
        payload += data
        batch.n += 1
        if batch.n >= PACKED_BATCH:
            self._flush_packed(bus_name)
        raw_log((head + ",".join([BYTE_TEXT[b] for b in data]) + "]}").encode(), log_time=t)
        if dec is None:  # a kind of frame that never decodes: counted as its route says
            setattr(st, lay, getattr(st, lay) + 1)
            return
        if lay.crc_byte is not None and not crc_ok(lay, data):
            st.corrupt += 1
            return
        values = lay.fast.values(data)
        chan_log, tmpl, tick_at = dec
        chan_log((tmpl % values).encode(), log_time=t)
        if tick_at is not None:
            self.last_tick = int(values[tick_at])

    def record_error(self, bus_name: str, t: int, class_bits: int, data: bytes) -> None:
        """One error frame (a CAN controller's report, not traffic) received at `t` (ns), on
        `/hil/errors/<bus>`: its class bits, their names and its data. Its bus's transport
        counts it (`error_frames` in the stats)."""
        chan = self._errors.get(bus_name)
        if chan is None:
            chan = self._errors[bus_name] = self._channel(
                errors_topic(bus_name), self._schema(ERROR_FRAME_SCHEMA["title"], ERROR_FRAME_SCHEMA))
        chan.log(json.dumps({"can_id": class_bits, "classes": error_classes(class_bits),
                             "data": list(data)}).encode(), log_time=t)

    def _route(self, bus_name: str, frame_id: int, is_extended: bool, is_fd: bool, brs: bool, n: int) -> tuple:
        """Everything `record_frame` needs for one kind of frame, looked up once: its stats,
        packed block, raw channel and JSON head, and its layout and decoded channel; or, for
        a kind that never decodes (unknown id, wrong length, a request), the stat it counts in."""
        head = '{"id":%d,"is_extended":%s,"is_fd":%s,"dlc":%d,"data":[' % (
            frame_id, "true" if is_extended else "false", "true" if is_fd else "false", n)
        codec, batch = self.codecs[bus_name], self._batch[bus_name]
        block = batch.block(frame_id, is_extended | is_fd << 1 | brs << 2, n)
        common = (self.stats[bus_name], batch, block, self._raw[bus_name].log, head)
        kind = codec.kind_of(frame_id, n)
        if kind != "message":
            return (*common, {"unknown": "unknown", "request": "requests", "malformed": "malformed"}[kind], None)
        chan, tmpl, tick_at = self._dec[(bus_name, frame_id)]
        return (*common, codec.layout_for(frame_id, n), (chan.log, tmpl, tick_at))

    def _flush_packed(self, bus_name: str) -> None:
        if self._batch[bus_name].n:
            t_last, payload = self._batch[bus_name].take()
            self._packed[bus_name].log(payload, log_time=t_last)

    def event(self, event: str, *, at_ns: int | None = None, **fields) -> None:
        """One `/hil/events` message, logged at `at_ns` (the sender's clock, as the frames'
        times; the in-process engine's virtual time), else now."""
        if not self._closed:
            self._ev.log(json.dumps({"event": event, **fields}).encode(),
                         log_time=time.time_ns() if at_ns is None else at_ns)

    def stop(self) -> None:  # finalizes the file, safe to call twice
        if self._closed:
            return
        self._closed = True
        for name in self._batch:
            self._flush_packed(name)
        self._w.write_metadata(STATS_METADATA, {name: json.dumps(vars(st)) for name, st in self.stats.items()})
        self._w.close()


def open_log(spec: BenchSpec, path: Path, metadata: dict | None = None) -> MCAPRecorder:
    """A new log at `path` (its directory made), with the run's metadata and attachments."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return MCAPRecorder(path, spec.codecs, run_metadata(spec, metadata), run_attachments(spec))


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
        "mode": LOCKSTEP if spec.lockstep else REALTIME,
        "period_s": repr(cfg.period_s),
        "cycles": str(cfg.cycles),
        "seed": str(cfg.seed),
        "scenario": cfg.name,
        "config_hash": cfg.digest(),
        "dob": str(spec.dob).lower(),
        "law": cfg.control.law,
        "reference": "TorqueRef" if cfg.control.law in config_mod.TORQUE_LAWS else "AccRef",  # names.reference_message
        "joints": json.dumps([j.name for j in cfg.joints]),
        "control_space": cfg.control.space,
        "buses": json.dumps({n: {"backend": b.backend, "channel": b.channel, "fd": b.fd,
                                 "bitrate": b.bitrate, "data_bitrate": b.data_bitrate}
                             for n, b in spec.buses.items()}),
        "limits": json.dumps([lim.model_dump() for lim in cfg.limits]),
    }
    if spec.data_id is not None:  # the E2E data ID every control CRC covers (not in the frames)
        meta["data_id"] = f"0x{spec.data_id:04X}"
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return meta


def run_attachments(spec: BenchSpec) -> dict[str, tuple[str, bytes]]:
    import yaml

    cfg = spec.cfg
    return {
        **{bus_dbc(bus): ("text/x-dbc", dbc_text(c.db).encode()) for bus, c in spec.codecs.items()},
        CONFIG_YAML: ("application/yaml", yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False).encode()),
        ROBOT_URDF: ("application/xml", config_mod.urdf_path(cfg).read_bytes()),
    }
