"""`hil sweep`: a grid of short in-process runs on Dask, one table row a run whose figures are
exactly `hil inspect --json` of the run's MCAP; an explicit scheduler; failed runs; bad keys."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from hil.sweep import flatten  # `hil inspect --json` as the table's contract flattens it

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ,
       "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
CONTRACT = ["run", "status", "error", "log", "seed"]


def hil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, env=ENV,
                          timeout=timeout, cwd=ROOT, check=False)


def csv_equal(cell: str, value) -> bool:
    if value is None:
        return cell == ""
    if isinstance(value, bool):
        return cell == ("true" if value else "false")
    if isinstance(value, int):
        return int(cell) == value
    if isinstance(value, float):
        return math.isnan(value) and math.isnan(float(cell)) or float(cell) == value
    return cell == value


def read(out: Path) -> tuple[list[str], list[dict], list[dict]]:
    with (out / "sweep.csv").open() as f:
        rd = csv.DictReader(f)
        rows = list(rd)
        header = list(rd.fieldnames)
    table = pq.read_table(out / "sweep.parquet")
    assert table.column_names == header
    return header, rows, table.to_pylist()


def test_sweep_grid_rows_are_inspect_of_each_log(tmp_path):
    out = tmp_path / "sw"
    r = hil("sweep", "paper-fig15", "--set", "duration_s=0.3", "--set", "joints.*.g=300,1000",
            "--set", "control.law=dob,pd", "--jobs", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "hil sweep: 4/4 runs done, 0 failed" in r.stderr  # piped: a line a run
    header, rows, prows = read(out)
    assert header[:8] == [*CONTRACT, "set.duration_s", "set.joints.*.g", "set.control.law"]
    assert len(rows) == len(prows) == 4
    grid = {(300, "dob"), (300, "pd"), (1000, "dob"), (1000, "pd")}
    assert {(int(r["set.joints.*.g"]), r["set.control.law"]) for r in rows} == grid
    assert {(p["set.joints.*.g"], p["set.control.law"]) for p in prows} == grid
    assert len({r["run"] for r in rows}) == 4 and all(r["run"].startswith("r00") for r in rows)
    for row, prow in zip(rows, prows):
        assert (row["status"], row["error"], row["seed"]) == ("ok", "", "0")
        assert prow["run"] == row["run"] and prow["status"] == "ok" and prow["seed"] == 0
        assert row["log"] == f"runs/{row['run']}.mcap" and (out / row["log"]).is_file()
    for row, prow in zip(rows[:2], prows[:2]):  # the figures are `hil inspect --json` of the row's log
        ins = hil("inspect", "--json", str(out / row["log"]))
        assert ins.returncode == 0, ins.stderr
        rep = flatten(json.loads(ins.stdout))
        figures = [c for c in header if c not in CONTRACT and not c.startswith("set.")]
        assert set(rep) <= set(figures)  # every leaf; the others are other runs' (a pd run has no DOB lag)
        assert all(row[k] == "" and prow[k] is None for k in set(figures) - set(rep))
        assert len(figures) > 100 and "deviation.joint.shoulder.max" in figures
        for k, v in rep.items():
            assert csv_equal(row[k], v), (k, row[k], v)
            assert prow[k] == v or (isinstance(v, float) and math.isnan(v) and math.isnan(prow[k])), k
        # the overrides reached the run: its recorded config is the grid point's
        assert rep["run.law"] == row["set.control.law"] and rep["duration_s"] == pytest.approx(0.3)
        if row["set.control.law"] == "dob":
            assert rep["dob.shoulder.g_rad_s"] == float(row["set.joints.*.g"])
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["scenario"] == "paper-fig15" and doc["seeds"] == 1 and doc["hil_version"] and doc["started"]
    assert [a["key"] for a in doc["axes"]] == ["duration_s", "joints.*.g", "control.law"]
    assert (out / "plots" / "deviation.joint.shoulder.max.png").stat().st_size > 1000
    assert r.stdout.splitlines()[0].split()[:2] == ["run", "status"]  # the summary table


@pytest.fixture
def cluster(monkeypatch):
    """A loopback-only Dask cluster of daemonic workers (Dask's default), closed afterwards."""
    from distributed import LocalCluster

    monkeypatch.setenv("PYTHONPATH", ENV["PYTHONPATH"])  # the spawned workers import hil
    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                     dashboard_address=None, silence_logs=logging.ERROR)
    try:
        yield c
    finally:
        c.close()


def test_sweep_on_a_scheduler_with_seeds(tmp_path, cluster):
    out = tmp_path / "sw"
    assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    r = hil("sweep", "paper-fig15", "--set", "duration_s=0.3", "--set", "emulator.payload.mass=0,2",
            "--seeds", "2", "--scheduler", cluster.scheduler_address, "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"scheduler {cluster.scheduler_address}" in r.stderr
    _, rows, prows = read(out)
    assert sorted((float(r["set.emulator.payload.mass"]), int(r["seed"])) for r in rows) == \
        [(0, 0), (0, 1), (2, 0), (2, 1)]
    for row, prow in zip(rows, prows):
        assert row["status"] == "ok" and (out / row["log"]).is_file()
        assert int(row["run.seed"]) == prow["run.seed"] == int(row["seed"])  # the seed is the run's
        assert row["run"].endswith(f"-seed={row['seed']}")
    # mass 2 kg tracks worse than none, whatever the seed
    dev = {(float(r["set.emulator.payload.mass"]), r["seed"]): float(r["deviation.joint.shoulder.max"])
           for r in rows}
    assert all(dev[(2.0, s)] > dev[(0.0, s)] for s in ("0", "1"))


def test_a_failed_run_is_a_row_and_the_others_complete(tmp_path):
    out = tmp_path / "sw"
    # 0.1 ms for a lockstep input is less than a cycle: that run stops on a lockstep timeout
    r = hil("sweep", "paper-fig15", "--set", "duration_s=0.3", "--set", "runtime.lockstep_timeout_s=3,0.0001",
            "--set", "joints.*.g=500,700", "--jobs", "2", "--out", str(out))
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    _, rows, prows = read(out)
    assert len(rows) == 4
    for row, prow in zip(rows, prows):
        failed = float(row["set.runtime.lockstep_timeout_s"]) < 0.001
        assert row["status"] == prow["status"] == ("failed" if failed else "ok")
        if failed:
            assert "missing" in row["error"] and "\n" not in row["error"]
        else:
            assert row["error"] == "" and int(row["cycles"]) == 300
    assert "hil sweep: 4/4 runs done, 2 failed" in r.stderr


@pytest.mark.parametrize("arg, named", [
    ("joints.*.gg=100,300", "joints.*.gg"),
    ("joints.7.g=100", "joints.7.g"),
    ("emulator.payload.mass=1,-1", "emulator.payload.mass"),
])
def test_a_bad_key_or_value_is_one_line_before_anything_runs(tmp_path, arg, named):
    out = tmp_path / "sw"
    r = hil("sweep", "paper-fig15", "--set", arg, "--out", str(out), timeout=60)
    assert r.returncode == 2
    assert r.stderr.startswith("hil: error: ") and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert named in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()  # nothing ran


def test_the_shipped_sweep_plans_its_grid(tmp_path):
    from hil.sweep import load_sweep, prepare, sweep_names

    assert "g-tradeoff" in sweep_names()
    prep = prepare(load_sweep("g-tradeoff"), tmp_path / "sw")
    assert len(prep.runs) == 15 and not (tmp_path / "sw").exists()
    gs = sorted({r.settings["joints.*.g"] for r in prep.runs})
    assert gs == [100, 300, 700, 1500, 3000]
    for r in prep.runs:
        assert r.config["duration_s"] <= 2.0
        assert {j["g"] for j in r.config["joints"]} == {r.settings["joints.*.g"]}
        noise = {j["plant"]["encoder_noise_counts"] for j in r.config["joints"]}
        assert noise == {r.settings["joints.*.plant.encoder_noise_counts"]}


def test_paper_compare_measures_the_dob_against_its_baselines(tmp_path):
    """The shipped paper-compare sweep, whole, on the local engine: 4 payloads x 4 laws, and
    the paper's claim read off its table (every figure checked against the run's own log)."""
    from hil.analysis import inspect_log

    out = tmp_path / "pc"
    r = hil("sweep", "paper-compare", "--jobs", "2", "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr
    _, rows, _ = read(out)
    grid = {(float(x["set.emulator.payload.mass"]), x["set.control.law"]): x for x in rows}
    assert len(rows) == 16 and {law for _, law in grid} == {"dob", "pd", "pd_gravity", "computed_torque"}
    for x in rows:
        report = flatten(inspect_log(out / x["log"]))  # what `hil inspect --json` computes from the log
        assert report["run.law"] == x["run.law"] == x["set.control.law"]
        dev = {k: v for k, v in report.items() if k.startswith("deviation.")}
        assert dev and all(csv_equal(x[k], v) for k, v in dev.items())

    def worst(x: dict) -> float:
        return max(float(v) for k, v in x.items() if k.startswith("deviation.joint.") and k.endswith(".max"))

    for mass in (0.0, 1.0, 2.0, 3.0):
        dob, ct = worst(grid[mass, "dob"]), worst(grid[mass, "computed_torque"])
        assert dob < ct / 5, (mass, dob, ct)  # robust where inverse dynamics is not
    ct = [worst(grid[m, "computed_torque"]) for m in (0.0, 1.0, 2.0, 3.0)]
    assert ct == sorted(ct)  # inverse dynamics degrades with the payload it does not know
