"""The events a node core reports, as types (h11's way): each kind of event is a small
frozen class with its fields, and its `name` is the `event` of its `/hil/events` record.

A core appends instances to its `events` list; its runner reports each one as
`(ev.name, ev.fields(wall_ns))` (the processes engine on the node's status stream, the
in-process engine to its recorder), so the log's records are these fields and nothing else,
a time on the core's clock given on the wall clock (`on_clock`). The log reader gives events
back as dicts (`Log.events`): a log is read without this module.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True, slots=True)
class Event:
    name: ClassVar[str]
    on_clock: ClassVar[tuple[str, ...]] = ()  # fields that are times on the core's clock

    def fields(self, wall_ns: Callable[[float], int] | None = None) -> dict:
        """The record's fields, in declaration order; an optional field left None is left out.
        With `wall_ns` (its runner's clock to the wall clock, in ns), a time on the core's clock
        (`on_clock`) is given as `<field>_wall_ns`, the time a log holds: the core's clock is
        its process's own."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if wall_ns is not None and f.name in self.on_clock:
                out[f"{f.name}_wall_ns"] = wall_ns(v)
            elif v is not None or f.default is not None:
                out[f.name] = v
        return out


# -- servo
@dataclass(frozen=True, slots=True)
class AxisRunning(Event):
    """The servo's axis is in closed-loop torque control: the cycles start."""
    name: ClassVar[str] = "axis_running"
    axis: int


@dataclass(frozen=True, slots=True)
class TorqueDisabled(Event):
    """A dry run (no `--enable-torque`): the axis stays idle."""
    name: ClassVar[str] = "torque_disabled"
    axis: int
    message: str


@dataclass(frozen=True, slots=True)
class ControlledStop(Event):
    """Stop category 1 begun: the axis holds on its own DOB loop for `hold_s`, then goes IDLE."""
    name: ClassVar[str] = "controlled_stop"
    axis: int
    cycle: int
    hold_s: float


# -- controller
@dataclass(frozen=True, slots=True)
class Resynced(Event):
    """Lockstep: the controller took up the cycle every joint reports, `missed` cycles it never
    heard (it was off the bus, or their frames were lost)."""
    name: ClassVar[str] = "resynced"
    cycle: int
    missed: int


@dataclass(frozen=True, slots=True)
class Singularity(Event):
    """The task-space law entered a singular region (damped least squares at `damping`)."""
    name: ClassVar[str] = "singularity"
    cycle: int
    damping: float


@dataclass(frozen=True, slots=True)
class SingularityCleared(Event):
    name: ClassVar[str] = "singularity_cleared"
    cycle: int
    damping: float


# -- emulator
@dataclass(frozen=True, slots=True)
class AxisStateChanged(Event):
    """An emulated ODrive axis changed state (CANSimple AxisState and AxisError)."""
    name: ClassVar[str] = "axis_state"
    axis: int
    state: int
    error: int


@dataclass(frozen=True, slots=True)
class StreamingUnarmed(Event):
    """Free-running emulator: samples go out although these axes are not armed."""
    name: ClassVar[str] = "streaming_unarmed"
    axes: list


@dataclass(frozen=True, slots=True)
class Schedule(Event):
    """Realtime: the cycles start, sample k due at t0 + k period_s."""
    name: ClassVar[str] = "schedule"
    on_clock: ClassVar[tuple[str, ...]] = ("t0",)
    t0: float
    period_s: float


@dataclass(frozen=True, slots=True)
class Skipped(Event):
    """Realtime: a stall; `count` periods from `cycle` integrated with the held setpoints, unsampled."""
    name: ClassVar[str] = "skipped"
    cycle: int
    count: int


@dataclass(frozen=True, slots=True)
class NotSent(Event):
    """Realtime: frames of `message` that their node chose not to send, acting on fresher
    inputs (a servo's superseded samples, the controller's answers to JointStates a newer one
    overtook, its skipped cycles), as (first cycle, count) ranges of its counter: gaps that no
    bus lost. `hil inspect` counts them as `not_sent`, not `lost`."""
    name: ClassVar[str] = "not_sent"
    message: str
    ranges: tuple[tuple[int, int], ...]


class NotSentBook:
    """A node's `NotSent` ranges, gathered and given out (`due`) as one event a message at
    most every DECLARE_EVERY cycles, and at its end (`take`): a stalled node skips many
    frames, and an event for each would load the status stream just when the machine is
    already behind."""

    DECLARE_EVERY = 250  # cycles

    def __init__(self) -> None:
        self.ranges: dict[str, list[list[int]]] = {}
        self.next_at = self.DECLARE_EVERY

    def add(self, message: str, cycle: int, count: int) -> None:
        r = self.ranges.setdefault(message, [])
        if r and r[-1][0] + r[-1][1] == cycle:
            r[-1][1] += count
        else:
            r.append([cycle, count])

    def due(self, k: int) -> list[NotSent]:
        """The events to report at cycle `k`: none before the next declaration is due."""
        if k < self.next_at:
            return []
        self.next_at = k + self.DECLARE_EVERY
        return self.take()

    def take(self) -> list[NotSent]:
        out = [NotSent(m, tuple((c, n) for c, n in r)) for m, r in self.ranges.items()]
        self.ranges = {}
        return out


@dataclass(frozen=True, slots=True)
class Slipped(Event):
    """Realtime: slower than real time; the schedule moved by `shift_s`, `count` periods not run."""
    name: ClassVar[str] = "slipped"
    cycle: int
    count: int
    shift_s: float


@dataclass(frozen=True, slots=True)
class Done(Event):
    """The emulator's last cycle, with its counts (late torques, skipped and slipped periods,
    malformed frames)."""
    name: ClassVar[str] = "done"
    cycle: int
    late: int
    skipped: int
    slipped: int
    malformed: int


# -- injected faults (hil.runtime.faults, and the emulator's encoder faults)
@dataclass(frozen=True, slots=True)
class FaultInjected(Event):
    name: ClassVar[str] = "fault_injected"
    kind: str
    target: str
    cycle: int
    axis: int | None = None  # encoder faults: the axis
    duration_s: float | None = None  # bus_off: how long


@dataclass(frozen=True, slots=True)
class TxRefused(Event):
    """Frames a node's bus refused to send, its transmit queue full (ENOBUFS) past the runner's
    patience: never on the bus. Cumulative for the node and the bus, `ids` by arbitration ID
    ("0x1a5"), so the last one a node reports is its total. `hil inspect` counts them as
    `refused` (among `lost`: no receiver had them)."""
    name: ClassVar[str] = "tx_refused"
    bus: str
    frames: int
    ids: dict


def tx_refused(records: list[dict]) -> dict[str, int]:
    """Frames refused per bus, over the log's `tx_refused` records (the last, that is the
    largest, of each node and bus); malformed records count nothing."""
    last: dict[tuple, int] = {}
    for r in records:
        if r.get("event") == TxRefused.name and isinstance(r.get("frames"), int):
            key = (r.get("node"), r.get("bus"))
            last[key] = max(last.get(key, 0), r["frames"])
    out: dict[str, int] = {}
    for (_node, bus), n in last.items():
        out[str(bus)] = out.get(str(bus), 0) + n
    return out


@dataclass(frozen=True, slots=True)
class BusRejoined(Event):
    """A node back on the bus after a bus_off, with the frames it lost both ways."""
    name: ClassVar[str] = "bus_rejoined"
    node: str
    cycle: int
    lost: int


def periods_not_run(records: list[dict]) -> tuple[int, int]:
    """(skipped, slipped): the periods a realtime emulator did not run in time, from the
    `/hil/events` records of a run (as the log or the engine holds them): integrated after a
    stall without a sample (`Skipped`), or not run at all, slower than real time (`Slipped`).
    (0, 0) in lockstep."""
    count = {Skipped.name: 0, Slipped.name: 0}
    for e in records:
        if e.get("node") == "emulator" and e.get("event") in count:
            count[e["event"]] += int(e.get("count", 0))
    return count[Skipped.name], count[Slipped.name]


def not_sent_cycles(records: list[dict]) -> tuple[dict[str, list[tuple[int, int]]], list[tuple[int, int]]]:
    """The counter gaps of a realtime run that are no loss, from its `/hil/events` records:
    per message, the (cycle, count) ranges its node declared not sent (`NotSent`), and the
    realtime emulator's skipped periods (`Skipped`), whose cycles have no frame on the sim
    channel. Empty in lockstep, where a gap is always a loss. A record without the fields
    declares nothing: its gaps stay losses."""
    by_message: dict[str, list[tuple[int, int]]] = {}
    skipped: list[tuple[int, int]] = []
    for e in records:
        try:
            if e.get("event") == NotSent.name:
                ranges = [(int(c), int(n)) for c, n in e["ranges"]]
                by_message.setdefault(str(e["message"]), []).extend(ranges)
            elif e.get("event") == Skipped.name and e.get("node") == "emulator":
                skipped.append((int(e["cycle"]), int(e["count"])))
        except (KeyError, TypeError, ValueError):
            continue
    return by_message, skipped
