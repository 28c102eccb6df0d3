"""`hil check`: limit patterns on the inspect report, limits files, JUnit XML, and the CLI on a real log."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from hil.tools.check import CheckResult, check_report, limits_for, write_junit
from hil.errors import ConfigError, HilError
from tests.conftest import run_hil, up_log

REPORT = {
    "cycles": 500,
    "duration_s": 0.5,
    "run": {"cycles": "500", "limits": [{"key": "frames.lost", "op": "==", "value": 0.0},
                                        {"key": "deviation.joint.*.final", "op": "<=", "value": 1e-4}]},
    "buses": {
        "control": {"frames": 4702, "load_pct": 85.4, "over_capacity": False,
                    "messages": {"SimTick": {"frames": 500, "load_pct": 7.8},
                                 "AccRef_J0": {"frames": 500, "load_pct": 5.3}}},
        "drive": {"frames": 4047, "load_pct": 71.1, "over_capacity": False,
                  "messages": {"Axis0_Heartbeat": {"frames": 343, "load_pct": 1.3}}},
    },
    "timing": {"period_ms": {"mean": 1.0, "p99": 1.2, "max": 2.5}, "deadline_misses": 0},
    "frames": {"lost": 0, "corrupt": 2},
    "deviation": {"joint": {"base_yaw": {"rms": 1e-5, "max": 3e-5, "final": 0.0},
                            "shoulder": {"rms": 7e-5, "max": 2.5e-4, "final": 4e-6},
                            "elbow": {"rms": 6e-5, "max": 1.8e-4, "final": 2e-4}},
                  "task": {"pos_rms_m": 0.001, "pos_max_m": None}},
    "warnings": ["w0", "w1"],
    "events": [{"event": "start", "n": 1}, {"event": "stop", "n": 2}],
}


def lim(key: str, op: str, value: float) -> dict:
    return {"key": key, "op": op, "value": value}


def check1(key: str, op: str, value: float, report: dict = REPORT) -> list[CheckResult]:
    return check_report(report, [lim(key, op, value)])


# ------------------------------------------------------------------ patterns
def test_plain_key_pass_and_fail():
    [r] = check1("frames.lost", "==", 0)
    assert (r.key, r.pattern, r.op, r.threshold, r.value, r.ok) == ("frames.lost", "frames.lost", "==", 0.0, 0.0, True)
    assert r.message == ""
    [r] = check1("frames.corrupt", "==", 0)
    assert not r.ok and r.value == 2.0 and r.message
    [r] = check1("cycles", ">=", 500)  # a top-level key
    assert r.ok and r.key == "cycles"


def test_wildcard_expands_to_every_key_at_its_level():
    rs = check1("deviation.joint.*.final", "<=", 1e-4)
    assert [r.key for r in rs] == ["deviation.joint.base_yaw.final", "deviation.joint.shoulder.final",
                                   "deviation.joint.elbow.final"]  # in the report's order
    assert [r.ok for r in rs] == [True, True, False]
    assert all(r.pattern == "deviation.joint.*.final" for r in rs)
    assert rs[2].value == 2e-4


def test_several_wildcards_and_levels():
    rs = check1("buses.*.messages.*.load_pct", "<", 10)
    assert {r.key for r in rs} == {"buses.control.messages.SimTick.load_pct",
                                   "buses.control.messages.AccRef_J0.load_pct",
                                   "buses.drive.messages.Axis0_Heartbeat.load_pct"}
    assert all(r.ok for r in rs)
    rs = check1("*.*.p99", "<", 2)  # wildcard first: timing.period_ms.p99
    assert [(r.key, r.ok) for r in rs] == [("timing.period_ms.p99", True)]


def test_wildcard_is_one_level_exactly():
    # '*' is not '**': deviation.*.final would need deviation.<x>.final, which does not exist
    [r] = check1("deviation.*.final", "<=", 1)
    assert not r.ok and r.value is None and "no such key" in r.message and r.key == "deviation.*.final"
    # and it does not match the level itself: buses.* are mappings, not numbers
    rs = check1("buses.*", "<", 1)
    assert len(rs) == 2 and not any(r.ok for r in rs) and all("not a number" in r.message for r in rs)


def test_wildcard_branches_without_the_rest_are_not_matches():
    rs = check1("buses.*.messages.SimTick.frames", "==", 500)
    assert [(r.key, r.ok) for r in rs] == [("buses.control.messages.SimTick.frames", True)]


def test_lists_by_index_and_wildcard():
    [r] = check1("events.1.n", "==", 2)
    assert r.ok and r.key == "events.1.n"
    rs = check1("events.*.n", ">", 0)
    assert [r.key for r in rs] == ["events.0.n", "events.1.n"] and all(r.ok for r in rs)
    [r] = check1("events.7.n", ">", 0)
    assert not r.ok and "no such key" in r.message


@pytest.mark.parametrize("key", ["frames.missing", "deviation.joint.wrist.final", "nothing",
                                 "deviation.joint.*.nope", "frames.lost.deeper", "deviation.nope.*.final"])
def test_missing_keys_fail_never_pass(key):
    for op in ("<=", "<", ">=", ">", "=="):
        [r] = check1(key, op, 1)
        assert not r.ok and r.value is None and r.key == key
        assert r.message.startswith("no such key"), r.message
        line = r.describe()
        assert key in line and op in line and "no such key" in line and "\n" not in line


def test_missing_key_says_what_there_is():
    [r] = check1("deviation.joint.wrist.final", "<", 1)
    assert "wrist" in r.message and "base_yaw" in r.message and "elbow" in r.message


@pytest.mark.parametrize("key,why", [("run.cycles", "'500'"),  # a string, even a numeric one
                                     ("buses.control.over_capacity", "false"),  # booleans are not numbers
                                     ("deviation.task.pos_max_m", "null"),
                                     ("timing.period_ms", "mapping"),
                                     ("warnings", "list")])
def test_non_numeric_values_fail(key, why):
    [r] = check1(key, "<=", 1e9)
    assert not r.ok and r.value is None and "not a number" in r.message and why in r.message


def test_nan_fails_for_every_op():
    rep = {"x": math.nan}
    for op in ("<=", "<", ">=", ">", "=="):
        [r] = check_report(rep, [lim("x", op, 0)])
        assert not r.ok and "NaN" in r.message


@pytest.mark.parametrize("op,thr,ok", [
    ("<=", 0.0001, True), ("<=", 0.0002, True), ("<=", 0.00009, False),
    ("<", 0.0002, True), ("<", 0.0001, False),
    (">=", 0.0001, True), (">=", 0.00011, False),
    (">", 0.00009, True), (">", 0.0001, False),
    ("==", 0.0001, True), ("==", 0.0001000001, False),
])
def test_every_op(op, thr, ok):
    [r] = check_report({"a": {"b": 0.0001}}, [lim("a.b", op, thr)])
    assert r.ok is ok and r.op == op and r.threshold == thr


def test_int_values_and_results_in_limit_order():
    rs = check_report(REPORT, [lim("frames.corrupt", "<", 3), lim("cycles", "==", 500), lim("nope", "<", 1)])
    assert [(r.key, r.ok) for r in rs] == [("frames.corrupt", True), ("cycles", True), ("nope", False)]
    assert all(isinstance(r.value, float) for r in rs[:2])


def test_describe_is_one_line_with_key_value_op_threshold():
    [r] = check1("frames.corrupt", "==", 0)
    assert r.describe() == "frames.corrupt = 2 == 0: limit not met"
    r = check1("deviation.joint.*.final", "<=", 1e-4)[2]
    assert r.describe() == "deviation.joint.elbow.final = 0.0002 <= 0.0001  [deviation.joint.*.final]: limit not met"
    # a failing value that prints like its threshold is shown in full
    [r] = check_report({"v": 1.00000001e-4}, [lim("v", "<=", 1e-4)])
    assert repr(1.00000001e-4) in r.describe()


# ------------------------------------------------------------------ limits files
def test_limits_default_to_the_logs(tmp_path):
    assert limits_for(REPORT, None) == REPORT["run"]["limits"]
    with pytest.raises(HilError, match="--limits"):
        limits_for({"run": {}}, None)
    with pytest.raises(HilError, match="no limits"):
        limits_for({"run": {"limits": []}}, None)


def test_limits_file_list_or_mapping(tmp_path):
    entries = [lim("frames.lost", "==", 0), lim("deviation.joint.*.max", "<", 0.01)]
    a = tmp_path / "a.yaml"
    a.write_text(yaml.safe_dump(entries))
    b = tmp_path / "b.yaml"
    b.write_text(yaml.safe_dump({"limits": entries}))
    want = [{"key": "frames.lost", "op": "==", "value": 0.0}, {"key": "deviation.joint.*.max", "op": "<", "value": 0.01}]
    assert limits_for(REPORT, a) == want and limits_for(REPORT, b) == want
    # a scenario file works as a limits file (its other keys are ignored)
    scen = Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "paper-fig15.yaml"
    assert {"key": "frames.lost", "op": "==", "value": 0.0} in limits_for(REPORT, scen)


def test_limits_scientific_value_without_a_dot(tmp_path):
    # PyYAML (YAML 1.1) reads 1e-4 without a dot as a string; it is taken as the number it spells
    f = tmp_path / "l.yaml"
    f.write_text('- {key: frames.lost, op: "<=", value: 1e-4}\n')
    assert limits_for(REPORT, f) == [{"key": "frames.lost", "op": "<=", "value": 1e-4}]


@pytest.mark.parametrize("text,where", [
    ('- {key: a, op: "<", value: 1}\n- {key: b, op: "<", value: 1}\n- {key: c, op: "=<", value: 1}\n',
     "limits[2].op"),
    ('- {key: a, op: "<", value: 1}\n- {key: b, op: "<"}\n', "limits[1].value"),
    ('- {key: a, op: "<", value: abc}\n', "limits[0].value"),
    ('- {key: a, op: "<", value: true}\n', "limits[0].value"),
    ('- {op: "<", value: 1}\n', "limits[0].key"),
    ('- {key: "a..b", op: "<", value: 1}\n', "limits[0].key"),
    ('- {key: 3, op: "<", value: 1}\n', "limits[0].key"),
    ('- {key: a, op: "<", value: 1, vlaue: 2}\n', "limits[0].vlaue"),
    ('- frames.lost < 0\n', "limits[0]"),
    ('limits: {key: a}\n', "limits"),
    ('limit: []\n', "limits"),
    ('', "limits"),
])
def test_bad_limits_name_the_entry(tmp_path, text, where):
    f = tmp_path / "l.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        limits_for(REPORT, f)
    assert ei.value.key_path == where
    assert "\n" not in str(ei.value)


def test_bad_limits_in_the_log_are_named_too():
    with pytest.raises(ConfigError) as ei:
        limits_for({"run": {"limits": [lim("a", "<", 1), {"key": "b", "op": "!=", "value": 1}]}}, None)
    assert ei.value.key_path == "limits[1].op"


def test_limits_file_errors_are_one_line(tmp_path):
    with pytest.raises(HilError) as ei:
        limits_for(REPORT, tmp_path / "nope.yaml")
    assert "nope.yaml" in str(ei.value) and "no such" in str(ei.value) and "\n" not in str(ei.value)
    bad = tmp_path / "bad.yaml"
    bad.write_text("limits: [\n  {key: a\n")
    with pytest.raises(HilError) as ei:
        limits_for(REPORT, bad)
    assert "not valid YAML" in str(ei.value) and "\n" not in str(ei.value)
    empty = tmp_path / "empty.yaml"
    empty.write_text("limits: []\n")
    with pytest.raises(HilError, match="nothing to check"):
        limits_for(REPORT, empty)


# ------------------------------------------------------------------ JUnit
def test_junit_structure(tmp_path):
    rs = check_report(REPORT, [lim("deviation.joint.*.final", "<=", 1e-4), lim("frames.lost", "==", 0),
                               lim("frames.nope", "<", 1), lim("run.cycles", "==", 500)])
    out = tmp_path / "sub" / "junit.xml"
    write_junit(rs, out, suite="hil check run.mcap")
    assert out.read_bytes().startswith(b"<?xml")
    root = ET.parse(out).getroot()
    assert root.tag == "testsuite"  # the root, as GitLab and Jenkins accept it
    assert root.get("name") == "hil check run.mcap"
    assert root.get("tests") == "6" and root.get("failures") == "3" and root.get("errors") == "0"
    cases = root.findall("testcase")
    assert len(cases) == 6 and all(c.get("classname") == "hil.check" for c in cases)
    assert [c.get("name") for c in cases] == [
        "deviation.joint.base_yaw.final <= 0.0001", "deviation.joint.shoulder.final <= 0.0001",
        "deviation.joint.elbow.final <= 0.0001", "frames.lost == 0", "frames.nope < 1", "run.cycles == 500"]
    failed = {c.get("name"): c.find("failure") for c in cases if c.find("failure") is not None}
    assert set(failed) == {"deviation.joint.elbow.final <= 0.0001", "frames.nope < 1", "run.cycles == 500"}
    assert "limit not met" in failed["deviation.joint.elbow.final <= 0.0001"].get("message")
    assert "no such key" in failed["frames.nope < 1"].get("message")
    assert "not a number" in failed["run.cycles == 500"].get("message")
    for c in cases:  # a JUnit testcase holds failure before system-out, nothing else
        assert [ch.tag for ch in c] in (["system-out"], ["failure", "system-out"])
    assert int(root.get("tests")) == len(cases) and int(root.get("failures")) == len(failed)


def test_junit_empty_and_escaping(tmp_path):
    out = tmp_path / "j.xml"
    write_junit([], out, suite='odd <suite> & "name"')
    root = ET.parse(out).getroot()
    assert root.get("name") == 'odd <suite> & "name"' and root.get("tests") == "0" and not list(root)


# ------------------------------------------------------------------ CLI on a real log
@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    return up_log(tmp_path_factory.mktemp("check"), "paper-fig15", "--lockstep", "--bus", "udp", "--duration", "0.3")


@pytest.mark.multiprocess
def test_cli_check_pass_and_fail(log, tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump({"limits": [
        lim("frames.lost", "==", 0), lim("frames.corrupt", "==", 0), lim("cycles", "==", 300),
        lim("deviation.joint.*.max", "<", 0.5), lim("buses.*.frames", ">", 0)]}))
    r = run_hil("check", str(log), "--limits", str(good), "--junit", str(tmp_path / "good.xml"))
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines and all(ln.startswith("PASS ") for ln in lines)
    assert any("deviation.joint.elbow.max" in ln for ln in lines)  # wildcards expanded to the joints
    assert "0 failed" in r.stderr
    root = ET.parse(tmp_path / "good.xml").getroot()
    assert root.get("failures") == "0" and int(root.get("tests")) == len(lines)

    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump([lim("frames.lost", "<", 0), lim("cycles", "==", 300),
                                   lim("deviation.joint.wrist.final", "<", 1)]))
    r = run_hil("check", str(log), "--limits", str(bad), "--junit", str(tmp_path / "bad.xml"))
    assert r.returncode == 1, r.stdout + r.stderr
    fails = [ln for ln in r.stdout.splitlines() if ln.startswith("FAIL ")]
    assert len(fails) == 2
    assert fails[0].startswith("FAIL frames.lost = 0 < 0") and "no such key" in fails[1]
    assert "1 passed, 2 failed" in r.stderr
    root = ET.parse(tmp_path / "bad.xml").getroot()
    assert root.get("tests") == "3" and root.get("failures") == "2"
    assert len(root.findall("testcase/failure")) == 2


@pytest.mark.multiprocess
def test_cli_check_uses_the_logs_limits_and_reports_bad_files(log, tmp_path):
    # the scenario's own limits, recorded in the log: a result per limit (the '*' per joint)
    r = run_hil("check", str(log))
    assert r.returncode in (0, 1), r.stderr
    lines = r.stdout.strip().splitlines()
    # 3 per-joint finals, lost, corrupt; and the default bus limits, load and RTA, per real bus
    assert len(lines) == 5 + 2 * 3 and all(ln.startswith(("PASS ", "FAIL ")) for ln in lines)
    assert {ln.split()[1] for ln in lines} >= {"frames.lost", "frames.corrupt", "deviation.joint.elbow.final",
                                               "buses.drive1.load_pct", "buses.control.rta.frames_late"}
    # a bad limits file: exit 2, one line naming the entry
    bad = tmp_path / "bad.yaml"
    bad.write_text('- {key: frames.lost, op: "<", value: 0}\n- {key: frames.lost, op: "~", value: 0}\n')
    r = run_hil("check", str(log), "--limits", str(bad))
    assert r.returncode == 2 and "limits[1].op" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_hil("check", str(log), "--limits", str(tmp_path / "missing.yaml"))
    assert r.returncode == 2 and "missing.yaml" in r.stderr and len(r.stderr.strip().splitlines()) == 1
