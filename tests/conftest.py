"""Shared helpers: run bench commands in a private network namespace, and never leak a process."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from functools import lru_cache

import pytest


@lru_cache(maxsize=1)
def netns_prefix() -> tuple[str, ...]:
    """`unshare -n` with lo up, where we may; otherwise nothing (the udp backend is loopback-pinned)."""
    if shutil.which("unshare") is None:
        return ()
    r = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True)
    return ("unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"') if r.returncode == 0 else ()


# bash: `wait_ready LOG PID`, until the node started in the background with its status lines
# in LOG has said it is ready (its buses open and filtered), 60 s at most, or has ended
WAIT_READY_SH = (  # prepend it to a script, after its format()
    "wait_ready() { for _ in $(seq 600); do grep -q '\"event\": \"ready\"' \"$1\" && return 0; "
    "kill -0 \"$2\" 2>/dev/null || return 1; sleep 0.1; done; return 1; }")


def hil_argv(*args: str) -> list[str]:
    return [*netns_prefix(), sys.executable, "-m", "hil.cli", *args]


class Bench:
    """A started command in its own session, killed (the whole group) if the test fails. Its
    stdout and stderr are read as they come, so a test can wait for a line (`wait_for`)."""

    def __init__(self, argv: list[str]):
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  start_new_session=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self.err_t: list[float] = []  # when each stderr line was read (time.monotonic)
        self._new_line = threading.Condition()
        self._readers = [threading.Thread(target=self._read, args=(f, buf), daemon=True)
                         for f, buf in ((self.p.stdout, self.out), (self.p.stderr, self.err))]
        for t in self._readers:
            t.start()

    def _read(self, stream, buf: list[str]) -> None:
        for line in iter(stream.readline, ""):
            with self._new_line:
                buf.append(line)
                if buf is self.err:
                    self.err_t.append(time.monotonic())
                self._new_line.notify_all()
        with self._new_line:
            self._new_line.notify_all()

    def wait_for(self, text: str, timeout: float = 120) -> str:
        """The first stderr line holding `text`, once it is there; fails at `timeout`, or at once
        if the command ends without it. The timeout only bounds the wait."""
        deadline = time.monotonic() + timeout
        with self._new_line:
            while True:
                line = next((ln for ln in self.err if text in ln), None)
                if line is not None:
                    return line
                ended = self.p.poll() is not None and not any(t.is_alive() for t in self._readers)
                left = deadline - time.monotonic()
                if ended or left <= 0:
                    pytest.fail(f"no {text!r} on stderr ({'it ended' if ended else f'{timeout:.0f} s'}): "
                                + "".join(self.err))
                self._new_line.wait(min(left, 0.5))

    def seen_at(self, text: str) -> float | None:
        """When the first stderr line holding `text` was read (time.monotonic), if it was."""
        with self._new_line:
            return next((t for ln, t in zip(self.err, self.err_t) if text in ln), None)

    def wait(self, timeout: float = 180) -> subprocess.CompletedProcess:
        try:
            self.p.wait(timeout=timeout)
            for t in self._readers:
                t.join(timeout=30)
        finally:
            self.kill()
        out, err = "".join(self.out), "".join(self.err)
        return subprocess.CompletedProcess(self.p.args, self.p.returncode, out, err)

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except ProcessLookupError:
            pass

    def kill(self) -> None:
        if self.p.poll() is None:
            self.signal(signal.SIGKILL)
            self.p.wait()
        else:  # the leader is gone; make sure nothing of its group survives
            self.signal(signal.SIGKILL)


@pytest.fixture
def bench():
    started: list[Bench] = []

    def start(*args: str) -> Bench:
        b = Bench(hil_argv(*args))
        started.append(b)
        return b

    yield start
    for b in started:
        b.kill()


def run_hil(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return Bench(hil_argv(*args)).wait(timeout)


def up_log(out, *args: str, timeout: float = 180):
    """`hil up ARGS --out OUT`, which must succeed: the path of its log."""
    from pathlib import Path

    r = run_hil("up", *args, "--out", str(out), timeout=timeout)
    assert r.returncode == 0, r.stderr
    return Path(r.stdout.strip().splitlines()[-1])


def inspect_json(path: str, timeout: float = 120) -> dict:
    """`hil inspect --json PATH`, which must succeed: the report."""
    r = subprocess.run([sys.executable, "-m", "hil.cli", "inspect", "--json", path], capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def one_drive_bus(cfg):
    """`cfg` with every drive on the `drive` bus: for the tests of a core's logic, which does not
    depend on the bus plan (tests/test_buses.py tests the plans)."""
    for j in cfg.joints:
        j.drive_bus = "drive"
    return cfg


def drive_payloads(path) -> dict[int, list[bytes]]:
    """The drive buses of a lockstep log, per ID: every payload from the first encoder sample on
    (bring-up heartbeats are paced by the wall clock), heartbeats left out. Two lockstep runs of
    one scenario, seed and data ID give the same."""
    from hil.analysis import load

    buses = load(path).buses
    drive = {fid: fr for bus, by_id in buses.items() if bus.startswith("drive") for fid, fr in by_id.items()}
    t0 = min(fr.t[0] for fid, fr in drive.items() if fid & 0x1F == 0x09)
    return {fid: [bytes(row) for row, t in zip(fr.data, fr.t) if t >= t0 and fid & 0x1F != 0x01]
            for fid, fr in drive.items()}
