"""One bench run composed, for `hil up` and `hil sweep`: the spec from a config and the
command line's choices (`plan`), then the run on one of the two engines (`run_bench`).
Nothing here prints: progress and start-up lines go to the callbacks."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from hil.bench.supervisor import RunResult
from hil.config import Config
from hil.errors import BusError, HilError
from hil.protocol import codec
from hil.runtime.spec import BenchSpec
from hil.transport import bus as busmod

ENGINES = ("processes", "inproc")


def plan(cfg: Config, *, engine: str = "processes", bus_specs: dict[str, str] | None = None,
         lockstep: bool = False, torque_enabled: bool = True, rt: bool = False, data_id: int | None = None,
         emulator: bool = True, force: bool = False, wire: bool = False) -> BenchSpec:
    """The run's spec, checked: the engine and its options, the robot against the config, and
    (processes engine) every bus opened once and claimed, so a bad choice is one error before
    anything starts. The in-process engine is lockstep by nature. A run gets a fresh random E2E
    data ID unless one is given. A plan whose worst-case bus timing (`hil.analysis.rta`) cannot
    meet its deadlines is refused, naming the frames and the remedies, unless `force`; the
    verdict is the spec's `bus_verdict`."""
    from hil.kinematics import check_robot
    from hil.protocol.codec import new_data_id

    if engine not in ENGINES:
        raise HilError(f"--engine {engine}: expected {' or '.join(ENGINES)}")
    if engine == "inproc" and (rt or not emulator):
        raise HilError("--engine inproc runs the emulator in lockstep: it takes neither --rt nor --no-emulator")
    if wire and (engine != "inproc" or lockstep):
        raise HilError("--wire runs the in-process engine on the realtime schedule in virtual time, each bus "
                       "timing its frames: give it --engine inproc, without --lockstep")
    if engine == "inproc" and bus_specs:
        raise HilError("--engine inproc hands frames from core to core in memory, on no bus: it takes no --bus")
    spec = BenchSpec.build(cfg, bus_specs or {}, lockstep=(lockstep or engine == "inproc") and not wire,
                           torque_enabled=torque_enabled, rt=rt, sim=emulator,
                           data_id=new_data_id() if data_id is None else data_id)
    check_robot(cfg, spec.load().robot)  # the DBCs and the URDF read once, before any node is forked
    from hil.analysis.rta import REMEDIES, plan_verdict

    spec.bus_verdict = plan_verdict(spec)
    if spec.bus_verdict.late and not force:
        raise HilError(f"the bus plan cannot meet its deadlines: {'; '.join(spec.bus_verdict.late)}. "
                       f"Remedies: {REMEDIES}; --force runs it anyway")
    if engine == "processes":
        probe(spec, emulator)  # a bus in use is refused; real drives are expected to talk on theirs
    return spec


def probe(spec: BenchSpec, emulator: bool = True) -> None:
    """Open and close every bus once (creating vcanN where needed), so a bus that cannot
    be opened fails `hil up` with one line before any process starts. Every bus is claimed
    for this process (`busmod.claim`: a second `hil up` on the same bus is refused), and must
    be quiet for `busmod.LISTEN_S` (a frame there is someone else's). Without our emulator
    (`emulator=False`) the drives are expected to talk: the drive buses are not listened to,
    and on the control bus what an emulator sends (its NodeStatus) is allowed. The sim channel
    is a bus of the run only with our emulator."""
    listen = list(spec.buses) if emulator else spec.control_buses
    allow = {} if emulator else {"control": {spec.control.message(f"NodeStatus_{codec.NODE_EMULATOR}").frame_id}}
    errors, opened = [], {}
    for name, rb in spec.buses.items():  # claimed in one fixed order: of two benches, one wins
        try:
            busmod.claim(rb)
        except BusError as err:
            errors.append(str(err))
            for other in spec.buses.values():  # holding none, it can block no one
                busmod.release(other)
            break
    for name in spec.buses if not errors else ():  # every bus, so one message names every fix
        try:
            opened[name] = busmod.open_for(spec.buses[name])
        except BusError as err:
            errors.append(str(err))
    try:
        if not errors:
            heard = busmod.listen({n: b for n, b in opened.items() if n in listen}, allow=allow)
            errors += [busmod.heard_message(spec.buses[n], msg) for n, msg in heard.items()]
    finally:
        for b in opened.values():
            b.shutdown()
    if errors:
        raise BusError("; ".join(errors))


def run_bench(spec: BenchSpec, path: Path, *, engine: str = "processes",
              on_status: Callable[[dict], None] | None = None, emulator: bool = True,
              on_started: Callable[[str], None] | None = None, wire: bool = False) -> RunResult:
    """Run the planned bench into the MCAP at `path` and say how it ended (`wire`: the in-process
    engine on its wire model, `hil.bench.inproc`)."""
    if engine == "inproc":
        from hil.bench.inproc import InprocEngine

        return InprocEngine(spec, path, on_status, wire=wire).run()
    from hil.bench.supervisor import Supervisor

    return Supervisor(spec, path, on_status, emulator=emulator, on_started=on_started).run()
