"""`hil sweep`: one scenario run over a grid of config values, on Dask, into one table.

A sweep is a scenario, axes (`KEY: [values]`, a KEY a dotted config path with list indices
or `*` for every element: `joints.*.g`), a number of seeds and the columns its summary
shows. It comes from a sweep file (`hil/sweeps/*.yaml`, or your own YAML with a `scenario:`
key) or from a scenario alone plus `--set KEY=V1,V2,...`.

Steps, each a function here:

- `load_sweep`: the sweep's definition (file and command line merged);
- `prepare`: every grid point applied to the scenario's raw dict (after `extends:`) and
  validated by `hil.config.from_dict`, so a bad key or value is one error naming it before
  anything runs; the run ids, seeds and data IDs;
- `execute`: each run as one Dask task (`run_task`: the bench on the in-process engine, then
  `hil.analysis.inspect_log` of its MCAP, in the worker), collected with `as_completed`; a
  failed run is a row saying why and never stops the others;
- `write_tables`, `plot_sweep`: `sweep.csv`, `sweep.parquet` and `plots/*.png`;
  `summary_text`: the table of the sweep's columns for a terminal.

The table (a contract: `hil report` reads it): `run`, `status` (ok | failed), `error` (empty
when ok), `log` (relative to the sweep's directory), `seed`, `set.<KEY>` per axis, then
every number, bool and string of the run's `hil inspect --json` report, flattened with
dotted keys (lists skipped).
"""

from __future__ import annotations

import copy
import csv
import itertools
import json
import logging
import math
import multiprocessing
import numbers
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from hil import dotted
from hil.errors import ConfigError, HilError

CONTRACT = ("run", "status", "error", "log", "seed")  # the table's first columns, in order
DEFAULT_COLUMNS = ["deviation.joint.*.max", "deviation.task.pos_max_m"]
DATA_ID_BASE = 0x5E00  # run i's E2E data ID: DATA_ID_BASE + i (mod 2^16), so a sweep reproduces
SWEEP_KEYS = {"name", "description", "scenario", "set", "seeds", "duration_s", "columns"}
_SAFE = re.compile(r"[^A-Za-z0-9._=+-]+")
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")  # 1e-4, which YAML 1.1 leaves a string


# ------------------------------------------------------------------ definition
@dataclass
class Axis:
    key: str  # a dotted config path: emulator.payload.mass, joints.*.g, joints.1.J_n
    values: list
    origin: str = "--set"  # where it was given, for errors: --set, or "<sweep>: set"


@dataclass
class Sweep:
    name: str
    scenario: str  # a scenario name or YAML path
    axes: list[Axis]
    seeds: int = 1
    duration_s: float | None = None
    columns: list[str] = field(default_factory=lambda: list(DEFAULT_COLUMNS))
    description: str = ""
    source: str = ""  # the sweep file (or the scenario, for a sweep given on the command line)


@dataclass
class Run:
    index: int
    id: str
    settings: dict  # axis key -> value
    seed: int
    data_id: int
    config: dict  # the validated config, as JSON


@dataclass
class Prepared:
    sweep: Sweep
    runs: list[Run]
    out: Path
    engine: str
    scenario_source: str


@dataclass
class SweepResult:
    rows: list[dict]  # one per run, in run order
    csv: Path
    parquet: Path
    plots: list[Path]
    failed: int
    interrupted: bool = False


def sweep_names() -> list[str]:
    d = resources.files("hil") / "sweeps"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".yaml"))


def parse_value(text: str) -> Any:
    """A value as a YAML scalar (`1`, `1.5`, `true`, `pd`, `[0, 0, 0.1]`); `1e-4` is a number."""
    text = text.strip()
    if _NUMBER.match(text):
        return int(text) if re.fullmatch(r"[+-]?\d+", text) else float(text)
    try:
        return yaml.safe_load(text) if text else ""
    except yaml.YAMLError:
        return text


def _split_values(text: str) -> list[str]:
    """V1,V2,... split on the commas outside brackets and quotes."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    return [*out, cur]


def parse_set(text: str) -> Axis:
    """`KEY=V1,V2,...` as an axis."""
    key, eq, values = text.partition("=")
    key = key.strip()
    if not eq or not key or not values.strip():
        raise HilError(f"--set {text}: expected KEY=V1,V2,... (e.g. joints.*.g=300,700)")
    parts = _split_values(values)
    if any(not p.strip() for p in parts):
        raise HilError(f"--set {text}: an empty value")
    return Axis(key, [parse_value(p) for p in parts])


def _sweep_error(source: str, key: str, expected: str, got: object = None) -> ConfigError:
    return ConfigError(f"{source}:{key}", expected, got)


def _read_sweep_file(data: dict, source: str, base_dir: Path | None) -> Sweep:
    extra = [k for k in data if k not in SWEEP_KEYS]
    if extra:
        raise _sweep_error(source, str(extra[0]), f"a sweep key ({', '.join(sorted(SWEEP_KEYS))})")
    scenario = data.get("scenario")
    if not isinstance(scenario, str) or not scenario:
        raise _sweep_error(source, "scenario", "a scenario name or YAML file", scenario)
    if base_dir is not None and not Path(scenario).is_absolute() and (base_dir / scenario).is_file():
        scenario = str(base_dir / scenario)  # a scenario file next to the sweep file
    sets = data.get("set") or {}
    if not isinstance(sets, dict):
        raise _sweep_error(source, "set", "a mapping KEY: [values]", type(sets).__name__)
    axes = []
    for k, v in sets.items():
        values = v if isinstance(v, list) else [v]
        if not values:
            raise _sweep_error(source, f"set.{k}", "at least one value")
        axes.append(Axis(str(k), values, f"{source}: set"))
    seeds = data.get("seeds", 1)
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise _sweep_error(source, "seeds", "a number of seeds >= 1", seeds)
    duration = data.get("duration_s")
    if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float))
                                 or duration <= 0):
        raise _sweep_error(source, "duration_s", "a number of seconds > 0", duration)
    columns = data.get("columns") or list(DEFAULT_COLUMNS)
    if not isinstance(columns, list) or not all(isinstance(c, str) and c for c in columns):
        raise _sweep_error(source, "columns", "a list of `hil inspect --json` key paths", columns)
    name = data.get("name") or (Path(source).stem if base_dir is not None else source)
    description = " ".join(str(data.get("description", "")).split())
    return Sweep(str(name), scenario, axes, seeds, duration, columns, description, source)


def load_sweep(ref: str, sets: list[str] = (), seeds: int | None = None) -> Sweep:
    """A shipped sweep's name, a sweep YAML file (it has `scenario:`), or a scenario name or
    YAML file; `sets` (`KEY=V1,V2`) add axes or replace the file's values of a key."""
    from hil import config

    path = Path(ref)
    sweep = None
    if ref in sweep_names():
        text = (resources.files("hil") / "sweeps" / f"{ref}.yaml").read_text()
        sweep = _read_sweep_file(_yaml_mapping(text, ref), ref, None)
        sweep.name = sweep.name or ref
    elif path.suffix in (".yaml", ".yml") and path.is_file():
        data = _yaml_mapping(path.read_text(), str(path))
        if "scenario" in data:
            sweep = _read_sweep_file(data, str(path), path.resolve().parent)
    elif not path.exists() and ref not in config.scenario_names():
        raise ConfigError("SCENARIO_OR_SWEEP", f"a sweep ({', '.join(sweep_names())}), a scenario "
                          f"({', '.join(config.scenario_names())}) or a YAML file", ref)
    if sweep is None:  # a scenario alone: the command line gives the axes
        sweep = Sweep(path.stem if path.suffix in (".yaml", ".yml") else ref, ref, [], source=ref)
    for text in sets or ():
        ax = parse_set(text)
        old = next((a for a in sweep.axes if a.key == ax.key), None)
        if old is not None:
            old.values, old.origin = ax.values, ax.origin
        else:
            sweep.axes.append(ax)
    if seeds is not None:
        if seeds < 1:
            raise HilError(f"--seeds {seeds}: expected a number of seeds >= 1")
        sweep.seeds = seeds
    return sweep


def _yaml_mapping(text: str, source: str) -> dict:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(source, f"valid YAML ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(source, "a YAML mapping", type(data).__name__)
    return data


def raw_scenario(ref: str) -> tuple[dict, str]:
    """The scenario's YAML as a dict, `extends:` merged (as `hil.config.load` reads it), and
    its source name for errors."""
    from hil import config

    path = Path(ref)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise ConfigError("SCENARIO", "an existing YAML file", str(path))
        text, source = path.read_text(), str(path)
    elif ref in config.scenario_names():
        text, source = (resources.files("hil") / "scenarios" / f"{ref}.yaml").read_text(), ref
    else:
        raise ConfigError("SCENARIO", f"one of {', '.join(config.scenario_names())} or a YAML file path", ref)
    data = _yaml_mapping(text, source)
    if "extends" in data:
        base = data.pop("extends")
        if base not in config.scenario_names():
            raise ConfigError(f"{source}:extends", f"one of {', '.join(config.scenario_names())}", base)
        base_text = (resources.files("hil") / "scenarios" / f"{base}.yaml").read_text()
        data = config._merged(_yaml_mapping(base_text, base), data)
    return data, source


# ------------------------------------------------------------------- overrides
def apply_override(data: dict, key: str, value: Any, defaults: dict) -> None:
    """Set `key` (dotted; list indices; `*` for every element or key) to `value` in the raw
    config dict `data`, in place. A level the YAML leaves out is filled in from `defaults`
    (the validated config, dumped), so `joints.*.g` works on a scenario that keeps the
    builtin joints. Unknown keys are left for validation to name; a path that cannot be
    followed (an index out of range, a number's sub-key) is a ConfigError naming it."""
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ConfigError(key or "<empty>", "a dotted config key such as emulator.payload.mass or joints.*.g")

    def walk(node: Any, dflt: Any, i: int) -> None:
        part, last, here = parts[i], i == len(parts) - 1, ".".join(parts[:i]) or "<root>"
        if isinstance(node, list):
            if part == "*":
                idx = range(len(node))
            else:
                try:
                    idx = [int(part)]
                except ValueError:
                    raise ConfigError(key, f"a list index or * after {here}", part) from None
                if not 0 <= idx[0] < len(node):
                    raise ConfigError(key, f"an index 0..{len(node) - 1} of {here} ({len(node)} entries)",
                                      idx[0])
            for j in idx:
                sub = dflt[j] if isinstance(dflt, list) and j < len(dflt) else None
                if last:
                    node[j] = copy.deepcopy(value)
                else:
                    node[j] = descend(node[j], sub, i, f"{here}.{j}")
        elif isinstance(node, dict):
            dd = dflt if isinstance(dflt, dict) else {}
            keys = list(dict.fromkeys([*node, *dd])) if part == "*" else [part]
            for k in keys:
                if last:
                    node[k] = copy.deepcopy(value)
                    continue
                child = node.get(k)
                if child is None:
                    if k in dd and dd[k] is None:
                        raise ConfigError(key, f"{here}.{k} to be set in the scenario (it is null there)"
                                          .removeprefix("<root>."))
                    child = copy.deepcopy(dd[k]) if k in dd else {}
                node[k] = descend(child, dd.get(k), i, f"{here}.{k}".removeprefix("<root>."))
        else:
            raise ConfigError(key, f"a mapping or list at {here}, which is a value", node)

    def descend(child: Any, dflt: Any, i: int, at: str) -> Any:
        if not isinstance(child, (dict, list)):
            raise ConfigError(key, f"{at} to be a mapping or a list (it is a value)", child)
        walk(child, dflt, i + 1)
        return child

    walk(data, defaults, 0)


def _fmt(v: Any) -> str:
    """A value in a run id or a legend: 1500 not 1500.0, true, pd, [0,0,0.1]."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def short_names(keys: list[str]) -> dict[str, str]:
    """Each key's shortest dotted suffix (without `*`) that no other key shares: `joints.*.g`
    -> `g`, `emulator.payload.mass` -> `mass`."""
    segs = {k: [p for p in k.split(".") if p != "*"] or [k] for k in keys}
    out = {}
    for k in keys:
        for n in range(1, len(segs[k]) + 1):
            cand = ".".join(segs[k][-n:])
            if all(".".join(segs[o][-n:]) != cand for o in keys if o != k):
                break
        out[k] = cand
    return out


def _safe(text: str) -> str:
    return _SAFE.sub("_", text).strip("_") or "_"


def _one_line(err: BaseException) -> str:
    text = str(err) if isinstance(err, HilError) else f"{type(err).__name__}: {err}"
    return " ".join(text.split()) or type(err).__name__


def prepare(sweep: Sweep, out: Path, engine: str = "inproc") -> Prepared:
    """Every grid point validated (the scenario's raw dict, each axis value applied, then
    `hil.config.from_dict`), the robot checked, the runs named; nothing has run yet."""
    from hil import config
    from hil.kinematics import check_robot

    if engine != "inproc":
        raise HilError(f"--engine {engine}: hil sweep runs the in-process engine only (inproc): parallel "
                       "runs of the processes engine would share the buses")
    for path in (out / "sweep.json", out / "sweep.csv"):
        if path.exists():
            raise HilError(f"--out {out}: holds a sweep already ({path.name}); give a new directory")
    raw, source = raw_scenario(sweep.scenario)
    base_cfg = config.from_dict(copy.deepcopy(raw), source)
    defaults = base_cfg.model_dump(mode="json")
    if sweep.duration_s is not None:
        raw["duration_s"] = sweep.duration_s
    keys = [a.key for a in sweep.axes]
    if len(set(keys)) != len(keys):
        raise HilError(f"{sweep.source}: a key given twice: {next(k for k in keys if keys.count(k) > 1)}")

    def applied(settings: dict, origin: dict) -> dict:
        d = copy.deepcopy(raw)
        for k, v in settings.items():
            try:
                apply_override(d, k, v, defaults)
            except ConfigError as err:
                raise HilError(f"{origin[k]} {k}={_fmt(v)}: {err}") from None
        return d

    origin = {a.key: a.origin for a in sweep.axes}
    for a in sweep.axes:  # one value at a time first: an error names the key and value at fault
        for v in a.values:
            try:
                config.from_dict(applied({a.key: v}, origin), source)
            except ConfigError as err:
                raise HilError(f"{a.origin} {a.key}={_fmt(v)}: {err}") from None
    labels = short_names([a.key for a in sweep.axes if len(a.values) > 1])
    grid = list(itertools.product(*(a.values for a in sweep.axes)))
    width = max(3, len(str(len(grid) * sweep.seeds - 1)))
    runs, robots = [], set()
    for combo in grid:
        settings = dict(zip(keys, combo))
        try:
            cfg = config.from_dict(applied(settings, origin), source)
        except ConfigError as err:
            both = ", ".join(f"{k}={_fmt(v)}" for k, v in settings.items())
            raise HilError(f"the run {both}: {err}") from None
        if any(f.kind == "kill" for f in cfg.faults):  # as InprocEngine refuses it, before anything runs
            raise HilError(f"{source}: a kill fault needs --engine processes (one process a node, to kill), "
                           "which hil sweep does not run")
        robot = (cfg.robot.urdf, cfg.robot.tool_frame, tuple(j.name for j in cfg.joints))
        if robot not in robots:
            robots.add(robot)
            check_robot(cfg)
        dumped = cfg.model_dump(mode="json")
        for i in range(sweep.seeds):
            n = len(runs)
            seed = cfg.seed + i
            label = "-".join(f"{labels[k]}={_fmt(v)}" for k, v in settings.items() if k in labels)
            rid = _safe(f"r{n:0{width}d}" + (f"-{label}" if label else "") + f"-seed={seed}")[:200]
            runs.append(Run(n, rid, settings, seed, (DATA_ID_BASE + n) % (1 << 16), {**dumped, "seed": seed}))
    return Prepared(sweep, runs, out, engine, source)


# ---------------------------------------------------------------- one run (a task)
def run_one(cfg, path: Path, engine: str = "inproc", data_id: int | None = None,
            on_status: Callable[[dict], None] | None = None):
    """One lockstep run of `cfg` into `path`, as `hil up --engine inproc` runs it; its `RunResult`."""
    from hil.bench.run import plan, run_bench

    if engine != "inproc":
        raise HilError(f"engine {engine}: a sweep runs the in-process engine only (inproc)")
    spec = plan(cfg, engine=engine, data_id=data_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    _allow_children()
    return run_bench(spec, path, engine=engine, on_status=on_status)


def _allow_children() -> None:
    """The engine forks its recorder with multiprocessing, which refuses to in a daemonic
    process: a Dask worker is one unless started with `distributed.worker.daemon: False` (our
    LocalCluster is; a `dask worker` or another cluster's may not be). The recorder child is
    joined (or killed) by the engine before the run returns, so the flag guards nothing here."""
    proc = multiprocessing.current_process()
    if proc._config.get("daemon"):  # multiprocessing's only switch for it
        proc._config["daemon"] = False


def flatten(report: dict) -> dict:
    """Every number, bool, string (and null) leaf of a `hil inspect --json` report under its
    dotted key; lists skipped; the report's own `log` (an absolute path) left to the table's.
    Numbers as Python's int and float (numpy's too: the report of `inspect_log` before JSON)."""
    out: dict = {}
    for key, v in dotted.flatten({k: v for k, v in report.items() if k != "log"}).items():
        if v is None or isinstance(v, (bool, str)):
            out[key] = v
        elif isinstance(v, numbers.Integral):
            out[key] = int(v)
        elif isinstance(v, numbers.Real):
            out[key] = float(v)
    for k in CONTRACT:
        out.pop(k, None)
    return out


def _base_row(task: dict) -> dict:
    return {"run": task["run"], "status": "ok", "error": "", "log": task["log"], "seed": task["seed"],
            **{f"set.{k}": v for k, v in task["settings"].items()}}


def failed_row(task: dict, error: str) -> dict:
    row = _base_row(task)
    row.update(status="failed", error=error)
    if not (Path(task["out"]) / task["log"]).exists():
        row["log"] = ""
    return row


def run_task(task: dict) -> dict:
    """One run and its `inspect_log`, in the worker: the table's row. Never raises."""
    from hil import config
    from hil.analysis import inspect_log

    row = _base_row(task)
    path = Path(task["out"]) / task["log"]
    try:
        cfg = config.from_dict(task["config"], task["run"])
        res = run_one(cfg, path, task["engine"], task["data_id"])
        if not (res.ok or res.expected_stop):  # the stop the scenario injects is its end, as in hil up
            row.update(status="failed", error=" ".join(str(res.reason).split()) or "the run failed")
    except Exception as err:  # noqa: BLE001 - a row saying why, the other runs go on
        row.update(status="failed", error=_one_line(err))
    if not path.exists():
        row["log"] = ""
        if row["status"] == "ok":
            row.update(status="failed", error=f"no log was written ({task['log']})")
        return row
    try:
        row.update(flatten(inspect_log(path)))
    except Exception as err:  # noqa: BLE001
        if row["status"] == "ok":
            row.update(status="failed", error=f"inspect {task['log']}: {_one_line(err)}")
    return row


# ------------------------------------------------------------------ distribution
def _quiet_dask() -> None:
    for name in ("distributed", "dask", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.ERROR)


def execute(prep: Prepared, jobs: int | None = None, scheduler: str | None = None,
            on_start: Callable[[str], None] | None = None,
            on_row: Callable[[dict], None] | None = None) -> SweepResult:
    """Every run as a Dask task, on a LocalCluster of `jobs` worker processes (default: one a
    CPU) or on the scheduler at `scheduler`; rows as they complete (`on_row`). The tables and
    plots are written at the end, and on Ctrl-C for the runs done (then `interrupted`)."""
    import os

    import dask

    _quiet_dask()
    from distributed import Client, LocalCluster, as_completed

    if jobs is not None and jobs < 1:
        raise HilError(f"--jobs {jobs}: expected a number of worker processes >= 1")
    out = prep.out.resolve()
    (out / "runs").mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    _write_json(prep, out, started, None)
    tasks = [{"run": r.id, "index": r.index, "settings": r.settings, "seed": r.seed, "data_id": r.data_id,
              "config": r.config, "engine": prep.engine, "out": str(out), "log": f"runs/{r.id}.mcap"}
             for r in prep.runs]
    rows: dict[int, dict] = {}
    interrupted = False
    cluster = client = None
    with dask.config.set({"distributed.worker.daemon": False,  # the engine forks its recorder
                          "distributed.scheduler.work-stealing": True,
                          "logging.distributed": "error"}):
        try:
            if scheduler:
                try:
                    client = Client(scheduler, timeout="10s")
                except (OSError, TimeoutError, ValueError) as err:
                    raise HilError(f"--scheduler {scheduler}: cannot connect ({_one_line(err)})") from None
                where = f"scheduler {scheduler}, {len(client.scheduler_info().get('workers', {}))} workers"
            else:
                n = max(1, min(jobs or os.cpu_count() or 1, len(tasks)))
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=None, silence_logs=logging.ERROR)
                client = Client(cluster)
                where = f"{n} local worker process{'es' if n > 1 else ''}"
            if on_start:
                on_start(where)
            futures = {client.submit(run_task, t, key=f"hil-sweep-{t['index']}-{t['run']}", pure=False): t
                       for t in tasks}
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    row = fut.result()
                except Exception as err:  # noqa: BLE001 - a worker died, the task was lost
                    row = failed_row(t, f"the task failed: {_one_line(err)}")
                rows[t["index"]] = row
                if on_row:
                    on_row(row)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()
    ordered = [rows[i] for i in sorted(rows)]
    csv_path, pq_path = write_tables(ordered, out)
    plots = plot_sweep(ordered, prep.sweep, out / "plots")
    failed = sum(r["status"] != "ok" for r in ordered)
    _write_json(prep, out, started, {"done": len(ordered), "failed": failed, "interrupted": interrupted,
                                     "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return SweepResult(ordered, csv_path, pq_path, plots, failed, interrupted)


def _write_json(prep: Prepared, out: Path, started: str, end: dict | None) -> None:
    from hil import __version__

    sw = prep.sweep
    doc = {"name": sw.name, "description": sw.description, "source": sw.source, "scenario": sw.scenario,
           "axes": [{"key": a.key, "values": a.values} for a in sw.axes], "seeds": sw.seeds,
           "duration_s": sw.duration_s, "columns": sw.columns, "engine": prep.engine,
           "hil_version": __version__, "started": started,
           "runs": [{"run": r.id, "settings": r.settings, "seed": r.seed, "data_id": f"0x{r.data_id:04X}",
                     "log": f"runs/{r.id}.mcap"} for r in prep.runs],
           **(end or {})}
    (out / "sweep.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")


# ---------------------------------------------------------------------- tables
def table_columns(rows: list[dict]) -> list[str]:
    """The contract's columns, the axes', then every figure in first-seen order."""
    cols = list(CONTRACT)
    for r in rows:
        for k in r:
            if k not in cols and k.startswith("set."):
                cols.append(k)
    seen = dict.fromkeys(cols)
    for r in rows:
        for k in r:
            if k not in seen:
                seen[k] = None
    return list(seen)


def _csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)  # a float as repr: it reads back exactly


def _arrow_column(values: list):
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, pa.bool_())
    if present and all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in present):
        return pa.array(values, pa.int64())
    if present and all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in present):
        return pa.array([None if v is None else float(v) for v in values], pa.float64())
    return pa.array([None if v is None else (v if isinstance(v, str) else _csv_cell(v)) for v in values],
                    pa.string())


def write_tables(rows: list[dict], out: Path) -> tuple[Path, Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = table_columns(rows)
    csv_path, pq_path = out / "sweep.csv", out / "sweep.parquet"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_csv_cell(r.get(c)) for c in cols])
    table = pa.table({c: _arrow_column([r.get(c) for r in rows]) for c in cols})
    pq.write_table(table, pq_path)
    return csv_path, pq_path


def expand_columns(patterns: list[str], keys: list[str]) -> list[str]:
    """The table's keys each pattern matches (`*`: one level, any key), in table order."""
    out: list[str] = []
    for p in patterns:
        rx = re.compile("^" + r"\.".join("[^.]+" if s == "*" else re.escape(s) for s in p.split(".")) + "$")
        out += [k for k in keys if rx.match(k) and k not in out]
    return out


def _is_num(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if _is_num(v):
        return f"{v:.4g}"
    return _fmt(v)


def summary_text(result: SweepResult, sweep: Sweep, width: int = 100) -> str:
    """The sweep's columns per run, in blocks that fit `width` (the first with the run's id and
    status, the others with its number), then the failed runs' errors."""
    rows = result.rows
    if not rows:
        return "no run completed"
    keys = [k for k in table_columns(rows) if k not in CONTRACT and not k.startswith("set.")]
    cols = expand_columns(sweep.columns, keys)
    heads = short_names(cols)
    ids = [r["run"] for r in rows]
    tags = [i.split("-", 1)[0] for i in ids]  # r003: the run in the blocks after the first
    cells = {c: [_cell(r.get(c)) for r in rows] for c in cols}
    wid = {c: max(len(heads[c]), *(len(x) for x in cells[c])) for c in cols}
    status = max(len("status"), *(len(r["status"]) for r in rows))
    lead = [max(len("run"), *(len(i) for i in ids)) + 2 + status, max(len("run"), *(len(t) for t in tags))]
    blocks, cur, used = [], [], lead[0]
    for c in cols:
        if cur and used + 2 + wid[c] > width:
            blocks.append(cur)
            cur, used = [], lead[1]
        cur.append(c)
        used += 2 + wid[c]
    blocks.append(cur)
    lines: list[str] = []
    for n, b in enumerate(blocks):
        if n:
            lines.append("")
        head = f"{'run':<{lead[0] - status - 2}}  {'status':<{status}}" if n == 0 else f"{'run':<{lead[1]}}"
        lines.append("  ".join([head, *(f"{heads[c]:>{wid[c]}}" for c in b)]).rstrip())
        for i, r in enumerate(rows):
            first = f"{ids[i]:<{lead[0] - status - 2}}  {r['status']:<{status}}" if n == 0 else \
                f"{tags[i]:<{lead[1]}}"
            lines.append("  ".join([first, *(f"{cells[c][i]:>{wid[c]}}" for c in b)]).rstrip())
    if not cols:
        lines.append(f"(none of the columns {', '.join(sweep.columns)} is in the reports)")
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines.append("")
        lines += [f"{r['run']}: {r['error']}" for r in failed]
    return "\n".join(lines)


# ----------------------------------------------------------------------- plots
def plot_sweep(rows: list[dict], sweep: Sweep, out: Path) -> list[Path]:
    """Per numeric summary column: it against the first numeric axis of more than one value
    (or the first such axis as categories), one line per combination of the other axes;
    over several seeds, the mean with the min-max band. The failed runs are left out."""
    axes = [a for a in sweep.axes if len(a.values) > 1]
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok or (not axes and sweep.seeds < 2):
        return []
    import numpy as np
    from matplotlib.figure import Figure

    xaxis = next((a for a in axes if all(_is_num(v) for v in a.values)), axes[0] if axes else None)
    xkey = f"set.{xaxis.key}" if xaxis else "seed"
    xvals = list(xaxis.values) if xaxis else sorted({r["seed"] for r in ok})
    numeric_x = all(_is_num(v) for v in xvals)
    others = [a for a in axes if a is not xaxis]
    names = short_names([a.key for a in axes])
    keys = [k for k in table_columns(ok) if k not in CONTRACT and not k.startswith("set.")]
    cols = [c for c in expand_columns(sweep.columns, keys) if any(_is_num(r.get(c)) for r in ok)]
    out.mkdir(parents=True, exist_ok=True)
    combos = list(itertools.product(*(a.values for a in others)))
    pos = {json.dumps(v, sort_keys=True, default=str): i for i, v in enumerate(xvals)}
    paths = []
    for c in cols:
        fig = Figure(figsize=(6.4, 4.2), dpi=120, layout="constrained")
        ax = fig.add_subplot()
        for k, combo in enumerate(combos):
            sel = [r for r in ok if all(r.get(f"set.{a.key}") == v for a, v in zip(others, combo))]
            xs, mean, lo, hi = [], [], [], []
            for x in xvals:
                ys = [r[c] for r in sel if _is_num(r.get(c)) and r.get(xkey) == x and not math.isnan(r[c])]
                if ys:
                    xs.append(x if numeric_x else pos[json.dumps(x, sort_keys=True, default=str)])
                    mean.append(float(np.mean(ys)))
                    lo.append(min(ys))
                    hi.append(max(ys))
            if not xs:
                continue
            label = ", ".join(f"{names[a.key]}={_fmt(v)}" for a, v in zip(others, combo)) or None
            if numeric_x:
                line, = ax.plot(xs, mean, "o-", label=label)
                if any(h > m for h, m in zip(hi, lo)):
                    ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2)
            else:  # categories: points (min-max bars), side by side per combination, no lines between
                shift = 0.3 * (k / max(1, len(combos) - 1) - 0.5) if len(combos) > 1 else 0.0
                err = [np.subtract(mean, lo), np.subtract(hi, mean)]
                ax.errorbar([x + shift for x in xs], mean, yerr=err, fmt="o", capsize=3, label=label)
        if numeric_x:
            pos_x = [float(x) for x in xvals]
            if min(pos_x) > 0 and max(pos_x) / min(pos_x) >= 20:
                ax.set_xscale("log")
        else:
            ax.set_xticks(range(len(xvals)), [_fmt(x) for x in xvals])
        ax.set_xlabel(xaxis.key if xaxis else "seed")
        ax.set_ylabel(c)
        ax.set_title(f"{sweep.name}: {c}", fontsize=10)
        ax.grid(True, alpha=0.3)
        if others:
            ax.legend(fontsize=8)
        path = out / f"{_safe(c)}.png"
        fig.savefig(path)
        paths.append(path)
    return paths


# -------------------------------------------------------------------- progress
class SweepProgress:
    """stderr while a sweep runs: on a terminal a rich bar (done, left, failed, ETA); piped, a
    line after each run: `hil sweep: 3/16 runs done, 1 failed, ETA 42 s`."""

    def __init__(self, total: int, tty: bool, echo: Callable[[str], None]):
        self.total, self.tty, self.echo = total, tty, echo
        self.done = self.failed = 0
        self.t0 = time.monotonic()
        self.bar = self.task = None

    def start(self, where: str) -> None:
        self.t0 = time.monotonic()
        if self.tty:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("hil sweep"), BarColumn(),
                                TextColumn("{task.completed}/{task.total} runs done, {task.fields[left]} "
                                           "left, {task.fields[failed]} failed, ETA"), TimeRemainingColumn(),
                                console=Console(stderr=True))
            self.bar.start()
            self.task = self.bar.add_task("sweep", total=self.total, left=self.total, failed=0)

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row["status"] != "ok"
        left = self.total - self.done
        if row["status"] != "ok":
            msg = f"hil sweep: {row['run']} failed: {row['error']}"
            if self.bar is not None:
                self.bar.console.print(msg, markup=False, highlight=False, soft_wrap=True)
            else:
                self.echo(msg)
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done, left=left, failed=self.failed)
        else:
            eta = (time.monotonic() - self.t0) / self.done * left
            self.echo(f"hil sweep: {self.done}/{self.total} runs done, {self.failed} failed, ETA {eta:.0f} s")

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
