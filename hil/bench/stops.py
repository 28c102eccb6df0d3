"""Stop categories as IEC 60204-1 names them, for the log's `stop` event."""

from __future__ import annotations

from enum import IntEnum


class StopCategory(IntEnum):
    UNCONTROLLED = 0  # torque removed at once, the brakes hold (the plant or its drives are gone)
    CONTROLLED = 1  # every axis holds on its own DOB loop, then torque is removed (IDLE, brakes)

    def describe(self) -> str:
        return {0: "category 0: uncontrolled stop, torque off at once",
                1: "category 1: controlled stop, then torque off"}[int(self)]
