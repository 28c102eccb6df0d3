"""An emulator that falls behind (descheduled, a GC, a slow step) must not fault the frames that
came on time: a real drive's CAN controller takes each frame as it arrives, so its watchdog is
fed at the frame's arrival, and it expires only if no frame arrived within the timeout.

Tier 1: the core on a stepped clock, frames stamped with their arrival (`hil.emulator.core`).
Tier 2: a realtime `hil node emulator --free-run` on the udp backend in a private network
namespace, two axes armed and fed every 10 ms by a stock ODrive client (ODrive's DBC,
`tests/odrive_client.py`), the emulator stopped (SIGSTOP) for 150 ms while the feeds go on; and
the control: the feeds stop for 150 ms, the emulator running, and the watchdog trips.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import pytest

from firmware_sim.odrive import AxisError, AxisState, ControlMode
from hil import config
from hil.emulator.core import EmulatorCore
from hil.errors import NodeFault
from hil.logfile import events as ev
from hil.runtime.spec import BenchSpec
from tests.conftest import netns_prefix
from tests.odrive_client import (
    CLOSED_LOOP,
    IDLE,
    PASSTHROUGH,
    TORQUE_CONTROL,
    VELOCITY_CONTROL,
    WATCHDOG_TIMER_EXPIRED,
    Client,
    load_db,
)
from tests.test_cores import decoded, feed, spec

ROOT = Path(__file__).resolve().parents[1]
STALL_S = 0.15  # longer than the watchdog's 0.1 s
FEED_S = 0.01  # the client's setpoint period
# where the stall catches the emulator: waiting on the bus for a period's torques (until T/4
# before the next deadline; there the runner used to judge the period, and the watchdogs, on
# the first frame it read after the stall, the others still queued), asleep to a deadline, running
STALL_AT = ("bus", "timer", "cpu")
SYSCALLS = {"x86_64": {"bus": {7, 23, 270, 271}, "timer": {35, 230}},  # poll, select, pselect6, ppoll;
            "aarch64": {"bus": {72, 73}, "timer": {101, 115}}}  # nanosleep, clock_nanosleep


# ---------------------------------------------------------------------------- tier 1
def realtime_core() -> tuple:
    """A realtime emulator standing in for real drives (`free_run`), axis 0 armed in torque
    control at t = 0, its cycles started (sample 0 due at 2 ms)."""
    sp = spec(lockstep=False)
    emu = EmulatorCore(sp, free_run=True)
    node = sp.cfg.joints[0].node_id
    for m in (sp.drive.set_controller_mode(node, ControlMode.TORQUE_CONTROL, 1),
              sp.drive.set_axis_state(node, AxisState.CLOSED_LOOP_CONTROL)):
        feed(emu, "drive", m, 0.0)
    assert emu.running and emu.axes[0].torque_enabled and emu.t0 is not None  # the cycles started
    return sp, emu


def torques(sp, times: list[float], value: float = 0.0) -> list:
    """Set_Input_Torque frames to axis 0, stamped with their arrival times."""
    out = []
    for t in times:
        m = sp.drive.set_input_torque(sp.cfg.joints[0].node_id, value)
        m.timestamp = t
        out.append(m)
    return out


def run(emu, frames: list, until: float, now: float = 0.0) -> None:
    """The runner, keeping up from `now` on: the core polled at each of its wake-ups up to
    `until`, every frame that has arrived by then handed over first (`frames`, in arrival
    order, consumed)."""
    while (t := max(now, emu.next_wakeup())) <= until:
        hand_over(emu, frames, t)
        emu.poll(t)


def hand_over(emu, frames: list, now: float) -> None:
    while frames and frames[0].timestamp <= now:
        emu.on_frame("drive", frames.pop(0))


def watchdog_trips(sp, emu) -> list[dict]:
    """The heartbeats of axis 0 sent since the last call that report the watchdog's error."""
    hb = sp.drive.message(f"Axis{sp.cfg.joints[0].node_id}_Heartbeat").frame_id
    return [sig for name, sig in decoded(sp.drive, [f for f in emu.take() if f[1].arbitration_id == hb])
            if sig["Axis_Error"] & AxisError.WATCHDOG_TIMER_EXPIRED]


def test_a_stalled_core_judges_the_watchdog_on_the_frames_that_came_meanwhile():
    """Fed every 10 ms; then 150 ms without a poll while the feeds go on coming. Handed the
    queued frames (as they came, stamped on time) and polled at the late time, the axis is
    still armed; the missed periods are skipped, and it goes on."""
    sp, emu = realtime_core()
    frames = torques(sp, [0.01 * i for i in range(1, 60)])
    run(emu, frames, 0.2)
    while not emu.collecting:  # the stall comes while it collects a period's torques
        hand_over(emu, frames, t := emu.next_wakeup())
        emu.poll(t)
    k, late = emu.k, emu.next_wakeup() + STALL_S  # no poll meanwhile; the feeds queue
    assert emu.behind(late)  # the runner must hand over what is queued before it polls
    hand_over(emu, frames, late)
    emu.poll(late)
    assert emu.k == k + 1 and emu.axes[0].armed and emu.axes[0].error == 0  # judged: still fed
    run(emu, frames, 0.55, now=late)
    assert emu.axes[0].armed and emu.axes[0].error == 0 and watchdog_trips(sp, emu) == []
    assert emu.skipped >= 140 and emu.k > k + 150  # the stall's periods integrated, never sampled


def test_feeds_that_stop_trip_the_watchdog_after_its_timeout_and_not_before():
    sp, emu = realtime_core()
    frames = torques(sp, [0.01 * i for i in range(1, 21)])  # the last feed arrives at 0.2 s
    timeout = sp.cfg.emulator.drive.watchdog_timeout_s
    T = sp.cfg.period_s
    run(emu, frames, 0.2 + timeout - T)
    assert emu.axes[0].armed and watchdog_trips(sp, emu) == []
    run(emu, frames, 0.2 + timeout + 2 * T)  # the period the watchdog expires in steps by then
    assert not emu.axes[0].armed and emu.axes[0].error == AxisError.WATCHDOG_TIMER_EXPIRED
    assert watchdog_trips(sp, emu)  # said at once
    assert [e for e in emu.events if isinstance(e, ev.AxisStateChanged)][-1].error == AxisError.WATCHDOG_TIMER_EXPIRED


def test_a_feed_that_came_after_the_expiry_finds_the_axis_disarmed_however_late_it_is_read():
    """The feeds stop for 150 ms and resume while the core is stalled: read together at the
    end, the first one after the gap came after the watchdog had expired, so the axis is
    disarmed, as a real drive would have been at 100 ms."""
    sp, emu = realtime_core()
    frames = torques(sp, [0.01 * i for i in range(1, 21)] + [0.35 + 0.01 * i for i in range(6)])
    run(emu, frames, 0.2)
    hand_over(emu, frames, 0.41)  # stalled from 0.2 s to 0.41 s
    emu.poll(0.41)
    assert not emu.axes[0].armed and emu.axes[0].error == AxisError.WATCHDOG_TIMER_EXPIRED
    run(emu, frames, 0.42, now=0.41)
    assert watchdog_trips(sp, emu)


def test_a_torque_read_late_counts_for_its_period_by_when_it_came():
    """Read only after the period's cutoff (T/4 before the next deadline): a torque that came
    before it drives the period; one that came after is late, the period keeps the previous
    setpoint, and it acts from the next period."""
    sp, emu = realtime_core()
    T = sp.cfg.period_s
    run(emu, [], emu.t0 + 0.5 * T)  # sample 0 out, its truth (none) at mid-period: collecting
    assert emu.sampled and emu.collecting and emu.k == 0
    cutoff = emu.cutoff()
    frames = torques(sp, [cutoff - 1e-5], 0.02)
    now = cutoff + 5 * T  # stalled past the cutoff
    hand_over(emu, frames, now)
    emu.poll(now)
    assert emu.k == 1 and emu.late == 0 and emu.axes[0].torque_target == pytest.approx(0.02)
    emu.poll(now)  # the periods it was late are skipped
    assert emu.k == 5 and emu.skipped == 4 and not emu.sampled and emu.next_wakeup() <= now
    emu.poll(now)  # the one due is sampled, at the next poll (the runner's urgent part)
    assert emu.sampled
    emu.poll(now)  # past its mid-period too
    assert emu.collecting
    cutoff = emu.cutoff()
    frames = torques(sp, [cutoff + 1e-5], 0.04)
    now = cutoff + 3 * T
    hand_over(emu, frames, now)
    emu.poll(now)
    assert emu.k == 6 and emu.late == 1
    assert emu.axes[0].torque_target == pytest.approx(0.02)  # the period kept the previous setpoint
    assert emu.axes[0].input_torque == pytest.approx(0.04)  # for the next period



def test_a_runner_slower_than_real_time_moves_the_schedule_instead_of_chasing_it():
    """Each catch-up costs time too: a runner that finds a backlog that has not shrunk since the
    last catch-up cannot catch up by integrating (each period would cost one), so the schedule
    moves, logged; a one-off stall's backlog shrinks, and is integrated."""
    sp, emu = realtime_core()
    T, t0 = sp.cfg.period_s, emu.t0

    def between_cycles(at: float) -> None:  # the runner's catch-up, before the next sample
        emu.catch_up(at)
        assert not emu.sampled

    between_cycles(t0 + 150.5 * T)  # a stall: integrated
    between_cycles(t0 + 190.5 * T)  # the backlog shrank (40 < 150): integrated
    assert (emu.k, emu.skipped, emu.slipped) == (190, 190, 0)
    emu.catch_up(t0 + 190.5 * T)  # caught up
    between_cycles(t0 + 194.5 * T)  # then slower than real time: 4, 5
    between_cycles(t0 + 199.5 * T)
    assert (emu.k, emu.skipped, emu.slipped) == (194, 194, 5) and emu.t0 == pytest.approx(t0 + 5 * T)
    assert emu.events[-1] == ev.Slipped(cycle=194, count=5, shift_s=pytest.approx(5 * T))
    assert emu.next_wakeup() == pytest.approx(t0 + 199 * T)  # sample 194, on the moved schedule
    assert emu.status()["misses"] == 199

def test_a_lockstep_timeout_is_judged_after_what_came_before_it():
    """Lockstep: the torques came, but the runner stalled past the lockstep timeout before
    reading them: `behind` says to hand them over first, and the cycle goes on, no fault."""
    sp = spec()
    emu = EmulatorCore(sp)
    dc = sp.drive
    for j in sp.cfg.joints:
        for m in (dc.set_controller_mode(j.node_id, ControlMode.TORQUE_CONTROL, 1),
                  dc.set_axis_state(j.node_id, AxisState.CLOSED_LOOP_CONTROL)):
            feed(emu, "drive", m, 0.0)
    assert emu.k == 0 and emu.sampled
    late = 1.0 + sp.cfg.runtime.lockstep_timeout_s
    assert not emu.behind(0.5) and emu.behind(late)
    for j in sp.cfg.joints:
        m = dc.set_input_torque(j.node_id, 0.0)
        m.timestamp = 0.001
        emu.on_frame("drive", m)
    emu.poll(late)
    assert emu.k == 1
    with pytest.raises(NodeFault, match="lockstep timeout"):  # nothing came: the fault
        emu.poll(late + sp.cfg.runtime.lockstep_timeout_s)


# ---------------------------------------------------------------------------- tier 2
def _rig_main() -> None:
    """Run in the namespace (`python -m tests.test_emulator_stall`): start the emulator, arm axis
    0 in torque control and axis 1 in velocity control (holding the shoulder), feed both every
    10 ms, stall the emulator, then stop feeding; print what was seen as JSON."""
    cfg, _ = config.load("paper-fig15")
    drive = BenchSpec.build(cfg, {"*": "udp"}).buses["drive"]
    result: dict = {"timeout_s": cfg.emulator.drive.watchdog_timeout_s}
    with tempfile.TemporaryFile("w+") as out:
        emu = subprocess.Popen([sys.executable, "-m", "hil.cli", "node", "emulator", "paper-fig15", "--bus", "udp",
                                "--free-run"], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
        try:
            with can.Bus(interface="hil_udp", channel=drive.channel, port=drive.port) as bus:
                rig = Rig(bus, load_db(), emu.pid)
                rig.arm()
                result["stalls"] = [rig.stall(at) for at in STALL_AT]
                result["control"] = rig.silence(STALL_S)
        finally:
            if emu.poll() is None:  # our child: stopped or not, it stops now
                emu.send_signal(signal.SIGCONT)
                emu.terminate()
                try:
                    emu.wait(10)
                except subprocess.TimeoutExpired:
                    emu.kill()
                    emu.wait()
            out.seek(0)
            result["emulator_events"] = [ln for ln in out.read().splitlines() if '"type": "status"' not in ln][-40:]
            print(json.dumps(result, default=float))


class Rig:
    """The client's loop: a feed to each axis every 10 ms on an absolute schedule (while
    `feeding`), the axes' heartbeats read in between."""

    def __init__(self, bus, db, pid: int):
        self.bus, self.pid = bus, pid
        self.axes = {0: Client(bus, db, 0), 1: Client(bus, db, 1)}
        self.feeding = True
        self.feeds = 0
        self.next_feed = self.last_feed = time.monotonic()
        self.heartbeats: list[tuple[float, int, int, int]] = []  # (monotonic, node, state, error)
        self.hb_id = {db.get_message_by_name(f"Axis{n}_Heartbeat").frame_id: n for n in self.axes}
        self.hb_msg = db.get_message_by_name("Axis0_Heartbeat")

    def feed(self) -> None:
        self.axes[0].send("Set_Input_Torque", Input_Torque=0.0)
        self.axes[1].send("Set_Input_Vel", Input_Vel=0.0, Input_Torque_FF=0.0)

    def arm(self) -> None:
        """Both axes into closed loop, error-free (again, after a trip)."""
        self.run_until(lambda: all(self.state(n) is not None for n in self.axes), 30.0)  # powered on
        for (n, c), mode in zip(self.axes.items(), (TORQUE_CONTROL, VELOCITY_CONTROL)):
            if self.state(n) != (CLOSED_LOOP, 0):
                c.send("Clear_Errors", Identify=0)
                c.send("Set_Controller_Mode", Control_Mode=mode, Input_Mode=PASSTHROUGH)
                c.send("Set_Axis_State", Axis_Requested_State=CLOSED_LOOP)
        self.run_until(lambda: all(self.state(n) == (CLOSED_LOOP, 0) for n in self.axes), 5.0)
        self.run(0.1)

    def state(self, node: int) -> tuple[int, int] | None:
        """(state, error) of its latest heartbeat."""
        hb = [(s, e) for _, n, s, e in self.heartbeats if n == node]
        return hb[-1] if hb else None

    def _feed_due(self) -> None:
        now = time.monotonic()
        if self.feeding and now >= self.next_feed:
            self.feed()
            self.feeds += 1
            self.last_feed = now
            self.next_feed += FEED_S
            if self.next_feed < now:  # never a burst to catch up: the client itself was late
                self.next_feed = now + FEED_S

    def _step(self, until: float) -> None:
        self._feed_due()
        wake = min(until, self.next_feed) if self.feeding else until
        msg = self.bus.recv(timeout=max(0.0, wake - time.monotonic()))
        if msg is not None and msg.arbitration_id in self.hb_id:
            sig = self.hb_msg.decode(bytes(msg.data), decode_choices=False)
            t = msg.timestamp - time.time() + time.monotonic()  # its kernel receive time, monotonic
            self.heartbeats.append((t, self.hb_id[msg.arbitration_id], int(sig["Axis_State"]), int(sig["Axis_Error"])))

    def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._step(end)

    def run_until(self, pred, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() >= end:
                raise AssertionError(f"not within {timeout} s; heartbeats: {self.heartbeats[-6:]}")
            self._step(min(end, time.monotonic() + 0.01))

    def _proc(self, name: str) -> str:
        try:
            with open(f"/proc/{self.pid}/{name}") as f:
                return f.read()
        except OSError:
            return ""

    def where(self) -> str:
        """What the emulator is doing: "bus" (blocked on a socket: collecting a period's torques),
        "timer" (sleeping to a deadline or mid-period), "cpu" (running), from its /proc entry."""
        if self._proc("syscall").startswith("running"):
            return "cpu"
        wchan = self._proc("wchan")
        return "bus" if "poll" in wchan else "timer" if "sleep" in wchan else wchan

    def _stopped_at(self) -> str:
        """Where the stopped emulator stopped: in which system call (its number), or "cpu"."""
        end = time.monotonic() + 0.1
        while self._proc("stat").rpartition(")")[2].split()[:1] != ["T"] and time.monotonic() < end:
            pass
        nr = self._proc("syscall").split()[:1]
        if nr == ["-1"]:
            return "cpu"
        calls = SYSCALLS.get(platform.machine(), {})
        return next((at for at, nrs in calls.items() if nr and int(nr[0]) in nrs), "unknown" if calls else "any")

    def _stop(self, at: str) -> str:
        """SIGSTOP the emulator once it is `at` (`where`), and stopped there (its system call);
        else let it go at once and try again, feeding meanwhile, for at most 3 s."""
        end = time.monotonic() + 3.0
        while True:
            self._feed_due()
            if self.where() != at and time.monotonic() < end:
                continue
            os.kill(self.pid, signal.SIGSTOP)
            found = self._stopped_at()
            if found in (at, "any") or time.monotonic() >= end:
                return found
            os.kill(self.pid, signal.SIGCONT)

    def stall(self, at: str) -> dict:
        """Stop the emulator for STALL_S once it is `at` (`_stop`), feeding throughout; SIGCONT,
        then read its heartbeats until each axis has sent a few. Returns the heartbeats from the
        stall on that were not armed and error-free; re-arms."""
        fed = self.feeds
        self.run_until(lambda: self.feeds > fed, 1.0)  # just fed
        t_look = time.monotonic()
        try:
            found = self._stop(at)
            t_stop = time.monotonic()
            self.run(STALL_S)
        finally:
            os.kill(self.pid, signal.SIGCONT)
        t_cont = time.monotonic()
        self.run_until(lambda: all(sum(t > t_cont and n == node for t, n, _, _ in self.heartbeats) >= 3
                                   for node in self.axes), 10.0)
        self.run(0.05)
        bad = [hb[1:] for hb in self.heartbeats if hb[0] >= t_look and hb[2:] != (CLOSED_LOOP, 0)]
        self.arm()
        return {"at": at, "found": found, "stalled_s": t_cont - t_stop, "bad": bad[:3]}

    def silence(self, seconds: float) -> dict:
        """No feed for `seconds`, the emulator running: when each axis first reported an error or
        left closed loop, after the last feed."""
        self.feeding = False
        t_last = self.last_feed
        self.run(seconds)
        trips: dict = {}
        for t, n, s, e in self.heartbeats:
            if t >= t_last and n not in trips and (s, e) != (CLOSED_LOOP, 0):
                trips[n] = {"after_s": t - t_last, "state": s, "error": e}
        return trips


@pytest.mark.multiprocess
@pytest.mark.skipif(not netns_prefix(), reason="needs unshare -n: the drives and their client must share a "
                    "private network namespace")
def test_a_stalled_realtime_emulator_keeps_the_axes_the_feeds_kept_alive():
    p = subprocess.Popen([*netns_prefix(), sys.executable, "-m", "tests.test_emulator_stall"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:  # the rig and its emulator: their own process group
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, err
    r = json.loads(out)
    events = "\n".join(r["emulator_events"])
    for s in r["stalls"]:
        assert s["stalled_s"] >= STALL_S, s
        assert s["bad"] == [], (s, events)  # every axis still CLOSED_LOOP_CONTROL, no error
    timeout = r["timeout_s"]
    assert set(r["control"]) == {"0", "1"}, (r["control"], events)
    for trip in r["control"].values():
        assert trip["state"] == IDLE and trip["error"] & WATCHDOG_TIMER_EXPIRED, trip
        assert timeout <= trip["after_s"] < timeout + 0.1, trip  # at its timeout, not before


if __name__ == "__main__":
    _rig_main()
