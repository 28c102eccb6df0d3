"""`hil inspect`'s text rendering of the report."""

from __future__ import annotations

from hil.analysis.rta import verdict_line
from hil.logfile.events import periods_not_run


def render_text(r: dict, width: int | None = None) -> str:
    """The report as tables, `width` columns wide (default: the terminal's, or $COLUMNS, else 100)."""
    import shutil
    from io import StringIO

    from rich.console import Console
    from rich.table import Table

    buf = StringIO()
    con = Console(file=buf, width=width or shutil.get_terminal_size((100, 24)).columns, force_terminal=False)
    run = r["run"]
    law = run.get("law") or ("dob" if run.get("dob") is not False else "pd")  # older logs: dob only
    con.print(f"[bold]{r['log']}[/bold]")
    con.print(f"scenario {run.get('scenario')}  mode {run.get('mode')}  law {law}  seed {run.get('seed')}  "
              f"cycles {r['cycles']}  duration {r['duration_s']:.3f} s (wall {r['wall_s']:.2f} s)")
    t = Table(title="timing (ms)")
    for c in ("figure", "p50/mean", "p99", "max"):
        t.add_column(c)
    p = r["timing"]["period_ms"]
    t.add_row("period", f"{p['mean']:.4f}", f"{p['p99']:.4f}", f"{p['max']:.4f}")
    ll = r["timing"]["loop_latency_ms"]
    t.add_row(f"loop latency sample->{run.get('reference', 'AccRef')}", f"{ll['p50']:.4f}", f"{ll['p99']:.4f}", f"{ll['max']:.4f}")
    for node, s in r["timing"]["node_latency_ms"].items():
        t.add_row(f"{node} latency", f"{s['p50']:.4f}", f"{s['p99']:.4f}", f"{s['max']:.4f}")
    con.print(t)
    basis = r["timing"].get("basis")
    if basis == "lockstep-wall-clock":
        con.print("  (a lockstep run: process wall-clock times of a run as fast as the CPUs allowed, not "
                  "real-time figures; deadlines do not apply)")
    elif basis == "virtual":
        con.print("  (the in-process engine: virtual times, a fixed hop a frame; nothing here was measured)")
    con.print(f"deadline misses {r['timing']['deadline_misses']}   jitter {r['timing']['jitter_ms']:.4f} ms   "
              f"cycle-time violations {r['timing'].get('cycle_time_violations', 0)}")
    skipped, slipped = periods_not_run(r.get("events", []))
    if skipped or slipped:  # periods with no sample at all: no deadline to miss, and yet not run in time
        con.print(f"  emulator: {skipped} periods skipped after stalls (integrated with the held setpoints, "
                  f"never sampled), {slipped} slipped (slower than real time: the schedule moved, the "
                  "periods never run)")
    bad = {k: v["cycle_time_violations"] for k, v in r["frames"].get("per_message", {}).items()
           if v.get("cycle_time_violations")}
    if bad:
        con.print("  " + ", ".join(f"{k} {v}" for k, v in sorted(bad.items(), key=lambda kv: -kv[1])[:8])
                  + (" ..." if len(bad) > 8 else ""))
    b = Table(title="buses (load: worst-case stuffing, as canbusload; exact: the frames' own stuff bits)")
    for c in ("bus", "frames", "load %", "peak 10 ms %", "exact load %", "exact peak %", "kernel drops"):
        b.add_column(c)
    for name, s in r["buses"].items():
        b.add_row(name, str(s["frames"]), f"{s['load_pct']:.1f}", f"{s['peak_load_pct']:.1f}",
                  f"{s.get('load_exact_pct', 0.0):.1f}", f"{s.get('peak_load_exact_pct', 0.0):.1f}",
                  str(s["kernel_dropped"]))
    con.print(b)
    for name, s in r["buses"].items():  # the worst case the wire would see, beside what was measured
        if "rta" in s:
            con.print(verdict_line(name, s["rta"]))
    f = r["frames"]
    con.print(f"frames: lost {f['lost']}  not sent {f.get('not_sent', 0)}  duplicated {f['duplicated']}  "
              f"out of order {f['out_of_order']}  "
              f"corrupt {f['corrupt']}  malformed {f.get('malformed', 0)}  "
              f"unknown id {f.get('unknown_id', 0)}  error frames {f.get('error_frames', 0)}"
              + (f"  refused {f['refused']} (senders' transmit queues full)" if f.get("refused") else ""))
    if r["deviation"]["joint"]:  # a task-space run has no joint command to deviate from
        d = Table(title="joint deviation q_cmd - q (rad)")
        for c in ("joint", "rms", "max", "final"):
            d.add_column(c)
        for name, s in r["deviation"]["joint"].items():
            d.add_row(name, f"{s['rms']:.3e}", f"{s['max']:.3e}", f"{s['final']:.3e}")
        con.print(d)
    if "task" in r["deviation"]:
        tk = r["deviation"]["task"]
        con.print(f"task: pos rms {tk['pos_rms_m']:.3e} m  max {tk['pos_max_m']:.3e} m  "
                  f"vel max {tk['vel_max_mps']:.4f} m/s  (peak command speed {tk['cmd_speed_max_mps']:.3f} m/s)")
    for name, s in r["dob"].items():
        line = f"dob {name}: tau_dis_hat - tau_dis rms {s['rms_error_nm']:.3f} Nm (tau_dis rms {s['tau_dis_rms_nm']:.2f} Nm)"
        if "rms_error_vs_G_nm" in s:
            line += f"; vs G(s) tau_dis rms {s['rms_error_vs_G_nm']:.3f} Nm"
        if "lag_ms" in s:
            line += f"; lag {s['lag_ms']:.2f} ms"
            if "expected_lag_ms" in s:
                line += f" (1/g {s['expected_lag_ms']:.2f} ms)"
        con.print(line)
    f = r.get("faults") or {}
    if "node" in f:
        safe = ", ".join(f"{j} {'never' if v is None else f'{v:.1f} ms'}" for j, v in f["safe_ms"].items())
        detect = "unknown" if f["detect_ms"] is None else f"{f['detect_ms']:.1f} ms"
        con.print(f"[red]stopped:[/red] {f['reason']} (category {f['category']}); detected {detect} after "
                  f"its last frame; IDLE after {safe}")
    for j, e in (f.get("drive_error") or {}).items():
        con.print(f"[red]drive error[/red] {j}: 0x{e['error']:X}, IDLE after {e['idle_ms']} ms, "
                  f"{e['torque_frames_after']} torque setpoints sent to it after")
    integ = r.get("integrity")
    if integ:
        con.print(f"[red]integrity:[/red] {len(integ['damaged_chunks'])} damaged chunk(s)"
                  + ("; the log is cut short" if integ["truncated"] else "") + "; the figures cover the rest")
    for w in r["warnings"]:
        con.print(f"[yellow]warning:[/yellow] {w}")
    return buf.getvalue()

