"""The README's quickstart and the commands it gives next, run as written (its code blocks,
read from the file), twice in a row in a fresh directory: after the second demo run the globs
match two logs, and every command must still work."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import netns_prefix

pytestmark = pytest.mark.multiprocess

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_commands() -> list[str]:
    """The demo (the quickstart's first line, after its install) and the follow-up block."""
    blocks = re.findall(r"```sh\n(.*?)```", README.read_text(), re.S)
    quick, then = blocks[0], blocks[1]
    demo = quick.splitlines()[0].split("#")[0].split("&&", 1)[1].strip()
    follow = [ln.split("#")[0].strip() for ln in then.splitlines() if ln.split("#")[0].strip()]
    assert demo.startswith("hil up") and follow, (demo, follow)
    return [demo, *follow]


def test_the_readme_commands_work_as_written_twice_in_a_row(tmp_path):
    bindir = tmp_path / "bin"  # `hil` as the README types it, whatever PATH the suite runs with
    bindir.mkdir()
    shim = bindir / "hil"
    shim.write_text(f'#!/bin/sh\nexec {sys.executable} -m hil.cli "$@"\n')
    shim.chmod(0o755)
    home = tmp_path / "user"
    home.mkdir()
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}",
           "PYTHONPATH": str(README.parent) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    commands = readme_commands()
    for run in (1, 2):
        for cmd in commands:
            r = subprocess.run([*netns_prefix(), "sh", "-c", cmd], cwd=home, env=env, capture_output=True,
                               text=True, timeout=300)
            assert r.returncode == 0, f"run {run}: {cmd}: {r.stderr}"
            assert "Traceback" not in r.stderr, (cmd, r.stderr)
    assert len(list((home / "logs").glob("paper-fig15-*.mcap"))) == 2
    assert (home / "run.log").stat().st_size > 0 and list((home / "plots").glob("compare-*.png"))
