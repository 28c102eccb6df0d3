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
    torque_enabled: bool = True
    rt: bool = False
    data_id: int | None = None  # the run's E2E data ID (`hil up` picks one); None: the pre-data-ID CRC

    @classmethod
    def build(cls, cfg: Config, bus_specs: dict[str, str] | None = None, **kw) -> "BenchSpec":
        specs = dict(bus_specs or {})
        every = specs.pop("*", None)
        if unknown := [n for n in specs if n not in cfg.buses.all()]:
            raise BusError(f"--bus {unknown[0]}=...: this config's buses are {', '.join(cfg.buses.all())}")
        buses = {name: busmod.resolve(name, b, specs.get(name, every)) for name, b in cfg.buses.all().items()}
        return cls(cfg, buses, **kw)

    @property
    def drive_buses(self) -> list[str]:
        """The drive buses, in the config's order."""
        return self.cfg.buses.drives()

    def drive_bus(self, joint: int) -> str:
        """The drive bus joint `joint`'s drive is on."""
        return self.cfg.joints[joint].bus

    def drive_db(self, bus: str):
        """The drive DBC of one drive bus: the CANSimple frames of the axes on it."""
        return codec.resolve_drive_db([j.node_id for j in self.cfg.joints if j.bus == bus])

    @property
    def dob(self) -> bool:
        """The servos' DOB is in the loop: the paper's law."""
        return self.cfg.control.law == "dob"

    @cached_property
    def control(self) -> codec.ControlCodec:
        return codec.ControlCodec(codec.resolve_control_db(self.cfg.n_joints), self.data_id)

    @cached_property
    def drive(self) -> codec.DriveCodec:
        return codec.DriveCodec(codec.resolve_drive_db([j.node_id for j in self.cfg.joints]))

    @cached_property
    def codecs(self) -> dict:
        """Each bus's codec, by bus: the control codec, and on each drive bus one of its axes."""
        return {"control": self.control, **{b: codec.DriveCodec(self.drive_db(b)) for b in self.drive_buses}}

    def probe(self, emulator: bool = True) -> None:
        """Open and close every bus once (creating vcanN where needed), so a bus that cannot
        be opened fails `hil up` with one line before any process starts. Every bus is claimed
        for this process (`busmod.claim`: a second `hil up` on the same bus is refused), and must
        be quiet for `busmod.LISTEN_S` (a frame there is someone else's). Without our emulator
        (`emulator=False`) the drives are expected to talk: the drive bus is not listened to, and
        on the control bus what an emulator sends (its NodeStatus, sim-only frames) is allowed."""
        listen = list(self.buses) if emulator else ["control"]
        allow = {} if emulator else {"control": {
            m.frame_id for m in self.control.db.messages
            if "emulator" in m.senders or m.name == f"NodeStatus_{codec.NODE_EMULATOR}"}}
        errors, opened = [], {}
        for name, rb in self.buses.items():  # claimed in one fixed order: of two benches, one wins
            try:
                busmod.claim(rb)
            except BusError as err:
                errors.append(str(err))
                for other in self.buses.values():  # holding none, it can block no one
                    busmod.release(other)
                break
        for name in self.buses if not errors else ():  # every bus, so one message names every fix
            try:
                opened[name] = self.open(name)
            except BusError as err:
                errors.append(str(err))
        try:
            if not errors:
                heard = busmod.listen({n: b for n, b in opened.items() if n in listen}, allow=allow)
                errors += [busmod.heard_message(self.buses[n], msg) for n, msg in heard.items()]
        finally:
            for b in opened.values():
                b.shutdown()
        if errors:
            raise BusError("; ".join(errors))

    def open(self, name: str, ids: list[int] | None = None, rcvbuf: int = busmod.RCVBUF) -> can.BusABC:
        """Open one bus, with exact-ID receive filters when `ids` is given."""
        filters = None
        if ids is not None:
            filters = [{"can_id": i, "can_mask": 0x1FFFFFFF if i > 0x7FF else 0x7FF,
                        "extended": i > 0x7FF} for i in ids]
        return busmod.open_bus(self.buses[name], filters, rcvbuf)
