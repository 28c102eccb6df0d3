"""`hil report`: the self-contained HTML of a run and of a sweep, rendered by a real browser.

Two short in-process runs of Fig. 15 (with and without the DOB, so one passes its limits and
one fails them); each run's report is loaded in headless Chromium (`--dump-dom`) and what the
browser built is compared with `hil check`, `hil inspect --json` and `hil plot` of the same log.
A sweep directory is made from the two runs as `hil sweep` writes one (sweep.json, sweep.csv,
plots/), and its report is checked the same way. Without `chromium` on PATH the browser tests
skip, unless CI is set: then they fail.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from hil.sweep import flatten
from hil.tools.report_html import expand_columns, figure_key, fmt, fmt_text, run_html, sweep_html
from tests.conftest import Bench, hil_argv, up_log

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


# ------------------------------------------------------------------ the browser and its DOM
def _strict() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


@pytest.fixture(scope="module")
def chromium() -> str:
    path = shutil.which("chromium")
    if path is None:
        msg = "hil report browser tests not run: no `chromium` on PATH (apt-get install chromium)"
        if _strict():
            pytest.fail(msg + " (CI is set, so this fails instead of skipping)", pytrace=False)
        pytest.skip(msg)
    return path


class Node:
    def __init__(self, tag: str, attrs: dict[str, str], parent: Node | None):
        self.tag, self.attrs, self.parent, self.children = tag, attrs, parent, []

    def text(self) -> str:
        return "".join(c if isinstance(c, str) else c.text() for c in self.children)

    def iter(self):
        yield self
        for c in self.children:
            if isinstance(c, Node):
                yield from c.iter()

    def find_all(self, tag: str | None = None, cls: str | None = None, **attrs: str) -> list[Node]:
        return [n for n in self.iter() if (tag is None or n.tag == tag)
                and (cls is None or cls in n.attrs.get("class", "").split())
                and all(n.attrs.get(k.replace("_", "-")) == v for k, v in attrs.items())]

    def by_id(self, id_: str) -> Node:
        found = self.find_all(id=id_)
        assert len(found) == 1, f"{len(found)} elements with id={id_!r}"
        return found[0]

    def body_rows(self) -> list[Node]:
        return [tr for tb in self.find_all("tbody") for tr in tb.find_all("tr")]


class DomBuilder(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.root = self.cur = Node("#document", {}, None)

    def handle_starttag(self, tag, attrs):
        n = Node(tag, {k: v or "" for k, v in attrs}, self.cur)
        self.cur.children.append(n)
        if tag not in VOID:
            self.cur = n

    def handle_endtag(self, tag):
        n = self.cur
        while n is not None and n.tag != tag:
            n = n.parent
        if n is not None and n.parent is not None:
            self.cur = n.parent

    def handle_data(self, data):
        self.cur.children.append(data)


def browser_dom(chromium: str, html: Path, profile: Path) -> Node:
    """The DOM headless Chromium builds from the file (run as root: --no-sandbox)."""
    r = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                        "--no-first-run", f"--user-data-dir={profile}", "--dump-dom",
                        html.resolve().as_uri()],
                       check=False, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0 and "<html" in r.stdout, r.stderr[-2000:]
    p = DomBuilder()
    p.feed(r.stdout)
    p.close()
    return p.root


def assert_self_contained(dom: Node) -> None:
    """Nothing to fetch: no script, no stylesheet link, every image a data: URI, no http(s) anywhere
    in an attribute or the inline CSS."""
    assert not dom.find_all("script") and not dom.find_all("link") and not dom.find_all("iframe")
    for n in dom.iter():
        for k, v in n.attrs.items():
            assert "http://" not in v and "https://" not in v, (n.tag, k, v[:100])
    for img in dom.find_all("img"):
        assert img.attrs["src"].startswith("data:image/png;base64,"), img.attrs["src"][:60]
        assert img.attrs.get("alt"), "an <img> without alt text"
    for style in dom.find_all("style"):
        css = style.text()
        assert "url(" not in css and "@import" not in css


def cells(table: Node) -> list[list[str]]:
    """The text of each body row's cells (<th> and <td>)."""
    return [[c.text() for c in tr.children if isinstance(c, Node)] for tr in table.body_rows()]


def png_of(img: Node) -> bytes:
    import base64

    return base64.b64decode(img.attrs["src"].split(",", 1)[1], validate=True)


def decoded_shape(png: bytes) -> tuple[int, ...]:
    import matplotlib.image

    assert png.startswith(PNG_MAGIC)
    return matplotlib.image.imread(io.BytesIO(png), format="png").shape


# ------------------------------------------------------------------ fixtures: two runs, their reports
def start(*args: str) -> Bench:
    return Bench(hil_argv(*args))


def finish(b: Bench, ok: tuple[int, ...] = (0,)) -> subprocess.CompletedProcess:
    r = b.wait(180)
    assert r.returncode in ok, (r.args, r.returncode, r.stderr[-3000:])
    return r


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """Two 0.5 s in-process runs of Fig. 15 (DOB on: passes; off: fails), and for each its report,
    `hil check` and `hil inspect --json`; the first's `hil plot` too. The commands run side by side."""
    tmp = tmp_path_factory.mktemp("report")
    fig15 = ("paper-fig15", "--engine", "inproc", "--duration", "0.5")
    logs = {"dob": up_log(tmp / "dob", *fig15), "nodob": up_log(tmp / "nodob", *fig15, "--no-dob")}
    out = {"tmp": tmp, "logs": logs}
    jobs = {}
    for k, log in logs.items():
        jobs[("report", k)] = start("report", str(log), "--out", str(tmp / f"{k}.html"))
        jobs[("check", k)] = start("check", str(log))
        jobs[("inspect", k)] = start("inspect", "--json", str(log))
    jobs[("plot", "dob")] = start("plot", str(logs["dob"]), "--out", str(tmp / "plots"))
    for key, b in jobs.items():
        out[key] = finish(b, (0, 1) if key[0] == "check" else (0,))
    return out


def test_the_command_says_what_it_draws_and_where_it_wrote(runs):
    r = runs[("report", "dob")]
    html = runs["tmp"] / "dob.html"
    assert r.stdout.strip().splitlines()[-1] == str(html) and html.stat().st_size > 10_000
    drawn = [ln for ln in r.stderr.splitlines() if ln.startswith("hil report: drawing ")]
    assert any(ln.endswith("-joints.png") for ln in drawn), r.stderr


@pytest.mark.parametrize("which", ["dob", "nodob"])
def test_a_run_report_as_the_browser_reads_it(chromium, runs, which, tmp_path):
    dom = browser_dom(chromium, runs["tmp"] / f"{which}.html", tmp_path / "profile")
    assert_self_contained(dom)
    check = runs[("check", which)]
    rep = json.loads(runs[("inspect", which)].stdout)

    # the verdict is hil check's, and so is each limit's line
    verdict = dom.by_id("verdict")
    assert verdict.attrs["data-ok"] == ("true" if check.returncode == 0 else "false"), verdict.text()
    assert (check.returncode == 0) == (which == "dob")  # the demo's point: without the DOB, fig15 fails
    lines = [ln for ln in check.stdout.splitlines() if ln.startswith(("PASS ", "FAIL "))]
    rows = dom.by_id("limits").body_rows()
    assert len(rows) == len(lines) > 0
    for tr, ln in zip(rows, lines):
        cells = [c.text().strip() for c in tr.find_all("td")]
        assert cells[0] == ln[:4] and tr.attrs["data-ok"] == str(ln.startswith("PASS")).lower()
        assert ln[5:].startswith(cells[1]), (cells, ln)  # the concrete key

    # the tables of hil inspect
    dev = dom.by_id("deviation")
    assert dev.tag == "table" and dev.find_all("th")
    for joint, s in rep["deviation"]["joint"].items():
        tr = dev.find_all("tr", data_name=joint)
        assert len(tr) == 1, joint
        assert fmt(s["max"]) in [td.text() for td in tr[0].find_all("td")], (joint, s["max"])
    assert "max (rad)" in [th.text() for th in dev.find_all("th")]
    task = dom.by_id("deviation-task").find_all("tr", data_key="pos_max_m")[0]
    assert task.find_all("td")[0].text() == fmt(rep["deviation"]["task"]["pos_max_m"])
    timing = dom.by_id("timing")
    assert timing.tag == "table" and "p99 (ms)" in timing.text()
    period = timing.find_all("tr", data_name="period")[0]
    assert period.find_all("td")[1].text() == fmt(rep["timing"]["period_ms"]["p99"])
    buses = dom.by_id("buses")
    assert [tr.attrs["data-name"] for tr in buses.body_rows()] == list(rep["buses"])
    assert fmt(rep["buses"]["control"]["load_pct"]) in buses.text()
    dob = dom.by_id("dob")
    assert [tr.attrs["data-name"] for tr in dob.body_rows()] == list(rep["dob"])
    assert dom.find_all(id="sensitivity") == []  # no multisine in fig15
    events = dom.by_id("events")
    assert events.tag == "details" and len(events.body_rows()) == len(rep["events"])
    config = dom.by_id("config")
    assert config.tag == "details" and "name: paper-fig15" in config.find_all("pre")[0].text()
    header = dom.by_id("header").text()
    for text in ("paper-fig15", "lockstep", "inproc", str(rep["log"]), rep["run"]["hil_version"],
                 "Joint-space point-to-point move"):
        assert text in header, text


def test_every_figure_of_hil_plot_is_embedded_and_decodes(chromium, runs, tmp_path):
    dom = browser_dom(chromium, runs["tmp"] / "dob.html", tmp_path / "profile")
    plotted = [Path(p) for p in runs[("plot", "dob")].stdout.split()]
    assert plotted, runs[("plot", "dob")].stderr
    stem = runs["logs"]["dob"].stem
    figs = dom.find_all("figure", cls="fig")
    assert sorted(f.attrs["data-name"] for f in figs) == sorted(figure_key(p.name, stem) for p in plotted)
    for p in plotted:
        fig = dom.find_all("figure", cls="fig", data_name=figure_key(p.name, stem))[0]
        assert fig.find_all("figcaption")[0].text().strip()
        png = png_of(fig.find_all("img")[0])
        shape = decoded_shape(png)
        assert shape[:2] == decoded_shape(p.read_bytes())[:2] and shape[0] > 100 and shape[1] > 100, p.name


def test_what_comes_from_the_log_is_escaped(runs):
    """A hostile string in the log (a warning, the scenario's name) stays text."""
    rep = json.loads(runs[("inspect", "dob")].stdout)
    rep["warnings"] = ["<script>alert(1)</script> & <b>"]
    rep["run"]["scenario"] = '"><img src=x onerror=alert(1)>'
    html = run_html(rep, [], config_text="name: <i>x</i>\n")
    assert "<script>" not in html and "<img src=x" not in html and "<i>x</i>" not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt; &amp; &lt;b&gt;" in html
    # a log without limits: everything else is shown, and the verdict is not a pass (hil check fails it)
    p = DomBuilder()
    p.feed(run_html(rep, [], limits_error="the log records no limits (run.limits); pass --limits FILE"))
    assert p.root.by_id("verdict").attrs["data-ok"] == "false" and p.root.by_id("deviation").body_rows()


# ------------------------------------------------------------------ a sweep
@pytest.fixture(scope="module")
def sweep(runs) -> dict:
    """A sweep directory as `hil sweep` writes one, from the two runs: dob in [true, false]."""
    d = runs["tmp"] / "sweep"
    (d / "runs").mkdir(parents=True)
    rows = []
    for i, (k, dob) in enumerate((("dob", True), ("nodob", False))):
        log = d / "runs" / runs["logs"][k].name
        shutil.copy(runs["logs"][k], log)
        flat = flatten(json.loads(runs[("inspect", k)].stdout))
        rows.append({"run": f"r{i:03d}", "status": "ok", "error": "", "log": str(log.relative_to(d)),
                     "seed": 0, "set.dob": str(dob).lower(), **flat})
    columns = ["run", "status", "error", "log", "seed", "set.dob"]
    columns += [c for c in rows[0] if c not in columns]
    with open(d / "sweep.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, columns)
        w.writeheader()
        w.writerows(rows)
    (d / "sweep.json").write_text(json.dumps({
        "name": "dob-on-off", "scenario": "paper-fig15", "description": "Fig. 15 with & without the <DOB>",
        "axes": [{"key": "dob", "values": [True, False]}], "seeds": 1,  # as hil sweep writes them
        "columns": ["deviation.joint.*.max", "frames.lost", "buses.*.load_pct"]}))
    finish(start("plot", *(str(d / r["log"]) for r in rows), "--out", str(d / "plots")))
    r = finish(start("report", str(d), "--out", str(d / "report.html")))
    assert r.stdout.strip().splitlines()[-1] == str(d / "report.html")
    with open(d / "sweep.csv", newline="", encoding="utf-8") as fh:
        csv_rows = list(csv.DictReader(fh))
    return {"dir": d, "html": d / "report.html", "rows": csv_rows}


def test_a_sweep_report_as_the_browser_reads_it(chromium, sweep, tmp_path):
    dom = browser_dom(chromium, sweep["html"], tmp_path / "profile")
    assert_self_contained(dom)
    table = dom.by_id("sweep-table")
    trs = table.body_rows()
    assert [tr.attrs["data-run"] for tr in trs] == ["r000", "r001"]
    assert [tr.find_all("th")[0].text() for tr in trs] == ["r000", "r001"]
    heads = [th.text() for th in table.find_all("thead")[0].find_all("th")]
    joints = [c for c in sweep["rows"][0] if c.startswith("deviation.joint.") and c.endswith(".max")]
    assert len(joints) == 3 and heads[:2] == ["run", "status"]
    loads = [c for c in sweep["rows"][0] if c.startswith("buses.") and c.endswith(".load_pct") and c.count(".") == 2]
    assert loads == ["buses.control.load_pct", "buses.drive.load_pct", "buses.drive1.load_pct"]  # the real buses
    assert heads[heads.index("set.dob"):] == ["set.dob", *joints, "frames.lost", *loads, "log"]
    for tr, row in zip(trs, sweep["rows"]):
        for key in ("set.dob", *joints, "buses.control.load_pct"):
            td = tr.find_all("td", data_key=key)[0]
            assert td.attrs["data-value"] == row[key] and td.text() == fmt_text(row[key]), key
    shoulder = trs[1].find_all("td", data_key="deviation.joint.shoulder.max")[0]
    assert shoulder.text() == fmt(float(sweep["rows"][1]["deviation.joint.shoulder.max"]))
    assert "Fig. 15 with & without the <DOB>" in dom.by_id("header").text()
    assert cells(dom.by_id("sweep-axes")) == [["dob", "true, false"]]
    assert dom.by_id("verdict").attrs["data-ok"] == "true"
    plots = sorted(p.name for p in (sweep["dir"] / "plots").glob("*.png"))
    figs = dom.find_all("figure", cls="fig")
    assert plots and [f.attrs["data-name"] for f in figs] == plots
    for f in figs:
        assert decoded_shape(png_of(f.find_all("img")[0]))[0] > 100


def test_a_failed_run_of_a_sweep_is_shown_with_its_error():
    cols = ["run", "status", "error", "log", "seed", "set.a", "deviation.joint.j0.max",
            "deviation.joint.j1.max", "deviation.task.pos_max_m", "frames.lost"]
    rows = [dict(zip(cols, ["r0", "ok", "", "runs/r0.mcap", "0", "1", "0.000123456", "2e-05", "0.5", "0"])),
            dict(zip(cols, ["r1", "failed", "hil up: <exit 3>", "", "0", "2", "", "", "", ""]))]
    html = sweep_html({"name": "s", "axes": {"a": [1, 2]}}, rows, cols)  # no columns: the deviation maxima
    p = DomBuilder()
    p.feed(html)
    dom = p.root
    trs = dom.by_id("sweep-table").body_rows()
    assert [tr.attrs["class"] for tr in trs] == ["ok", "failed"]
    assert trs[1].find_all("td", cls="error")[0].text() == "hil up: <exit 3>"
    assert "hil up: <exit 3>" in dom.by_id("sweep-failed").text()
    assert dom.by_id("verdict").attrs["data-ok"] == "false"
    assert [td.attrs["data-key"] for td in trs[0].find_all("td") if "data-key" in td.attrs] == \
        ["seed", "set.a", "deviation.joint.j0.max", "deviation.joint.j1.max", "deviation.task.pos_max_m"]
    assert trs[0].find_all("td", data_key="deviation.joint.j0.max")[0].text() == "0.0001235"
    assert cells(dom.by_id("sweep-axes")) == [["a", "1, 2"]]  # sweep.json's axes given as a mapping
    assert expand_columns(["deviation.*.j0.max", "nope.*"], cols) == (["deviation.joint.j0.max"], ["nope.*"])


def test_what_cannot_be_reported_is_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "sweep.csv").write_text("")
    for args, needle in (((str(tmp_path / "nope.mcap"),), "no such file"),
                         ((str(tmp_path / "empty"),), "no .mcap log in it"),
                         ((str(tmp_path / "bad"),), "sweep.csv: empty")):
        r = finish(start("report", *args, "--out", str(tmp_path / "r.html")), (2,))
        assert needle in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "r.html").exists()
