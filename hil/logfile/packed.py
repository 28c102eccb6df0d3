"""The columnar `/hil/packed/<bus>` channel: its layout, the writer's batches (`PackedBatch`)
and the reader's decoding into per-id numpy arrays (`frames_from_packed`)."""

from __future__ import annotations

import struct
from array import array

import numpy as np

from hil.errors import HilError
from hil.logfile.model import Frames

PACKED_MAGIC = b"HPK2"
PACKED_ENCODING = "hil-packed-v2"
PACKED_LAYOUT = (
    "hil-packed-v2, all little-endian: magic 'HPK2', u32 number of blocks, then per block (one "
    "frame id): u32 id, u8 flags (bit0 extended, bit1 FD, bit2 BRS), u8 payload length L, "
    "u32 count n, int64 log_time_ns[n], u8 payload[n * L]. Within a block frames are in "
    "receive order. The same frames as /can/<bus>, batched by id so analysis maps them "
    "straight into numpy arrays instead of parsing JSON per frame.")
PACKED_BATCH = 65536  # large: a batch fills (most of) a chunk, so analysis opens few chunks


class PackedBatch:
    """A bus's frames gathered, per frame id, for the columnar `/hil/packed/<bus>` channel.
    A writer appends to the block of a frame's kind (`block`, looked up once per kind) and
    counts the frame in `n`; `take` empties the blocks in place, so a block stays valid."""

    def __init__(self):
        self.blocks: dict[tuple[int, int, int], tuple[array, bytearray]] = {}
        self.n = 0

    def block(self, frame_id: int, flags: int, length: int) -> tuple[array, bytearray]:
        """(log times, payloads) of one kind of frame: append a frame's time and its bytes."""
        key = (frame_id, flags, length)
        if key not in self.blocks:
            self.blocks[key] = (array("q"), bytearray())
        return self.blocks[key]

    def add(self, t: int, frame_id: int, flags: int, data: bytes) -> None:
        ts, payload = self.block(frame_id, flags, len(data))
        ts.append(t)
        payload += data
        self.n += 1

    def take(self) -> tuple[int, bytes]:
        """(the last frame's log time, the message payload); the blocks are emptied."""
        full = [(key, blk) for key, blk in self.blocks.items() if blk[0]]
        parts = [PACKED_MAGIC, struct.pack("<I", len(full))]
        t_last = 0
        for (fid, flags, length), (ts, payload) in full:
            parts += [struct.pack("<IBBI", fid, flags, length, len(ts)), ts.tobytes(), bytes(payload)]
            t_last = max(t_last, ts[-1])
            del ts[:]
            del payload[:]
        self.n = 0
        return t_last, b"".join(parts)


def frames_from_packed(messages: list[tuple[str, memoryview]]) -> dict[str, dict[int, Frames]]:
    """The `hil-packed-v2` messages of all buses, (bus, payload) in log order, into per-id arrays:
    each allocated once, at its full size, and filled message by message, the payloads (views
    into the decompressed chunks) let go as they are copied. Empties `messages`."""
    out, blocks, sizes = _packed_blocks(messages)
    widths: dict[tuple[str, int], set[int]] = {}
    for mine in blocks:
        for k, _t, data in mine:
            widths.setdefault(k, set()).add(data.shape[1])
    ts = {k: np.empty(n, np.int64) for k, (n, _w, _f) in sizes.items()}
    # zeros: a block narrower than its id's widest is padded with zero bytes
    datas = {k: np.zeros((n, w), np.uint8) for k, (n, w, _f) in sizes.items()}
    filled = dict.fromkeys(sizes, 0)
    # ids whose blocks differ in payload length keep each frame's length
    varying = {k for k, w in widths.items() if len(w) > 1}
    lengths = {k: np.empty(sizes[k][0], np.uint8) for k in varying}
    for i in range(len(blocks)):
        for k, t, data in blocks[i]:
            a = filled[k]
            ts[k][a:a + len(t)] = t
            datas[k][a:a + len(t), :data.shape[1]] = data
            if k in varying:
                lengths[k][a:a + len(t)] = data.shape[1]
            filled[k] = a + len(t)
        blocks[i] = None  # its views go: a chunk is freed once all its messages are copied
    for (bus, fid), (_n, _w, f) in sizes.items():
        t, data, n = ts.pop((bus, fid)), datas.pop((bus, fid)), lengths.pop((bus, fid), None)
        if len(t) > 1 and np.any(t[1:] < t[:-1]):  # batches of one id are in order; be safe anyway
            order = np.argsort(t, kind="stable")
            t, data, n = t[order], data[order], (n[order] if n is not None else None)
        out[bus][fid] = Frames(t, data, bool(f & 2), bool(f & 1), n)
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
        if buf[:4] != PACKED_MAGIC:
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

