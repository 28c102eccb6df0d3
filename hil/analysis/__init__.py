"""Every figure of a run from its MCAP alone (`hil inspect`), as named steps:

- `view`: a loaded log as the figures read it (DBCs, metadata, CRC-checked decoded messages),
  shared by inspect and plot;
- `decode`: vectorized decoding of DBC signals, grouped-message slots;
- `pairing`: frames of one cycle matched by E2E counter, the cycle clock and its windows;
- `integrity`: E2E CRCs and counters; `busload`: frame bits and stuffing;
- `timing`: period, latencies, deadline misses, cycle times; `dob`: the DOB against G(s);
- `deviation`: joint and task-space tracking; `report`: `inspect_log`; `text`: `render_text`.

Reading the file is `hil.logfile`'s. The names below are this package's public surface.
"""

from hil.analysis.busload import (
                                  STUFF_SAMPLE,
                                  CanBits,
                                  can_bitstream,
                                  fd_wire_length,
                                  frame_bits,
                                  frame_bits_exact,
                                  stuff_bits_exact,
)
from hil.analysis.decode import Signals, decode_all, decode_signal, group_slot, slot_signals
from hil.analysis.dob import dob_vs_g, first_order, xcorr_lag
from hil.analysis.integrity import counter_check, crc_ok, sequence_check
from hil.analysis.pairing import WINDOW_S, CycleClock, by_cycle, first_of_each, paired, paired_cycles, unwrap
from hil.analysis.report import inspect_log, report
from hil.analysis.text import render_text
from hil.analysis.timing import CycleTimes, _median, _stats_ms, cycle_time_violations
from hil.analysis.view import LogView
from hil.logfile import Frames, Log, load
from hil.logfile.reader import _load_stream, _summary

__all__ = ["STUFF_SAMPLE", "WINDOW_S", "CanBits", "CycleClock", "CycleTimes", "Frames", "Log", "LogView",
           "Signals", "_load_stream", "_median", "_stats_ms", "_summary", "by_cycle", "can_bitstream",
           "counter_check", "crc_ok", "cycle_time_violations", "decode_all", "decode_signal", "dob_vs_g",
           "fd_wire_length", "first_of_each", "first_order", "frame_bits", "frame_bits_exact", "group_slot",
           "inspect_log", "load", "paired", "paired_cycles", "render_text", "report", "sequence_check",
           "slot_signals", "stuff_bits_exact", "unwrap", "xcorr_lag"]
