"""Frames of one cycle, matched by their E2E counters (never by position, so a lost, late or
duplicated frame never shifts the pairing), and the cycle clock: the sample instants that
number the cycles and cut the run into bus-load windows. Shared by `hil inspect`, `hil plot`
and benchmarks/realtime.py."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WINDOW_S = 0.010  # bus-load window, as CANoe's and canbusload's peak load


def paired(*counters: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Cycles present in every stream (unwrapped 8-bit counters) and each stream's indices of them;
    of a cycle seen twice (a duplicated frame) the first frame is used."""
    return paired_cycles(*(unwrap(c) for c in counters))


def paired_cycles(*cycles: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """`paired` of already unwrapped counters."""
    firsts = [first_of_each(k) for k in cycles]
    common = firsts[0][0]
    for uk, _ in firsts[1:]:
        if _is_range(common) and _is_range(uk):
            common = np.arange(max(common[0], uk[0]), min(common[-1], uk[-1]) + 1, dtype=np.int64)
        else:
            common = np.intersect1d(common, uk, assume_unique=True)
    idx = []
    for uk, first in firsts:
        at = common - uk[0] if _is_range(uk) else np.searchsorted(uk, common)
        idx.append(at if first is None else first[at])
    return common, idx


def first_of_each(k: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """np.unique(k, return_index=True), without its sort when k is strictly increasing (a stream
    with no duplicated or reordered frame: nearly always); the index is then None (k itself)."""
    if _increasing(k):
        return k, None
    return np.unique(k, return_index=True)


def _increasing(k: np.ndarray) -> bool:
    """Strictly increasing."""
    return len(k) < 2 or bool(np.all(k[1:] > k[:-1]))


def _is_range(u: np.ndarray) -> bool:
    """A sorted unique array with no gap: lo, lo + 1, ..., hi."""
    return len(u) > 0 and int(u[-1]) - int(u[0]) == len(u) - 1


DELAY_BURST = 8  # frames after a long gap that tell a delay (a backlog draining) from a loss


def unwrap(counter: np.ndarray, t: np.ndarray | None = None, cycle_ns: int | None = None) -> np.ndarray:
    """Cycle index from an 8-bit counter (steps of 1..128 forward).

    With the frames' times and their nominal spacing (realtime logs, whose cycles follow the
    wall clock), a gap of more than 128 lost frames is resolved too: each step gets the
    multiple of 256 that brings it closest to the elapsed time over the spacing; unless the
    frames after it come as a backlog (over the next DELAY_BURST frames, the median time a
    cycle advanced is under half the spacing): then they were held up on the way, queued
    behind a busy bus, and none was lost."""
    out = np.empty(len(counter), np.int64)
    if len(out) == 0:
        return out
    c0 = int(counter[0])
    # the steps, as integers, straight into the output (no integer copy of the counter first),
    # each mod 256 into -127..128: (d + 127) & 255 is (d + 127) mod 256; then summed in place
    d = out[1:]
    np.subtract(counter[1:], counter[:-1], out=d, dtype=np.int64, casting="unsafe")
    d += 127
    d &= 255
    d -= 127
    if t is not None and cycle_ns:
        dt = np.diff(t)
        wraps = np.maximum(np.rint((dt / cycle_ns - d) / 256), 0).astype(np.int64)
        for i in np.flatnonzero(wraps):  # rare: the long gaps
            steps, times = d[i + 1:i + 1 + DELAY_BURST], dt[i + 1:i + 1 + DELAY_BURST]
            if len(times) == DELAY_BURST and np.median(times / np.maximum(steps, 1)) < 0.5 * cycle_ns:
                wraps[i] = 0  # a backlog drained: its cycles pass at least twice as fast as the clock
        d += 256 * wraps
    np.cumsum(d, out=d)
    d += c0
    out[0] = c0
    return out



def by_cycle(t: np.ndarray, cycle: np.ndarray, n: int) -> np.ndarray:
    """Receive time (ns, float) of the frame of each cycle 0..n-1 (`t` the frames' times, `cycle`
    their unwrapped counters); NaN where there is none. Of a cycle seen twice, the later frame."""
    out = np.full(n, np.nan)
    if not n or not len(t):
        return out
    ok = (cycle >= 0) & (cycle < n)
    out[cycle[ok]] = t[ok]
    return out


def median_int(x: np.ndarray) -> float:
    """np.median of a non-empty integer array, from a sort: np.median's partition can take 50x
    longer on periodic data (sample steps that repeat a pattern, as in a long log)."""
    s = np.sort(x)
    return float(np.mean(s[(len(s) - 1) // 2:len(s) // 2 + 1]))


@dataclass
class CycleClock:
    """The bench's own time. Cycle k starts at the sample instant t_sample[k] (the first axis's
    encoder estimate k on the drive bus); the run ends a median period after the last sample.
    A frame belongs to the cycle of the last sample before it, so a lockstep run is seen as if it
    ran at 1/T. Without samples, wall-clock time from the first frame of the log."""

    t_sample: np.ndarray  # ns
    period: float  # s
    t_min: int  # first and last frame of the log, ns
    t_max: int

    @property
    def cycles(self) -> int:
        return int(len(self.t_sample))

    @property
    def win_cycles(self) -> int:
        """Cycles a bus-load window (10 ms) spans."""
        return max(1, int(round(WINDOW_S / self.period)))

    @property
    def t_end(self) -> int:
        ts = self.t_sample
        return int(ts[-1] + median_int(np.diff(ts))) if len(ts) > 1 else self.t_max

    @property
    def wall(self) -> float:
        return max((self.t_max - self.t_min) / 1e9, 1e-9)

    @property
    def duration(self) -> float:
        """The run's length in bench time (cycles x T), or its wall-clock length."""
        return self.cycles * self.period if self.cycles else self.wall

    @property
    def n_windows(self) -> int:
        """Windows of the load: the last one is partial."""
        if self.cycles:
            return int(self.duration / (self.win_cycles * self.period)) + 1
        return int(self.wall / WINDOW_S) + 1

    @property
    def window_s(self) -> float:
        return self.win_cycles * self.period if self.cycles else WINDOW_S

    def run_slice(self, t: np.ndarray) -> slice:
        """Where in sorted `t` the run is: from the first sample to the end of the run (bring-up
        and shut-down traffic is paced by the wall clock and has no cycle)."""
        if not self.cycles:
            return slice(None)
        return slice(np.searchsorted(t, self.t_sample[0]), np.searchsorted(t, self.t_end, side="right"))

    def in_run(self, t: np.ndarray) -> np.ndarray:
        """The frames of sorted `t` within the run (`run_slice`)."""
        return t[self.run_slice(t)]

    def windows(self, t: np.ndarray) -> np.ndarray:
        """The window of each frame of sorted `t` within the run (see `in_run`), in order, capped
        at the last window. A frame's window is that of the last sample before it."""
        if not self.cycles:
            idx = ((t - self.t_min) / 1e9 / WINDOW_S).astype(int)
        else:
            win_start = self.t_sample[::self.win_cycles]  # the first sample of each window
            # find where each window starts in t, rather than each frame among the samples
            bounds = np.append(np.searchsorted(t, win_start), np.searchsorted(t, self.t_end, side="right"))
            idx = np.repeat(np.arange(len(win_start)), np.diff(bounds))
        return np.minimum(idx, self.n_windows - 1)
