"""A runner's sending, when a bus's transmit queue is full.

A real interface queues at most its txqueuelen frames (10 on many CAN adapters); past that the
kernel refuses a frame (ENOBUFS). That is no reason for a node to crash, nor to block: the
runner tries again for a while (`patience_s`), then counts the frame as refused and goes on,
as the cores already go on past a lost frame. What was refused is reported as `TxRefused`
events (at its first refusal, then at most every REPORT_EVERY_S, and at the end). A bus that
has refused every frame for TX_STALL_S is a fault, which names the interface and the fix; any
other failure to send (the interface down, say) is a fault at once.

Patience: in realtime a tenth of the period (a burst a little over the queue drains within
it); in lockstep, where wall time does not count, the lockstep timeout, so no frame of a
lockstep run is refused for a burst; the last frames of a stop (torque off, the axis idle)
SHUTDOWN_TX_S.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable

import can

from hil.logfile.events import TxRefused
from hil.protocol.frame import Frame
from hil.transport.bus import send_frame, send_within, tx_full

TX_STALL_S = 0.1
SHUTDOWN_TX_S = 0.05
REPORT_EVERY_S = 1.0
REALTIME_PATIENCE_PERIODS = 0.1


def patience(lockstep: bool, period_s: float, lockstep_timeout_s: float) -> float:
    """How long a runner waits for a full transmit queue before it refuses a frame."""
    return lockstep_timeout_s if lockstep else REALTIME_PATIENCE_PERIODS * period_s


def _cannot(b: can.BusABC, bus: str, exc: can.CanError) -> str:
    return f"cannot send on the {bus} bus ({b.channel_info}): {exc}"


class Refusals:
    """What a node's buses refused, per bus and arbitration ID, its `TxRefused` events, and the
    stall judge. Pure: the times are arguments. A runner's `Transmitter` keeps one; the
    in-process engine's wire model one per core, for the frames its bounded queues refuse."""

    def __init__(self):
        self.refused: dict[str, Counter] = {}  # per bus, frames refused per arbitration ID
        self.events: list[TxRefused] = []
        self._streak: dict[str, float] = {}  # per bus, when its current run of refusals began
        self._t_report: float | None = None
        self._reported: dict[str, int] = {}

    def sent(self, bus: str) -> None:
        """A frame of `bus` went: its run of refusals, if any, is over."""
        if self._streak:
            self._streak.pop(bus, None)

    def refuse(self, bus: str, arbitration_id: int, t_first: float, now: float) -> float | None:
        """A frame refused at `now`, first tried at `t_first`: counted, reported at the first
        refusal and then every REPORT_EVERY_S. The time `bus` has refused every frame when that
        is TX_STALL_S or more (a fault), else None."""
        self.refused.setdefault(bus, Counter())[f"0x{arbitration_id:x}"] += 1
        since = self._streak.setdefault(bus, t_first)
        if self._t_report is None or now - self._t_report >= REPORT_EVERY_S:
            self.report(now)
        if now - since >= TX_STALL_S:
            self.report(now)
            return now - since
        return None

    def report(self, now: float) -> None:
        """A `TxRefused` event for each bus that refused frames since the last report."""
        self._t_report = now
        for bus, ids in self.refused.items():
            total = sum(ids.values())
            if total != self._reported.get(bus):
                self._reported[bus] = total
                self.events.append(TxRefused(bus, total, dict(ids)))


class Transmitter(Refusals):
    """Puts a node's frames on its buses (`send`), and keeps what the buses refused."""

    def __init__(self, patience_s: float = 0.0, now: Callable[[], float] = time.monotonic):
        super().__init__()
        self.patience_s = patience_s
        self.now = now

    def send(self, buses: dict[str, can.BusABC], bus: str, msg: Frame) -> str | None:
        """Send `msg` on `bus`: None once it is sent or refused and counted; the reason when
        the bus cannot be sent on (the node then faults)."""
        b = buses[bus]
        try:
            send_frame(b, msg)
        except can.CanError as exc:
            return self._full(b, bus, msg) if tx_full(exc) else _cannot(b, bus, exc)
        self.sent(bus)
        return None

    def _full(self, b: can.BusABC, bus: str, msg: Frame) -> str | None:
        t_first = self.now()
        try:
            if self.patience_s > 0 and send_within(b, msg, self.patience_s):
                self.sent(bus)
                return None
        except can.CanError as exc:
            return _cannot(b, bus, exc)
        stalled = self.refuse(bus, msg.arbitration_id, t_first, self.now())
        if stalled is None:
            return None
        chan = getattr(b, "channel", None)
        fix = f" (`sudo ip link set {chan} txqueuelen 1000`)" if isinstance(chan, str) and chan else ""
        return (f"the {bus} bus ({b.channel_info}) refused every frame for {1e3 * stalled:.0f} ms: "
                f"its transmit queue stays full (ENOBUFS); a longer queue may help{fix}")

    def report(self, now: float | None = None) -> None:
        super().report(self.now() if now is None else now)
