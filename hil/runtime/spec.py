"""The description of one bench run that every node shares: the config, the resolved
buses, the mode, and the codecs built from the resolved DBCs."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import can

from hil.transport import bus as busmod
from hil.protocol import codec
from hil.config import Config
from hil.errors import BusError


@dataclass
class BenchSpec:
    cfg: Config
    buses: dict[str, busmod.ResolvedBus]
    lockstep: bool = False
    dob: bool = True
    torque_enabled: bool = True
    rt: bool = False

    @classmethod
    def build(cls, cfg: Config, bus_specs: dict[str, str] | None = None, **kw) -> "BenchSpec":
        specs = bus_specs or {}
        buses = {name: busmod.resolve(name, getattr(cfg.buses, name), specs.get(name))
                 for name in ("control", "drive")}
        return cls(cfg, buses, **kw)

    @cached_property
    def control(self) -> codec.ControlCodec:
        return codec.ControlCodec(codec.resolve_control_db(self.cfg.n_joints))

    @cached_property
    def drive(self) -> codec.DriveCodec:
        return codec.DriveCodec(codec.resolve_drive_db([j.node_id for j in self.cfg.joints]))

    def probe(self) -> None:
        """Open and close every bus once (creating vcanN where needed), so a bus that cannot
        be opened fails `hil up` with one line before any process starts."""
        errors = []
        for name in self.buses:  # every bus, so one message names every fix
            try:
                self.open(name).shutdown()
            except BusError as err:
                errors.append(str(err))
        if errors:
            raise BusError("; ".join(errors))

    def open(self, name: str, ids: list[int] | None = None, rcvbuf: int = busmod.RCVBUF) -> can.BusABC:
        """Open one bus, with exact-ID receive filters when `ids` is given."""
        filters = None
        if ids is not None:
            filters = [{"can_id": i, "can_mask": 0x1FFFFFFF if i > 0x7FF else 0x7FF,
                        "extended": i > 0x7FF} for i in ids]
        return busmod.open_bus(self.buses[name], filters, rcvbuf)
