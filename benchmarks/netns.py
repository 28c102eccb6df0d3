"""Run a benchmark script inside a private network namespace, where it may (`unshare -n` as
root): its udp buses then meet nothing else on the host, and it meets nothing of theirs."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

FLAG = "--in-netns"


def enter() -> None:
    """Re-execute this script in a fresh network namespace with lo up, once; a no-op where
    that is not permitted, or inside it already (argv carries FLAG, which the script's argument
    parser must accept and ignore)."""
    if FLAG in sys.argv or os.geteuid() != 0:
        return
    if subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode != 0:
        return
    os.execvp("unshare", ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"',
                          sys.executable, *sys.argv, FLAG])


def parser(doc: str, duration: float | None = None, repeat: int | None = None) -> argparse.ArgumentParser:
    """A benchmark's argument parser: its docstring as help, FLAG accepted and hidden, and
    `--duration` (simulated seconds a run) and `--repeat` where the script takes them."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(FLAG, action="store_true", help=argparse.SUPPRESS)
    if duration is not None:
        ap.add_argument("--duration", type=float, default=duration, help="simulated seconds a run")
    if repeat is not None:
        ap.add_argument("--repeat", type=int, default=repeat, help="runs of each kind, alternating")
    return ap
