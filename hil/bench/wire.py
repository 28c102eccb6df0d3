"""A CAN bus in virtual time: pure, sans-I/O (no clock, socket or file; time is an argument).

What it models, per bus (`Wire`): frames handed in with the virtual time they were queued go out
one at a time, serialized at the bus's bit rate, and arbitrated as CAN controllers do:
non-preemptive fixed priority, the smallest arbitration field winning
(`hil.analysis.rta.arbitration_bits`: 11-bit frames win over 29-bit frames of the same base ID);
a frame on the wire finishes. Whenever the wire falls idle, or an idle wire sees a frame queued,
a start of frame (SOF) begins, and every frame queued strictly less than one nominal bit time
after it competes (`t_q < SOF + tau_bit`: the convention of the RTA's `ceil((w + J + tau_bit) /
T)`, which counts the releases before `w + tau_bit`). Frames of one arbitration ID go first in,
first out. A frame's time on the wire is the RTA's worst-case-stuffed transmission time
(`hil.analysis.rta.transmission_time`; FD frames with bit-rate switch send their data phase at
the data bit rate), so the RTA's response-time bound is an upper bound on what this model gives.
That time already holds the 3-bit intermission (`worst_case_bits`' 13 closing bits: CRC
delimiter, ACK slot, ACK delimiter, 7 EOF, 3 intermission), so a frame's end time here is the end
of its intermission: the first instant the next SOF may begin, and 3 bit times after the last EOF
bit a receiver sees.

What it does not model: error frames, retransmission, overload frames and bus-off (every frame
goes through once, first time); the bit-level arbitration of simultaneous SOFs beyond the
priority order (resynchronization, oscillator tolerance, a frame queued in the same bit cell);
the frame's real bit pattern (worst-case stuffing throughout, never the actual stuff bits); a
node controller's own transmit buffers (every queued frame is offered at once, as if each node had
a priority-ordered queue: no priority inversion; the in-process engine bounds each sender's queue
before a frame reaches the wire, `buses.<bus>.txqueuelen`).

Time: kept in integer ticks of 1 / lcm(1e9, bit rates) s (1 ns at the usual rates, finer
where a bit time is no whole number of ns), exact, so ties and order are deterministic; callers'
floats are taken to the nearest ns, ints and Fractions to the nearest tick (exactly, for any time
on the ns grid). Returned times are Fractions (they mix with floats; `float(t)` for a float);
handing one back, or a float of one on the ns grid, is exact.

The model decides lazily: the winner of an arbitration is final only once `deliver` has passed
its end; a frame queued later (never before the last `until` delivered) may still take the
arbitration of a frame on the wire that started less than one bit time before it.

Statistics (`Wire.stats`, per (arbitration ID, extended)): count, max and mean of end time minus
queue time; `Wire.busy`: the time the wire was busy up to the last `until`, so the utilisation
over a window [t0, t1] is (busy after deliver(t1) - busy after deliver(t0)) / (t1 - t0).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from fractions import Fraction

# rta is pure (it imports only hil.protocol.counters) and the one home of frame lengths and priority
from hil.analysis.rta import arbitration_bits, transmission_time

NS = 10 ** 9


def payload(frame) -> int:
    """Data bytes on the wire: none for a remote frame, else len(data) (the DLC where no data)."""
    if getattr(frame, "is_remote_frame", False):
        return 0
    data = getattr(frame, "data", None)
    return len(data) if data else int(getattr(frame, "dlc", 0) or 0)


@dataclass
class IdStats:
    """One arbitration ID's frames through the wire: latency = end of frame - queue time, kept in
    the wire's ticks (1 / scale s); `max`, `total`, `mean` in seconds."""

    scale: int
    count: int = 0
    max_ticks: int = 0
    total_ticks: int = 0

    @property
    def max(self) -> Fraction:
        return Fraction(self.max_ticks, self.scale)

    @property
    def total(self) -> Fraction:
        return Fraction(self.total_ticks, self.scale)

    @property
    def mean(self) -> Fraction | None:
        return Fraction(self.total_ticks, self.scale * self.count) if self.count else None


class Wire:
    """One bus (module docstring)."""

    def __init__(self, bitrate: int, data_bitrate: int | None = None):
        self.bitrate, self.data_bitrate = int(bitrate), (int(data_bitrate) if data_bitrate else None)
        # integer time: a tick of 1 / scale s, 1 ns or finer, in which every bit time is whole
        self.scale = math.lcm(NS, self.bitrate, self.data_bitrate or self.bitrate)
        self.tau = self.scale // self.bitrate  # the nominal bit time, in ticks
        # queued frames as (key, t_queued, seq, C, frame), times in ticks: `_ready` (a heap on key,
        # t, seq) holds those queued by `_free`, which compete at the next SOF whatever comes;
        # `_later` (a heap of (t, seq, item)) the others, whose part in the next arbitration
        # depends on when it starts
        self._ready: list[tuple] = []
        self._later: list[tuple] = []
        self._seq = 0
        self._free: int | None = None  # end of the last delivered frame (None: never used)
        self._horizon: int | None = None  # the latest `until` delivered: no frame queued before it
        self._busy = 0  # total C of the delivered frames
        self.stats: dict[tuple[int, bool], IdStats] = {}
        self._keys: dict = {}  # caches: arbitration key and C by frame kind
        self._C: dict = {}

    def ticks(self, t) -> int:
        """A time in seconds in ticks: a float to the nearest ns, an int or a Fraction to the
        nearest tick (exact for any time on the ns grid or on this wire's bit grid)."""
        if isinstance(t, float):
            return round(t * NS) * (self.scale // NS)
        return round(Fraction(t) * self.scale)

    def seconds(self, ticks: int) -> Fraction:
        return Fraction(ticks, self.scale)

    @property
    def horizon(self) -> Fraction | None:
        """The latest `until` delivered (s): frames may be queued from then on."""
        return None if self._horizon is None else self.seconds(self._horizon)

    @property
    def pending(self) -> int:
        """Frames queued and not yet delivered (the backlog)."""
        return len(self._ready) + len(self._later)

    def queue(self, t, frame) -> None:
        """`frame` queued for sending at virtual time `t` (not before the last `until` delivered)."""
        t = self.ticks(t)
        if self._horizon is not None and t < self._horizon:
            raise ValueError(f"frame queued at {t / self.scale} s, "
                             f"before the wire's time {self._horizon / self.scale} s")
        ext, remote = bool(frame.is_extended_id), bool(getattr(frame, "is_remote_frame", False))
        fd, brs = bool(getattr(frame, "is_fd", False)), bool(getattr(frame, "bitrate_switch", False))
        n = payload(frame)
        kk = (frame.arbitration_id, ext, remote)
        if (key := self._keys.get(kk)) is None:
            key = self._keys[kk] = arbitration_bits(*kk)
        if (C := self._C.get(ck := (n, ext, fd, brs))) is None:
            c = transmission_time(n, ext, fd, brs, self.bitrate, self.data_bitrate) * self.scale
            assert c.denominator == 1  # every bit time is a whole number of ticks
            C = self._C[ck] = int(c)
        self._seq += 1
        item = (key, t, self._seq, C, frame)
        if self._free is not None and t <= self._free:
            heapq.heappush(self._ready, item)
        else:
            heapq.heappush(self._later, (t, self._seq, item))

    def _sof(self) -> int | None:
        """The next start of frame: the end of the last frame if something waits by then, else
        the next queue time."""
        later, free = self._later, self._free
        while later and free is not None and later[0][0] <= free:
            heapq.heappush(self._ready, heapq.heappop(later)[2])  # waited for the wire: competes
        if self._ready:
            return free
        return later[0][0] if later else None

    def _within(self, cut: int):
        """The `_later` items queued before `cut` (a walk of the heap, pruned where t >= cut)."""
        later, stack = self._later, [0]
        while stack:
            i = stack.pop()
            if i < len(later) and later[i][0] < cut:
                yield later[i][2]
                stack += (2 * i + 1, 2 * i + 2)

    def _next(self) -> tuple[int, tuple] | None:
        """(SOF, winner) of the next arbitration as things stand, without committing to it."""
        sof = self._sof()
        if sof is None:
            return None
        cut = sof + self.tau
        if self._later and self._later[0][0] < cut:  # queued within a bit of the SOF: they compete
            return sof, min([*self._ready[:1], *self._within(cut)])
        return sof, self._ready[0]

    def next_delivery(self) -> Fraction | None:
        """Virtual time of the next end of frame (with its intermission), or None: nothing queued."""
        nxt = self._next()
        return None if nxt is None else self.seconds(nxt[0] + nxt[1][3])

    def deliver(self, until) -> list[tuple[Fraction, object]]:
        """Every frame whose end of frame is <= `until`, in wire order, as (end time, frame)."""
        until = self.ticks(until)
        self._horizon = until if self._horizon is None else max(self._horizon, until)
        out, ready, later, stats = [], self._ready, self._later, self.stats
        while (nxt := self._next()) is not None and nxt[0] + nxt[1][3] <= until:
            cut = nxt[0] + self.tau
            while later and later[0][0] < cut:  # they all lost to the winner, or it is one of them
                heapq.heappush(ready, heapq.heappop(later)[2])
            _, t, _, C, frame = heapq.heappop(ready)  # the same winner as `_next`'s
            end = self._free = nxt[0] + C
            self._busy += C
            if (s := stats.get(sk := (frame.arbitration_id, bool(frame.is_extended_id)))) is None:
                s = stats[sk] = IdStats(self.scale)
            s.count += 1
            s.total_ticks += end - t
            s.max_ticks = max(s.max_ticks, end - t)
            out.append((self.seconds(end), frame))
        return out

    @property
    def busy(self) -> Fraction:
        """Time the wire was busy up to `horizon` (s): the delivered frames and the part before the
        horizon of the one on the wire then (its SOF is settled: nothing is queued before it)."""
        nxt = self._next() if self._horizon is not None else None
        return self.seconds(self._busy + (max(0, self._horizon - nxt[0]) if nxt else 0))


class WireSet(dict):
    """Bus name -> `Wire`, stepped together (as an engine steps its buses)."""

    @classmethod
    def of(cls, rates: dict[str, tuple[int, int | None]]) -> WireSet:
        """From {bus: (bitrate, data_bitrate)}."""
        return cls({bus: Wire(br, dr) for bus, (br, dr) in rates.items()})

    def queue(self, t, bus: str, frame) -> None:
        self[bus].queue(t, frame)

    def next_delivery(self) -> Fraction | None:
        return min((t for w in self.values() if (t := w.next_delivery()) is not None), default=None)

    def deliver(self, until) -> list[tuple[Fraction, str, object]]:
        """Every bus's frames ending by `until`, as (end, bus, frame), by end time (ties: bus order)."""
        out = [(end, bus, f) for bus, w in self.items() for end, f in w.deliver(until)]
        return sorted(out, key=lambda x: x[0])
