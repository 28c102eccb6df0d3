"""A loaded log as the figures read it: its DBCs (from the attachments), run metadata, and
each message's frames and signals, without the frames that fail their E2E CRC. One view is
shared by `hil inspect` and `hil plot`, so both see the same frames, paired the same way."""

from __future__ import annotations

import json
from functools import cached_property

import numpy as np

from hil.analysis.decode import Signals, decode_all, group_slot, slot_signals
from hil.analysis.integrity import crc_ok
from hil.analysis.pairing import CycleClock
from hil.logfile.names import bus_kind, on_wire_model
from hil.logfile import SIM_BUS, Frames, bus_dbc, log_buses, Log, data_id_of, is_lockstep, is_realtime, reference_message


class LogView:
    def __init__(self, log: Log):
        import cantools

        self.log = log
        self.dbs: dict = {}
        self.why_no_db: dict[str, str] = {}  # bus -> why its DBC is not there
        for bus in log_buses(log.meta):
            att = bus_dbc(bus)
            raw = log.attachments.get(att)
            if raw is None:
                self.why_no_db[bus] = f"no {att} attachment"
                continue
            try:
                self.dbs[bus] = cantools.database.load_string(raw.decode(), database_format="dbc")
            except Exception as exc:  # noqa: BLE001 - a corrupt attachment degrades like a missing one
                self.why_no_db[bus] = f"the {att} attachment does not parse ({exc.__class__.__name__})"
        self._good: dict[int, np.ndarray] = {}
        self._cache: dict[tuple[str, str], tuple[Frames, Signals] | None] = {}
        self._clock: CycleClock | None = None

    # run metadata
    @property
    def meta(self) -> dict[str, str]:
        return self.log.meta

    @cached_property
    def data_id(self) -> int | None:
        """The run's E2E data ID (every control CRC covers it); None for logs without one."""
        return data_id_of(self.log.meta)

    @property
    def realtime(self) -> bool:
        return is_realtime(self.log.meta)

    @property
    def lockstep(self) -> bool:
        return is_lockstep(self.log.meta)

    @property
    def wire_model(self) -> bool:
        """The frames were timed by the in-process engine's wire model (`on_wire_model`)."""
        return on_wire_model(self.log.meta)

    @property
    def reference(self) -> str:
        """AccRef or TorqueRef: what the controller sends each joint each cycle."""
        return reference_message(self.log.meta)

    @property
    def period(self) -> float:
        return float(self.log.meta.get("period_s", "0.001"))

    @property
    def joints(self) -> list[str]:
        return json.loads(self.log.meta.get("joints", "[]"))

    @property
    def bus_cfg(self) -> dict:
        return json.loads(self.log.meta.get("buses", "{}"))

    # frames
    def where(self, bus: str, name: str) -> str:
        """The bus that carries message `name` of `bus`: "control" names the control side, so on a
        split plan it is the control bus whose DBC has the message (on one control bus, itself)."""
        if bus != "control" or len(self.control_buses) < 2:
            return bus
        return next((b for b in self.control_buses if self.message(b, name) is not None), bus)

    def message(self, bus: str, name: str):
        db = self.dbs.get(bus)
        try:
            return db.get_message_by_name(name) if db is not None else None
        except KeyError:
            return None

    @cached_property
    def codecs(self) -> dict:
        """Each bus's codec, built from its attached DBC: the one rule (`kind_of`) of which frames
        are its messages, as the recorder and the nodes apply it."""
        from hil.protocol.codec import ControlCodec, DriveCodec

        out = {}
        for bus, db in self.dbs.items():
            try:
                out[bus] = (ControlCodec if bus in self.e2e_buses else DriveCodec)(db)
            except Exception:  # noqa: BLE001 - a DBC the codec cannot compile: frames taken as they are
                pass
        return out

    @cached_property
    def kinds(self) -> dict[str, dict[int, dict[str, Frames]]]:
        """Every bus's frames per id, sorted by what they are (`_Codec.kind_of`: "message",
        "request", "malformed", "unknown"), whatever lengths the bus carried. A bus without a
        codec has only "message" (nothing to check its lengths against)."""
        out: dict[str, dict[int, dict[str, Frames]]] = {}
        for bus, by_id in self.log.buses.items():
            codec = self.codecs.get(bus)
            out[bus] = {}
            for fid, fr in by_id.items():
                parts: dict[str, list[Frames]] = {}
                for n, part in fr.by_length().items():
                    parts.setdefault(codec.kind_of(fid, n) if codec else "message", []).append(part)
                out[bus][fid] = {kind: merge_frames(ps) for kind, ps in parts.items()}
        return out

    def frames(self, bus: str, frame_id: int) -> Frames | None:
        """The frames of `frame_id` that are its DBC message (`kinds`): malformed ones and requests
        are left out, so nothing reads them as the message."""
        return self.kinds.get(bus, {}).get(frame_id, {}).get("message")

    def message_name(self, bus: str, frame_id: int) -> str:
        lay = self.codecs[bus].lookup(frame_id) if bus in self.codecs else None
        return lay.msg.name if lay is not None else f"0x{frame_id:X}"

    @cached_property
    def odd_frames(self) -> dict[str, dict]:
        """Per bus, the frames that are not their message: `malformed` per message (a known id at
        a length its message refuses), and the frames and distinct ids the DBC does not know."""
        out = {}
        for bus, by_id in self.kinds.items():
            mal = {self.message_name(bus, fid): len(k["malformed"].t) for fid, k in by_id.items() if "malformed" in k}
            unknown = [len(k["unknown"].t) for k in by_id.values() if "unknown" in k]
            out[bus] = {"malformed": mal, "unknown_id_frames": sum(unknown), "unknown_ids": len(unknown)}
        return out

    def crc_mask(self, m, bus: str = "control") -> np.ndarray:
        """Which frames of message `m` of an E2E bus (control, sim) pass their CRC (all, for a
        message without one)."""
        if (bus, m.frame_id) not in self._good:
            fr = self.frames(bus, m.frame_id)
            crc = next((s for s in m.signals if s.name == "CRC"), None)
            self._good[bus, m.frame_id] = (crc_ok(fr, m.frame_id, crc.start // 8, self.data_id) if crc is not None
                                           else np.ones(len(fr.t), bool))
        return self._good[bus, m.frame_id]

    def decoded(self, bus: str, name: str) -> tuple[Frames, Signals] | None:
        """`name`'s frames and signals; frames that fail their E2E CRC are left out, so a corrupt
        frame never reaches timing, deviation, the DOB figures or a plot. Kept per message:
        signals are decoded when first read, so only those the figures use are held. In realtime
        logs the counters are unwrapped with the frame times (gaps beyond 8 bits)."""
        if (bus, name) not in self._cache:
            self._cache[bus, name] = self._good_frames(self.where(bus, name), name)
        return self._cache[bus, name]

    def _good_frames(self, bus: str, name: str) -> tuple[Frames, Signals] | None:
        m = self.message(bus, name)
        fr = self.frames(bus, m.frame_id) if m is not None else None
        if fr is None or not len(fr.t):
            return None
        if bus in self.e2e_buses:
            ok = self.crc_mask(m, bus)
            if not ok.all():
                fr = Frames(fr.t[ok], fr.data[ok], fr.is_fd, fr.is_ext)
            if not len(fr.t):
                return None
        return fr, decode_all(fr, m, int(m.cycle_time * 1e6) if self.realtime and m.cycle_time else None)

    def grouped(self, base: str, j: int, first: str) -> tuple[Frames, Signals] | None:
        """Joint j's signals of a grouped frame, slot suffixes removed (see `group_slot`)."""
        bus = next((b for b in self.e2e_buses if f"{base}_G0" in {m.name for m in self.dbs[b].messages}), "control")
        where = group_slot(self.dbs.get(bus), base, j, first)
        d = self.decoded(bus, where[0]) if where else None
        return (d[0], slot_signals(d[1], where[1])) if d else None

    def sample_t(self) -> np.ndarray:
        """The sample instant of every cycle (ns): the first axis's encoder estimates on the drive
        bus (the emulator sends one per axis per cycle, as a drive does; this works without the
        emulator). Empty without them."""
        encs = sorted((m.frame_id, bus) for bus in self.drive_buses for m in self.dbs[bus].messages
                      if m.name.endswith("Get_Encoder_Estimates"))
        enc = self.frames(encs[0][1], encs[0][0]) if encs else None
        return enc.t if enc is not None else np.array([], dtype=np.int64)

    @property
    def control_buses(self) -> list[str]:
        """The control buses whose DBC the log has: control, control1, ..."""
        return [b for b in self.dbs if bus_kind(b) == "control"]

    @property
    def e2e_buses(self) -> list[str]:
        """The buses of the bench's own E2E-protected frames (counter and CRC): the control buses
        and the sim channel."""
        return [*self.control_buses, *([SIM_BUS] if SIM_BUS in self.dbs else [])]

    @property
    def drive_buses(self) -> list[str]:
        """The drive buses whose DBC the log has: every bus but the control buses and the sim channel."""
        return [b for b in self.dbs if b not in self.e2e_buses]

    def drive_bus_of(self, node: int) -> str:
        """The drive bus axis `node` is on (whose DBC has its frames); "drive" if none has."""
        name = f"Axis{node}_Heartbeat"
        return next((b for b in self.drive_buses if any(m.name == name for m in self.dbs[b].messages)), "drive")

    @property
    def clock(self) -> CycleClock:
        if self._clock is None:
            t_all = [fr.t for b in self.log.buses.values() for fr in b.values()]
            t_min = min((int(t.min()) for t in t_all if len(t)), default=0)
            t_max = max((int(t.max()) for t in t_all if len(t)), default=0)
            self._clock = CycleClock(self.sample_t(), self.period, t_min, t_max)
        return self._clock


def merge_frames(parts: list[Frames]) -> Frames:
    """Frames of one id in several parts (lengths), as one, in receive order: zero-padded to the
    widest, each frame's length kept where they differ."""
    if len(parts) == 1:
        return parts[0]
    width = max(p.data.shape[1] for p in parts)
    t = np.concatenate([p.t for p in parts])
    data = np.zeros((len(t), width), np.uint8)
    a = 0
    for p in parts:
        data[a:a + len(p.t), :p.data.shape[1]] = p.data
        a += len(p.t)
    length = np.concatenate([np.full(len(p.t), p.data.shape[1], np.uint8) for p in parts])
    order = np.argsort(t, kind="stable")
    return Frames(t[order], data[order], parts[0].is_fd, parts[0].is_ext, length[order])
