"""`--rt`: ask the kernel for realtime treatment where permitted, and say what was granted.

SCHED_FIFO at a per-role priority (the emulator's clock highest) and locked memory (no page
faults in the loop once a page is in); the CPUs the node may run on are reported. Each
request that is refused is reported, never fatal: the bench still runs, and the log says
what it ran with.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import functools
import os

# The recorder stays a normal process: as a realtime one that falls behind, it would run
# flat out catching up and push the realtime class into the kernel's RT throttling (seen:
# a 410 ms stall of the whole loop). Starved, it drops frames instead, and they are counted.
PRIORITY = {"emulator": 80, "servo": 70, "controller": 60}
# The emulator's work between samples (ground truth, torque collection, the plant step) gates
# the next sample, and so the whole next cycle: a step held up by the controller makes the
# sample late, its torques late, its step late again, a cascade of late cycles. It runs above
# the controller (an AccRef late runs one servo cycle stale, no more) and below the servos,
# whose torques it waits for anyway; only the sample itself is urgent (benchmarks/README.md
# has the figures against 55, below the controller).
EMULATOR_BETWEEN_SAMPLES = 65
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
# A node is forked from the supervisor: locking all of its mappings at once would copy every
# page it shares with the supervisor (about 120 MB a node here, and 0.35 s of start-up), most
# of which the loop never touches. MCL_ONFAULT locks each page as it is first touched, so
# the loop's working set, touched during bring-up, stays in (benchmarks/README.md has the
# figures).
MLOCK_FLAGS = MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT


def fifo_priority() -> int | None:
    """This process's SCHED_FIFO priority, None when it is not SCHED_FIFO."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            return os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        pass
    return None


def set_fifo_priority(prio: int) -> None:
    os.sched_setparam(0, os.sched_param(prio))


def apply_rt(role: str) -> dict[str, str]:
    got: dict[str, str] = {}
    prio = PRIORITY.get(role)
    if prio is None:
        got["sched"] = "unchanged (not a realtime role)"
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            got["sched"] = f"SCHED_FIFO {prio}"
        except (PermissionError, OSError) as exc:
            got["sched"] = f"SCHED_OTHER (SCHED_FIFO refused: {exc.strerror or exc}; needs root, "
            "CAP_SYS_NICE or an RLIMIT_RTPRIO)"
    got["affinity"] = ",".join(map(str, sorted(os.sched_getaffinity(0))))  # what the node may run on
    got["mlock"] = lock_memory()
    return got


def lock_memory() -> str:
    """Lock this process's memory as `--rt` does (`MLOCK_FLAGS`); what was granted, in words."""
    libc = _libc()
    if libc.mlockall(MLOCK_FLAGS) == 0:
        return "locked as touched"
    if ctypes.get_errno() == errno.EINVAL and libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        return "locked"  # a kernel before Linux 4.4, without MCL_ONFAULT: all of it at once
    return f"not locked ({os.strerror(ctypes.get_errno())}; raise RLIMIT_MEMLOCK)"


def leave_rt() -> None:
    """Back to a normal process, memory unlocked: for a node's exit, after its last frame.
    The kernel frees a node's address space in its exit at its priority, tens of ms with
    locked memory here: at SCHED_FIFO that starves the nodes still running (seen: the
    emulator's heartbeats and the recorder's NodeStatus 30-80 ms late at every run's end, and a
    drive's watchdog expiring on it)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError):
        pass
    _libc().munlockall()


@functools.cache
def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
