"""Signals of every frame of a message, decoded vectorized over the DBC's layouts
(little-endian integer and IEEE float signals), and the slots of grouped messages."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hil.analysis.pairing import unwrap
from hil.errors import HilError
from hil.logfile import Frames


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

