"""The contract every node core keeps with its runner (docs/architecture.md, section 2), as
a type: the servo, controller and emulator cores satisfy it (a test checks), and the runners
and the in-process engine rely on nothing else of theirs but the emulator's realtime entry
points and each role's `done`/`finished`."""

from __future__ import annotations

from typing import Callable, NamedTuple, Protocol, runtime_checkable

from hil.logfile.events import Event  # what a core reports: one class a kind of event
from hil.protocol.frame import Frame  # what it hears and sends (`hil.transport.bus` converts at the edge)

Outgoing = tuple[str, Frame]  # (bus name, frame), as a core sends it


class Take(NamedTuple):
    """Every frame already queued on `bus`, handed over without blocking; with `enough`, only
    until it holds (the frame a core needs was the last one queued: no empty read after it)."""

    bus: str
    enough: Callable[[], bool] | None = None


class Wait(NamedTuple):
    """How a process runner waits before a core's next poll, as the core asks (`wait(now)`).

    The runner first hands over what `take` names, in order, then polls; with nothing to take,
    it waits for the next frame on any bus of `on` until `until`, hands it over, asks again
    (the frame may leave a backlog to take), and polls. `until` None: no deadline of the core's
    (the runner still polls now and then, to see a stop); no buses and no `until`: poll now.
    A wait on no bus sleeps on the timer to `until`, spinning its last `busy` seconds (wake-up
    precision for a deadline). `urgent`: under `--rt`, this wait and the poll after it run at
    the node's own priority, the others at its lower one between them (the emulator's)."""

    on: tuple[str, ...] = ()
    until: float | None = None
    take: tuple[Take, ...] = ()
    busy: float = 0.0
    urgent: bool = False


def fresh(t_rx: float, now: float, period_s: float) -> bool:
    """A periodic frame received at `t_rx` (on the clock of `now`) less than half a period ago:
    nothing newer of it can be queued behind it, so there is no backlog to take."""
    return now - t_rx < 0.5 * period_s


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


@runtime_checkable
class Served(Core, Protocol):
    """A core the generic process runner runs (`hil.runtime.lifecycle.Node.serve`) from its
    first frame to its last cycle: it says how to wait, and how a stop signal ends it."""

    done: bool

    def wait(self, now: float) -> Wait: ...  # how the runner waits before the next poll

    def begin_stop(self, now: float) -> None: ...  # a stop signal: a controlled stop, done in time
