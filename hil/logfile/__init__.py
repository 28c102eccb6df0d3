"""The bench's MCAP log format in one place: the names of its topics, metadata and attachments
(`names`), the columnar packed channel (`packed`, writer and reader side), what a read log
holds (`model`) and the one loader (`reader.load`) that `hil inspect`, `plot`, `export` and the
benchmarks read logs with."""

from hil.logfile.model import DamagedChunk, Frames, Log
from hil.logfile.names import (
                               CONFIG_YAML,
                               CONTROL_DBC,
                               DATA_ID,
                               DRIVE_DBC,
                               EVENTS_TOPIC,
                               LOCKSTEP,
                               REALTIME,
                               ROBOT_URDF,
                               RUN_JSON_KEYS,
                               RUN_METADATA,
                               SIM_BUS,
                               STATS_METADATA,
                               bus_dbc,
                               data_id_of,
                               is_lockstep,
                               is_realtime,
                               log_buses,
                               reference_message,
)
from hil.logfile.packed import PACKED_BATCH, PACKED_ENCODING, PACKED_LAYOUT, PackedBatch, frames_from_packed
from hil.logfile.reader import check_file, frames_in_order, load

__all__ = ["CONFIG_YAML", "CONTROL_DBC", "DATA_ID", "DRIVE_DBC", "EVENTS_TOPIC", "LOCKSTEP",
           "PACKED_BATCH", "PACKED_ENCODING", "PACKED_LAYOUT", "REALTIME", "ROBOT_URDF", "RUN_JSON_KEYS",
           "RUN_METADATA", "SIM_BUS", "STATS_METADATA", "DamagedChunk", "Frames", "Log", "PackedBatch", "bus_dbc", "check_file",
           "data_id_of", "frames_from_packed", "frames_in_order", "is_lockstep", "is_realtime", "load", "log_buses",
           "reference_message"]
