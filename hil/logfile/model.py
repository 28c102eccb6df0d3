"""What a bench log holds, once read: frames per bus and id, metadata, attachments, events,
and what of the file could not be read."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.logfile.names import DBC_PREFIX

# One raw frame as the recorder writes it and the reader gives it back, a plain tuple (the
# recorder's hot path): (receive time ns, arbitration id, extended, FD, BRS, payload bytes)
RawFrame = tuple[int, int, bool, bool, bool, bytes]


@dataclass
class Frames:
    """All frames of one ID on one bus, in log order."""

    t: np.ndarray  # ns
    data: np.ndarray  # (n, length) uint8
    is_fd: bool
    is_ext: bool
    length: np.ndarray | None = None  # each frame's payload length, where they differ (else the width)

    def by_length(self) -> dict[int, Frames]:
        """These frames split by payload length, each part as wide as its frames' payload: a
        part is what one kind of frame (id, length) put on the wire."""
        if self.length is None:
            return {self.data.shape[1]: self}
        return {int(n): Frames(self.t[m], self.data[m, :n], self.is_fd, self.is_ext)
                for n in np.unique(self.length) for m in [self.length == n]}

@dataclass
class DamagedChunk:
    """A chunk of the file that fails its CRC or does not decompress: its messages are lost."""

    offset: int  # of the chunk record in the file
    start_ns: int  # log time of its first and last message (from the chunk's own header or index)
    end_ns: int
    channels: list[str]  # the topics it held, where the file says (its message indexes)
    reason: str

@dataclass
class Log:
    path: Path
    meta: dict[str, str]
    stats: dict[str, dict]
    attachments: dict[str, bytes]
    events: list[dict]
    buses: dict[str, dict[int, Frames]] = field(default_factory=dict)
    truncated: str = ""
    damaged: list[DamagedChunk] = field(default_factory=list)
    t0_ns: int = 0  # log time of the first message of the file (0 when unknown)
    unparsed: dict[str, int] = field(default_factory=dict)  # per topic, messages that do not parse: skipped
    # per bus, its error frames from /hil/errors/<bus>: (receive time ns, class bits, data)
    error_frames: dict[str, list[tuple[int, int, bytes]]] = field(default_factory=dict)

    def damage_report(self) -> dict | None:
        """The `integrity` section of the report, or None for an intact log (whose report then
        has no such key: intact logs report exactly what they always did)."""
        if not self.damaged and not self.truncated and not self.unparsed:
            return None
        t0 = self.t0_ns
        return {"truncated": bool(self.truncated), "unparsed_messages": dict(self.unparsed),
                "damaged_chunks": [{"offset": d.offset, "start_s": (d.start_ns - t0) / 1e9 if d.start_ns else None,
                                    "end_s": (d.end_ns - t0) / 1e9 if d.end_ns else None,
                                    "channels": d.channels, "reason": d.reason} for d in self.damaged]}


def channels_text(channels: list[str]) -> str:
    """A damaged chunk's channels in a few words: the /dbc/<bus>/<Message> topics counted per bus."""
    dbc: dict[str, int] = {}
    rest = []
    for c in channels:
        parts = c.split("/")
        if c.startswith(DBC_PREFIX) and len(parts) > 3:
            dbc[parts[2]] = dbc.get(parts[2], 0) + 1
        else:
            rest.append(c)
    rest += [f"{DBC_PREFIX}{bus}/* ({n} messages)" for bus, n in dbc.items()]
    return ", ".join(rest) or "channels unknown"
