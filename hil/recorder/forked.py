"""The in-process engine's recorder: the same `RecorderCore` and MCAP writer, in a forked
child on the machine's other core, fed the frames and events in order through a pipe.

Writing a frame (its raw, packed and decoded messages) costs about as much as all the
cores' work on it, and no core in the engine listens to the recorder, so the cores' run
does not wait for the file: it hands the writer batches, and the pipe's buffer bounds how
far the writer may lag (a full pipe blocks the engine: backpressure, never a lost frame).

The recorder's NodeStatus runs on the frames' (virtual) times. The child ignores Ctrl-C and
finalizes the file when told to, or when the pipe closes: a crashed or killed engine still
leaves a readable MCAP.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
from pathlib import Path

from hil.errors import HilError
from hil.protocol.frame import Frame
from hil.recorder.core import RecorderCore
from hil.recorder.writer import open_log
from hil.runtime.spec import BenchSpec

BATCH = 512  # frames and events a pipe message: pickling per batch is ~0.2 us a frame
# how far the writer may lag, in bytes sent and not yet read: with the kernel's default
# (208 KiB, about 6 batches) a 12-joint engine spent about 10 % of its time blocked on the
# writer, though the writer does less a frame (it works in bursts); the kernel caps the
# size at net.core.wmem_max
SEND_BUFFER = 4 << 20
STOP_TIMEOUT_S = 60.0  # for the child to write what it was sent and finalize the file
_EVENT = ""  # the bus name of an event item


def _serve(conn, engine_end, spec: BenchSpec, path: Path, metadata: dict) -> None:
    engine_end.close()  # the engine's end, forked along: else its death would never read as EOF
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the engine decides when the file ends
    core = RecorderCore(spec, open_log(spec, path, metadata))
    rec, record = core.rec, core.rec.record_frame
    status_at = core.next_wakeup()
    try:
        while True:
            try:
                batch = conn.recv()
            except EOFError:  # the engine is gone: keep what came, and say so
                core.on_event("stop", {"reason": "the in-process engine ended without stopping the run"})
                break
            if batch is None:
                break
            for item in batch:
                if item[0] == _EVENT:
                    core.on_event(item[1], item[2], item[3])
                    continue
                record(*item)
                t = item[1] * 1e-9
                if t >= status_at:  # the recorder's NodeStatus, recorded as sent
                    for bus, msg in core.poll(t):
                        msg.timestamp = t
                        rec.record(bus, msg)
                    status_at = core.next_wakeup()
    finally:
        core.finalize()
        try:
            conn.send({"frames": {b: s.frames for b, s in rec.stats.items()}})
        except OSError:
            pass


class ForkedRecorder:
    """`record` and `on_event` in the engine; `finalize` ends the file and gives its stats."""

    def __init__(self, spec: BenchSpec, path: Path, metadata: dict):
        ctx = multiprocessing.get_context("fork")  # the spec as it is, nothing re-imported
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, self._conn, spec, path, metadata),
                                 name="hil-recorder", daemon=True)
        self._proc.start()
        child.close()
        with socket.socket(fileno=os.dup(self._conn.fileno())) as sock:  # the pair's socket, as a socket
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        self._items: list[tuple] = []
        self.stats: dict = {}
        self._finalized = False

    def record(self, bus: str, msg: Frame) -> None:
        self._items.append((bus, int(msg.timestamp * 1e9), msg.arbitration_id, msg.is_extended_id, msg.is_fd,
                            msg.bitrate_switch, bytes(msg.data)))
        if len(self._items) >= BATCH:
            self._send()

    def on_event(self, name: str, fields: dict, at_ns: int | None = None) -> None:
        self._items.append((_EVENT, name, fields, at_ns))

    def _send(self) -> None:
        items, self._items = self._items, []
        try:
            self._conn.send(items)
        except OSError as exc:
            raise HilError(f"the recorder process ended early (exit code {self._proc.exitcode}): {exc}") from None

    def finalize(self) -> dict:
        """What was sent written, the file finalized; the frames a bus. Safe to call twice."""
        if not self._finalized:
            self._finalized = True
            try:
                if self._items:
                    self._send()
                self._conn.send(None)
                if not self._conn.poll(STOP_TIMEOUT_S):
                    raise HilError(f"the recorder did not finalize the log within {STOP_TIMEOUT_S:.0f} s")
                self.stats = self._conn.recv()
            except (OSError, EOFError):
                raise HilError(f"the recorder process ended early (exit code {self._proc.exitcode})") from None
            finally:
                self._conn.close()
                self._proc.join(5.0)
                if self._proc.is_alive():
                    self._proc.kill()
                    self._proc.join()
        return self.stats
