"""The node processes of `hil up`, forked from the supervisor.

The supervisor has already imported what every node shares (python-can, cantools, the
config, the codecs) and built the run's spec, DBCs resolved: a forked node starts from
there and imports only its own role's modules (Pinocchio for the emulator and the
controller, the MCAP writer for the recorder). Starting six interpreters instead, each
importing all of it, costs each node about half a second of CPU, on a machine with two
cores. A forked node is as separate a process as an exec'd one: its own session, its own
stdio pipes to the supervisor, the parent-death signal, nothing shared after the fork.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

from hil.errors import HilError
from hil.runtime.spec import BenchSpec

UNKNOWN_EXIT = 255  # the exit code of a node reaped by someone else


class NodeProcess:
    """A forked node: the part of `subprocess.Popen` the supervisor uses (pid, stdin, stdout,
    stderr as binary pipes; poll, wait, returncode: negative for a signal)."""

    def __init__(self, pid: int, stdin, stdout, stderr):
        self.pid, self.stdin, self.stdout, self.stderr = pid, stdin, stdout, stderr
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: gone, its status unknown
                self.returncode = UNKNOWN_EXIT
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"node {self.pid}", timeout)
            time.sleep(0.005)
        return self.returncode


def fork_node(name: str, role: str, spec: BenchSpec, env: dict[str, str], *, joint: int | None = None,
              out: Path | None = None) -> NodeProcess:
    """Fork the node `name` of `role` on `spec`, with `env` as its environment; `ps` and `top`
    show it as hil-<name>."""
    pipes = [os.pipe() for _ in range(3)]  # stdin, stdout, stderr: (read end, write end)
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the node; it never returns
        code = 1
        try:
            os.setsid()
            _set_name(f"hil-{name}")
            for s in (signal.SIGINT, signal.SIGTERM):
                signal.signal(s, signal.SIG_DFL)  # the supervisor's; the node installs its own
            for fd, (r, w) in zip((0, 1, 2), pipes):
                os.dup2(r if fd == 0 else w, fd)
            os.closerange(3, os.sysconf("SC_OPEN_MAX"))  # no supervisor socket or pipe stays open here
            os.environ.clear()
            os.environ.update(env)
            code = _run(role, spec, joint, out)
        except HilError as err:
            os.write(2, f"hil: error: {err}\n".encode())
            code = 3
        except BaseException:  # noqa: BLE001 - the node's own crash: its traceback, for the supervisor
            os.write(2, traceback.format_exc().encode())
        finally:
            os._exit(code)
    (r_in, w_in), (r_out, w_out), (r_err, w_err) = pipes
    for fd in (r_in, w_out, w_err):
        os.close(fd)
    return NodeProcess(pid, os.fdopen(w_in, "wb"), os.fdopen(r_out, "rb", buffering=0),
                       os.fdopen(r_err, "rb"))


def _run(role: str, spec: BenchSpec, joint: int | None, out: Path | None) -> int:
    from hil.bench.roles import make_node

    t_started = time.monotonic()
    # fresh stdio objects on the new descriptors (the inherited ones may hold the parent's buffers)
    sys.stdin = open(0, "r", closefd=False)
    sys.stdout = open(1, "w", closefd=False)
    sys.stderr = open(2, "w", closefd=False)
    n = make_node(role, spec, joint=joint, out=out, events_in=sys.stdin if role == "recorder" else None,
                  serve_after=role == "emulator")
    n.rt, n.t_started = spec.rt, t_started
    code = n.main()
    sys.stdout.flush()
    return code


PR_SET_NAME = 15  # linux/prctl.h


def _set_name(name: str) -> None:
    """The process's name (/proc/<pid>/comm, at most 15 bytes), as ps and top show it."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass
