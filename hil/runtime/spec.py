"""The description of one bench run that every node shares: the config, the resolved
buses, the mode, the codecs built from the resolved DBCs, and the robot's model built from
its URDF. `load()` reads both files at once, so a core built from the spec opens none."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

from hil.config import Config
from hil.errors import BusError
from hil.logfile.names import SIM_BUS
from hil.protocol import codec
from hil.transport import bus as busmod

if TYPE_CHECKING:
    import pinocchio as pin

    from hil.analysis.rta import PlanVerdict

@dataclass
class BenchSpec:
    cfg: Config
    buses: dict[str, busmod.ResolvedBus]
    lockstep: bool = False
    torque_enabled: bool = True
    rt: bool = False
    data_id: int | None = None  # the run's E2E data ID (`hil up` picks one); None: the pre-data-ID CRC
    sim: bool = True  # the emulator runs: its sim channel is a bus of the run
    bus_verdict: PlanVerdict | None = None  # the worst-case bus timing, once planned (`hil.bench.run.plan`)

    @classmethod
    def build(cls, cfg: Config, bus_specs: dict[str, str] | None = None, **kw) -> BenchSpec:
        specs = dict(bus_specs or {})
        every = specs.pop("*", None)
        plan = [*cfg.bus_plan(), *([SIM_BUS] if kw.get("sim", True) else [])]
        if unknown := [n for n in specs if n not in plan]:
            raise BusError(f"--bus {unknown[0]}=...: this run's buses are {', '.join(plan)}")
        named = {n: cfg.buses.all()[n] for n in plan}
        # a bare --bus SPEC sets every bus; one that names an interface (pcan:PCAN_USBBUS1) only
        # the real ones: the sim channel stays where its config puts it unless named
        sim_spec = every if every is not None and ":" not in every else None
        buses = {name: busmod.resolve(name, b, specs.get(name, every if name != SIM_BUS else sim_spec))
                 for name, b in named.items()}
        return cls(cfg, buses, **kw)

    @property
    def drive_buses(self) -> list[str]:
        """The run's drive buses, in the config's order."""
        return [b for b in self.buses if b in self.cfg.buses.drives()]

    @property
    def control_buses(self) -> list[str]:
        """The run's control buses: `control`, then any further one a servo is on."""
        return [b for b in self.buses if b in self.cfg.buses.controls()]

    def drive_bus(self, joint: int) -> str:
        """The drive bus joint `joint`'s drive is on."""
        return self.cfg.joints[joint].drive_bus

    def control_bus(self, joint: int) -> str:
        """The control bus joint `joint`'s servo is on."""
        return self.cfg.joints[joint].control_bus

    def drive_db(self, bus: str):
        """The drive DBC of one drive bus: the CANSimple frames of the axes on it."""
        return codec.resolve_drive_db([j.node_id for j in self.cfg.joints if j.drive_bus == bus])

    def control_db(self, bus: str):
        """The control DBC of one control bus: the frames of the servos on it and the controller's
        heartbeat; on `control` also the monitoring frames and the emulator's and recorder's
        heartbeats. With one control bus, the whole resolved control DBC."""
        if len(self.control_buses) == 1:
            return self.control.db
        on = [j for j, jc in enumerate(self.cfg.joints) if jc.control_bus == bus]
        nodes = {codec.NODE_CONTROLLER, *(codec.servo_node(j) for j in on),
                 *((codec.NODE_EMULATOR, codec.NODE_RECORDER) if bus == "control" else ())}

        def here(m) -> bool:
            base, index = codec.ControlCodec._split(m)
            if base in codec.PER_JOINT:
                return index in on
            return index in nodes if base == "NodeStatus" else bus == "control"
        return codec.subset_db(self.control.db, here)

    @property
    def dob(self) -> bool:
        """The servos' DOB is in the loop: the paper's law."""
        return self.cfg.control.law == "dob"

    @cached_property
    def control(self) -> codec.ControlCodec:
        return codec.ControlCodec(codec.resolve_control_db(self.cfg.n_joints), self.data_id)

    @cached_property
    def sim_codec(self) -> codec.ControlCodec:
        """The sim channel's: SimTruth, SimTick (E2E-protected as the control frames are)."""
        return codec.ControlCodec(codec.resolve_sim_db(self.cfg.n_joints), self.data_id, self.cfg.n_joints)

    @cached_property
    def drive(self) -> codec.DriveCodec:
        return codec.DriveCodec(codec.resolve_drive_db([j.node_id for j in self.cfg.joints]))

    @cached_property
    def codecs(self) -> dict:
        """Each bus's codec, by bus, over that bus's DBC: each control bus's share of the control
        frames (with one control bus, `control` itself), each drive bus's axes, the sim channel's."""
        one = len(self.control_buses) == 1
        return {**{b: self.control if one else codec.ControlCodec(self.control_db(b), self.data_id)
                   for b in self.control_buses},
                **{b: codec.DriveCodec(self.drive_db(b)) for b in self.drive_buses},
                **({SIM_BUS: self.sim_codec} if SIM_BUS in self.buses else {})}

    @cached_property
    def robot(self) -> pin.Model:
        """The robot's Pinocchio model from the config's URDF, checked against its joints. Shared:
        a core that changes its model (the plant's armature and payload) takes a copy."""
        from hil.config import urdf_path
        from hil.kinematics import load_model  # Pinocchio: imported where a robot is modelled

        return load_model(urdf_path(self.cfg), [j.name for j in self.cfg.joints])

    def load(self) -> BenchSpec:
        """Read now what the cores would read on first use: every DBC (the codecs) and the URDF
        (the robot). A core built from a loaded spec opens no file (tests/test_layering.py), and
        nodes forked after it start with both parsed."""
        _ = self.control, self.drive, self.codecs, self.robot
        if self.sim:
            _ = self.sim_codec
        return self
