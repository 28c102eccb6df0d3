"""The contract every node core keeps with its runner (docs/architecture.md, section 2), as
a type: the servo, controller and emulator cores satisfy it (a test checks), and the runners
and the in-process engine rely on nothing else of theirs but the emulator's realtime entry
points and each role's `done`/`finished`."""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

from hil.logfile.events import Event  # what a core reports: one class a kind of event
from hil.protocol.frame import Frame  # what it hears and sends (`hil.transport.bus` converts at the edge)

Outgoing = tuple[str, Frame]  # (bus name, frame), as a core sends it


@runtime_checkable
class Core(Protocol):
    name: str
    subscriptions: dict[str, list[int]]  # {bus: arbitration ids} it must receive
    events: list[Event]  # what to log; the runner forwards them and clears the list
    send_now: Callable[[str, Frame], None] | None  # set by a runner: each frame out as it is made

    def on_frame(self, bus: str, msg: Frame) -> None: ...  # one received frame

    def poll(self, now: float) -> None: ...  # act on what came in; after every frame and at next_wakeup()

    def next_wakeup(self) -> float | None: ...  # when poll must run even if no frame comes

    def take(self) -> list[Outgoing]: ...  # the frames made since the last call, in order

    def status(self) -> dict: ...  # the status line's figures
