"""`hil doctor`: can this machine run the bench, and on which bus backend?

Each check says in plain words what it found and, where something is missing, what to
do about it. Levels: "ok"; "warn" (something is missing or tight, but the bench still
runs, e.g. on the udp backend); "fail" (a blocker: the bench cannot run at all). So
`exit_code` is non-zero exactly when a check failed.

The roots of /sys, /proc and /lib/modules are parameters, so the parsing can be tested
on a fake tree.
"""

from __future__ import annotations

import os
import platform
import resource
import shutil
import socket
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

from hil.transport import bus as busmod

CAN_ARPHRD = 280  # ARPHRD_CAN in /sys/class/net/<if>/type
CAN_MTU, CANFD_MTU = 16, 72
CAP_NET_ADMIN, CAP_IPC_LOCK, CAP_SYS_MODULE, CAP_SYS_NICE = 12, 14, 16, 23
IFF_UP = 0x1
UDP_PROBE_GROUP = "239.74.163.99"
PROCS_BESIDES_SERVOS = 3  # recorder, emulator, controller (the supervisor mostly sleeps)


@dataclass
class Check:
    name: str
    level: str  # "ok" | "warn" | "fail"
    detail: str
    advice: str = ""


@dataclass
class CanIface:
    name: str
    mtu: int
    txqueuelen: int
    operstate: str
    up: bool
    hardware: bool  # has a device behind it (not vcan/vxcan)

    @property
    def kind(self) -> str:
        return {CANFD_MTU: "CAN FD", CAN_MTU: "classic CAN"}.get(self.mtu, f"MTU {self.mtu}")

    def describe(self) -> str:
        return (f"{self.name}: {self.kind} (MTU {self.mtu}), txqueuelen {self.txqueuelen}, "
                f"operstate {self.operstate}, {'up' if self.up else 'DOWN'}")


def _read(path: Path, default: str = "") -> str:
    try:
        return path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return default


def _int(text: str, default: int = -1, base: int = 10) -> int:
    try:
        return int(text, base)
    except ValueError:
        return default


def can_interfaces(sys_root: Path | str = "/sys") -> list[CanIface]:
    """Every network interface of type CAN (280) under <sys_root>/class/net, sorted by name."""
    net = Path(sys_root) / "class" / "net"
    try:
        entries = sorted(net.iterdir())
    except OSError:
        return []
    out = []
    for dev in entries:
        if _int(_read(dev / "type")) != CAN_ARPHRD:
            continue
        out.append(CanIface(
            name=dev.name,
            mtu=_int(_read(dev / "mtu")),
            txqueuelen=_int(_read(dev / "tx_queue_len")),
            operstate=_read(dev / "operstate", "?"),
            up=bool(_int(_read(dev / "flags"), 0, 16) & IFF_UP),
            hardware=(dev / "device").exists(),
        ))
    return out


def effective_caps(proc_root: Path | str = "/proc") -> int | None:
    """CapEff of this process as a bit mask, or None if /proc/self/status can't be read."""
    for line in _read(Path(proc_root) / "self" / "status").splitlines():
        if line.startswith("CapEff:"):
            return _int(line.split(":", 1)[1].strip(), None, 16)
    return None


def _has_cap(caps: int | None, bit: int) -> bool:
    if caps is None:  # no /proc: fall back to euid
        return os.geteuid() == 0
    return bool(caps >> bit & 1)


def _default_buses() -> list[tuple[str, str, bool]]:
    """(bus name, default channel, fd) of the buses `hil up`'s default scenario opens (its bus
    plan and the sim channel)."""
    from hil import config

    cfg, _ = config.load("paper-fig15")
    return [(n, b.channel, b.data_bitrate is not None) for n, b in cfg.buses.all().items()
            if n in (*cfg.bus_plan(), "sim")]


def _vcan_setup(missing: list[tuple[str, bool]]) -> str:
    cmds: list[str] = []
    for chan, fd in missing:
        cmds += [c for c in busmod.vcan_commands(chan, fd) if c not in cmds]
    return "; ".join(f"sudo {c}" for c in cmds)


# --- the checks -------------------------------------------------------------------------

def check_af_can() -> tuple[Check, bool]:
    if not hasattr(socket, "AF_CAN"):
        return Check("AF_CAN (SocketCAN)", "warn", "this Python was built without socket.AF_CAN, so it "
                     "cannot use SocketCAN", "use a Linux build of CPython; meanwhile the bench runs on "
                     "--bus udp (loopback multicast)"), False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return Check("AF_CAN (SocketCAN)", "warn", f"this kernel has no SocketCAN: creating a CAN_RAW "
                     f"socket failed ({exc.strerror or exc})",
                     "load it with `sudo modprobe can_raw` or use a kernel with CONFIG_CAN/CONFIG_CAN_RAW "
                     "(containers and microVM kernels often lack it); meanwhile the bench runs on --bus "
                     "udp (loopback multicast)"), False
    return Check("AF_CAN (SocketCAN)", "ok", "the kernel has SocketCAN: a CAN_RAW socket can be created"), True


def check_vcan_module(sys_root: Path, modules_root: Path, release: str) -> tuple[Check, bool]:
    name = "vcan module"
    if (sys_root / "module" / "vcan").exists():
        return Check(name, "ok", "vcan is loaded"), True
    moddir = modules_root / release
    if "vcan.ko" in _read(moddir / "modules.builtin"):
        return Check(name, "ok", f"vcan is built into kernel {release}"), True
    if not moddir.is_dir():
        have = sorted(p.name for p in modules_root.iterdir()) if modules_root.is_dir() else []
        return Check(name, "warn", f"vcan is not loaded and cannot be loaded: there is no {moddir} for the "
                     f"running kernel {release}" + (f" (only for {', '.join(have)})" if have else ""),
                     "install the modules of the running kernel (e.g. linux-modules-$(uname -r)), or use a "
                     "kernel with CONFIG_CAN_VCAN; meanwhile use --bus udp"), False
    if shutil.which("modprobe") is None:
        return Check(name, "warn", f"vcan is not loaded, and modprobe (kmod) is not installed to check "
                     f"{moddir}", "install kmod, then `sudo modprobe vcan`"), False
    r = subprocess.run(["modprobe", "-n", "vcan"], capture_output=True, text=True)
    if r.returncode != 0:
        why = (r.stderr.strip().splitlines() or ["modprobe -n vcan failed"])[-1]
        return Check(name, "warn", f"vcan is not loaded and not loadable: {why}",
                     "install the kernel's extra modules (CONFIG_CAN_VCAN=m), or use --bus udp"), False
    return Check(name, "ok", f"vcan is not loaded yet but loadable (`modprobe -n vcan` found it in {moddir}); "
                 "hil loads it when it creates vcanN, or run `sudo modprobe vcan`"), True


def check_permission(caps: int | None) -> tuple[Check, bool]:
    name = "permission to create interfaces"
    root = os.geteuid() == 0
    who = "root" if root else f"uid {os.geteuid()}"
    if _has_cap(caps, CAP_NET_ADMIN):
        how = "CAP_NET_ADMIN is in CapEff" if caps is not None else "(no /proc: assumed from euid 0)"
        return Check(name, "ok", f"{who}, {how}: hil up can create vcan0/vcan1 itself"), True
    setup = _vcan_setup([(c, fd) for _, c, fd in _default_buses()])
    return Check(name, "warn", f"{who} without CAP_NET_ADMIN: hil cannot create missing vcanN itself"
                 + (" (root, but the capability is dropped, e.g. in a container)" if root else ""),
                 f"create them once as root: {setup}; or run hil as root"), False


def check_interfaces(ifaces: list[CanIface], af_can: bool, can_create: bool) -> Check:
    name = "CAN interfaces"
    problems, advice = [], []
    for _, chan, fd in _default_buses():
        i = next((x for x in ifaces if x.name == chan), None)
        if i is None:
            continue
        if fd and i.mtu < CANFD_MTU:
            problems.append(f"{chan} has MTU {i.mtu}, but the control bus needs CAN FD (MTU 72)")
            advice.append(f"sudo ip link set {chan} down; sudo ip link set {chan} mtu {CANFD_MTU}; "
                          f"sudo ip link set up {chan}")
    for i in ifaces:
        if not i.up:
            problems.append(f"{i.name} is down")
            advice.append(f"sudo ip link set up {i.name}")
        if i.hardware and 0 <= i.txqueuelen < 100:
            problems.append(f"{i.name} has txqueuelen {i.txqueuelen}: a 1 kHz burst can overflow it (ENOBUFS)")
            advice.append(f"sudo ip link set {i.name} txqueuelen 1000")
    if not ifaces:
        if not af_can:
            detail = "none (this kernel has no SocketCAN)"
        elif can_create:
            detail = "none yet; hil up creates vcan0 (CAN FD) and vcan1 when it starts"
        else:
            detail = "none, and this process may not create them"
        return Check(name, "ok", detail)
    detail = "; ".join(i.describe() for i in ifaces)
    if problems:
        return Check(name, "warn", detail + ". Problems: " + "; ".join(problems), "; ".join(advice))
    return Check(name, "ok", detail)


def check_cpus(n_joints: int = 3) -> Check:
    total = os.cpu_count() or 1
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = total
    procs = PROCS_BESIDES_SERVOS + n_joints
    where = f"{usable} usable CPU{'s' if usable != 1 else ''}" + (f" (of {total})" if usable != total else "")
    if usable >= procs:
        return Check("CPUs", "ok", f"{where} for the {procs} busy processes of a {n_joints}-joint bench "
                     f"(recorder, emulator, controller, {n_joints} servos)")
    return Check("CPUs", "warn", f"{where} for the {procs} busy processes of a {n_joints}-joint bench "
                 f"(recorder, emulator, controller, {n_joints} servos): tight. Lockstep runs are correct, "
                 f"only slower; realtime runs at 1 kHz will likely count deadline misses",
                 f"use --lockstep here, or a machine with at least {procs} cores for realtime runs")


def _try_fifo() -> str:
    """Try SCHED_FIFO priority 1 on a throw-away thread (the policy is per thread on Linux)."""
    result = ["not tried"]

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            result[0] = ""
        except OSError as exc:
            result[0] = exc.strerror or str(exc)

    t = threading.Thread(target=probe, name="hil-doctor-rt-probe", daemon=True)
    t.start()
    t.join(2.0)
    return result[0]


def _limit(v: int) -> str:
    return "unlimited" if v == resource.RLIM_INFINITY else str(v)


def check_realtime(caps: int | None) -> Check:
    name = "realtime scheduling"
    if not hasattr(os, "SCHED_FIFO"):
        return Check(name, "warn", "this platform has no SCHED_FIFO", "realtime runs will have more jitter")
    prio_max = os.sched_get_priority_max(os.SCHED_FIFO)
    soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    facts = (f"SCHED_FIFO priorities up to {prio_max}; RLIMIT_RTPRIO {_limit(soft)}/{_limit(hard)}; "
             f"{'root' if os.geteuid() == 0 else f'uid {os.geteuid()}'}"
             f"{', CAP_SYS_NICE' if _has_cap(caps, CAP_SYS_NICE) else ', no CAP_SYS_NICE'}")
    err = _try_fifo()
    if not err:
        return Check(name, "ok", f"allowed ({facts}); a SCHED_FIFO test thread started fine, so "
                     "`hil up --rt` can use it")
    return Check(name, "warn", f"not allowed ({facts}): setting SCHED_FIFO failed ({err}), so "
                 "`hil up --rt` runs without it",
                 "only realtime-mode jitter suffers; to allow it, run as root with CAP_SYS_NICE, or add "
                 "`@realtime - rtprio 99` to /etc/security/limits.conf and your user to that group")


def _try_mlock() -> str:
    """`--rt`'s memory lock (`hil.runtime.realtime.lock_memory`) in a forked child, since it
    locks the whole process: what the kernel granted, in its words."""
    from hil.runtime.realtime import lock_memory

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into the caller
        code = 0
        try:
            os.write(w, lock_memory().encode())
        except BaseException:  # noqa: BLE001 - whatever it was, the child must end here
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        got = f.read().decode()
    os.waitpid(pid, 0)
    return got or "not tried (the test process ended first)"


def check_memlock(caps: int | None) -> Check:
    name = "locked memory"
    soft, hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    facts = (f"RLIMIT_MEMLOCK {_limit(soft)}/{_limit(hard)} bytes"
             f"{', CAP_IPC_LOCK' if _has_cap(caps, CAP_IPC_LOCK) else ', no CAP_IPC_LOCK'}")
    got = _try_mlock()
    if got.startswith("locked"):
        return Check(name, "ok", f"allowed ({facts}): a test process locked its memory ({got}), so "
                     "`hil up --rt` keeps its nodes' pages in")
    return Check(name, "warn", f"not allowed ({facts}): a test process's mlockall failed: {got}, so "
                 "`hil up --rt` runs with its nodes' memory unlocked",
                 "only realtime-mode jitter suffers (page faults in the loop); to allow it, run as root "
                 "(CAP_IPC_LOCK), or raise the limit: `ulimit -l unlimited`, or `@realtime - memlock "
                 "unlimited` in /etc/security/limits.conf")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def probe_udp(timeout: float = 2.0) -> str:
    """Send one frame over a hil_udp loopback pair; "" if it arrived, else why not."""
    import can

    a = b = None
    try:
        port = _free_udp_port()
        a = can.Bus(interface="hil_udp", channel=UDP_PROBE_GROUP, port=port)
        b = can.Bus(interface="hil_udp", channel=UDP_PROBE_GROUP, port=port)
        sent = can.Message(arbitration_id=0x7D0, is_extended_id=False, data=b"doctor")
        a.send(sent)
        got = b.recv(timeout)
        if got is None:
            return f"a frame sent to {UDP_PROBE_GROUP}:{port} on loopback did not arrive within {timeout:g} s"
        if got.arbitration_id != sent.arbitration_id or bytes(got.data) != sent.data:
            return f"a different frame arrived: {got}"
        return ""
    except Exception as exc:  # noqa: BLE001 - any failure means the backend doesn't work here
        return f"{type(exc).__name__}: {exc}"
    finally:
        for bus in (a, b):
            if bus is not None:
                try:
                    bus.shutdown()
                except Exception:  # noqa: BLE001
                    pass


def check_backends(auto_socketcan: bool, socketcan_ready: bool, socketcan_why: str,
                   udp_err: str) -> list[Check]:
    """`auto_socketcan`: what `auto` picks, i.e. hil.transport.bus.kernel_has_af_can()."""
    udp_ok = not udp_err
    bench_runs = socketcan_ready or udp_ok
    if udp_ok:
        udp = Check("udp backend", "ok", f"a frame crossed a hil_udp loopback pair ({UDP_PROBE_GROUP}, "
                    "TTL 0, pinned to 127.0.0.1)")
    else:
        udp = Check("udp backend", "warn" if bench_runs else "fail",
                    f"the loopback multicast backend does not work: {udp_err}",
                    "check that the loopback interface is up (`ip link set lo up`) and that multicast "
                    "to 239.0.0.0/8 is not blocked on lo")
    if auto_socketcan:
        if socketcan_ready:
            auto = Check("backend auto", "ok", "auto picks socketcan (the kernel has AF_CAN); SocketCAN is "
                         "ready: " + socketcan_why)
        else:
            auto = Check("backend auto", "warn" if udp_ok else "fail",
                         "auto picks socketcan (the kernel has AF_CAN), but SocketCAN is not ready: "
                         + socketcan_why,
                         "do what the checks above say" + (", or use --bus udp" if udp_ok else ""))
    elif udp_ok:
        auto = Check("backend auto", "ok", "auto picks udp (loopback multicast), since this kernel has no "
                     "AF_CAN; everything runs, but without kernel CAN timestamps and can-utils",
                     "for SocketCAN (vcan, candump) use a kernel with CAN support")
    else:
        auto = Check("backend auto", "fail", "auto picks udp, since this kernel has no AF_CAN, and udp does "
                     "not work either: the bench cannot run here", udp.advice)
    return [udp, auto]


def diagnose(sys_root: Path | str = "/sys", proc_root: Path | str = "/proc",
             modules_root: Path | str = "/lib/modules", release: str | None = None) -> list[Check]:
    sys_root, proc_root, modules_root = Path(sys_root), Path(proc_root), Path(modules_root)
    release = release or platform.release()
    caps = effective_caps(proc_root)

    af, af_can = check_af_can()
    vcan, vcan_ok = check_vcan_module(sys_root, modules_root, release)
    perm, can_create = check_permission(caps)
    ifaces = can_interfaces(sys_root)
    checks = [af, vcan, perm, check_interfaces(ifaces, af_can, can_create), check_cpus(),
              check_realtime(caps), check_memlock(caps)]

    by_name = {i.name: i for i in ifaces}
    missing = [(chan, fd) for _, chan, fd in _default_buses()
               if chan not in by_name or (fd and by_name[chan].mtu < CANFD_MTU)]
    if not af_can:
        ready, why = False, "no AF_CAN"
    elif not missing:
        ready, why = True, "the default interfaces exist"
    elif vcan_ok and can_create:
        ready, why = True, f"hil up will create {', '.join(c for c, _ in missing)} (vcan loadable, permitted)"
    else:
        need = "vcan is not loadable" if not vcan_ok else "no permission to create interfaces"
        ready, why = False, f"{', '.join(c for c, _ in missing)} missing and {need}; create them with: " \
                            + _vcan_setup(missing)
    checks += check_backends(busmod.kernel_has_af_can(), ready, why, probe_udp())
    return checks


def exit_code(checks: list[Check]) -> int:
    """Non-zero only when the bench cannot run at all (some check is a blocker)."""
    return 1 if any(c.level == "fail" for c in checks) else 0
