"""The bench config: one YAML file, validated by a schema with defaults.

Defaults reproduce the paper's Table 2 (K1 = 90 1/s, K2 = 2000 1/s^2, g = 700 rad/s,
T = 1 ms) on the builtin 3-DOF arm. Scenarios ship in `hil/scenarios/` and are
addressable by name. Every error names its key path and what was expected.
"""

from __future__ import annotations

import hashlib
import json
import re
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal, Union, get_args, get_origin

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hil.errors import ConfigError

BUILTIN_URDF = "builtin:arm3"
Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


class PlantJoint(_Strict):
    """The true joint as the emulator models it. The servo never sees these values."""

    rotor_inertia: NonNeg = 5e-5  # kg m^2, motor side; reflected through gear_ratio^2
    viscous: NonNeg = 0.8  # N m s/rad, joint side (D in eq. 1)
    coulomb: NonNeg = 1.5  # N m, joint side (c in eq. 1)
    coulomb_vel_eps: Pos = 1e-3  # rad/s: tanh smoothing of sign(q_dot)
    kt_ratio: Pos = 1.0  # true K_t / K_tn (the last term of eq. 4)
    ripple: NonNeg = 0.0  # relative torque ripple amplitude
    ripple_per_rev: int = Field(6, ge=0)  # ripple periods per motor revolution
    encoder_cpr: int = Field(16384, ge=16)  # counts per motor revolution
    encoder_noise_counts: NonNeg = 0.0  # std dev of Gaussian noise on each encoder reading (counts; seeded)
    torque_limit_motor: Pos | None = None  # N m at the motor; None = tau_max / gear


class JointConfig(_Strict):
    name: str  # the URDF joint's name
    node_id: int = Field(ge=0, le=63)  # its drive's CAN node id (ODrive axis0.config.can.node_id)
    drive_bus: str = "drive"  # the drive bus its drive is on: drive, drive1 or a drive<N> of `buses`
    control_bus: str = "control"  # the control bus its servo is on: control or a control<N> of `buses`
    gear_ratio: Pos = 100.0  # motor turns per joint turn
    direction: Literal[1, -1] = 1  # 1 or -1: the motor's sense against the joint's
    J_n: Pos  # kg m^2 nominal inertia, joint side (eq. 2)
    K_tn: Pos = 10.0  # N m/A nominal torque constant, joint side
    tau_max: Pos = 60.0  # N m, joint-side torque limit applied by the servo
    g: Pos = 700.0  # DOB cut-off, rad/s (Table 2)
    plant: PlantJoint = PlantJoint()  # the true joint (the emulator's; never seen by the servo)


def _arm3_joints() -> list[JointConfig]:
    return [
        JointConfig(name="base_yaw", node_id=0, J_n=1.2, tau_max=60.0,
                    plant=PlantJoint(kt_ratio=0.95, viscous=2.0, coulomb=3.0)),  # large slewing bearing
        JointConfig(name="shoulder", node_id=1, J_n=1.5, tau_max=80.0,
                    plant=PlantJoint(kt_ratio=1.05, ripple=0.02)),
        JointConfig(name="elbow", node_id=2, J_n=0.6, tau_max=40.0, drive_bus="drive1",  # two axes a drive bus
                    plant=PlantJoint(kt_ratio=0.97)),
    ]


class RobotConfig(_Strict):
    urdf: str = BUILTIN_URDF  # builtin:<name> or a URDF file path
    tool_frame: str = "tool0"  # the URDF frame whose position is x (eq. 10)


Law = Literal["dob", "pd", "pd_gravity", "computed_torque"]
TORQUE_LAWS = ("pd_gravity", "computed_torque")  # central torque laws: TorqueRef frames, servos pass through


class ControlConfig(_Strict):
    space: Literal["joint", "task"] = "joint"  # joint (eq. 16) or task (eq. 20-21)
    law: Law = "dob"  # dob: AccRef to DOB servos (the paper); pd: AccRef, no DOB (--no-dob); pd_gravity: J_n q_ddot_ref + gravity of the nominal model, as TorqueRef; computed_torque: RNEA of the nominal model (payload unknown), as TorqueRef
    K1: Pos = 90.0  # 1/s, velocity gain of eq. (16) (Table 2)
    K2: Pos = 2000.0  # 1/s^2, position gain of eq. (16) (Table 2)
    dls_threshold: Pos = 0.02  # smallest singular value of J_aco below which DLS is used
    dls_damping: Pos = 0.05  # lambda_max of the damped least squares
    null_K1: NonNeg = 40.0  # 1/s, task space with more joints than 3: velocity gain of the null-space posture task, q_ddot += (I - J+ J)(-null_K1 q_dot - null_K2 (q - start_q)); 0 and 0: none
    null_K2: NonNeg = 400.0  # 1/s^2, its position gain (pull to the start posture); 40 and 400: a double pole at 20 rad/s


class JointPTP(_Strict):
    kind: Literal["joint_ptp"] = "joint_ptp"  # joint-space point-to-point moves
    points: Annotated[list[list[float]], Field(min_length=1)]  # rad, first = start
    move_s: Pos = 1.0  # duration of each quintic move
    dwell_s: NonNeg = 0.5  # rest at each point after the move (and before the first)


class LineSegment(_Strict):
    type: Literal["line"] = "line"  # a straight line
    to: Vec3  # m
    duration_s: Pos  # s, a quintic time law along it


class CircleSegment(_Strict):
    type: Literal["circle"] = "circle"  # an arc about `center`
    center: Vec3  # m
    axis: Vec3 = [0.0, 0.0, 1.0]  # the arc's axis (right-handed)
    angle_rad: float = 6.283185307179586  # rad swept
    duration_s: Pos  # s, a quintic time law along it


class TaskPath(_Strict):
    kind: Literal["task_path"] = "task_path"  # a tool path of line and circle segments
    start_q: list[float]  # rad: start configuration; the path starts at its FK
    segments: Annotated[list[Union[LineSegment, CircleSegment]], Field(min_length=1)]  # in order, from the start's tool position
    dwell_s: NonNeg = 0.3  # rest before the first segment


class Payload(_Strict):
    mass: NonNeg = 0.0  # kg, unknown to the controller and the servos
    com: Vec3 = [0.0, 0.0, 0.0]  # m, in the tool frame


class Contact(_Strict):
    """A constant external force at the tool frame, active during [t_on, t_off)."""

    force: Vec3  # N, world frame
    t_on: NonNeg = 0.0  # s of the run
    t_off: Pos = 1e9  # s of the run


class Waveform(_Strict):
    """A disturbance's time course w(t), on the run's clock (cycle k at k T), zero outside
    [start_s, stop_s). `amplitude` scales it; `w_rad_s` gives its frequencies, by kind:
    step: none; sine: [w]; multisine: [w1, ..., wn], each at `amplitude`, Schroeder phases
    (a low crest factor); chirp: [w0, w1], a linear sweep over [start_s, stop_s) (stop_s
    finite); noise: [w_lo, w_hi], band-limited noise of RMS `amplitude` (64 seeded random-
    phase sines across the band)."""

    kind: Literal["step", "sine", "multisine", "chirp", "noise"]  # the waveform's kind (see above)
    amplitude: float  # N m (a torque), or the scale of `force` (a force profile)
    w_rad_s: list[Pos] = []  # rad/s: the frequencies, by kind
    start_s: NonNeg = 0.0  # s of the run
    stop_s: Pos = 1e9  # s of the run (exclusive)

    @model_validator(mode="after")
    def _frequencies(self):
        need = {"step": (0, 0), "sine": (1, 1), "multisine": (1, 10_000), "chirp": (2, 2), "noise": (2, 2)}
        lo, hi = need[self.kind]
        if not lo <= len(self.w_rad_s) <= hi:
            more = "" if lo == hi else " or more"
            raise ValueError(f"{lo}{more} frequencies in w_rad_s for a {self.kind}, got {len(self.w_rad_s)}")
        if self.kind == "chirp" and self.stop_s >= 1e9:
            raise ValueError("a finite stop_s for a chirp (it sweeps from start_s to stop_s)")
        if self.kind == "noise" and self.w_rad_s[0] >= self.w_rad_s[1]:
            raise ValueError("w_rad_s = [w_lo, w_hi] with w_lo < w_hi for noise")
        if self.stop_s <= self.start_s:
            raise ValueError("stop_s after start_s")
        return self


class TorqueDisturbance(Waveform):
    """An external torque on one joint (joint side, N m, added to what the motor gives)."""

    joint: Union[int, str]  # index or name


class ForceProfile(Waveform):
    """An external force at the tool frame: `force` (N) times w(t) (`amplitude` scales it,
    default 1), in the world frame or the tool frame (it turns with the tool)."""

    amplitude: float = 1.0
    force: Vec3  # N, a vector
    frame: Literal["world", "tool"] = "world"  # world (a fixed direction) or tool (turns with the tool)


class PayloadChange(_Strict):
    """At `at_s` the payload becomes this one (a pick-up; mass 0: a drop), unknown to the
    controller and the servos as the initial one is."""

    at_s: NonNeg  # s of the run
    mass: NonNeg  # kg; 0 drops it
    com: Vec3 = [0.0, 0.0, 0.0]  # m, in the tool frame


class DriveConfig(_Strict):
    """The emulated ODrive axes (ODrive's axis/controller/motor config). The rest of the
    drive's settings are ODrive 0.6's defaults (`hil.emulator.axis.AxisConfig`); each joint's
    torque limit is its plant's (`plant.torque_limit_motor`)."""

    enable_watchdog: bool = True  # axis.config.enable_watchdog (ODrive: off; on in every scenario here)
    watchdog_timeout_s: Pos = 0.1  # axis.config.watchdog_timeout
    vel_limit: Pos = 100.0  # turn/s, motor side; ODrive's default 2 would cap a geared joint's torque
    torque_constant: Pos = 0.04  # N m/A, motor side: Iq in Get_Iq
    vbus_voltage: Pos = 24.0  # V: Get_Bus_Voltage_Current


class EmulatorConfig(_Strict):
    substeps: int = Field(4, ge=1, le=100)  # integration substeps per period (and encoder-PLL steps, unless pll_substeps)
    pll_substeps: int | None = Field(None, ge=1, le=400)  # encoder-PLL steps per period, a multiple of substeps (None: substeps)
    gravity: Vec3 = [0.0, 0.0, -9.81]  # m/s^2, world frame
    payload: Payload = Payload()  # a payload at the tool frame from the start
    contact: Contact | None = None  # a constant tool force over a window
    disturbances: list[TorqueDisturbance] = []  # per-joint torque disturbances (seeded)
    forces: list[ForceProfile] = []  # tool-frame force profiles
    payload_changes: list[PayloadChange] = []  # pick-ups and drops, in time order
    pll_bandwidth: Pos = 2000.0  # rad/s: drive-side encoder PLL (ODrive encoder.config.bandwidth)
    heartbeat_period_s: Pos = 0.01  # ODrive heartbeat_rate_ms; encoder estimates go every period_s
    drive: DriveConfig = DriveConfig()  # the emulated ODrive axes

    @property
    def pll_steps(self) -> int:
        """The encoder PLL's steps per period: `pll_substeps`, else one a substep."""
        return self.substeps if self.pll_substeps is None else self.pll_substeps


class ServoConfig(_Strict):
    stale_cycles: int = Field(5, ge=1)  # AccRef older than this -> hold
    hold_K1: Pos = 60.0  # local hold: q_ddot_ref = -K1 q_dot - K2 (q - q_hold)
    hold_K2: Pos = 900.0  # 1/s^2, local hold's position gain
    bringup_timeout_s: Pos = 2.0  # s for the drive to reach closed loop before the axis is not driven
    encoder_timeout_s: Pos = 1.0  # realtime: no encoder estimate this long is a fault (axis set idle)
    stop_hold_s: Pos = 0.05  # a controlled stop (category 1): hold on the DOB loop this long, then IDLE


class BusConfig(_Strict):
    spec: str = "auto"  # auto | udp | socketcan | <python-can interface>[:channel]
    channel: str  # vcanN (socketcan) or a udp group
    bitrate: int = Field(1_000_000, gt=0)  # bit/s, nominal: the load is figured at it
    data_bitrate: int | None = None  # CAN FD data phase; None = classic CAN
    udp_port: int = Field(ge=1024, le=65535)  # the udp backend's port
    txqueuelen: int = Field(10, ge=1)  # --wire: frames a sender's queue holds (Linux's, 10 on CAN adapters); more are refused


EXTRA_BUS = re.compile(r"(control|drive)\d+")  # further buses: control1, ..., drive2, ...


class BusesConfig(_Strict):
    """The control bus, the drive buses and the sim channel. Further buses are keys named
    control<N> or drive<N>, with a BusConfig each; each joint names the control bus its servo
    is on and the drive bus its drive is on (`joints[].control_bus`, `joints[].drive_bus`).
    The controller is on every control bus in use; its monitoring frames, the emulator's and
    the recorder's stay on `control`. A bus no joint is on is not opened."""

    model_config = ConfigDict(extra="allow")
    __pydantic_extra__: dict[str, BusConfig]
    control: BusConfig = BusConfig(channel="vcan0", data_bitrate=5_000_000, udp_port=43120)  # CAN FD: the control frames
    drive: BusConfig = BusConfig(channel="vcan1", udp_port=43121)  # classic CAN: ODrive CANSimple
    drive1: BusConfig = BusConfig(channel="vcan2", udp_port=43122)  # a second drive bus: 1 Mbit/s classic CAN carries two ODrive axes at 1 kHz within 80 %
    sim: BusConfig = BusConfig(channel="vcansim", data_bitrate=5_000_000, udp_port=43119)  # the emulator's sim-only frames (dbc/sim.dbc), a channel no real bus carries

    @model_validator(mode="after")
    def _names(self) -> "BusesConfig":
        for name in self.__pydantic_extra__ or {}:
            if not EXTRA_BUS.fullmatch(name):
                raise ValueError(f"buses.{name}: a known key (control, drive, drive1, sim), control<N> or drive<N>")
        seen: dict[tuple, str] = {}
        for name, b in self.all().items():
            for what, key in (("channel", b.channel), ("udp_port", b.udp_port)):
                if (what, key) in seen:
                    raise ValueError(f"buses.{name}.{what}: one of its own ({key} is {seen[what, key]}'s)")
                seen[what, key] = name
        return self

    def all(self) -> dict[str, BusConfig]:
        """Every bus by name: the real ones (`real`), then the sim channel."""
        return {**self.real(), "sim": self.sim}

    def real(self) -> dict[str, BusConfig]:
        """The buses a real robot has: the control buses, then the drive buses."""
        b = {"control": self.control, "drive": self.drive, "drive1": self.drive1, **(self.__pydantic_extra__ or {})}
        return {n: b[n] for n in (*self.controls(), *self.drives())}

    def controls(self) -> list[str]:
        return ["control", *(n for n in self.__pydantic_extra__ or {} if n.startswith("control"))]

    def drives(self) -> list[str]:
        return ["drive", "drive1", *(n for n in self.__pydantic_extra__ or {} if n.startswith("drive"))]


class Limit(_Strict):
    key: str  # a `hil inspect --json` key path; '*' matches one level
    op: Literal["<=", "<", ">=", ">", "=="]  # <=, <, >=, > or ==
    value: float  # the threshold


BUS_LIMITS = (Limit(key="buses.*.load_pct", op="<=", value=80.0),  # worst-case stuffing, as canbusload
              Limit(key="buses.*.rta.frames_late", op="==", value=0))  # every frame within its deadline


class RuntimeConfig(_Strict):
    lockstep_timeout_s: Pos = 3.0  # a lockstep input missing this long is a fault
    loss_timeout_s: Pos = 0.5  # lockstep: a servo's AccRef not in this long after its sample is lost (stale)
    heartbeat_timeout_s: Pos = 2.0  # a node silent this long stops the bench
    busy_wait_s: NonNeg = 0.00008  # realtime: spin this long before each deadline (oversleep p99 75 us here)
    drive_timeout_s: Pos = 5.0  # --no-emulator: every drive must heartbeat within this


class Fault(_Strict):
    """One injected fault, from `at_cycle` (or `at_s`) on. Where each is applied: `hil.runtime.faults`."""

    kind: Literal["kill", "drop", "delay", "corrupt", "babble", "bus_off", "encoder_stuck", "encoder_dropout",  # the fault (section 6b)
                  "drive_error"]
    at_cycle: int | None = Field(None, ge=0)  # the run's cycle it starts at (or at_s)
    at_s: NonNeg | None = None  # s of the run it starts at, counted in cycles (or at_cycle)
    node: str | None = None  # kill: the node (servo<j>, controller, emulator, recorder); babble: the sender; bus_off
    message: str | None = None  # drop, delay, corrupt: a resolved control message, e.g. AccRef_J1
    count: int = Field(1, ge=1)  # drop, delay, corrupt: that many frames of it, from the start on
    probability: Annotated[float, Field(ge=0, le=1)] | None = None  # instead: each frame, seeded
    delay_cycles: int = Field(2, ge=1)  # delay: held back this many of the sender's cycles
    joint: int | None = Field(None, ge=0)  # encoder_stuck, encoder_dropout, drive_error
    duration_s: Pos = 0.05  # encoder_stuck, encoder_dropout, babble, bus_off
    error: int = Field(0x1, ge=1)  # drive_error: the ODrive error bits the drive raises (0x1: INITIALIZING)
    frames_per_cycle: int = Field(20, ge=1)  # babble

    @model_validator(mode="after")
    def _when(self) -> "Fault":
        if (self.at_cycle is None) == (self.at_s is None):
            raise ValueError("faults: give one of at_cycle or at_s")
        need = {"kill": "node", "drop": "message", "delay": "message", "corrupt": "message", "babble": "node",
                "bus_off": "node", "encoder_stuck": "joint", "encoder_dropout": "joint", "drive_error": "joint"}[self.kind]
        if getattr(self, need) is None:
            raise ValueError(f"faults: {self.kind} needs {need}")
        return self

    def start_cycle(self, period_s: float) -> int:
        return self.at_cycle if self.at_cycle is not None else int(round(self.at_s / period_s))


class Config(_Strict):
    name: str = "custom"  # the run's name, in its log's file name (a scenario's is its file name)
    description: str = ""  # what the scenario shows (`hil scenarios`)
    period_s: Pos = 0.001  # T (Table 2)
    duration_s: Pos = 3.0  # s of bench time: cycles = round(duration_s / period_s)
    seed: int = 0  # seeds every random term (ripple phase, encoder offset, noise, drop probabilities)
    robot: RobotConfig = RobotConfig()  # the arm's model
    control: ControlConfig = ControlConfig()  # eq. (16) or (20)-(21)
    joints: Annotated[list[JointConfig], Field(min_length=1)] = Field(default_factory=_arm3_joints)  # one per URDF joint, in order
    trajectory: Annotated[Union[JointPTP, TaskPath], Field(discriminator="kind")]  # joint_ptp or task_path
    emulator: EmulatorConfig = EmulatorConfig()  # the emulated arm, drives and disturbances
    servo: ServoConfig = ServoConfig()  # the joint servos' own settings
    buses: BusesConfig = BusesConfig()  # the control and drive buses
    runtime: RuntimeConfig = RuntimeConfig()  # liveness timeouts and realtime scheduling
    limits: list[Limit] = []  # what `hil check` and `hil up --check` apply to the log
    bus_limits: bool = True  # add to `limits` that every real bus carries <= 80 % (worst case) and meets its RTA
    faults: list[Fault] = []  # fault injection (the fault-<kind> scenarios)

    @model_validator(mode="after")
    def _consistent(self) -> "Config":
        n = len(self.joints)
        for f in self.faults:
            if f.joint is not None and f.joint >= n:
                raise ValueError(f"faults: joint {f.joint}: expected 0..{n - 1}")
            nodes = ["controller", "emulator", *(f"servo{j}" for j in range(n))]
            if f.node is not None and f.node not in nodes + ["recorder"] * (f.kind == "kill"):
                raise ValueError(f"faults: {f.kind} node {f.node!r}: expected one of {', '.join(nodes)}"
                                 + (", recorder" if f.kind == "kill" else ""))
        names = [j.name for j in self.joints]
        if len(set(names)) != n:
            raise ValueError("joints: names must be unique")
        ids = [j.node_id for j in self.joints]
        if len(set(ids)) != n:
            raise ValueError("joints: node_id values must be unique")
        for kind, names in (("drive", self.buses.drives()), ("control", self.buses.controls())):
            for i, j in enumerate(self.joints):
                if getattr(j, f"{kind}_bus") not in names:
                    raise ValueError(f"joints[{i}].{kind}_bus: one of the {kind} buses {', '.join(names)}, "
                                     f"got {getattr(j, f'{kind}_bus')!r}")
        for i, d in enumerate(self.emulator.disturbances):
            if d.joint not in names and not (isinstance(d.joint, int) and 0 <= d.joint < n):
                raise ValueError(f"emulator.disturbances[{i}].joint: a joint index 0..{n - 1} or one of "
                                 f"{', '.join(names)}, got {d.joint!r}")
            if isinstance(d.joint, str):
                d.joint = names.index(d.joint)
        at = [c.at_s for c in self.emulator.payload_changes]
        if at != sorted(at):
            raise ValueError("emulator.payload_changes: expected in time order (at_s)")
        emu = self.emulator
        if emu.pll_steps % emu.substeps:
            raise ValueError(f"emulator.pll_substeps: a multiple of emulator.substeps ({emu.substeps}), "
                             f"got {emu.pll_substeps}")
        kp_dt = 2.0 * emu.pll_bandwidth * self.period_s / emu.pll_steps
        if kp_dt > 1.0:  # the discrete PLL (kp = 2 bw) is only stable for kp dt <= 1
            need = int(-(-2.0 * emu.pll_bandwidth * self.period_s // 1))
            key = "pll_substeps" if emu.pll_substeps is not None else "substeps"
            raise ValueError(f"emulator.{key}: >= {need} for pll_bandwidth "
                             f"{emu.pll_bandwidth:g} rad/s at period_s {self.period_s:g}")
        tr = self.trajectory
        if isinstance(tr, JointPTP):
            for i, p in enumerate(tr.points):
                if len(p) != n:
                    raise ValueError(f"trajectory.points[{i}]: expected {n} joint values")
            if self.control.space == "task":
                raise ValueError("control.space: task needs a task_path trajectory")
        elif len(tr.start_q) != n:
            raise ValueError(f"trajectory.start_q: expected {n} joint values")
        if self.bus_limits:  # a plan real wires could not carry fails `hil check` (a limit the scenario sets stays)
            self.limits += [lim.model_copy() for lim in BUS_LIMITS if all(x.key != lim.key for x in self.limits)]
        return self

    def bus_plan(self) -> list[str]:
        """The real buses of the run: `control` (the controller's monitoring frames are there), then
        each further control bus and each drive bus some joint is on, in `buses`' order."""
        used = {"control"} | {j.control_bus for j in self.joints} | {j.drive_bus for j in self.joints}
        return [b for b in self.buses.real() if b in used]

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def cycles(self) -> int:
        return int(round(self.duration_s / self.period_s))

    def digest(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True)


# ------------------------------------------------------------------- loading
def scenario_names() -> list[str]:
    d = resources.files("hil") / "scenarios"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".yaml"))


def _close_keys(loc: tuple) -> list[str]:
    """The keys the model at `loc`'s parent has that look like its last part (a typo's fix)."""
    import difflib
    import typing

    model: type[BaseModel] = Config
    for part in loc[:-1]:
        if isinstance(part, int) or part not in model.model_fields:
            continue
        todo, found = [model.model_fields[part].annotation], None
        while todo and found is None:  # the first model inside list[...], X | None, Union[...]
            t = todo.pop(0)
            if isinstance(t, type) and issubclass(t, BaseModel):
                found = t
            else:
                todo += [a for a in typing.get_args(t) if a is not type(None)]
        if found is None:
            return []
        model = found
    return difflib.get_close_matches(str(loc[-1]), list(model.model_fields), n=2, cutoff=0.5)


def _format_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("joint_ptp", "task_path", "line", "circle"):
            continue  # discriminator tags pydantic inserts into the path
        else:
            out += ("." if out else "") + str(part)
    return out or "<root>"


def from_dict(data: object, source: str = "config") -> Config:
    if not isinstance(data, dict):
        raise ConfigError("<root>", f"a YAML mapping in {source}", type(data).__name__)
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = _format_loc(err["loc"])
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            near = _close_keys(err["loc"])
            msg = ("a known key" + (f" (did you mean {' or '.join(repr(k) for k in near)}?)" if near else "")
                   + "; every key is in docs/config.md, `hil scenarios --show NAME` shows them")
        elif err["type"] == "value_error":
            msg = msg.removeprefix("Value error, ")
            head, sep, rest = msg.partition(": ")
            if sep and (not err["loc"] or head.split(".")[0].split("[")[0] == str(err["loc"][0])):
                loc, msg = head, rest  # a check that names its own key path
        msg = msg.removeprefix("expected ").removeprefix("Input should be ")  # ConfigError says "expected"
        more = f" (+{len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise ConfigError(f"{source}:{loc}", msg + more, err.get("input") if
                          err["type"] != "extra_forbidden" and not isinstance(err.get("input"), dict)
                          else None) from None


def load(ref: str) -> tuple[Config, str]:
    """Load a config by scenario name or YAML path. Returns the config and its YAML text."""
    path = Path(ref)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise ConfigError("CONFIG", "an existing YAML file", str(path))
        text = path.read_text()
        source = str(path)
    elif ref in scenario_names():
        text = (resources.files("hil") / "scenarios" / f"{ref}.yaml").read_text()
        source = ref
    else:
        raise ConfigError("SCENARIO", f"one of {', '.join(scenario_names())} or a YAML file path", ref)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(source, f"valid YAML ({exc.__class__.__name__}: {exc})") from None
    seen = [ref]
    while isinstance(data, dict) and "extends" in data:  # a scenario on top of another one, which may extend
        base = data.pop("extends")
        if base not in scenario_names():
            raise ConfigError(f"{source}:extends", f"one of {', '.join(scenario_names())}", base)
        if base in seen:
            raise ConfigError(f"{source}:extends", "no scenario that extends itself", " -> ".join([*seen, base]))
        seen.append(base)
        data = _merged(yaml.safe_load((resources.files("hil") / "scenarios" / f"{base}.yaml").read_text()), data)
    return from_dict(data, source), text


def _merged(base: dict, over: dict) -> dict:
    """`over` on top of `base`: mappings merge key by key, anything else is replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def urdf_path(cfg: Config) -> Path:
    """The URDF file the config names; builtin robots ship as package data."""
    ref = cfg.robot.urdf
    if ref.startswith("builtin:"):
        p = Path(str(resources.files("hil") / "robots" / f"{ref.split(':', 1)[1]}.urdf"))
        if not p.is_file():
            shipped = sorted(f.name[:-5] for f in (resources.files("hil") / "robots").iterdir() if f.name.endswith(".urdf"))
            raise ConfigError("robot.urdf", f"one of {', '.join('builtin:' + n for n in shipped)} or a path to a URDF "
                              "file", ref)
        return p
    p = Path(ref).expanduser()
    if not p.is_file():
        raise ConfigError("robot.urdf", "a path to an existing URDF file", ref)
    return p


# ---------------------------------------------------------------------- reference
def _field_comments() -> dict[tuple[str, str], str]:
    """(model class, field) -> the comment on the field's line in this file: its unit and meaning."""
    import io
    import tokenize

    out: dict[tuple[str, str], str] = {}
    cls, field = None, None
    for tok in tokenize.generate_tokens(io.StringIO(Path(__file__).read_text()).readline):
        if tok.type == tokenize.NAME and tok.start[1] == 0:
            cls = None
        if tok.type == tokenize.NAME and tok.string == "class" and tok.start[1] == 0:
            cls = "?"
        elif cls == "?" and tok.type == tokenize.NAME:
            cls = tok.string
        elif cls and tok.type == tokenize.NAME and tok.start[1] == 4 and field is None:
            field = (tok.start[0], tok.string)
        elif tok.type == tokenize.COMMENT and field is not None and tok.start[0] == field[0] and cls:
            out[(cls, field[1])] = tok.string.lstrip("# ").strip()
        if tok.type in (tokenize.NEWLINE, tokenize.NL):
            field = None
    return out


def _models_in(annotation) -> list[type[BaseModel]]:
    import typing

    out, todo = [], [annotation]
    while todo:
        t = todo.pop(0)
        if isinstance(t, type) and issubclass(t, BaseModel):
            out.append(t)
        else:
            todo += list(typing.get_args(t))
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def reference() -> str:
    """Every config key as Markdown: its path, type, default and meaning (the schema's own field
    comments). `hil config --reference` prints it; docs/config.md is this, generated."""
    comments = _field_comments()
    rows: list[str] = []

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, f in model.model_fields.items():
            path = f"{prefix}{name}"
            subs = [m for m in _models_in(f.annotation) if m is not model]
            if get_origin(f.annotation) is Literal:  # the values themselves
                kind = " | ".join(str(v) for v in get_args(f.annotation))
            else:
                kind = getattr(f.annotation, "__name__", None) or \
                    str(f.annotation).replace("typing.", "").replace("hil.config.", "").replace("NoneType", "None")
            if f.is_required():
                default = "required"
            else:
                d = f.get_default(call_default_factory=True)
                default = ("(below)" if isinstance(d, BaseModel) else
                           f"{len(d)} entries" if isinstance(d, list) and d and subs else repr(d))
            text = next((comments[(c.__name__, name)] for c in model.__mro__ if (c.__name__, name) in comments),
                        "")  # a field a model inherits keeps its base's comment
            rows.append(f"| `{path}` | {_cell(kind)} | {_cell(default)} | {_cell(text)} |")
            is_list = "list[" in str(f.annotation)
            for sub in subs:
                walk(sub, f"{path}[]." if is_list else f"{path}.")
        if model is BusesConfig:  # its further keys: control<N>, drive<N>, each a BusConfig
            rows.append(f"| `{prefix}control<N>`, `{prefix}drive<N>` | BusConfig | none | {_cell(' '.join(BusesConfig.__doc__.split('. ')[1].split()))} |")

    walk(Config, "")
    head = ("# Config reference\n\nEvery key of a bench config (one YAML file, `hil/config.py`), generated "
            "from the schema by `hil config --reference`. A key path with `[]` is a list's entry. Units and "
            "meanings are the schema's own; `hil scenarios --show NAME` prints a scenario with every key "
            "resolved.\n\n| key | type | default | meaning |\n|---|---|---|---|\n")
    return head + "\n".join(rows) + "\n"
