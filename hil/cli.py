"""The `hil` command line. Commands are thin: options and a docstring, then one call into
the library. This is the only layer that prints."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Annotated, Optional

import typer

from hil.errors import HilError

STARTED = time.monotonic()  # the interpreter and the CLI are up: a node's start-up phases go on from here
PROGRESS_S = 5.0  # `hil up` with stderr piped: a progress line this often

# plain help, as CAN tools print theirs: flags without a type, values with a metavar
app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  rich_markup_mode=None,
                  help="HIL bench for robot manipulators: DOB joint servos, a task-space controller and a "
                       "Pinocchio emulator over CAN, recorded to MCAP.")
STATE = {"debug": False}
# and arguments by their metavar alone, as options are (typer appends "<str>", "<list[Path]>")
typer.core.TyperArgument.display_type_rich = lambda self, ctx: None

BusOpt = Annotated[Optional[list[str]], typer.Option(
    "--bus", metavar="SPEC",
    help="udp | socketcan | auto | INTERFACE[:CHANNEL] for every bus, or BUS=SPEC for one (control, drive, drive<N>)")]
LockOpt = Annotated[bool, typer.Option("--lockstep", help="deterministic, as fast as the CPUs allow")]
DurOpt = Annotated[Optional[float], typer.Option("--duration", metavar="SECONDS",
                                                 help="run length in seconds (default: the scenario's)")]
SeedOpt = Annotated[Optional[int], typer.Option("--seed", metavar="N", help="seed of every random disturbance")]
DobOpt = Annotated[bool, typer.Option("--no-dob", help="the same as --law pd: tau_dis_hat = 0, for comparison runs")]
LawOpt = Annotated[Optional[str], typer.Option(
    "--law", metavar="LAW", help="control law: dob | pd | pd_gravity | computed_torque (default: the scenario's "
                                 "control.law)")]
DataIdOpt = Annotated[Optional[str], typer.Option(
    "--data-id", metavar="ID",
    help="the run's 16-bit E2E data ID (0x1A2B), CRC'd with every control frame, never sent")]


def _data_id(text: str | None) -> int | None:
    from hil.protocol.codec import parse_data_id

    try:
        return None if text is None else parse_data_id(text)
    except ValueError as exc:
        raise HilError(str(exc)) from None


def _fail(err: BaseException, code: int = 2) -> None:
    if STATE["debug"]:
        traceback.print_exception(err)
    typer.echo(f"hil: error: {err}", err=True)
    raise typer.Exit(code)


def _bus_specs(values: list[str] | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for v in values or []:
        name, eq, spec = v.partition("=")
        if eq:
            out[name] = spec  # the config's bus names: BenchSpec.build checks them
        else:
            out["*"] = v  # every bus
    return out


def _load(ref: str, duration: float | None, seed: int | None, law: str | None = None, no_dob: bool = False):
    from typing import get_args

    from hil import config

    cfg, _ = config.load(ref)
    if no_dob:
        if law not in (None, "pd"):
            raise HilError(f"--no-dob is --law pd: it cannot go with --law {law}")
        law = "pd"
    if law is not None:
        if law not in get_args(config.Law):
            raise HilError(f"--law {law}: expected one of {', '.join(get_args(config.Law))}")
        cfg.control.law = law
    if duration is not None:
        if duration <= 0:
            raise HilError("--duration: expected a number of seconds > 0")
        cfg.duration_s = duration
    if seed is not None:
        cfg.seed = seed
    return cfg


@app.callback()
def _main(debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False) -> None:
    STATE["debug"] = debug
    signal.signal(signal.SIGINT, signal.default_int_handler)  # the command handles Ctrl-C from here


def _interrupted(*_a) -> None:
    """Ctrl-C before a command runs (while the CLI starts): one line, nothing to clean up."""
    os.write(2, b"hil: interrupted\n")
    os._exit(130)


def refused_line(refused: dict[str, int], buses: dict, wire: bool) -> str:
    """`hil up`'s line for the frames the nodes' full transmit queues refused: per bus, and
    how to lengthen each queue (the wire model's setting, or the SocketCAN interface's)."""
    if wire:
        longer = ", ".join(f"buses.{bus}.txqueuelen" for bus in refused)
    else:
        longer = ", ".join(f"`sudo ip link set {rb.channel} txqueuelen 1000`" for bus in refused
                           if (rb := buses.get(bus)) is not None and rb.backend == "socketcan")
    return (f"hil: the nodes' transmit queues were full and refused {sum(refused.values())} frames "
            f"({', '.join(f'{bus} {n}' for bus, n in refused.items())}): a longer queue may help "
            f"({longer or 'in the interface driver'}); `hil inspect` counts them")


@app.command()
def up(
    scenario: Annotated[str, typer.Argument(help="scenario name (paper-fig15, paper-fig16, ...) or YAML file",
                                            metavar="SCENARIO")]
    = "paper-fig15",
    lockstep: LockOpt = False,
    duration: DurOpt = None,
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="directory for the MCAP log")] = \
        Path("logs"),
    bus: BusOpt = None,
    law: LawOpt = None,
    no_dob: DobOpt = False,
    seed: SeedOpt = None,
    no_emulator: Annotated[bool, typer.Option(
        "--no-emulator", help="drive real drives (or a separately started `hil node emulator`: give it and "
                              "this run the same --data-id)")] = False,
    enable_torque: Annotated[bool, typer.Option(
        "--enable-torque", help="with --no-emulator: arm the drives and send torque (opt-in)")] = False,
    rt: Annotated[bool, typer.Option("--rt", help="ask for SCHED_FIFO and locked memory, and say "
                                     "what each node got")] = False,
    check: Annotated[bool, typer.Option("--check", help="at the end, apply the scenario's limits to "
                                        "the log, as `hil check` does")] = False,
    junit: Annotated[Optional[Path], typer.Option("--junit", metavar="FILE",
                                                  help="with --check: JUnit XML here")] = None,
    engine: Annotated[str, typer.Option("--engine", metavar="NAME",
                                        help="processes: one OS process a node on real buses; "
                                        "inproc: every node core in one process, lockstep, for fast "
                                        "campaigns")] = "processes",
    data_id: Annotated[Optional[str], typer.Option(
        "--data-id", metavar="ID", help="pin the run's 16-bit E2E data ID (default: a random one per run), e.g. to "
                          "reproduce a lockstep run's frames byte for byte")] = None,
    force: Annotated[bool, typer.Option("--force", help="run a bus plan whose worst-case timing (response-time "
                                        "analysis) cannot meet its deadlines, instead of refusing it")] = False,
    wire: Annotated[bool, typer.Option("--wire", help="with --engine inproc: each bus serializes its frames at "
                                       "its bitrate, arbitrated by ID, in virtual time (delays and deadline "
                                       "misses an overloaded wire would cause)")] = False,
    quiet: Annotated[bool, typer.Option("-q", "--quiet", help="only errors on stderr, and the log's path on "
                                        "stdout: log=$(hil up -q ...)")] = False,
) -> None:
    """Start the whole bench, show live status, stop cleanly at the end or on Ctrl-C."""
    say = typer.echo if not quiet else (lambda *_a, **_k: None)  # what -q keeps quiet
    try:
        from hil.bench.run import plan, run_bench

        cfg = _load(scenario, duration, seed, law, no_dob)
        torque = enable_torque or not no_emulator
        spec = plan(cfg, engine=engine, bus_specs=_bus_specs(bus), lockstep=lockstep, torque_enabled=torque, rt=rt,
                    data_id=_data_id(data_id), emulator=not no_emulator, force=force, wire=wire)
        lockstep = spec.lockstep
        if not torque:
            say("hil: torque disabled: the drives stay idle (a dry run); pass --enable-torque to "
                "arm them", err=True)
        for rb in spec.buses.values() if engine == "processes" else ():
            if rb.notice:
                say(f"hil: {rb.notice}", err=True)
        law_tag = "" if cfg.control.law == "dob" else "-" + cfg.control.law.replace("_", "-")
        path = _new_log_path(out, f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}{law_tag}")
        where = ("in-process engine" if engine == "inproc" else
                 ", ".join(rb.describe() for rb in spec.buses.values()))
        say(f"hil: {cfg.name}: {cfg.cycles} cycles of {cfg.period_s * 1e3:g} ms, "
                   f"{'lockstep' if lockstep else 'realtime'}, {where}, data ID 0x{spec.data_id:04X}",
                   err=True)
        if not quiet:  # what real wires would make of this plan (the udp backend has no wire timing)
            say(f"hil: {spec.bus_verdict.summary}", err=True)
            for line in spec.bus_verdict.late:  # refused by `plan` unless --force
                say(f"hil: warning: {line}", err=True)
        tty = sys.stderr.isatty()
        shown = [-PROGRESS_S]

        def show(s: dict) -> None:
            eta = (s["cycles"] - s["cycle"]) / s["rate"] if s["rate"] > 0 else None
            line = f"cycle {s['cycle']}/{s['cycles']}  {s['rate']:.0f} cycles/s" + \
                (f"  ETA {eta:.0f} s" if eta is not None else "")
            if "late" in s:
                line += (f"  misses {s['late']}  stale {s['stale']}  loop latency p50 {s['lat_p50_ms']:.2f} ms "
                         f"max {s['lat_max_ms']:.2f} ms")
            if tty:
                say("\r" + line.ljust(100), nl=False, err=True)
            elif s["cycle"] > 0 and time.monotonic() - shown[0] >= PROGRESS_S:
                shown[0] = time.monotonic()  # piped (CI): a line when the cycles start, then every PROGRESS_S
                say(f"hil: running: {line}", err=True)

        res = run_bench(spec, path, engine=engine, on_status=show, emulator=not no_emulator,
                        on_started=lambda line: say(f"hil: {line}", err=True), wire=wire)
    except HilError as err:
        _fail(err)
    except KeyboardInterrupt:  # before the bench's own handlers: nothing was started
        _fail(HilError("interrupted before the bench started: no log was written"), 130)
    if tty:
        say("", err=True)
    for ev in res.events:
        if ev.get("event") == "rt":
            got = ", ".join(f"{k} {v}" for k, v in ev.items() if k not in ("event", "node"))
            say(f"hil: --rt {ev['node']}: {got}", err=True)
    rate = res.cycles / res.wall_s if res.wall_s else 0.0
    frames = ", ".join(f"{bus} {n}" for bus, n in res.stats.get("frames", {}).items()) or "none recorded"
    (typer.echo if not res.ok else say)(  # a failed run says why, quiet or not
        f"hil: {res.reason}: {res.cycles}/{res.expected_cycles} cycles in {res.wall_s:.1f} s "
        f"({rate:.0f} cycles/s incl. start-up); frames {frames}", err=True)
    lost = res.stats.get("lost") or {}
    if lost:  # data the user would miss: said even with -q
        typer.echo(f"hil: the log misses {sum(lost.values())} frames that were on the bus "
                   f"({', '.join(f'{bus} {n}' for bus, n in lost.items())}): the recorder fell behind "
                   "(`hil inspect` counts the kernel drops and the frames unrecorded at its stop)", err=True)
    refused = res.tx_refused
    if refused:  # frames never on the bus: said even with -q
        typer.echo(refused_line(refused, spec.buses, wire), err=True)
    skipped, slipped = res.periods_not_run
    if skipped or slipped:
        say(f"hil: not real time: the emulator skipped {skipped} and slipped {slipped} of {res.expected_cycles} "
            "periods (this machine did not hold the period; `hil inspect` counts the misses; "
            + ("" if rt else "--rt gives the nodes realtime priority where permitted; ")
            + "--lockstep and --engine inproc do not depend on its speed; a longer period_s has more room, "
            "as in the scenario realtime-250hz)", err=True)
    if not res.path.exists():
        typer.echo(f"hil: no log was written: the recorder had not created {res.path}", err=True)
        raise typer.Exit(max(res.exit_code, 1))
    typer.echo(str(res.path))
    code = res.exit_code
    if res.expected_stop:
        say("hil: that stop is the one the scenario injects", err=True)
        code = 0  # the scenario's limits (with --check) judge how the bench stopped
    if check and res.path.exists():
        code = max(code, _check_log(res.path, None, junit, to_stderr=True))  # stdout: the log path
    raise typer.Exit(code)


class _Progress:
    """Progress of long work on stderr, as `hil up` shows its cycles: a live bar on a terminal,
    and with stderr piped (CI) a line every PROGRESS_S with the rate and the ETA. Call it with
    (done, total)."""

    def __init__(self, what: str, unit: str):
        self.what, self.unit = what, unit
        self.bar = self.task = None
        self.t0 = self.shown = time.monotonic()

    def __enter__(self) -> "_Progress":
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn(self.what), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                                console=Console(stderr=True), transient=True)
            self.bar.start()
        return self

    def __call__(self, done: int, total: int) -> None:
        if self.bar is not None:
            if self.task is None:
                self.task = self.bar.add_task(self.what, total=total)
            self.bar.update(self.task, completed=done)
            return
        now = time.monotonic()
        if now - self.shown >= PROGRESS_S and done < total:
            self.shown = now
            rate = done / (now - self.t0)
            eta = f", ETA {(total - done) / rate:.0f} s" if rate > 0 else ""
            typer.echo(f"{self.what}: {done}/{total} {self.unit}, {rate:.0f} {self.unit}/s{eta}", err=True)

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()


def _new_log_path(out: Path, stem: str) -> Path:
    """out/stem.mcap, or stem-2.mcap, -3, ... where a run of the same second took it."""
    path, n = out / f"{stem}.mcap", 1
    while path.exists():
        n += 1
        path = out / f"{stem}-{n}.mcap"
    return path


def _check_log(log: Path, limits: Path | None, junit: Path | None, to_stderr: bool = False) -> int:
    return _check_logs([log], limits, junit, to_stderr)


def _check_logs(logs: list[Path], limits: Path | None, junit: Path | None, to_stderr: bool = False) -> int:
    """`hil check` of each log: its PASS/FAIL lines (headed by the log's name when there are
    several), one JUnit suite per log; 1 when any fails."""
    from hil.analysis import inspect_log
    from hil.logfile.reader import unreadable
    from hil.tools.check import check_report, integrity_results, limits_for, write_junit

    suites, failed_any = [], False
    for log in logs:
        try:
            report = inspect_log(log)
            # a damaged, cut-short or incomplete log fails whatever its limits say
            results = check_report(report, limits_for(report, limits)) + integrity_results(report)
        except (HilError, OSError) as err:
            _fail(err)
        except Exception as err:  # noqa: BLE001 - one line, never a traceback without --debug
            _fail(unreadable(log, err) if not STATE["debug"] else err)
        if len(logs) > 1:
            typer.echo(f"{log}:", err=to_stderr)
        for r in results:
            typer.echo(("PASS " if r.ok else "FAIL ") + r.describe(), err=to_stderr)
        failed = [r for r in results if not r.ok]
        failed_any |= bool(failed)
        typer.echo(f"hil check: {len(results) - len(failed)} passed, {len(failed)} failed"
                   + (f" ({log.name})" if len(logs) > 1 else ""), err=True)
        suites.append((f"hil check {log.name}", results))
    if junit is not None:
        try:
            write_junit(suites[0][1], junit, suites[0][0], more=suites[1:])
        except HilError as err:
            _fail(err)
    return 1 if failed_any else 0


@app.command()
def node(
    role: Annotated[str, typer.Argument(help="recorder | emulator | servo | controller")],
    scenario: Annotated[str, typer.Argument(help="scenario name or YAML file")] = "paper-fig15",
    joint: Annotated[Optional[int], typer.Option("--joint", metavar="J", help="servo: joint index")] = None,
    lockstep: LockOpt = False,
    duration: DurOpt = None,
    bus: BusOpt = None,
    law: LawOpt = None,
    no_dob: DobOpt = False,
    no_torque: Annotated[bool, typer.Option("--no-torque", help="servo: send zero torque")] = False,
    seed: SeedOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", metavar="FILE", help="recorder: MCAP file")] = None,
    free_run: Annotated[bool, typer.Option("--free-run", help="emulator: stream like real drives from "
                                           "power-on, armed or not")] = False,
    serve_after: Annotated[bool, typer.Option("--serve-after", hidden=True,
                                              help="emulator: after the last cycle, serve the drives until "
                                              "stopped (hil up)")] = False,
    rt: Annotated[bool, typer.Option("--rt", help="SCHED_FIFO, locked memory where permitted")] = False,
    data_id: DataIdOpt = None,
) -> None:
    """Run one bench process alone (the building block of `hil up`)."""
    from hil.runtime.spec import BenchSpec

    try:
        cfg = _load(scenario, duration, seed, law, no_dob)
        spec = BenchSpec.build(cfg, _bus_specs(bus), lockstep=lockstep,
                               torque_enabled=not no_torque, data_id=_data_id(data_id))
        from hil.bench.roles import make_node

        n = make_node(role, spec, joint=joint,
                      out=out or Path("logs") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}.mcap",
                      events_in=None if sys.stdin is None or sys.stdin.isatty() else sys.stdin,
                      free_run=free_run, serve_after=serve_after,
                      forever=duration is None and not serve_after)
        n.rt = rt
        n.t_started = STARTED
        code = n.main()
    except HilError as err:
        _fail(err, 3)
    raise typer.Exit(code)


LogsArg = Annotated[Optional[list[Path]], typer.Argument(
    help="MCAP log(s), or a directory of them; none: the newest in logs/", metavar="LOG", show_default=False)]


def _logs(logs: list[Path] | None) -> list[Path]:
    from hil.logfile.reader import resolve_logs

    try:
        return resolve_logs(logs)
    except HilError as err:
        _fail(err)


def _one_log(logs: list[Path] | None, command: str) -> Path:
    found = _logs(logs)
    if len(found) > 1:
        _fail(HilError(f"{command} takes one log, got {len(found)} ({', '.join(p.name for p in found[:3])}"
                       f"{' ...' if len(found) > 3 else ''}): name one"))
    return found[0]


@app.command()
def inspect(
    logs: LogsArg = None,
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output (a contract; several "
                                          "logs: a list)")] = False,
) -> None:
    """Timing, integrity, bus load and deviation figures of a run, from the MCAP alone."""
    from hil.analysis import inspect_log, render_text

    reports = []
    for log in _logs(logs):
        try:
            if sys.stderr.isatty() and log.is_file() and log.stat().st_size > 50 * 2**20:
                from rich.console import Console
                from rich.progress import Progress

                with Progress(transient=True, console=Console(stderr=True)) as bar:  # stdout: the report
                    task = bar.add_task(f"reading {log.name}", total=log.stat().st_size)
                    reports.append(inspect_log(log, lambda done, total: bar.update(task, completed=done)))
            else:
                reports.append(inspect_log(log))
        except HilError as err:
            _fail(err)
        except Exception as err:  # noqa: BLE001 - one line, never a traceback without --debug
            from hil.logfile.reader import unreadable

            _fail(unreadable(log, err) if not STATE["debug"] else err)
    if as_json:
        typer.echo(json.dumps(reports[0] if len(reports) == 1 else reports, indent=2))
    else:
        typer.echo("\n".join(render_text(r) for r in reports))


@app.command()
def check(
    logs: LogsArg = None,
    limits: Annotated[Optional[Path], typer.Option("--limits", metavar="FILE", help="YAML limits file (default: the "
                                                   "scenario's limits recorded in the log)")] = None,
    junit: Annotated[Optional[Path], typer.Option("--junit", metavar="FILE", help="write JUnit XML here (one suite a log)")] = None,
) -> None:
    """Apply limits (a --json key path, wildcards allowed, an operator, a threshold) to a log, or
    to each of several; exit 1 when any fails."""
    raise typer.Exit(_check_logs(_logs(logs), limits, junit))


@app.command()
def plot(
    logs: LogsArg = None,
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="directory for the PNG figures")] = Path("plots"),
) -> None:
    """PNG figures of a run: joint tracking (Fig. 15), task path (Fig. 16), DOB estimate,
    latency histograms and bus load. Several runs: their joint and tool deviations overlaid,
    each labelled by the settings in which the runs differ."""
    from hil.tools.plot import plot_logs

    logs = _logs(logs)
    try:  # stderr says what is being drawn: a 12-joint log's figures take seconds each
        paths, skipped = plot_logs(logs, out, lambda name: typer.echo(f"hil plot: drawing {name}", err=True))
    except HilError as err:
        _fail(err)
    except Exception as err:  # noqa: BLE001 - one line, never a traceback without --debug
        from hil.logfile.reader import unreadable

        _fail(unreadable(logs[0] if len(logs) == 1 else Path(", ".join(map(str, logs))), err)
              if not STATE["debug"] else err)
    for p in paths:
        typer.echo(str(p))
    for why in skipped:
        typer.echo(f"hil plot: skipped {why}", err=True)


@app.command()
def export(
    logs: LogsArg = None,
    fmt: Annotated[str, typer.Option("--format", metavar="FORMAT", help="candump | asc | blf | csv")] = "candump",
    out: Annotated[Path, typer.Option("--out", metavar="FILE", help="output file")] = Path("export.log"),
    bus: Annotated[str, typer.Option("--bus", metavar="BUS", help="control | drive | all")] = "all",
) -> None:
    """Write a log's raw frames with python-can's writers, for can-utils, CANoe and SavvyCAN."""
    from hil.tools.export import export_log

    log = _one_log(logs, "export")
    try:
        with _Progress(f"hil export: {out.name}", "frames") as progress:
            n = export_log(log, fmt, out, bus, progress)
    except HilError as err:
        _fail(err)
    except Exception as err:  # noqa: BLE001 - one line, never a traceback without --debug
        from hil.logfile.reader import unreadable

        _fail(unreadable(log, err) if not STATE["debug"] else err)
    typer.echo(f"hil export: {n} frames -> {out}", err=True)


@app.command()
def scenarios(
    as_json: Annotated[bool, typer.Option("--json", help="name, description, joints and duration of each")] = False,
    show: Annotated[Optional[str], typer.Option("--show", metavar="NAME", help="print this scenario's (or YAML file's) "
                                                "resolved config: every key, defaults included")] = None,
) -> None:
    """Every shipped scenario, with its description: what `hil up NAME` runs. The files are in
    the package's hil/scenarios/ directory; `--show NAME` prints one resolved."""
    from hil import config

    if show is not None:
        import yaml

        try:
            cfg, _ = config.load(show)
        except HilError as err:
            _fail(err)
        from importlib import resources

        shipped = resources.files("hil") / "scenarios" / f"{show}.yaml"
        where = shipped if show in config.scenario_names() else Path(show).resolve()
        typer.echo(f"# {where}, resolved: every key, defaults included\n"
                   + yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), nl=False)
        return
    try:
        rows = []
        for name in config.scenario_names():
            cfg, _ = config.load(name)
            rows.append({"name": name, "description": " ".join(cfg.description.split()),
                         "joints": cfg.n_joints, "duration_s": cfg.duration_s})
    except HilError as err:
        _fail(err)
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        typer.echo(f"{r['name']:<{width}}  {r['joints']:>2} joints  {r['duration_s']:g} s  {r['description']}")
    from importlib import resources

    typer.echo(f"(the YAML files: {resources.files('hil') / 'scenarios'}; `hil scenarios --show NAME` resolves "
               "one, `hil up FILE.yaml` runs your own, `extends: NAME` builds on one)", err=True)


@app.command(name="config")
def config_of_log(
    log: LogsArg = None,
    reference: Annotated[bool, typer.Option("--reference", help="print the config reference instead: every "
                                            "key with its type, default and meaning (docs/config.md)")] = False,
) -> None:
    """The resolved config a log was run with (its config.yaml attachment), as YAML."""
    from hil.logfile import CONFIG_YAML, load

    if reference:
        from hil.config import reference as config_reference

        typer.echo(config_reference(), nl=False)
        return
    path = _one_log(log, "config")
    try:
        att = load(path).attachments.get(CONFIG_YAML)
    except HilError as err:
        _fail(err)
    if att is None:
        _fail(HilError(f"{path}: no {CONFIG_YAML} attachment"))
    typer.echo(att.decode(), nl=False)


@app.command()
def report(
    logs: Annotated[Optional[list[Path]], typer.Argument(
        help="an MCAP log, a directory of logs, or a sweep's directory (with sweep.csv); none: the newest "
             "in logs/", metavar="LOG|SWEEP_DIR", show_default=False)] = None,
    out: Annotated[Path, typer.Option("--out", metavar="FILE", help="the HTML file")] = Path("report.html"),
) -> None:
    """One self-contained HTML file (no network fetches): a run's header, limit verdicts, the tables
    of `hil inspect`, the figures of `hil plot` and its config; or a sweep's comparison table and plots."""
    from hil.tools.report_html import is_sweep_dir, write_report

    sweep = bool(logs) and len(logs) == 1 and is_sweep_dir(logs[0])
    src = logs[0] if sweep else _one_log(logs, "report")
    try:
        path = write_report(src, out, lambda name: typer.echo(f"hil report: drawing {name}", err=True))
    except HilError as err:
        _fail(err)
    except Exception as err:  # noqa: BLE001 - one line, never a traceback without --debug
        from hil.logfile.reader import unreadable

        _fail(err if STATE["debug"] else
              HilError(f"{src}: cannot read the sweep ({err.__class__.__name__}: {err})") if sweep else
              unreadable(src, err))
    typer.echo(str(path))


@app.command()
def sweep(
    target: Annotated[str, typer.Argument(
        metavar="SCENARIO_OR_SWEEP",
        help="a sweep (g-tradeoff, ...) or sweep YAML file, or a scenario name or YAML file with "
             "--set axes")],
    out: Annotated[Path, typer.Option(
        "--out", metavar="DIR",
        help="a new directory: runs/*.mcap, sweep.csv, sweep.parquet, sweep.json, plots/")],
    sets: Annotated[Optional[list[str]], typer.Option(
        "--set", metavar="KEY=V1,V2,...",
        help="an axis: a dotted config key (joints.*.g, emulator.payload.mass, control.K1) and its "
             "values; adds to or replaces the sweep file's")] = None,
    seeds: Annotated[Optional[int], typer.Option(
        "--seeds", metavar="N",
        help="runs per grid point, seeds the scenario's + 0..N-1 (default: the sweep's, 1)")] = None,
    jobs: Annotated[Optional[int], typer.Option(
        "--jobs", "-j", metavar="N", help="local Dask worker processes (default: one a CPU)")] = None,
    scheduler: Annotated[Optional[str], typer.Option(
        "--scheduler", metavar="ADDRESS",
        help="run on this Dask scheduler (tcp://HOST:PORT) instead of a local cluster; its workers "
             "must see DIR")]
    = None,
    engine: Annotated[str, typer.Option("--engine", metavar="NAME", help="inproc (the only one for now)")]
    = "inproc",
) -> None:
    """Run a scenario over a grid of config values (x seeds) on Dask: one MCAP a run and one
    table of every `hil inspect --json` figure a run, with comparison plots; exit 1 when a run
    failed."""
    import shutil

    from hil.sweep import SweepProgress, execute, load_sweep, prepare, summary_text

    try:
        sw = load_sweep(target, sets or [], seeds)
        prep = prepare(sw, out, engine)
    except HilError as err:
        _fail(err)
    axes = " x ".join([*(f"{len(a.values)} {a.key}" for a in sw.axes if len(a.values) > 1),
                       f"{sw.seeds} seed{'s' if sw.seeds > 1 else ''}"])
    fixed = ", ".join(f"{a.key}={a.values[0]}" for a in sw.axes if len(a.values) == 1)
    progress = SweepProgress(len(prep.runs), sys.stderr.isatty(), lambda line: typer.echo(line, err=True))

    def started(where: str) -> None:
        typer.echo(f"hil sweep: {sw.name}: {len(prep.runs)} runs ({axes}) of {prep.scenario_source}"
                   f"{f' ({fixed})' if fixed else ''} on {where}", err=True)
        progress.start(where)

    try:
        res = execute(prep, jobs, scheduler, on_start=started, on_row=progress.update)
    except HilError as err:
        progress.stop()
        _fail(err)
    progress.stop()
    typer.echo(summary_text(res, sw, shutil.get_terminal_size().columns))
    for p in (res.csv, res.parquet):
        typer.echo(f"hil sweep: {p}", err=True)
    if res.plots:
        typer.echo(f"hil sweep: {len(res.plots)} plot{'s' if len(res.plots) > 1 else ''} in {res.plots[0].parent}",
                   err=True)
    if res.interrupted:
        _fail(HilError(f"interrupted: {len(res.rows)}/{len(prep.runs)} runs done, their rows written"), 130)
    raise typer.Exit(1 if res.failed else 0)


@app.command()
def doctor() -> None:
    """Check this machine for the bench: SocketCAN, vcan, permissions, interfaces, realtime
    scheduling and locked memory."""
    from hil.tools.doctor import diagnose, exit_code

    checks = diagnose()
    for c in checks:
        typer.echo(f"[{c.level:4}] {c.name}: {c.detail}" + (f"\n       -> {c.advice}" if c.advice else ""))
    raise typer.Exit(exit_code(checks))


def main() -> None:
    signal.signal(signal.SIGINT, _interrupted)
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("hil: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
