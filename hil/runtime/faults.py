"""Fault injection (`faults:` in the config), the part applied to what a node sends. Pure:
frames and the sender's cycle in, frames out; both engines run it on every node's outbox.

- drop: `count` frames of `message` (or each with `probability`, seeded) never reach the
  bus: the receiver's counter check counts them lost;
- delay: they reach it `delay_cycles` of the sender's cycles late;
- corrupt: they get their first byte inverted, so their E2E CRC fails: a receiver must count
  them and never apply them;
- babble: the node floods `frames_per_cycle` frames of the highest-priority 11-bit ID,
  which no DBC message has, for `duration_s`: the bus load shows it, receivers filter it.

The other kinds act elsewhere: kill in the supervisor; encoder_stuck, encoder_dropout and
drive_error in the emulated drives (`hil.emulator.core`).

A kill, and an encoder dropout in lockstep (a missing input is a timeout and a fault), end
the run: `stopping_nodes` names the node whose stop is then the expected response.
"""

from __future__ import annotations

import random
import zlib

import can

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
        self.held: list[tuple[int, tuple[str, can.Message]]] = []  # delayed: (release cycle, frame)
        self.babble = [(f.start_cycle(T), f.start_cycle(T) + max(1, round(f.duration_s / T)), f.frames_per_cycle)
                       for f in cfg.faults if f.kind == "babble" and f.node == node]
        self.rng = random.Random(cfg.seed * 1_000_003 + zlib.crc32(node.encode()))
        self._babbled = -1
        self.active = bool(self.hits or self.babble)

    def outgoing(self, frames: list[tuple[str, can.Message]], cycle: int) -> list[tuple[str, can.Message]]:
        """What goes on the bus instead of `frames`, sent at the sender's `cycle`."""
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
                frames = frames + [("control", can.Message(arbitration_id=BABBLE_ID, is_extended_id=False,
                                                           is_fd=True, bitrate_switch=True, data=BABBLE_DATA,
                                                           check=False)) for _ in range(n)]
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
