"""The role registry: a node process of each role, built from the run's spec. `hil node`
(one process alone, from its command line) and `hil up` (the supervisor's forked children)
build them here, so both run the same node."""

from __future__ import annotations

from pathlib import Path
from typing import IO

from hil.errors import HilError
from hil.runtime.lifecycle import Node
from hil.runtime.spec import BenchSpec
from hil.runtime.transmit import patience

ROLES = ("recorder", "emulator", "servo", "controller")


def make_node(role: str, spec: BenchSpec, *, joint: int | None = None, out: Path | None = None,
              events_in: IO[str] | None = None, free_run: bool = False, serve_after: bool = False,
              forever: bool = False) -> Node:
    """The node of `role`, its role's modules imported only now (a servo never loads Pinocchio),
    with its patience for a full transmit queue (`hil.runtime.transmit`)."""
    node = _node(role, spec, joint, out, events_in, free_run, serve_after, forever)
    node.tx.patience_s = patience(spec.lockstep, spec.cfg.period_s, spec.cfg.runtime.lockstep_timeout_s)
    return node


def _node(role: str, spec: BenchSpec, joint: int | None, out: Path | None, events_in: IO[str] | None,
          free_run: bool, serve_after: bool, forever: bool) -> Node:
    if role == "recorder":
        from hil.recorder.node import RecorderNode

        return RecorderNode(spec, out, events_in=events_in)
    if role == "emulator":
        from hil.emulator.node import EmulatorNode

        return EmulatorNode(spec, free_run=free_run, serve_after=serve_after, forever=forever)
    if role == "servo":
        from hil.servo.node import ServoNode

        if joint is None or not 0 <= joint < spec.cfg.n_joints:
            raise HilError(f"servo needs --joint 0..{spec.cfg.n_joints - 1}")
        return ServoNode(spec, joint)
    if role == "controller":
        from hil.controller.node import ControllerNode

        return ControllerNode(spec)
    raise HilError(f"unknown role {role!r}: expected {', '.join(ROLES[:-1])} or {ROLES[-1]}")
