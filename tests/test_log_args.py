"""Commands that read logs take them as users give them: several (a shell glob's matches), a
directory, or none (the newest in logs/). The README's own commands must keep working after
the demo has run twice."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tests.conftest import up_log


def hil(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=180, env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> tuple[Path, list[Path]]:
    """The demo run twice into ./logs of a fresh directory, as the README's user does."""
    home = tmp_path_factory.mktemp("user")
    logs = [up_log(home / "logs", "paper-fig15", "--engine", "inproc", "--duration", "0.3", *extra)
            for extra in ((), ("--no-dob",))]
    return home, logs


def test_a_glob_with_two_matches_is_read_as_two_logs(two_runs):
    home, logs = two_runs
    r = hil("inspect", "--json", *map(str, logs), cwd=home)
    assert r.returncode == 0, r.stderr
    reports = json.loads(r.stdout)
    assert [x["log"] for x in reports] == [str(p) for p in logs]
    r = hil("check", *map(str, logs), "--junit", "report.xml", cwd=home)
    assert r.returncode == 1, r.stderr  # the --no-dob run fails fig15's deviation limits
    root = ET.parse(home / "report.xml").getroot()
    assert root.tag == "testsuites" and [s.get("name") for s in root] == [f"hil check {p.name}" for p in logs]
    fails = [int(s.get("failures")) for s in root]
    assert fails[0] == 0 and fails[1] == r.stdout.split(f"{logs[1]}:")[1].count("FAIL ") > 0


def test_a_directory_or_nothing(two_runs):
    home, logs = two_runs
    r = hil("inspect", "--json", "logs", cwd=home)
    assert r.returncode == 0 and len(json.loads(r.stdout)) == 2, r.stderr
    r = hil("inspect", "--json", cwd=home)  # none named: the newest in logs/
    assert r.returncode == 0 and json.loads(r.stdout)["log"].endswith(logs[-1].name), r.stderr
    r = hil("export", "--out", "run.log", cwd=home)
    assert r.returncode == 0 and (home / "run.log").stat().st_size > 0, r.stderr


def test_what_cannot_be_read_as_asked_is_one_line(two_runs, tmp_path):
    home, logs = two_runs
    for args, cwd, needle in ((("export", *map(str, logs)), home, "export takes one log, got 2"),
                              (("inspect",), tmp_path, "no log named and none in logs/"),
                              (("check", str(tmp_path)), tmp_path, "no .mcap log in it")):
        r = hil(*args, cwd=cwd)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_hil_config_prints_the_config_a_log_ran_with(two_runs):
    import yaml

    from hil import config

    home, logs = two_runs
    r = hil("config", cwd=home)  # the newest: the --duration 0.3 run
    assert r.returncode == 0, r.stderr
    ran = config.from_dict(yaml.safe_load(r.stdout), "log")
    assert ran.name == "paper-fig15" and ran.duration_s == 0.3


def test_hil_up_quiet_gives_only_the_path(tmp_path):
    """log=$(hil up -q ...): stdout is the log's path alone, and stderr is empty on success."""
    r = hil("up", "-q", "paper-fig15", "--engine", "inproc", "--duration", "0.05", "--out", "logs", cwd=tmp_path)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    (log,) = (tmp_path / "logs").glob("*.mcap")
    assert r.stdout == f"{Path('logs') / log.name}\n"
