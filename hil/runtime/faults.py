"""Fault injection (`faults:` in the config), the part applied to what a node sends. Pure:
frames and the sender's cycle in, frames out; both engines run it on every node's outbox.

- drop: `count` frames of `message` (or each with `probability`, seeded) never reach the
  bus: the receiver's counter check counts them lost;
- delay: they reach it `delay_cycles` of the sender's cycles late;
- corrupt: they get their first byte inverted, so their E2E CRC fails: a receiver must count
  them and never apply them;
- bus_off: the node falls off the bus for `duration_s` of its clock, from its cycle on:
  what it sends is lost and it hears nothing; then it rejoins;
- babble: the node floods `frames_per_cycle` frames of the highest-priority 11-bit ID,
  which no DBC message has, for `duration_s`: the bus load shows it, receivers filter it.

The other kinds act elsewhere: kill in the node's runner (`crash_at`; the recorder's, which
has no cycles, in the supervisor); encoder_stuck, encoder_dropout and drive_error in the
emulated drives (`hil.emulator.core`).

`Faulted` puts a node's plan around its core, as a core itself, for both engines' runners.

A kill, and an encoder dropout in lockstep (a missing input is a timeout and a fault), end
the run: `stopping_nodes` names the node whose stop is then the expected response.
"""

from __future__ import annotations

import random
import zlib
from typing import Callable

from hil.logfile.events import BusRejoined, Event, FaultInjected
from hil.protocol.frame import Frame
from hil.runtime.contract import Outgoing
from hil.runtime.spec import BenchSpec


def stopping_nodes(cfg, lockstep: bool) -> set[str]:
    """The nodes whose fault stop a scenario's injected faults call for."""
    out = {f.node for f in cfg.faults if f.kind == "kill"}
    if lockstep:
        out |= {f"servo{f.joint}" for f in cfg.faults if f.kind == "encoder_dropout"}
    return out


BABBLE_ID = 0x000  # wins every arbitration on the bus
BABBLE_DATA = bytes([0xAA] * 8)


class FaultPlan:
    def __init__(self, spec: BenchSpec, node: str):
        cfg, T = spec.cfg, spec.cfg.period_s
        self.hits: dict[int, list] = {}  # frame id -> [fault, start cycle, frames left]
        for f in cfg.faults:
            if f.kind in ("drop", "delay", "corrupt"):
                fid = spec.control.message(f.message).frame_id
                self.hits.setdefault(fid, []).append([f, f.start_cycle(T), f.count])
        self.held: list[tuple[int, Outgoing]] = []  # delayed: (release cycle, frame)
        self.babble = [(f.start_cycle(T), f.start_cycle(T) + max(1, round(f.duration_s / T)), f.frames_per_cycle)
                       for f in cfg.faults if f.kind == "babble" and f.node == node]
        self.rng = random.Random(cfg.seed * 1_000_003 + zlib.crc32(node.encode()))
        self._babbled = -1
        self.node = node
        # bus_off: (start cycle, seconds) windows, from the node's cycle on, timed on its clock
        # (its cycles stop while it hears nothing)
        self.off = sorted((f.start_cycle(T), f.duration_s) for f in cfg.faults if f.kind == "bus_off" and f.node == node)
        self._off_until: float | None = None
        self.lost_off_bus = 0  # frames it could not send, or never heard, while off the bus
        self.events: list[Event] = []
        self.active = bool(self.hits or self.babble or self.off)

    def off_bus(self, cycle: int, now: float) -> bool:
        """The node is off the bus (bus_off): its frames are lost both ways."""
        if self._off_until is None:
            if not self.off or cycle < self.off[0][0]:
                return False
            _, duration = self.off.pop(0)
            self._off_until = now + duration
            self.events.append(FaultInjected("bus_off", self.node, cycle, duration_s=duration))
        if now < self._off_until:
            return True
        self._off_until = None
        self.events.append(BusRejoined(self.node, cycle, self.lost_off_bus))
        return self.off_bus(cycle, now)

    def outgoing(self, frames: list[Outgoing], cycle: int, now: float = 0.0) -> list[Outgoing]:
        """What goes on the bus instead of `frames`, sent at the sender's `cycle` at `now`."""
        if frames and self.off_bus(cycle, now):
            self.lost_off_bus += len(frames)
            return []
        if self.hits:
            out = []
            for frame in frames:
                f = self._hit(frame[1].arbitration_id, cycle)
                if f is None:
                    out.append(frame)
                elif f.kind == "corrupt":
                    frame[1].data[0] ^= 0xFF
                    out.append(frame)
                elif f.kind == "delay":
                    self.held.append((cycle + f.delay_cycles, frame))
                # drop: gone
            if self.held and self.held[0][0] <= cycle:
                out += [fr for due, fr in self.held if due <= cycle]
                self.held = [(due, fr) for due, fr in self.held if due > cycle]
            frames = out
        for start, end, n in self.babble:
            if start <= cycle < end and cycle != self._babbled:
                self._babbled = cycle
                frames = frames + [("control", Frame(BABBLE_ID, BABBLE_DATA, is_fd=True, bitrate_switch=True))
                                   for _ in range(n)]
        return frames

    def _hit(self, frame_id: int, cycle: int):
        """The fault this frame falls to, if any (counting it)."""
        for entry in self.hits.get(frame_id, ()):
            f, start, left = entry
            if cycle < start or left <= 0:
                continue
            if f.probability is None:
                entry[2] -= 1
                return f
            if self.rng.random() < f.probability:
                return f
        return None


class Faulted:
    """A core with its node's injected faults around it, and a core itself: what it hears
    passes the bus-off gate, what it sends (taken, or sent at once) passes `outgoing`, and
    the plan's events join the core's. Everything else is the core's own."""

    def __init__(self, core, plan: FaultPlan, now: Callable[[], float]):
        object.__setattr__(self, "core", core)
        object.__setattr__(self, "plan", plan)
        object.__setattr__(self, "_now", now)

    def on_frame(self, bus: str, msg: Frame) -> None:
        if self.plan.off_bus(self.core.k, self._now()):
            self.plan.lost_off_bus += 1
        else:
            self.core.on_frame(bus, msg)

    def take(self) -> list[Outgoing]:
        core, plan = self.core, self.plan
        frames = plan.outgoing(core.take(), core.k, self._now())
        core.events += plan.events
        plan.events.clear()
        return frames

    def __getattr__(self, name: str):
        return getattr(self.core, name)

    def __setattr__(self, name: str, value) -> None:
        if name == "send_now" and value is not None:  # each frame at once, through the plan
            core, plan, now, send = self.core, self.plan, self._now, value

            def value(bus: str, msg: Frame) -> None:
                for b, m in plan.outgoing([(bus, msg)], core.k, now()):
                    send(b, m)
        setattr(self.core, name, value)


def crash_cycle(spec: BenchSpec, node: str) -> int | None:
    """kill: the node's own crash (SIGKILL) at this cycle of its own, so a lockstep run is
    killed at the same frame every time (its runner acts on it: `Node.flush`)."""
    T = spec.cfg.period_s
    return min((f.start_cycle(T) for f in spec.cfg.faults if f.kind == "kill" and f.node == node), default=None)


def faulted(core, spec: BenchSpec, now: Callable[[], float]):
    """`core` inside its node's fault plan (`Faulted`), or as it is when the plan injects
    nothing into its frames: the fault-free path costs nothing."""
    plan = FaultPlan(spec, core.name)
    return Faulted(core, plan, now) if plan.active else core
