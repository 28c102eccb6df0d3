"""`hil up`: start the bench's processes, supervise them, stop them in order.

Start: every node is forked at once (`hil.bench.spawn`), each importing only its role's
modules; each reports `ready` once subscribed to its buses. The recorder records from then
on; the others wait for a "go" on stdin, which they get, in the order emulator, servos,
controller, once every node is ready: nothing is sent before everyone listens. Stop order is
the reverse. Every node reports a JSON status line at least every 0.2 s on its stdout; a
node that exits with an error or goes silent for `runtime.heartbeat_timeout_s` stops the
bench with a message naming the node and its cycle. Events from the nodes are forwarded to
the recorder's stdin so they land in `/hil/events`.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from hil.bench.spawn import NodeProcess, fork_node
from hil.bench.stops import StopCategory
from hil.errors import HilError
from hil.logfile.events import Done, periods_not_run, tx_refused
from hil.logfile.names import LOCKSTEP, REALTIME
from hil.runtime.faults import stopping_nodes
from hil.runtime.lifecycle import GATE_ENV, SUPERVISOR_ENV, BusGroup
from hil.runtime.spec import BenchSpec
from hil.runtime.transmit import SHUTDOWN_TX_S
from hil.transport.bus import open_for, open_send_only, send_within

STOP_GRACE_S = 0.8  # SIGTERM -> SIGKILL; keeps Ctrl-C to full stop within about 1 s
RECORDER_GRACE_S = 5.0  # the recorder drains and finalizes: this long, and longer while it still reports


def node_env(gated: bool) -> dict[str, str]:
    """The nodes' matrices are 3x3 to 6x6: BLAS worker threads would only spin and take the
    CPU the loop needs (seen in a profile as blas_thread_server), so BLAS runs single-threaded.
    A node stops when this process dies (`lifecycle.stop_with_supervisor`), and a `gated` one
    waits for "go" once ready (`Node._gate`)."""
    env = {**os.environ, **{k: os.environ.get(k, "1") for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")},
           SUPERVISOR_ENV: str(os.getpid())}
    if gated:
        env[GATE_ENV] = "1"
    else:
        env.pop(GATE_ENV, None)
    return env


@dataclass
class Proc:
    name: str
    popen: NodeProcess
    buf: bytes = b""
    last_beat: float = field(default_factory=time.monotonic)
    cycle: int = 0
    state: str = "starting"
    ready: bool = False
    fields: dict = field(default_factory=dict)
    finalized: dict | None = None
    role: str = ""
    joint: int | None = None
    pidfd: int | None = None  # readable when the process has exited: death is seen at once
    t_spawn: float = field(default_factory=time.monotonic)
    startup: dict = field(default_factory=dict)  # its start-up phases (s), from its `ready`


@dataclass
class RunResult:
    path: Path
    ok: bool
    reason: str
    cycles: int
    expected_cycles: int
    wall_s: float
    events: list[dict]
    stats: dict
    expected_stop: bool = False  # stopped by the fault the scenario injects (`faults.stopping_nodes`)

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1

    @property
    def periods_not_run(self) -> tuple[int, int]:
        """(skipped, slipped) periods of a realtime emulator (`hil.logfile.events.periods_not_run`)."""
        return periods_not_run(self.events)

    @property
    def tx_refused(self) -> dict[str, int]:
        """Frames the nodes' full transmit queues refused, per bus (`hil.logfile.events.tx_refused`)."""
        return tx_refused(self.events)


class Supervisor:
    def __init__(self, spec: BenchSpec, path: Path, on_status: Callable[[dict], None] | None = None,
                 emulator: bool = True, on_started: Callable[[str], None] | None = None):
        self.spec, self.path = spec, path
        self.on_status = on_status or (lambda _s: None)
        self.on_started = on_started or (lambda _s: None)
        self.emulator = emulator
        self.procs: list[Proc] = []
        self.sel = selectors.DefaultSelector()
        self.events: list[dict] = []
        self.emulator_done = False  # its `done` event came: it has run its last period
        self.reason = ""
        self._stop_requested = False
        self.fault_proc: Proc | None = None
        self.drive_tx: dict[str, object] = {}  # per drive bus: a send-only handle (Estop)

    # -------------------------------------------------------------- processes
    def _spawn(self, name: str, role: str, joint: int | None = None) -> Proc:
        # stdin: the recorder's events, the others' "go"
        t_spawn = time.monotonic()
        p = fork_node(name, role, self.spec, node_env(gated=role != "recorder"), joint=joint,
                      out=self.path if role == "recorder" else None)
        os.set_blocking(p.stdout.fileno(), False)
        proc = Proc(name, p, role=role, joint=joint, t_spawn=t_spawn)
        self.sel.register(p.stdout, selectors.EVENT_READ, proc)
        try:
            proc.pidfd = os.pidfd_open(p.pid)
            self.sel.register(proc.pidfd, selectors.EVENT_READ, proc)
        except (AttributeError, OSError):
            pass  # no pidfd (old kernel): the closing stdout pipe still tells
        self.procs.append(proc)
        return proc

    def _recorder(self) -> Proc | None:
        return next(iter(self._role("recorder")), None)

    def _forward(self, ev: dict) -> None:
        self.events.append(ev)
        if ev.get("event") == Done.name and ev.get("node") == "emulator":
            self.emulator_done = True  # a flag, not a search: a stalling emulator sends thousands of events
        rec = self._recorder()
        if rec is None or rec.popen.stdin is None or rec.popen.poll() is not None:
            return
        try:
            rec.popen.stdin.write((json.dumps(ev) + "\n").encode())
            rec.popen.stdin.flush()
        except (BrokenPipeError, OSError):
            pass

    def _pump(self, timeout: float) -> None:
        for key, _ in self.sel.select(timeout):
            proc: Proc = key.data
            if key.fileobj == proc.pidfd:
                self.sel.unregister(proc.pidfd)
                os.close(proc.pidfd)
                proc.pidfd = None
                proc.popen.poll()  # reap it: its exit code is known from here on
                continue
            try:
                chunk = os.read(key.fd, 65536)
            except BlockingIOError:
                continue
            if not chunk:
                self.sel.unregister(key.fileobj)
                continue
            proc.buf += chunk
            *lines, proc.buf = proc.buf.split(b"\n")
            for line in lines:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                proc.last_beat = time.monotonic()
                if msg.get("type") == "status":
                    proc.cycle = int(msg.get("cycle", proc.cycle))
                    proc.state = msg.get("state", proc.state)
                    proc.fields = msg
                elif msg.get("type") == "event":
                    if msg["event"] == "ready":
                        proc.ready = True
                        proc.startup = startup_phases(proc.t_spawn, msg)
                    elif msg["event"] == "finalized":
                        proc.finalized = msg
                    else:
                        ev = {k: v for k, v in msg.items() if k != "type"}
                        self._forward(ev)

    def _drain(self, procs: list[Proc], timeout: float = 2.0) -> None:
        """Read to the end what exited processes wrote: the pidfd may be seen before the last
        lines in their pipes are read, and those say how far they got."""
        pipes = {id(p.popen.stdout) for p in procs}
        end = time.monotonic() + timeout
        while time.monotonic() < end and any(id(k.fileobj) in pipes for k in self.sel.get_map().values()):
            self._pump(0.05)

    def _check(self, cycle: int | None = None) -> str | None:
        """The first fault: a node that died (exit code not 0) or fell silent, named with the
        bench's `cycle` (default: the node's last reported one). Sets `fault_proc`."""
        now = time.monotonic()
        silent = self.spec.cfg.runtime.heartbeat_timeout_s
        for p in self.procs:
            rc = p.popen.poll()
            why = None
            if rc is not None and rc != 0:
                at = p.cycle if cycle is None else cycle
                fault = next((e for e in reversed(self.events) if e.get("node") == p.name
                              and e.get("event") == "fault"), None) if rc > 0 else None
                if fault is not None:  # the node's own reason, once
                    why = f"{p.name} faulted at cycle {at}: {fault.get('reason', fault.get('message'))}"
                elif rc < 0:
                    why = f"{p.name} died at cycle {at}: killed by {signal.Signals(-rc).name}"
                else:
                    err = p.popen.stderr.read().decode(errors="replace").strip().splitlines() if p.popen.stderr else []
                    why = f"{p.name} died at cycle {at}: {err[-1] if err else f'exit code {rc}'}"
            elif rc is None and now - p.last_beat > silent:
                why = f"{p.name} silent for {now - p.last_beat:.1f} s, since its cycle {p.cycle}"
            if why:
                self.fault_proc = p
                return why
        return None

    def _safe_stop(self, reason: str) -> None:
        """A fault: the dead servo's axis gets Estop at once (its drive's watchdog would
        disarm it too); one `stop` event with the category and the reason goes to the log.
        Every other axis then makes a controlled stop as the nodes are stopped."""
        p, t_detect = self.fault_proc, time.time_ns()
        estop = None
        if p is not None and p.role == "servo" and self.drive_tx:
            joint = self.spec.cfg.joints[p.joint]
            node = joint.node_id
            try:
                if send_within(self.drive_tx[joint.drive_bus], self.estop_frames[node], SHUTDOWN_TX_S):
                    estop = node
            except Exception:  # noqa: BLE001 - the stop goes on whatever the bus does
                pass
        category = StopCategory.CONTROLLED if p is None or p.role != "emulator" else StopCategory.UNCONTROLLED
        self._forward({"event": "stop", "node": "supervisor", "category": int(category),
                       "category_name": category.describe(), "reason": reason,
                       "fault_node": p.name if p else None, "t_detect_ns": t_detect,
                       **({"estop_axis": estop} if estop is not None else {})})

    def _wait_ready(self, proc: Proc, timeout: float = 60.0) -> None:
        deadline = proc.t_spawn + timeout
        while not proc.ready:
            self._pump(0.05)
            if self._stop_requested:  # first: a Ctrl-C between a fork and its setsid reaches that node too
                raise HilError("interrupted while starting")
            why = self._check()
            if why:
                raise HilError(why)
            if time.monotonic() > deadline:
                raise HilError(f"{proc.name} did not become ready within {timeout:.0f} s")
            for p in self.procs:
                p.last_beat = time.monotonic()  # starting (and gated) nodes are not yet heartbeating

    def _go(self, proc: Proc) -> None:
        try:
            proc.popen.stdin.write(b"go\n")
            proc.popen.stdin.close()
        except (BrokenPipeError, OSError):
            pass  # it died: `_check` names it

    @staticmethod
    def _signal(p: Proc, sig: int) -> bool:
        """Signal a still-running node's process group (each node has its own session)."""
        if p.popen.poll() is not None:
            return False
        try:
            os.killpg(p.popen.pid, sig)
        except ProcessLookupError:
            return False
        return True

    def _terminate(self, procs: list[Proc], grace: float = STOP_GRACE_S, working: float | None = None) -> None:
        """SIGTERM, then SIGKILL after `grace`; with `working`, not while a node still reports
        (a status line within the last `working` seconds): it is still at its stop."""
        for p in procs:
            self._signal(p, signal.SIGTERM)
        deadline = time.monotonic() + grace

        def waiting(p: Proc) -> bool:
            now = time.monotonic()
            reporting = working is not None and now - p.last_beat < working
            return p.popen.poll() is None and (now < deadline or reporting)

        while any(waiting(p) for p in procs):
            self._pump(0.02)
        for p in procs:
            if p.popen.poll() is None:
                self._signal(p, signal.SIGKILL)
                p.popen.wait()

    def wait_for_drives(self) -> None:
        """--no-emulator: every configured drive must heartbeat on its drive bus in time."""
        dc, joints = self.spec.drive, self.spec.cfg.joints
        want = {(j.drive_bus, dc.message(f"Axis{j.node_id}_Heartbeat").frame_id): j.node_id for j in joints}
        buses = {b: open_for(self.spec.buses[b], [i for (on, i) in want if on == b]) for b in dict.fromkeys(j.drive_bus for j in joints)}
        rx, seen = BusGroup(buses), set()
        deadline = time.monotonic() + self.spec.cfg.runtime.drive_timeout_s
        try:
            while seen != set(want.values()) and time.monotonic() < deadline and not self._stop_requested:
                got = rx.recv_frame(0.05)
                if got is not None and (got[0], got[1].arbitration_id) in want:
                    seen.add(want[got[0], got[1].arbitration_id])
                self._pump(0.0)
        finally:
            for bus in buses.values():
                bus.shutdown()
        missing = {b: sorted(n for (on, _), n in want.items() if on == b and n not in seen) for b in buses}
        if any(missing.values()):
            on = "; ".join(f"{ids} on {self.spec.buses[b].describe()}" for b, ids in missing.items() if ids)
            raise HilError(
                f"no heartbeat from drive node ids {on} within "
                f"{self.spec.cfg.runtime.drive_timeout_s:g} s (seen: {sorted(seen)}); check power, wiring, "
                "termination, bitrate and each drive's CAN node id")
        self._forward({"event": "drives_found", "node": "supervisor", "axes": sorted(seen)})

    def request_stop(self, *_a) -> None:
        self._stop_requested = True

    # ------------------------------------------------------------------ run
    def _role(self, role: str) -> list[Proc]:
        return [p for p in self.procs if p.role == role]

    def run(self) -> RunResult:
        cfg = self.spec.cfg
        n = cfg.cycles
        t_start = time.monotonic()
        ok = False
        done = 0
        old = {s: signal.signal(s, self.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            # sends only (Estop to a dead servo's axis), so its receive queue stays small; the
            # frames are built now, so that a fault costs a send and no DBC resolution
            self.drive_tx = {b: open_send_only(self.spec.buses[b]) for b in self.spec.drive_buses}
            self.estop_frames = {j.node_id: self.spec.drive.estop(j.node_id) for j in cfg.joints}
            order = [("recorder", "recorder", None)]
            if self.emulator:
                order.append(("emulator", "emulator", None))
            order += [(f"servo{j}", "servo", j) for j in range(cfg.n_joints)]
            order.append(("controller", "controller", None))
            try:
                for name, role, joint in order:
                    self._spawn(name, role, joint)
                for p in self.procs:
                    self._wait_ready(p)
                    if p.role == "recorder" and not self.emulator:
                        self.wait_for_drives()
            except HilError as err:
                if self.fault_proc is None and not self._stop_requested:
                    raise
                self.reason = str(err)  # a node died, or Ctrl-C, while starting: the same safe stop
                return self._stopped(n, t_start, 0)
            t_ready, t_go_ns = time.monotonic(), time.time_ns()
            for p in self.procs[1:]:
                self._go(p)
            self._forward({"event": "bench_started", "node": "supervisor", "mode":
                           LOCKSTEP if self.spec.lockstep else REALTIME, "cycles": n,
                           "startup": {"ready_s": round(t_ready - self.procs[0].t_spawn, 4), "t_go_ns": t_go_ns,
                                       "nodes": {p.name: p.startup for p in self.procs}}})
            self.on_started(f"all {len(self.procs)} nodes up, running")
            workers = self._role("servo") + self._role("controller")
            emu = next(iter(self._role("emulator")), None)
            rate_t, rate_c = time.monotonic(), 0
            # a kill of the recorder, which counts no cycles; the other nodes crash at their own cycle
            kills = [f for f in cfg.faults if f.kind == "kill" and f.node == "recorder"]
            while True:
                self._pump(0.01 if kills else 0.05)
                done = emu.cycle if emu is not None and not self.spec.lockstep else min(p.cycle for p in workers)
                for f in [f for f in kills if done >= f.start_cycle(cfg.period_s)]:  # the run's clock
                    kills.remove(f)
                    self._kill(f.node, done)
                why = self._check(done)
                if why:
                    self.reason = why
                    break
                if self._stop_requested:
                    self.reason = "interrupted (Ctrl-C)"
                    break
                if all(p.popen.poll() == 0 for p in workers):
                    self._drain(workers)  # their last status lines, which can come after the exit is seen
                    ok = all(p.cycle >= n for p in workers)
                    self.reason = "complete" if ok else "nodes stopped before the last cycle"
                    if ok and emu is not None:
                        self._wait_emulator_done()
                    break
                if not self.spec.lockstep and (
                        self.emulator_done
                        or (not self.emulator and all(p.popen.poll() == 0 for p in self._role("servo")))):
                    # realtime: the plant's clock ends the run (or, with real drives, the servos'
                    # count of samples); the controller, which follows them, is then stopped
                    ok, self.reason = True, "complete"
                    break
                cyc = min(p.cycle for p in workers)
                now = time.monotonic()
                if now - rate_t >= 0.5:
                    rate, rate_t, rate_c = (cyc - rate_c) / (now - rate_t), now, cyc
                    self.on_status(self._status_line(cyc, n, rate))
            return self._stopped(n, t_start, done, ok)
        finally:
            self._stop_nodes()
            for s, h in old.items():
                signal.signal(s, h)

    def _wait_emulator_done(self) -> None:
        """The servos and the controller are through their last cycle: the emulator still steps
        the plant over it and sends its ground truth (its `done` event) before it is stopped,
        so a log holds the run's last period, however loaded the machine."""
        deadline = time.monotonic() + self.spec.cfg.runtime.lockstep_timeout_s
        while time.monotonic() < deadline and not self.emulator_done:
            self._pump(0.01)
            if self._check() or self._stop_requested:
                return

    def _stopped(self, n: int, t_start: float, done: int, ok: bool = False) -> RunResult:
        """The end of a run, however it ended: the safe stop, the nodes stopped, the result."""
        self._safe_stop(self.reason)
        if not ok:
            self._forward({"event": "bench_interrupted" if self._stop_requested else "bench_fault",
                           "node": "supervisor", "message": self.reason})
        else:
            self._forward({"event": "bench_complete", "node": "supervisor", "cycles": n})
        self._stop_nodes()
        rec = self._recorder()
        if rec is not None and rec.finalized is None and ok:
            ok, self.reason = False, "the recorder did not confirm a finalized log"
        return RunResult(self.path, ok, self.reason, n if ok else done, n,
                         time.monotonic() - t_start, self.events,
                         (rec.finalized or {}) if rec else {},
                         expected_stop=self.fault_proc is not None and self.fault_proc.name in
                         stopping_nodes(self.spec.cfg, self.spec.lockstep))

    def _kill(self, node: str, cycle: int) -> None:
        """A `kill` fault: SIGKILL to the node, as a crash would end it, once the bench's cycle
        (as the nodes last reported it) has reached the fault's."""
        p = next((p for p in self.procs if p.name == node), None)
        if p is None:
            raise HilError(f"faults: kill: no node {node!r} in this bench")
        self._forward({"event": "fault_injected", "node": "supervisor", "kind": "kill", "target": node,
                       "cycle": cycle})
        self._signal(p, signal.SIGKILL)

    def _stop_nodes(self) -> None:
        """The controller and every servo at once (each servo holds on its own DOB loop for
        `servo.stop_hold_s`, whatever the controller says, then sets its axis IDLE: a
        controlled stop), then the emulator (after the servos' IDLE), the recorder last (it
        drains). Safe to call twice."""
        hold = self.spec.cfg.servo.stop_hold_s
        self._terminate(self._role("controller") + self._role("servo"), STOP_GRACE_S + hold)
        self._terminate(self._role("emulator"))
        rec = self._recorder()
        if rec is not None:
            if rec.popen.stdin:
                try:
                    rec.popen.stdin.close()
                except OSError:
                    pass
            self._terminate([rec], RECORDER_GRACE_S, self.spec.cfg.runtime.heartbeat_timeout_s)
            self._pump(0.0)
        for bus in self.drive_tx.values():
            bus.shutdown()
        self.drive_tx = {}

    def _status_line(self, cyc: int, n: int, rate: float) -> dict:
        emu = next(iter(self._role("emulator")), None)
        stale = sum(int(p.fields.get("stale", 0)) for p in self.procs)
        servos = [p.fields for p in self._role("servo")]
        return {"cycle": cyc, "cycles": n, "rate": rate, "late": int(emu.fields.get("misses", 0)) if emu else 0,
                "stale": stale, "lat_p50_ms": max((f.get("lat_p50_ms", 0.0) for f in servos), default=0.0),
                "lat_max_ms": max((f.get("lat_max_ms", 0.0) for f in servos), default=0.0),
                "frames": self._recorder().fields.get("frames", {}) if self._recorder() else {}}


def startup_phases(t_spawn: float, ready: dict) -> dict:
    """A node's start-up, from its `ready` event (monotonic times, one clock for all processes):
    spawn (`hil up`: the fork; `hil node`: exec, interpreter, the CLI), imports (the role's
    modules; `hil node` also the config and DBCs), bus open (the node's configure: buses
    subscribed, models built)."""
    t0, t1, t2 = ready.get("t_started"), ready.get("t_created"), ready.get("t_ready")
    if None in (t0, t1, t2):
        return {}
    return {"spawn_s": round(t0 - t_spawn, 4), "imports_s": round(t1 - t0, 4), "bus_open_s": round(t2 - t1, 4)}
