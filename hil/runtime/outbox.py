"""What a node core sends, and how it leaves: the one piece of output every core shares."""

from __future__ import annotations

from typing import Callable

from hil.protocol.frame import Frame
from hil.runtime.contract import Outgoing


class Outbox:
    """A core's frames, in the order it makes them. A runner takes them after each poll
    (`take`), or sets `send_now` to put each one on its bus the moment it is made: a servo's
    JointState then leaves before its torque frame is even encoded, the controller's AccRefs
    before its monitoring frames, an axis's encoder estimate before the next axis's, as the
    loop's critical path wants. Either way the core never touches a bus."""

    def __init__(self) -> None:
        self.frames: list[Outgoing] = []
        self.send_now: Callable[[str, Frame], None] | None = None

    def emit(self, bus: str, msg: Frame) -> None:
        if self.send_now is None:
            self.frames.append((bus, msg))
        else:
            self.send_now(bus, msg)

    def take(self) -> list[Outgoing]:
        out, self.frames = self.frames, []
        return out
