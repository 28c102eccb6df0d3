"""Every figure of a run from its MCAP alone (`hil inspect`), as named steps:

- `view`: a loaded log as the figures read it (DBCs, metadata, CRC-checked decoded messages),
  shared by inspect and plot;
- `decode`: vectorized decoding of DBC signals, grouped-message slots;
- `pairing`: frames of one cycle matched by E2E counter, the cycle clock and its windows;
- `integrity`: E2E CRCs and counters; `busload`: frame bits and stuffing;
- `timing`: period, latencies, deadline misses, cycle times; `dob`: the DOB against G(s);
- `deviation`: joint and task-space tracking; `report`: `inspect_log`; `text`: `render_text`.

Reading the file is `hil.logfile`'s. The names below are this package's public surface. They
are resolved on first use (PEP 562), so importing one submodule (`hil up` imports
`hil.analysis.rta`) loads that submodule's own imports only, not every step and reader.
"""

from __future__ import annotations

import importlib

_SOURCES = {  # submodule -> the public names it provides here
    "hil.analysis.busload": ("STUFF_SAMPLE", "CanBits", "can_bitstream", "fd_wire_length", "frame_bits",
                             "frame_bits_exact", "stuff_bits_exact"),
    "hil.analysis.decode": ("Signals", "decode_all", "decode_signal", "group_slot", "slot_signals"),
    "hil.analysis.dob": ("dob_vs_g", "first_order", "xcorr_lag"),
    "hil.analysis.integrity": ("counter_check", "crc_ok", "sequence_check"),
    "hil.analysis.pairing": ("WINDOW_S", "CycleClock", "by_cycle", "first_of_each", "paired", "paired_cycles",
                             "unwrap"),
    "hil.analysis.report": ("inspect_log",),
    "hil.analysis.text": ("render_text",),
    "hil.analysis.timing": ("CycleTimes", "_median", "_stats_ms", "cycle_time_violations"),
    "hil.analysis.view": ("LogView",),
    "hil.logfile": ("Frames", "Log", "load"),
    "hil.logfile.reader": ("_load_stream", "_summary"),
}
_SOURCE_OF = {name: mod for mod, names in _SOURCES.items() for name in names}

__all__ = sorted(_SOURCE_OF)


def __getattr__(name: str):
    mod = _SOURCE_OF.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value  # resolved once; later look-ups are plain attributes
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
