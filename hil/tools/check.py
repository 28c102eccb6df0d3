"""`hil check`: limits on the `hil inspect --json` report, for CI.

A limit is `{key, op, value}`: `key` is a dot path into the report (`frames.lost`,
`deviation.joint.elbow.final`); a `*` segment matches exactly one level, any key there (or any
element of a list), and may appear several times (`buses.*.messages.*.load_pct`). Numeric
segments index lists. A wildcard expands like a glob: every concrete path that resolves to the
end is checked, branches that lack the rest of the path are not matches.

Nothing passes silently: a pattern that matches nothing is a FAIL ("no such key"), and so is a
value that is not a number (a string, a mapping, null, true/false, NaN).
"""

from __future__ import annotations

import math
import operator
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, HilError

OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt, "==": operator.eq}
_OPS_TEXT = "one of " + ", ".join(OPS)


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.6g}"


@dataclass
class CheckResult:
    key: str  # the concrete key path (the pattern itself when it matched nothing)
    pattern: str  # the limit's key, wildcards and all
    op: str
    threshold: float
    value: float | None
    ok: bool
    message: str  # why it failed; "" when it passed

    def describe(self) -> str:
        """One line: key, value, op, threshold, and why when it failed."""
        val, thr = _num(self.value), _num(self.threshold)
        if self.value is not None and self.value != self.threshold and val == thr:
            # do not print a FAIL as "0.0001 <= 0.0001": show both in full
            val, thr = repr(self.value), repr(self.threshold)
        line = f"{self.key} = {val} {self.op} {thr}" if self.value is not None else \
            f"{self.key} {self.op} {thr}"
        if self.pattern != self.key:
            line += f"  [{self.pattern}]"
        return line + (f": {self.message}" if self.message else "")


# ------------------------------------------------------------------ limits
def limits_for(report: dict, path: Path | None) -> list[dict]:
    """The limits to apply: from the YAML file `path` (a list of {key, op, value}, or a mapping
    with a `limits:` list, such as a scenario file) when given, else the scenario's limits that
    the log recorded (`run.limits`). Validated; a bad entry raises ConfigError naming it
    (`limits[2].op`)."""
    if path is not None:
        entries = _read_limits_file(Path(path))
    else:
        run = report.get("run") if isinstance(report, dict) else None
        if not isinstance(run, dict) or "limits" not in run:
            raise HilError("the log records no limits (run.limits); pass --limits FILE")
        entries = run["limits"]
        if not isinstance(entries, list):
            raise ConfigError("run.limits", "a list of {key, op, value}", type(entries).__name__)
        if not entries:
            raise HilError("the log's scenario defines no limits, so there is nothing to check; "
                           "pass --limits FILE")
    return [_validate(i, e) for i, e in enumerate(entries)]


def _read_limits_file(path: Path) -> list:
    import yaml

    if not path.exists():
        raise HilError(f"{path}: no such limits file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise HilError(f"{path}: cannot read the limits file ({exc.__class__.__name__}: {exc})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}, column {where.column + 1}" if where is not None else ""
        what = getattr(exc, "problem", None) or exc.__class__.__name__
        raise HilError(f"{path}: not valid YAML{at}: {what}") from None
    if isinstance(doc, dict):
        if "limits" not in doc:
            raise ConfigError("limits", f"{path.name} to be a list of {{key, op, value}} or a mapping "
                                        "with a 'limits:' list", f"a mapping with {sorted(map(str, doc))}")
        doc = doc["limits"]
    if not isinstance(doc, list):
        raise ConfigError("limits", "a list of {key, op, value}",
                          "nothing (empty file)" if doc is None else type(doc).__name__)
    if not doc:
        raise HilError(f"{path}: no limits in the file, so there is nothing to check")
    return doc


def _validate(i: int, e: Any) -> dict:
    where = f"limits[{i}]"
    if not isinstance(e, dict):
        raise ConfigError(where, "a mapping {key, op, value}", e)
    extra = sorted(set(map(str, e)) - {"key", "op", "value"})
    if extra:
        raise ConfigError(f"{where}.{extra[0]}", "only key, op and value")
    key = e.get("key")
    if not isinstance(key, str) or not key.strip():
        raise ConfigError(f"{where}.key", "a key path such as deviation.joint.*.final", key)
    key = key.strip()
    if any(not seg for seg in key.split(".")):
        raise ConfigError(f"{where}.key", "a dot path without empty segments", key)
    op = e.get("op")
    if op not in OPS:
        raise ConfigError(f"{where}.op", _OPS_TEXT, op)
    value = e.get("value")
    if isinstance(value, str):  # PyYAML reads `1e-4` (no dot) as a string: take it as the number it is
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"{where}.value", "a number", e.get("value")) from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        raise ConfigError(f"{where}.value", "a number", value)
    return {"key": key, "op": op, "value": float(value)}


# ------------------------------------------------------------------ check
class _Missing(Exception):
    def __init__(self, why: str):
        self.why = why


def _children(node: Any) -> list[tuple[str, Any]]:
    if isinstance(node, dict):
        return [(str(k), v) for k, v in node.items()]
    if isinstance(node, list):
        return [(str(i), v) for i, v in enumerate(node)]
    return []


def _match(node: Any, segs: list[str], prefix: list[str]) -> list[tuple[str, Any]]:
    """Every (concrete path, value) that `segs` reaches from `node`. Raises _Missing with the
    reason when nothing matches along a path without wildcards."""
    if not segs:
        return [(".".join(prefix), node)]
    seg, rest = segs[0], segs[1:]
    here = ".".join(prefix) or "the report"
    if seg == "*":
        kids = _children(node)
        if not kids:
            raise _Missing(f"{here} has no keys to match '*'" if isinstance(node, (dict, list))
                           else f"{here} is a value ({_short(node)}), not a mapping")
        out: list[tuple[str, Any]] = []
        whys = []
        for k, v in kids:
            try:
                out += _match(v, rest, prefix + [k])
            except _Missing as m:
                whys.append(m.why)
        if not out:
            raise _Missing(whys[0] if len(set(whys)) == 1 else f"no key under {here} has {'.'.join(rest)}")
        return out
    if isinstance(node, dict):
        if seg not in node:
            have = ", ".join(sorted(map(str, node))[:12]) + (", ..." if len(node) > 12 else "")
            raise _Missing(f"{here} has no key {seg!r} (it has: {have or 'nothing'})")
        return _match(node[seg], rest, prefix + [seg])
    if isinstance(node, list):
        if not seg.isdigit() or int(seg) >= len(node):
            raise _Missing(f"{here} is a list of {len(node)}; {seg!r} is not an index of it")
        return _match(node[int(seg)], rest, prefix + [seg])
    raise _Missing(f"{here} is a value ({_short(node)}), it has no key {seg!r}")


def _short(v: Any) -> str:
    s = repr(v) if not isinstance(v, (dict, list)) else ("a mapping" if isinstance(v, dict) else "a list")
    return s if len(s) <= 40 else s[:37] + "..."


def _numeric(v: Any) -> tuple[float | None, str]:
    if isinstance(v, bool):
        return None, f"not a number: {str(v).lower()}"
    if isinstance(v, (int, float)):
        f = float(v)
        if math.isnan(f):
            return None, "not a number: NaN"
        return f, ""
    if v is None:
        return None, "not a number: null (the figure could not be computed)"
    return None, f"not a number: {_short(v)}"


def check_report(report: dict, limits: list[dict]) -> list[CheckResult]:
    """One result per concrete key each limit's pattern matches (one FAIL when it matches none),
    in the order of the limits and, within a pattern, of the report."""
    results: list[CheckResult] = []
    for lim in limits:
        pattern, op, thr = lim["key"], lim["op"], float(lim["value"])
        cmp = OPS[op]
        try:
            matches = _match(report, pattern.split("."), [])
        except _Missing as m:
            results.append(CheckResult(pattern, pattern, op, thr, None, False, f"no such key: {m.why}"))
            continue
        for key, raw in matches:
            value, why = _numeric(raw)
            if value is None:
                results.append(CheckResult(key, pattern, op, thr, None, False, why))
                continue
            ok = bool(cmp(value, thr))
            results.append(CheckResult(key, pattern, op, thr, value, ok, "" if ok else "limit not met"))
    return results


# ------------------------------------------------------------------ JUnit
def _testcase_name(r: CheckResult) -> str:
    return f"{r.key} {r.op} {_num(r.threshold)}"


def write_junit(results: list[CheckResult], path: Path, suite: str,
                more: list[tuple[str, list[CheckResult]]] = ()) -> None:
    """JUnit XML as GitLab and Jenkins read it: one <testsuite> (the root) with one <testcase>
    per result, classname "hil.check", a <failure> for each failed one, and the one-line
    description in <system-out>. With `more` suites (several logs), a <testsuites> root."""
    path = Path(path)
    suites = [(suite, results), *more]
    root = ET.Element("testsuites") if more else None
    for name, rs in suites:
        failures = sum(not r.ok for r in rs)
        attrs = {"name": name, "tests": str(len(rs)), "failures": str(failures), "errors": "0", "skipped": "0",
                 "time": "0"}
        ts = ET.SubElement(root, "testsuite", attrs) if root is not None else ET.Element("testsuite", attrs)
        for r in rs:
            tc = ET.SubElement(ts, "testcase", {"classname": "hil.check", "name": _testcase_name(r), "time": "0"})
            if not r.ok:
                kind = ("missing-key" if r.message.startswith("no such key") else
                        "not-a-number" if r.value is None else "limit")
                f = ET.SubElement(tc, "failure", {"message": r.describe(), "type": kind})
                f.text = r.describe()
            ET.SubElement(tc, "system-out").text = r.describe()
    tree = ET.ElementTree(root if root is not None else ts)
    ET.indent(tree)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tree.write(path, encoding="utf-8", xml_declaration=True)
    except OSError as exc:
        raise HilError(f"{path}: cannot write the JUnit file ({exc.strerror or exc})") from None


# ------------------------------------------------------------------ the log itself
def integrity_results(report: dict) -> list[CheckResult]:
    """Failures of the log itself, which no limit can pass: damaged chunks, messages that do not
    parse, a log cut short, and fewer cycles than the run's scenario asked for (`run.cycles`,
    hil.run's `cycles`). Empty for an intact, complete log (so its check lists only its limits)."""
    out: list[CheckResult] = []
    integ = report.get("integrity") or {}
    damaged = integ.get("damaged_chunks") or []
    if damaged:
        from hil.logfile.model import channels_text

        where = ", ".join(f"byte {d.get('offset')} ({channels_text(d.get('channels') or [])})"
                          for d in damaged[:4]) + (" ..." if len(damaged) > 4 else "")
        out.append(CheckResult("integrity.damaged_chunks", "integrity.damaged_chunks", "==", 0.0,
                               float(len(damaged)), False, f"the log has damaged chunks: {where}"))
    unparsed = integ.get("unparsed_messages") or {}
    if unparsed:
        out.append(CheckResult("integrity.unparsed_messages", "integrity.unparsed_messages", "==", 0.0,
                               float(sum(unparsed.values())), False, "the log has messages that do not parse: "
                               + ", ".join(f"{n} on {t}" for t, n in unparsed.items())))
    if integ.get("truncated"):
        out.append(CheckResult("integrity.truncated", "integrity.truncated", "==", 0.0, 1.0, False,
                               "the log was cut short (no summary: the recorder did not finalize it)"))
    run = report.get("run") if isinstance(report.get("run"), dict) else {}
    try:
        expected = int(run.get("cycles")) if run.get("cycles") is not None else None
    except (TypeError, ValueError):
        expected = None
    cycles = report.get("cycles")
    faults = report.get("faults") or {}
    injected = {e.get("target") for e in report.get("events", []) if e.get("event") == "fault_injected"}
    if faults.get("node") in injected:  # stopped by the fault its scenario injects: the limits judge it
        expected = None
    if expected is not None and isinstance(cycles, int) and cycles < expected:
        out.append(CheckResult("cycles", "cycles", ">=", float(expected), float(cycles), False,
                               f"the log holds {cycles} of the scenario's {expected} cycles"))
    return out
