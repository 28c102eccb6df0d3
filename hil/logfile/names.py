"""The names of the bench's MCAP layout (a public contract, DESIGN.md): topics, metadata,
attachments and JSON schemas, and the run-mode tests. Writer and readers import them from
here, so that a name is spelled once."""

from __future__ import annotations

import json
from collections.abc import Mapping

# topics
RAW_PREFIX = "/can/"  # /can/<bus>: one JSON message per raw frame
DBC_PREFIX = "/dbc/"  # /dbc/<bus>/<Message>: decoded signals
PACKED_PREFIX = "/hil/packed/"  # /hil/packed/<bus>: the same frames, columnar (see hil.logfile.packed)
EVENTS_TOPIC = "/hil/events"
ERRORS_PREFIX = "/hil/errors/"  # /hil/errors/<bus>: the CAN controllers' error frames, one JSON message each

# metadata records
RUN_METADATA = "hil.run"  # versions, backends, mode, period, seed, config hash, cycles, ...
STATS_METADATA = "hil.stats"  # written at the stop: per bus frame, corrupt and drop counts
# hil.run values that are JSON text (numbers and booleans among them: typed in `hil inspect --json`)
RUN_JSON_KEYS = ("versions", "buses", "limits", "joints", "cycles", "seed", "dob", "period_s")

# attachments
CONTROL_DBC = "control.dbc"
DRIVE_DBC = "drive.dbc"
SIM_BUS = "sim"  # the emulator's sim-only frames: a channel no real bus carries (no load, no RTA)
CONFIG_YAML = "config.yaml"
ROBOT_URDF = "robot.urdf"
CLASSIC_BUSES = ("control", "drive")  # the buses of a log whose run metadata names none


def bus_kind(bus: str) -> str:
    """What a bus is by its name: "control" (control, control<N>), "drive" (drive, drive<N>)
    or "sim"."""
    return bus.rstrip("0123456789")


def bus_dbc(bus: str) -> str:
    """The DBC attachment of a bus: control.dbc, drive.dbc, drive<N>.dbc, sim.dbc."""
    return f"{bus}.dbc"


def log_buses(meta: Mapping[str, str]) -> list[str]:
    """The buses of a run, in its order: the control bus, each drive bus, the sim channel (hil.run
    `buses`; logs from before the sim channel carried the sim-only frames on the control bus)."""
    try:
        return list(json.loads(meta["buses"])) or list(CLASSIC_BUSES)
    except (KeyError, ValueError, TypeError):
        return list(CLASSIC_BUSES)

RAW_SCHEMA = {
    "type": "object",
    "title": "hil.CanFrame",
    "properties": {
        "id": {"type": "integer", "description": "arbitration id"},
        "is_extended": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "dlc": {"type": "integer", "description": "payload length in bytes"},
        "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
    },
}
EVENT_SCHEMA = {
    "type": "object",
    "title": "hil.Event",
    "properties": {"event": {"type": "string"}, "node": {"type": "string"}, "cycle": {"type": "integer"},
                   "message": {"type": "string"}},
}


ERROR_FRAME_SCHEMA = {
    "type": "object",
    "title": "hil.CanErrorFrame",
    "properties": {
        "can_id": {"type": "integer", "description": "the error class bits (linux/can/error.h), without CAN_ERR_FLAG"},
        "classes": {"type": "array", "items": {"type": "string"}, "description": "the classes the bits name"},
        "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255},
                 "description": "the class details and error counters"},
    },
}


def errors_topic(bus: str) -> str:
    return ERRORS_PREFIX + bus


def raw_topic(bus: str) -> str:
    return RAW_PREFIX + bus


def dbc_topic(bus: str, message: str) -> str:
    return f"{DBC_PREFIX}{bus}/{message}"


def packed_topic(bus: str) -> str:
    return PACKED_PREFIX + bus


def bus_of(topic: str) -> str:
    """The bus of a /can/<bus>, /hil/packed/<bus> or /hil/errors/<bus> topic."""
    return topic.rsplit("/", 1)[1]


# run modes (hil.run `mode`): the one place that says what realtime and lockstep mean
LOCKSTEP, REALTIME = "lockstep", "realtime"
WIRE_MODEL = "wire_model"  # hil.run key, "true": an in-process run on the wire model (frames timed by their bus)


def on_wire_model(meta: Mapping[str, str]) -> bool:
    """The in-process engine's wire model timed the frames: the cores on their realtime schedule
    in virtual time, each frame delivered at its end of frame on its bus."""
    return meta.get(WIRE_MODEL) == "true"


def is_realtime(meta: Mapping[str, str]) -> bool:
    """The run followed the wall clock (its cycles are paced by it: frame times resolve long
    counter gaps, and late AccRefs are deadline misses)."""
    return meta.get("mode") == REALTIME


def reference_message(meta: Mapping[str, str]) -> str:
    """The per-joint frame the controller answers each cycle with: AccRef, or TorqueRef under
    a central torque law (the run's `reference`; logs from before it carried AccRef)."""
    return meta.get("reference", "AccRef")


def is_lockstep(meta: Mapping[str, str]) -> bool:
    """The run went as fast as the CPUs allowed: wall-clock gaps mean nothing."""
    return meta.get("mode") == LOCKSTEP


# the run's E2E data ID (hil.run `data_id`, "0x1A2B"): CRC'd with every control frame, not sent
DATA_ID = "data_id"


def data_id_of(meta: Mapping[str, str]) -> int | None:
    """The run's E2E data ID, or None for a log without one (older logs, `hil node recorder`
    started without `--data-id`): their CRCs are checked the pre-data-ID way."""
    raw = meta.get(DATA_ID)
    if raw is None or raw == "":
        return None
    try:
        value = int(raw, 0)
    except ValueError:
        value = -1
    if not 0 <= value <= 0xFFFF:
        from hil.errors import HilError

        raise HilError(f"hil.run metadata {DATA_ID}={raw!r}: expected a 16-bit number such as 0x1A2B")
    return value
