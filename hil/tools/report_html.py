"""`hil report`: one self-contained HTML file of a run or of a sweep.

A run's report holds its header, the limit verdicts (as `hil check` computes them), the tables
of `hil inspect`, the figures of `hil plot` and the resolved config; a sweep's (a directory of
`hil sweep`, with sweep.json and sweep.csv) its definition, a comparison table of its runs and
its comparison plots. The file fetches nothing: inline CSS, no script, every figure embedded as
a `data:image/png;base64` URI, so it can be mailed, attached to a CI job or opened offline.

The builders are pure (`run_html`, `sweep_html`: dicts, check results and PNG bytes in, an HTML
string out); `write_report` reads the log or the sweep directory and writes the file. Every
text that comes from a log or a sweep is escaped.

Stable hooks for tests and users: `#verdict` (`data-ok="true|false"`), the tables `#limits`,
`#timing`, `#frames`, `#buses`, `#deviation`, `#deviation-task`, `#dob`, `#servo`, the section
`#sensitivity` (one `table.sensitivity[data-joint]` a joint), `#faults`, `#warnings`,
`#events`, `#config`; each figure `figure.fig[data-name="joints.png"]`; a sweep's
`#sweep-table` (one `tr[data-run]` a run, each value cell with its CSV text in `data-value`).
"""

from __future__ import annotations

import base64
import csv
import json
import math
import tempfile
from collections.abc import Callable, Iterable
from datetime import datetime, timezone
from html import escape
from pathlib import Path
from typing import Any

from hil.errors import HilError

SWEEP_CSV, SWEEP_JSON, SWEEP_PLOTS = "sweep.csv", "sweep.json", "plots"
META_COLUMNS = ("run", "status", "error", "log", "seed")  # a sweep row's own columns (and set.*)
DEFAULT_SWEEP_COLUMNS = ("deviation.joint.*.max", "deviation.task.pos_max_m")
DASH = "\u2013"

# the figures of `hil plot` (hil.tools.plot.FIGURES), by the key in their file name
FIGURE_CAPTIONS = {
    "joints": "Joint tracking: q against q_cmd per joint, with q_cmd \u2212 q beneath (Fig. 15).",
    "task": "Task space: the x\u2013y path, command against forward kinematics of the measured q, with "
            "|x_cmd \u2212 x| and |xd_cmd \u2212 xd| over time (Fig. 16).",
    "dob": "Disturbance observer: tau_dis_hat against the emulator's true tau_dis.",
    "latency": "Latency histograms: sample \u2192 JointState per servo, JointState \u2192 AccRef for the "
               "controller, and the loop latency sample \u2192 AccRef.",
    "busload": "Bus load per bus in 10 ms windows, stacked by message family, with the 100 % line.",
    "sensitivity": "Disturbance sensitivity: |G| and |1 \u2212 G| (Fig. 8), and the measured gain from "
                   "tau_dis to q_cmd \u2212 q against the sampled loop's theory and eq. (17).",
}

# unit suffixes of the report's keys, longest first: "rms_error_nm" -> "rms error (N m)"
_UNITS = (("_rad_s", "rad/s"), ("_mps", "m/s"), ("_nm", "N m"), ("_ms", "ms"), ("_pct", "%"),
          ("_db", "dB"), ("_hz", "Hz"), ("_m", "m"), ("_s", "s"))

CSS = """
:root { --fg: #1d2228; --muted: #5f6b76; --line: #d5dbe1; --head: #eef1f4; --pass: #1a7f37;
        --passbg: #e6f4ea; --fail: #b42318; --failbg: #fdecea; --warnbg: #fff6db; }
* { box-sizing: border-box; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif;
       color: var(--fg); margin: 0 auto; padding: 1.5em 2em 4em; max-width: 1300px; }
h1 { font-size: 1.6em; margin: 0 0 .2em; }
h2 { font-size: 1.25em; margin: 1.8em 0 .5em; border-bottom: 1px solid var(--line); padding-bottom: .2em; }
h3 { font-size: 1.05em; margin: 1.2em 0 .4em; }
p.description { color: var(--muted); max-width: 70em; margin: .2em 0 1em; }
nav { margin: .8em 0 0; font-size: .92em; }
nav a { margin-right: .9em; color: #1f5fa8; text-decoration: none; }
dl.meta { display: grid; grid-template-columns: max-content 1fr; gap: .15em 1.2em; margin: .8em 0; }
dl.meta dt { color: var(--muted); } dl.meta dd { margin: 0; }
code, pre { font-family: ui-monospace, SFMono-Regular, Menlo, Consolas, "Liberation Mono", monospace;
            font-size: .92em; }
pre { background: #f6f8fa; border: 1px solid var(--line); padding: .8em; overflow-x: auto; white-space: pre; }
table { border-collapse: collapse; margin: .4em 0 1em; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid var(--line); padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: var(--head); font-weight: 600; }
td.num { text-align: right; white-space: nowrap; }
caption { caption-side: top; text-align: left; color: var(--muted); padding: .2em 0; }
.verdict { display: inline-block; font-size: 1.3em; font-weight: 700; padding: .35em .9em; border-radius: 6px;
           margin: .4em 0 .8em; }
.verdict.pass { color: var(--pass); background: var(--passbg); border: 1px solid var(--pass); }
.verdict.fail { color: var(--fail); background: var(--failbg); border: 1px solid var(--fail); }
tr.pass td.result { color: var(--pass); font-weight: 700; }
tr.fail td.result { color: var(--fail); font-weight: 700; } tr.fail { background: var(--failbg); }
tr.failed { background: var(--failbg); } td.error, pre.error { color: var(--fail); }
pre.error { background: var(--failbg); border-color: var(--fail); white-space: pre-wrap; }
ul.warnings li { background: var(--warnbg); padding: .15em .5em; margin: .2em 0; list-style: none; }
.note { color: var(--muted); font-size: .92em; }
details { margin: .5em 0 1em; } summary { cursor: pointer; font-weight: 600; }
div.scroll { overflow-x: auto; } th.run { white-space: nowrap; }
figure.fig { margin: 1em 0 2em; }
figure.fig img { max-width: 100%; height: auto; border: 1px solid var(--line); }
figcaption { color: var(--muted); font-size: .92em; margin-top: .3em; }
footer { margin-top: 3em; color: var(--muted); font-size: .85em; }
"""


# ------------------------------------------------------------------ formatting
def fmt(v: Any) -> str:
    """A value as the report shows it: numbers to 4 significant digits, ints whole, None as a dash."""
    if v is None:
        return DASH
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "NaN"
        if math.isinf(v):
            return "inf" if v > 0 else "\u2212inf"
        return f"{v:.4g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=False, default=str)
    return str(v)


def fmt_text(text: str) -> str:
    """A CSV cell: a number formatted as `fmt` does, any other text as it is."""
    t = text.strip()
    if t == "":
        return DASH
    try:
        return fmt(int(t))
    except ValueError:
        pass
    try:
        return fmt(float(t))
    except ValueError:
        return text


def _is_number_text(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def header(key: str) -> str:
    """A report key as a column header, its unit from the key's suffix: "lag_ms" -> "lag (ms)"."""
    for suffix, unit in _UNITS:
        if key.endswith(suffix) and len(key) > len(suffix):
            return f"{key[:-len(suffix)].replace('_', ' ')} ({unit})"
    return key.replace("_", " ")


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _td(v: Any, cls: str = "") -> str:
    """One cell: escaped, numbers right-aligned with the full value in the title."""
    classes = [c for c in (cls, "num" if _is_num(v) else "") if c]
    attrs = f' class="{" ".join(classes)}"' if classes else ""
    if isinstance(v, float) and math.isfinite(v):
        attrs += f' title="{escape(repr(v))}"'
    return f"<td{attrs}>{escape(fmt(v))}</td>"


def _table(tid: str | None, headers: list[str], rows: Iterable[str], caption: str = "", cls: str = "",
           attrs: str = "") -> str:
    """A <table> with <th> headers (escaped here) and rows that are already <tr> markup."""
    a = (f' id="{escape(tid)}"' if tid else "") + (f' class="{escape(cls)}"' if cls else "") + attrs
    cap = f"<caption>{escape(caption)}</caption>" if caption else ""
    head = "".join(f'<th scope="col">{escape(h)}</th>' for h in headers)
    body = "\n".join(rows)
    return f"<table{a}>{cap}<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody></table>"


def _scalar_keys(rows: dict[str, dict], skip: Iterable[str] = ()) -> list[str]:
    """The union of the rows' keys that hold scalars, in first-seen order."""
    skip, keys = set(skip), []
    for r in rows.values():
        for k, v in (r.items() if isinstance(r, dict) else ()):
            if k not in skip and k not in keys and not isinstance(v, (dict, list)):
                keys.append(k)
    return keys


def _rows_table(tid: str | None, first: str, rows: dict[str, dict], labels: dict[str, str] | None = None,
                caption: str = "", skip: Iterable[str] = (), cls: str = "") -> str:
    """A table of {name: {key: value}}: one row a name, one column a scalar key."""
    labels = labels or {}
    keys = _scalar_keys(rows, skip)
    out = []
    for name, r in rows.items():
        r = r if isinstance(r, dict) else {}
        out.append(f'<tr data-name="{escape(str(name))}"><th scope="row">{escape(str(name))}</th>'
                   + "".join(_td(r.get(k)) for k in keys) + "</tr>")
    return _table(tid, [first] + [labels.get(k, header(k)) for k in keys], out, caption, cls)


def _kv_table(tid: str | None, items: dict[str, Any], labels: dict[str, str] | None = None,
              caption: str = "", first: tuple[str, str] = ("figure", "value")) -> str:
    """A two-column table of {key: value}."""
    labels = labels or {}
    rows = [f'<tr data-key="{escape(k)}"><th scope="row">{escape(labels.get(k, header(k)))}</th>{_td(v)}</tr>'
            for k, v in items.items()]
    return _table(tid, list(first), rows, caption)


def _section(sid: str, title: str, body: str) -> str:
    return f'<section id="sec-{escape(sid)}">\n<h2>{escape(title)}</h2>\n{body}\n</section>'


def _page(title: str, body: str, nav: list[tuple[str, str]]) -> str:
    from hil import __version__

    links = "".join(f'<a href="#sec-{escape(s)}">{escape(t)}</a>' for s, t in nav)
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            f"<meta name=\"generator\" content=\"hil {escape(__version__)}\">\n"
            f"<title>{escape(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n"
            f"{body.replace('<!--nav-->', f'<nav>{links}</nav>', 1)}\n"
            f"<footer>written by hil {escape(__version__)} (hil report); self-contained: no script, "
            "nothing fetched.</footer>\n</body>\n</html>\n")


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _figure(name: str, png: bytes, caption: str, alt: str, file: str = "") -> str:
    extra = f' data-file="{escape(file)}"' if file and file != name else ""
    return (f'<figure class="fig" data-name="{escape(name)}"{extra}>'
            f'<img src="{_data_uri(png)}" alt="{escape(alt)}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


# ------------------------------------------------------------------ a run
def run_html(report: dict, results: list, figures: list[tuple[str, bytes]] = (), skipped: list[str] = (),
             config_text: str | None = None, date: str | None = None, limits_error: str | None = None) -> str:
    """The report of one run. `report`: `hil inspect --json`'s dict; `results`: `hil check`'s
    results (limits, then the log's integrity: `CheckResult`s); `figures`: (file name, PNG bytes)
    as `hil plot` writes them; `skipped`: why the other figures were not drawn; `config_text`: the
    log's config.yaml; `limits_error`: why there are no limits to check, where there are none."""
    run = report.get("run") if isinstance(report.get("run"), dict) else {}
    cfg = _yaml(config_text)
    scenario = str(run.get("scenario") or cfg.get("name") or Path(str(report.get("log", "run"))).stem)
    parts = [_run_header(report, run, cfg, scenario, date), "<!--nav-->"]
    nav: list[tuple[str, str]] = []

    def add(sid: str, title: str, body: str) -> None:
        nav.append((sid, title))
        parts.append(_section(sid, title, body))

    add("limits", "limits", _verdict(results, limits_error) + _limits_table(results))
    add("timing", "timing", _timing(report.get("timing") or {}))
    add("frames", "frames and integrity", _frames(report))
    add("buses", "bus load", _buses(report.get("buses") or {}))
    add("deviation", "deviation", _deviation(report.get("deviation") or {}))
    add("dob", "disturbance observer", _rows_table(
        "dob", "joint", report.get("dob") or {}, caption="tau_dis_hat against the true tau_dis, per joint"))
    add("servo", "servo flags", _rows_table(
        "servo", "joint", report.get("servo") or {}, caption="cycles per joint with each flag set"))
    if report.get("sensitivity"):
        add("sensitivity", "disturbance sensitivity", _sensitivity(report["sensitivity"],
                                                                    report.get("sensitivity_fit") or {}))
    if report.get("faults"):
        add("faults", "faults", _faults(report["faults"]))
    add("warnings", "warnings", _warnings(report.get("warnings") or []))
    add("events", "events", _events(report.get("events") or []))
    add("figures", "figures", _figures(figures, skipped, report))
    add("config", "config", _config(config_text, run))
    return _page(f"hil report: {scenario}", "\n".join(parts), nav)


def _yaml(text: str | None) -> dict:
    if not text:
        return {}
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        return {}
    return doc if isinstance(doc, dict) else {}


def _run_header(report: dict, run: dict, cfg: dict, scenario: str, date: str | None) -> str:
    from hil import __version__

    desc = " ".join(str(cfg.get("description") or "").split())
    mode = str(run.get("mode", "?")) + (f" ({run['engine']} engine)" if run.get("engine") else "")
    expected = run.get("cycles")
    cycles = fmt(report.get("cycles")) + (f" of {fmt(expected)}" if expected is not None else "")
    dur = report.get("duration_s")
    wall = report.get("wall_s")
    period = run.get("period_s")
    items = [
        ("mode", mode),
        *([("control law", fmt(run["law"]))] if run.get("law") else []),
        ("DOB", fmt(run.get("dob"))),
        ("seed", fmt(run.get("seed"))),
        ("control space", fmt(run.get("control_space"))),
        ("cycles", cycles),
        ("period", f"{fmt(period * 1e3)} ms" if _is_num(period) else DASH),
        ("duration", (f"{fmt(dur)} s" if _is_num(dur) else DASH)
         + (f" (wall {fmt(wall)} s)" if _is_num(wall) else "")),
        ("date", date or DASH),
        ("hil version", f"{fmt(run.get('hil_version'))} (recorded); {__version__} (this report)"),
        ("data ID", fmt(run.get("data_id"))),
        ("config hash", fmt(run.get("config_hash"))),
        ("log", str(report.get("log", DASH))),
    ]
    versions = run.get("versions")
    if isinstance(versions, dict) and versions:
        items.append(("versions", ", ".join(f"{k} {v}" for k, v in versions.items())))
    code = ("log", "config hash", "data ID")
    dl = "".join(f"<dt>{escape(k)}</dt><dd>" + (f"<code>{escape(v)}</code>" if k in code else escape(v))
                 + "</dd>" for k, v in items)
    return (f'<header id="header"><h1>{escape(scenario)}</h1>'
            + (f'<p class="description" id="description">{escape(desc)}</p>' if desc else "")
            + f'<dl class="meta">{dl}</dl></header>')


def _verdict(results: list, limits_error: str | None) -> str:
    failed = sum(not r.ok for r in results)
    passed = len(results) - failed
    ok = failed == 0 and limits_error is None
    if limits_error is not None:
        text = f"NO LIMITS: {limits_error}" + (f" ({failed} integrity check(s) failed)" if failed else "")
    elif ok:
        text = f"PASS \u00b7 {passed} of {len(results)} checks passed"
    else:
        text = f"FAIL \u00b7 {failed} of {len(results)} checks failed"
    return (f'<p id="verdict" class="verdict {"pass" if ok else "fail"}" data-ok="{str(ok).lower()}" '
            f'data-passed="{passed}" data-failed="{failed}">{escape(text)}</p>\n'
            '<p class="note">As <code>hil check</code> judges the log: the scenario\'s limits recorded in '
            "it, then the log's own integrity (damage, a log cut short, missing cycles).</p>")


def _limits_table(results: list) -> str:
    rows = []
    for r in results:
        state = "pass" if r.ok else "fail"
        value, thr = _td(r.value), _td(r.threshold)
        if r.value is not None and r.value != r.threshold and fmt(r.value) == fmt(r.threshold):
            # do not show a FAIL as "0.0001 <= 0.0001": both in full, as hil check does
            value, thr = (f'<td class="num">{escape(repr(x))}</td>' for x in (r.value, r.threshold))
        rows.append(f'<tr class="{state}" data-ok="{str(r.ok).lower()}" data-key="{escape(r.key)}" '
                    f'title="{escape(r.describe())}">'
                    f'<td class="result">{"PASS" if r.ok else "FAIL"}</td>'
                    f"<td><code>{escape(r.key)}</code></td>"
                    + value + f"<td>{escape(r.op)}</td>" + thr
                    + f"<td>{'<code>' + escape(r.pattern) + '</code>' if r.pattern != r.key else ''}</td>"
                    + f"<td>{escape(r.message)}</td></tr>")
    return _table("limits", ["result", "key", "value", "op", "threshold", "limit pattern", "why"], rows)


def _stats_row(label: str, s: dict, first: str) -> str:
    s = s if isinstance(s, dict) else {}
    return (f'<tr data-name="{escape(label)}"><th scope="row">{escape(label)}</th>'
            + _td(s.get(first)) + _td(s.get("p99")) + _td(s.get("max")) + "</tr>")


def _timing(t: dict) -> str:
    rows = []
    if "period_ms" in t:
        rows.append(_stats_row("period", t["period_ms"], "mean"))
    if "loop_latency_ms" in t:
        rows.append(_stats_row("loop latency sample \u2192 AccRef", t["loop_latency_ms"], "p50"))
    for node, s in (t.get("node_latency_ms") or {}).items():
        rows.append(_stats_row(f"{node} latency", s, "p50"))
    out = [_table("timing", ["figure", "p50 / mean (ms)", "p99 (ms)", "max (ms)"], rows,
                  "period: mean; latencies: p50")]
    summary = {k: v for k, v in t.items() if not isinstance(v, (dict, list))}
    if summary:
        out.append(_kv_table("timing-summary", summary, {"deadline_misses": "deadline misses",
                                                          "jitter_ms": "jitter (ms)",
                                                          "cycle_time_violations": "cycle-time violations"}))
    basis = t.get("basis")
    if basis == "lockstep-wall-clock":
        out.append('<p class="note">A lockstep run: process wall-clock times of a run as fast as the CPUs '
                   "allowed, not real-time figures; deadlines do not apply.</p>")
    elif basis == "virtual":
        out.append('<p class="note">The in-process engine: virtual times, a fixed hop a frame; nothing here '
                   "was measured.</p>")
    return "\n".join(out)


def _frames(r: dict) -> str:
    f = r.get("frames") or {}
    totals = {k: v for k, v in f.items() if not isinstance(v, (dict, list))}
    out = [_table("frames", [header(k) for k in totals],
                  ["<tr>" + "".join(_td(v) for v in totals.values()) + "</tr>"],
                  "frames over both buses (E2E counters and CRC of the control frames)")]
    per = f.get("per_message") or {}
    bad = {k: v for k, v in per.items() if isinstance(v, dict)
           and any(v.get(x) for x in ("lost", "duplicated", "out_of_order", "corrupt", "malformed",
                                      "cycle_time_violations"))}
    if per:
        out.append(f"<details id=\"frames-per-message-details\"{' open' if bad else ''}><summary>per message "
                   f"({len(per)} messages{', ' + str(len(bad)) + ' with findings' if bad else ''})</summary>"
                   + _rows_table("frames-per-message", "message", per, {"cycle_time_ms": "cycle time (ms)"})
                   + "</details>")
    integ = r.get("integrity")
    if integ:
        out.append("<h3>integrity of the file</h3>")
        unparsed = integ.get("unparsed_messages") or {}
        out.append(_kv_table("integrity", {"truncated": integ.get("truncated"),
                                           "damaged chunks": len(integ.get("damaged_chunks") or []),
                                           "unparsed messages": sum(unparsed.values())}))
        chunks = integ.get("damaged_chunks") or []
        if chunks:
            rows = {str(i): {**{k: v for k, v in c.items() if k != "channels"},
                             "channels": ", ".join(map(str, c.get("channels") or []))}
                    for i, c in enumerate(chunks)}
            out.append(_rows_table("damaged-chunks", "#", rows, {"offset": "byte offset"}))
    return "\n".join(out)


BUS_LABELS = {"frames": "frames", "load_pct": "load (%)", "peak_load_pct": "peak 10 ms (%)",
              "load_exact_pct": "exact load (%)", "peak_load_exact_pct": "exact peak 10 ms (%)",
              "bitrate": "bitrate (bit/s)", "data_bitrate": "data bitrate (bit/s)",
              "kernel_dropped": "kernel drops", "unknown_id_frames": "unknown-ID frames",
              "unknown_ids": "unknown IDs", "unrecorded_at_stop": "unrecorded at stop", "error_frames": "error frames",
              "error_classes": "error classes", "over_capacity": "over capacity",
              "stuffing_sample_frames": "stuffing sample (frames)"}


def _buses(buses: dict) -> str:
    rows = {}
    for name, s in buses.items():
        s = s if isinstance(s, dict) else {}
        row = {k: v for k, v in s.items() if k not in ("stuffing", "messages", "malformed", "error_classes")}
        if isinstance(s.get("malformed"), dict):
            row["malformed"] = sum(v for v in s["malformed"].values() if _is_num(v))
        if isinstance(s.get("error_classes"), dict):  # the classes the error frames reported, if any
            row["error_classes"] = ", ".join(f"{k} {v}" for k, v in s["error_classes"].items()
                                             if _is_num(v) and v)
        rows[name] = row
    out = [_rows_table("buses", "bus", rows, BUS_LABELS,
                       "load: worst-case stuffing, as canbusload; exact: the frames' own stuff bits")]
    for text in dict.fromkeys(str(s.get("stuffing")) for s in buses.values() if isinstance(s, dict)
                              and s.get("stuffing")):
        out.append(f'<p class="note">{escape(text)}</p>')
    for name, s in buses.items():
        msgs = s.get("messages") if isinstance(s, dict) else None
        if msgs:
            out.append(f"<details><summary>{escape(name)}: per message ({len(msgs)})</summary>"
                       + _rows_table(f"bus-{name}-messages", "message", msgs, BUS_LABELS)
                       + "</details>")
        mal = s.get("malformed") if isinstance(s, dict) else None
        if mal:
            out.append(_kv_table(f"bus-{name}-malformed", mal, caption=f"{name}: malformed frames",
                                 first=("message", "frames")))
    return "\n".join(out)


DEVIATION_LABELS = {"rms": "rms (rad)", "max": "max (rad)", "final": "final (rad)",
                    "vel_rms": "vel rms (rad/s)", "vel_max": "vel max (rad/s)"}


def _deviation(d: dict) -> str:
    joint = d.get("joint") or {}
    if joint:
        out = [_rows_table("deviation", "joint", joint, DEVIATION_LABELS, "joint deviation q_cmd \u2212 q")]
    else:
        out = [_table("deviation", ["joint", "rms (rad)", "max (rad)", "final (rad)"],
                      [('<tr><td colspan="4" class="note">no joint command to deviate from (a task-space '
                        "run)</td></tr>")], "joint deviation q_cmd \u2212 q")]
    task = d.get("task")
    if isinstance(task, dict):
        out.append(_kv_table("deviation-task", task, {"singular_cycles": "singular cycles"},
                             "task deviation x_cmd \u2212 x (tool)"))
    return "\n".join(out)


SENS_COLUMNS = ("w_rad_s", "measured_db", "theory_discrete_db", "theory_eq17_db", "error_db")


def _sensitivity(sens: dict, fit: dict) -> str:
    out = [('<p class="note">Per joint and excited line: the measured gain from the true tau_dis to '
            "q_cmd \u2212 q, against the sampled loop's theory and eq. (17); error = measured \u2212 "
            "discrete.</p>")]
    if fit:
        out.append(_rows_table("sensitivity-fit", "joint", fit,
                               {"max_error_db_to_100": "max |error| up to 100 rad/s (dB)",
                                "max_error_db_above_100": "max |error| above 100 rad/s (dB)"},
                               "largest |error| per band"))
    for joint, rows in sens.items():
        rows = rows if isinstance(rows, list) else []
        keys = list(dict.fromkeys([*SENS_COLUMNS, *(k for r in rows if isinstance(r, dict) for k in r)]))
        trs = ["<tr>" + "".join(_td(r.get(k)) for k in keys) + "</tr>" for r in rows if isinstance(r, dict)]
        out.append(f"<h3>{escape(str(joint))}</h3>")
        out.append(_table(None, [header(k) for k in keys], trs, cls="sensitivity",
                          attrs=f' data-joint="{escape(str(joint))}"'))
    return f'<div id="sensitivity">{"".join(out)}</div>'


def _faults(f: dict) -> str:
    out = []
    if "node" in f:
        out.append(_kv_table("fault-stop", {"node": f.get("node"), "category": f.get("category"),
                                            "reason": f.get("reason"), "detect_ms": f.get("detect_ms")},
                             {"category": "stop category (IEC 60204-1)",
                              "detect_ms": "detected after its last frame (ms)"}, "how the run stopped"))
        safe = f.get("safe_ms") or {}
        if safe:
            out.append(_table("fault-safe", ["joint", "IDLE after (ms)"],
                              [f'<tr><th scope="row">{escape(str(j))}</th>'
                               + (_td(v) if v is not None else "<td>never</td>") + "</tr>"
                               for j, v in safe.items()]))
    if f.get("drive_error"):
        out.append(_rows_table("fault-drive-error", "joint", f["drive_error"],
                               {"error": "error bits", "idle_ms": "IDLE after (ms)",
                                "torque_frames_after": "torque setpoints after"},
                               "drives that reported an error"))
    rest = {k: v for k, v in f.items() if k not in ("node", "category", "reason", "detect_ms", "safe_ms",
                                                    "drive_error")}
    if rest:
        out.append(_kv_table(None, rest))
    return f'<div id="faults">{"".join(out)}</div>'


def _warnings(ws: list) -> str:
    if not ws:
        return '<ul id="warnings" class="warnings"></ul><p class="note">none</p>'
    return '<ul id="warnings" class="warnings">' + "".join(f"<li>{escape(str(w))}</li>" for w in ws) + "</ul>"


def _events(events: list) -> str:
    rows = []
    for i, e in enumerate(events):
        e = e if isinstance(e, dict) else {"event": e}
        rest = ", ".join(f"{k}={fmt(v)}" for k, v in e.items() if k not in ("event", "node"))
        rows.append(f"<tr><td class=\"num\">{i}</td><td>{escape(fmt(e.get('event')))}</td>"
                    f"<td>{escape(fmt(e.get('node')))}</td><td>{escape(rest)}</td></tr>")
    return (f'<details id="events"><summary>{len(events)} events</summary>'
            + _table("events-table", ["#", "event", "node", "fields"], rows) + "</details>")


def figure_key(file_name: str, stem: str) -> str:
    """`<stem>-joints.png` (as `hil plot` names it) -> `joints.png`."""
    return file_name[len(stem) + 1:] if stem and file_name.startswith(stem + "-") else file_name


def _figures(figures: list[tuple[str, bytes]], skipped: list[str], report: dict) -> str:
    log = Path(str(report.get("log", "")))
    out = []
    for name, png in figures:
        key = figure_key(name, log.stem)
        cap = FIGURE_CAPTIONS.get(Path(key).stem, key)
        out.append(_figure(key, png, cap, f"{Path(key).stem} figure of {log.name}", name))
    if skipped:
        out.append('<p class="note">not drawn:</p><ul class="skipped">'
                   + "".join(f"<li>{escape(s)}</li>" for s in skipped) + "</ul>")
    return "\n".join(out) or '<p class="note">no figures</p>'


def _config(config_text: str | None, run: dict) -> str:
    out = []
    if config_text is None:
        out.append('<p class="note">the log has no config.yaml attachment</p>')
    else:
        out.append(f'<details id="config"><summary>resolved config (the log\'s config.yaml)</summary>'
                   f"<pre>{escape(config_text)}</pre></details>")
    if run:
        out.append('<details id="run-metadata"><summary>run metadata (hil.run)</summary>'
                   f"<pre>{escape(json.dumps(run, indent=2, default=str))}</pre></details>")
    return "\n".join(out)


def run_report_html(log_path: Path, progress: Callable[[str], None] | None = None) -> str:
    """Read the log once: its `hil inspect` report, `hil check`'s verdicts, `hil plot`'s figures
    (drawn into a temporary directory) and its config; the run's HTML."""
    from hil.analysis.report import report as make_report
    from hil.logfile import CONFIG_YAML, load
    from hil.tools.check import check_report, integrity_results, limits_for
    from hil.tools.plot import render

    log = load(Path(log_path))
    rep = make_report(log)
    limits_error = None
    try:
        limits = limits_for(rep, None)
    except HilError as err:  # no limits recorded: the report still shows everything else
        limits, limits_error = [], str(err)
    results = check_report(rep, limits) + integrity_results(rep)
    with tempfile.TemporaryDirectory(prefix="hil-report-") as tmp:
        written, skipped = render(log, Path(tmp), progress)
        figures = [(p.name, p.read_bytes()) for p in written]
    att = log.attachments.get(CONFIG_YAML)
    config_text = att.decode("utf-8", "replace") if att is not None else None
    date = None
    if log.t0_ns > 946684800 * 10**9:  # a wall-clock log time (after 2000): the run's start
        date = datetime.fromtimestamp(log.t0_ns / 1e9, timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    return run_html(rep, results, figures, skipped, config_text, date, limits_error)


# ------------------------------------------------------------------ a sweep
def is_sweep_dir(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / SWEEP_CSV).is_file()


def expand_columns(patterns: Iterable[str], columns: list[str]) -> tuple[list[str], list[str]]:
    """The CSV columns the patterns name (the sweep's own expansion), and the patterns that name none."""
    from hil.sweep import expand_columns as expand

    patterns = [str(p) for p in patterns]
    return expand(patterns, columns), [p for p in patterns if not expand([p], columns)]


def sweep_html(definition: dict, rows: list[dict[str, str]], csv_columns: list[str],
               plots: list[tuple[str, bytes]] = (), where: str = "", notes: list[str] = ()) -> str:
    """The report of a sweep: `definition` (sweep.json; its `axes` as {key: [values]} or as
    [{"key", "values"}]), `rows` and `csv_columns` (sweep.csv), `plots` (plots/*.png as (file
    name, bytes)). The value columns: sweep.json's `columns` expanded over the CSV's, else the
    deviation maxima."""
    name = str(definition.get("name") or Path(where).name or "sweep")
    value_cols = [c for c in csv_columns if c not in META_COLUMNS and not c.startswith("set.")]
    patterns = definition.get("columns") or list(DEFAULT_SWEEP_COLUMNS)
    if isinstance(patterns, str):
        patterns = [patterns]
    shown, unmatched = expand_columns(patterns, value_cols)
    set_cols = [c for c in csv_columns if c.startswith("set.")]
    failed = [r for r in rows if (r.get("status") or "").strip().lower() != "ok"]
    notes = list(notes) + [f"column pattern {p!r} matches no column of {SWEEP_CSV}" for p in unmatched]

    parts = [_sweep_header(definition, name, rows, failed, where), "<!--nav-->"]
    nav: list[tuple[str, str]] = []

    def add(sid: str, title: str, body: str) -> None:
        nav.append((sid, title))
        parts.append(_section(sid, title, body))

    add("definition", "definition", _sweep_definition(definition, patterns))
    has_error = any((r.get("error") or "").strip() for r in rows)
    seed = ["seed"] if "seed" in csv_columns else []
    headers = ["run", "status", *(["error"] if has_error else []), *seed, *set_cols, *shown,
               *(["log"] if "log" in csv_columns else [])]
    trs = []
    for r in rows:
        ok = (r.get("status") or "").strip().lower() == "ok"
        cells = [f'<th scope="row" class="run">{escape(r.get("run", ""))}</th>',
                 f'<td class="status {"ok" if ok else "failed"}">{escape(r.get("status", ""))}</td>']
        if has_error:
            cells.append(f'<td class="error">{escape(r.get("error") or "")}</td>')
        for c in [*seed, *set_cols, *shown]:
            raw = r.get(c) or ""
            cls = ' class="num"' if _is_number_text(raw) else ""
            cells.append(f'<td{cls} data-key="{escape(c)}" data-value="{escape(raw)}">'
                         f"{escape(fmt_text(raw))}</td>")
        if "log" in csv_columns:
            cells.append(f"<td><code>{escape(r.get('log') or '')}</code></td>")
        trs.append(f'<tr class="{"ok" if ok else "failed"}" data-run="{escape(r.get("run", ""))}" '
                   f'data-status="{escape(r.get("status", ""))}">' + "".join(cells) + "</tr>")
    caption = f"one row per run; value columns: {', '.join(patterns)}"
    body = '<div class="scroll">' + _table("sweep-table", headers, trs, caption) + "</div>"
    body += "".join(f'<p class="note">{escape(n)}</p>' for n in notes)
    add("runs", f"runs ({len(rows)})", body)
    if failed:
        add("failed", f"failed runs ({len(failed)})", '<div id="sweep-failed">' + "".join(
            f'<h3>{escape(r.get("run", ""))}</h3>'
            f'<pre class="error">{escape(r.get("error") or "(no error text)")}</pre>'
            for r in failed) + "</div>")
    figs = [_figure(n, png, f"comparison plot {n}", f"sweep {name}: {Path(n).stem}") for n, png in plots]
    add("figures", "plots", "\n".join(figs) or '<p class="note">no plots in plots/</p>')
    return _page(f"hil report: sweep {name}", "\n".join(parts), nav)


def _sweep_header(definition: dict, name: str, rows: list, failed: list, where: str) -> str:
    desc = " ".join(str(definition.get("description") or "").split())
    items = [("scenario", fmt(definition.get("scenario"))), ("seeds", fmt(definition.get("seeds"))),
             ("runs", f"{len(rows)} ({len(rows) - len(failed)} ok, {len(failed)} failed)"),
             ("directory", where or DASH)]
    dl = "".join(f"<dt>{escape(k)}</dt><dd>{escape(v)}</dd>" for k, v in items)
    ok = not failed
    verdict = "every run ok" if ok else f"{len(failed)} of {len(rows)} runs failed"
    return (f'<header id="header"><h1>sweep {escape(name)}</h1>'
            + (f'<p class="description" id="description">{escape(desc)}</p>' if desc else "")
            + f'<dl class="meta">{dl}</dl>'
            + f'<p id="verdict" class="verdict {"pass" if ok else "fail"}" data-ok="{str(ok).lower()}" '
              f'data-failed="{len(failed)}">{escape(verdict)}</p></header>')


def sweep_axes(axes: Any) -> dict[str, list]:
    """sweep.json's axes as {key: [values]}: given so, or as a list of {"key", "values"}."""
    if isinstance(axes, dict):
        return {str(k): v if isinstance(v, list) else [v] for k, v in axes.items()}
    out: dict[str, list] = {}
    for a in axes if isinstance(axes, list) else ():
        if isinstance(a, dict) and "key" in a:
            v = a.get("values")
            out[str(a["key"])] = v if isinstance(v, list) else [v]
    return out


def _sweep_definition(d: dict, patterns: list) -> str:
    out = []
    axes = sweep_axes(d.get("axes"))
    out.append(_table("sweep-axes", ["key", "values"],
                      [f'<tr><th scope="row"><code>{escape(str(k))}</code></th>'
                       f"<td>{escape(', '.join(fmt(x) for x in v))}</td></tr>"
                       for k, v in axes.items()], "swept keys"))
    out.append(f"<p>columns: {', '.join(f'<code>{escape(str(p))}</code>' for p in patterns)}"
               + ("" if d.get("columns") else ' <span class="note">(none given: the deviation maxima)</span>')
               + "</p>")
    shown = ("name", "scenario", "description", "axes", "seeds", "columns")
    rest = {k: v for k, v in d.items()  # the runs' list and the like: in sweep.json below
            if k not in shown and not isinstance(v, (dict, list))}
    if rest:
        out.append(_kv_table("sweep-settings", rest, {k: k for k in rest}, first=("key", "value")))
    out.append("<details><summary>sweep.json</summary><pre>"
               + escape(json.dumps(d, indent=2, default=str)) + "</pre></details>")
    return "\n".join(out)


def sweep_report_html(directory: Path) -> str:
    """Read a sweep directory (sweep.json, sweep.csv, plots/*.png); its HTML."""
    directory = Path(directory)
    notes = []
    definition: dict = {}
    jpath = directory / SWEEP_JSON
    if jpath.is_file():
        try:
            definition = json.loads(jpath.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise HilError(f"{jpath}: cannot read the sweep definition "
                           f"({exc.__class__.__name__}: {exc})") from None
        if not isinstance(definition, dict):
            raise HilError(f"{jpath}: expected a JSON object, got {type(definition).__name__}")
    else:
        notes.append(f"no {SWEEP_JSON} in {directory}: the definition is unknown")
    cpath = directory / SWEEP_CSV
    try:
        with open(cpath, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = [dict(r) for r in reader]
            columns = list(reader.fieldnames or [])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise HilError(f"{cpath}: cannot read the sweep table ({exc.__class__.__name__}: {exc})") from None
    if not columns:
        raise HilError(f"{cpath}: empty, no header row")
    if "run" not in columns:
        raise HilError(f"{cpath}: no 'run' column (it has: {', '.join(columns[:8])})")
    rows = [{k: (v if isinstance(v, str) else "" if v is None else ",".join(v))  # short or long rows
             for k, v in r.items() if k is not None} for r in rows]
    plots = []
    for p in sorted((directory / SWEEP_PLOTS).glob("*.png")) if (directory / SWEEP_PLOTS).is_dir() else ():
        try:
            plots.append((p.name, p.read_bytes()))
        except OSError as exc:
            raise HilError(f"{p}: cannot read ({exc.strerror or exc})") from None
    return sweep_html(definition, rows, columns, plots, str(directory), notes)


# ------------------------------------------------------------------ entry point
def write_report(target: Path, out: Path, progress: Callable[[str], None] | None = None) -> Path:
    """`hil report`: the HTML of a run (an MCAP log) or of a sweep (a directory with sweep.csv),
    written to `out`; `progress(figure file name)` is told before each figure is drawn."""
    target, out = Path(target), Path(out)
    if target.is_dir():
        if not is_sweep_dir(target):
            raise HilError(f"{target}: a directory without {SWEEP_CSV}: name a log, or a sweep's directory")
        html = sweep_report_html(target)
    else:
        html = run_report_html(target, progress)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(html, encoding="utf-8")
    except OSError as exc:
        raise HilError(f"{out}: cannot write the report ({exc.strerror or exc})") from None
    return out
