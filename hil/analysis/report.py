"""The report of `hil inspect`: a composition of the named steps, each in its own module."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from hil.analysis.busload import bus_load
from hil.analysis.deviation import deviation_figures
from hil.analysis.dob import dob_figures
from hil.analysis.faults import fault_figures
from hil.analysis.integrity import integrity
from hil.analysis.rta import add_rta
from hil.analysis.sensitivity import sensitivity_figures, sensitivity_fit
from hil.analysis.servo import servo_figures
from hil.analysis.timing import cycle_time_check, timing_figures
from hil.analysis.view import LogView
from hil.logfile import RUN_JSON_KEYS, SIM_BUS, Log, load
from hil.logfile.events import tx_refused
from hil.logfile.model import channels_text


def inspect_log(path: Path, progress: Callable[[int, int], None] | None = None) -> dict:
    """The whole report. `progress(done, total)` is called while the file is read (bytes)."""
    return report(load(path, progress))


def report(log: Log) -> dict:
    view = LogView(log)
    warnings = read_warnings(view)
    per_msg, totals = integrity(view)
    ct_total = cycle_time_check(view, per_msg)
    buses = bus_load(view, warnings)
    channels = dict(buses)  # with the sim channel, for the frame counts
    sim = buses.pop(SIM_BUS, None)  # no real bus: no load, no RTA, not under `buses`
    add_rta(view, buses)  # buses.<bus>.rta: worst-case response times (Davis et al. 2007)
    refused = tx_refused(log.events)  # what the senders' full transmit queues kept off each bus
    for name, b in buses.items():
        b["refused"] = refused.get(name, 0)
    timing = timing_figures(view)
    deviation = deviation_figures(view, warnings)
    dob = dob_figures(view)
    out = {
        "log": str(log.path),
        "cycles": view.clock.cycles,
        "duration_s": view.clock.duration,
        "wall_s": view.clock.wall,
        "run": {k: (_json_or_text(v) if k in RUN_JSON_KEYS else v) for k, v in log.meta.items()},
        "buses": buses,
        "timing": {**timing, "cycle_time_violations": ct_total},
        "frames": {**totals, "malformed": sum(sum(b["malformed"].values()) for b in channels.values()),
                   "unknown_id": sum(b["unknown_id_frames"] for b in channels.values()),
                   "kernel_dropped": sum(b["kernel_dropped"] for b in channels.values()),
                   "unrecorded_at_stop": sum(b["unrecorded_at_stop"] for b in channels.values()),
                   "error_frames": sum(b["error_frames"] for b in channels.values()),
                   "refused": sum(refused.values()),
                   "per_message": per_msg},
        "deviation": deviation,
        "dob": dob,
        "servo": servo_figures(view),
        "events": [{k: v for k, v in e.items() if k != "t"} for e in log.events],
        "warnings": warnings,
    }
    if sim is not None:  # the emulator's sim-only frames, on a channel no real bus carries
        out["sim"] = {k: sim[k] for k in ("frames", "malformed", "unknown_id_frames", "kernel_dropped",
                                          "unrecorded_at_stop")} | {
            "messages": {name: {"frames": m["frames"]} for name, m in sim["messages"].items()}}
    sens = sensitivity_figures(view)
    if sens is not None:  # a run with sine or multisine excitation
        out["sensitivity"] = sens
        out["sensitivity_fit"] = sensitivity_fit(sens)
    faults = fault_figures(view)
    if faults is not None:  # a run stopped on a fault
        out["faults"] = faults
    damage = log.damage_report()
    if damage is not None:  # only where there is damage: an intact log's report is unchanged
        out["integrity"] = damage
    return out


def read_warnings(view: LogView) -> list[str]:
    """What of the file could not be read, and which buses cannot be decoded."""
    log = view.log
    warnings = [log.truncated] if log.truncated else []
    for d in log.damaged:
        warnings.append(f"damaged chunk at byte {d.offset} ({d.reason}), log time "
                        f"{(d.start_ns - log.t0_ns) / 1e9:.3f}..{(d.end_ns - log.t0_ns) / 1e9:.3f} s, channels "
                        f"{channels_text(d.channels)}: its frames are not in the figures")
    for topic, n in log.unparsed.items():
        warnings.append(f"{n} messages on {topic} do not parse: skipped")
    for bus, why in view.why_no_db.items():
        warnings.append(f"{why}: {bus} frames are counted but not decoded")
    return warnings


def _json_or_text(v: str):
    """A hil.run value parsed as the JSON it is written as; as text where it is not (older logs)."""
    try:
        return json.loads(v)
    except ValueError:
        return v
