"""`hil doctor`: the checks on this machine, and the sysfs/procfs parsing on a fake tree."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from hil.transport import bus as busmod
from hil.tools import doctor
from hil.tools.doctor import Check, can_interfaces, check_backends, check_interfaces, check_vcan_module, exit_code


def by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.name: c for c in checks}


def test_check_fields_and_levels():
    checks = doctor.diagnose()
    assert checks and all(isinstance(c, Check) for c in checks)
    for c in checks:
        assert c.level in ("ok", "warn", "fail"), c
        assert c.detail and isinstance(c.advice, str), c
    names = [c.name for c in checks]
    for want in ("AF_CAN (SocketCAN)", "vcan module", "permission to create interfaces", "CAN interfaces",
                 "CPUs", "realtime scheduling", "udp backend", "backend auto"):
        assert want in names


@pytest.mark.skipif(busmod.kernel_has_af_can(), reason="this kernel has AF_CAN")
def test_this_machine_has_no_af_can_and_auto_picks_udp():
    checks = by_name(doctor.diagnose())
    af = checks["AF_CAN (SocketCAN)"]
    assert af.level == "warn" and "no SocketCAN" in af.detail and "--bus udp" in af.advice
    assert checks["udp backend"].level == "ok", checks["udp backend"]
    auto = checks["backend auto"]
    assert auto.level == "ok" and "auto picks udp" in auto.detail, auto
    assert exit_code(list(checks.values())) == 0


@pytest.mark.skipif(busmod.kernel_has_af_can(), reason="this kernel has AF_CAN")
def test_hil_doctor_command_exits_0_and_says_udp():
    r = subprocess.run([sys.executable, "-m", "hil.cli", "doctor"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "auto picks udp" in r.stdout
    assert "Traceback" not in r.stdout + r.stderr
    assert all(ln.startswith(("[ok  ]", "[warn]", "[fail]", "       -> ")) for ln in r.stdout.splitlines()), r.stdout


def _memlock_line(argv: list[str]) -> tuple[str, str]:
    r = subprocess.run([*argv, sys.executable, "-m", "hil.cli", "doctor"], capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    return next(ln for ln in r.stdout.splitlines() if "locked memory:" in ln), r.stdout


@pytest.mark.skipif(not doctor._has_cap(doctor.effective_caps(Path("/proc")), doctor.CAP_IPC_LOCK)
                    or not (shutil.which("setpriv") and shutil.which("prlimit")),
                    reason="needs CAP_IPC_LOCK (root), setpriv and prlimit (util-linux)")
def test_doctor_tries_the_memory_lock_of_rt_and_says_what_the_kernel_refused():
    """`hil doctor` locks a test process's memory as `--rt` does. As root it is granted; without
    CAP_IPC_LOCK and under a 64 KiB RLIMIT_MEMLOCK the kernel refuses it, and doctor names the
    limit and the fix."""
    ok, _ = _memlock_line([])
    assert ok.startswith("[ok  ]") and ", CAP_IPC_LOCK" in ok, ok
    line, out = _memlock_line(["prlimit", "--memlock=65536:65536", "setpriv", "--inh-caps=-ipc_lock",
                               "--bounding-set=-ipc_lock"])
    assert line.startswith("[warn]") and "RLIMIT_MEMLOCK 65536/65536" in line and "no CAP_IPC_LOCK" in line, line
    assert "Cannot allocate memory" in line and "ulimit -l unlimited" in out, out


def test_exit_code_is_nonzero_only_for_a_blocker():
    ok, warn, fail = Check("a", "ok", "x"), Check("b", "warn", "y", "do z"), Check("c", "fail", "w")
    assert exit_code([ok, warn]) == 0
    assert exit_code([ok, warn, fail]) != 0


def test_backend_levels():
    lv = lambda cs: {c.name: c.level for c in cs}  # noqa: E731
    # this machine: no AF_CAN, udp works -> ok
    assert exit_code(check_backends(False, False, "no AF_CAN", "")) == 0
    # neither backend works -> the bench cannot run at all
    both_down = check_backends(False, False, "no AF_CAN", "OSError: no multicast on lo")
    assert lv(both_down) == {"udp backend": "fail", "backend auto": "fail"}
    assert exit_code(both_down) == 1
    # udp broken but SocketCAN ready: a warning only
    assert exit_code(check_backends(True, True, "interfaces exist", "timeout")) == 0


def test_udp_probe_sends_one_frame():
    assert doctor.probe_udp() == ""


def test_udp_probe_reports_failure(monkeypatch):
    import can

    def broken(*a, **kw):
        raise OSError("no multicast route")

    monkeypatch.setattr(can, "Bus", broken)
    assert "no multicast route" in doctor.probe_udp()


# --------------------------------------------------------------- fake /sys and /proc
def make_iface(root: Path, name: str, type_: int = 280, mtu: int = 72, qlen: int = 1000,
               oper: str = "unknown", flags: str = "0x81", hardware: bool = False) -> None:
    d = root / "class" / "net" / name
    d.mkdir(parents=True)
    for k, v in {"type": type_, "mtu": mtu, "tx_queue_len": qlen, "operstate": oper, "flags": flags}.items():
        (d / k).write_text(f"{v}\n")
    if hardware:
        (d / "device").mkdir()


@pytest.fixture
def fake_sys(tmp_path: Path) -> Path:
    root = tmp_path / "sys"
    make_iface(root, "vcan0", mtu=72)
    make_iface(root, "vcan1", mtu=16, oper="down", flags="0x80")
    make_iface(root, "can0", mtu=16, qlen=10, oper="up", flags="0x10041", hardware=True)
    make_iface(root, "eth0", type_=1, mtu=1500)
    make_iface(root, "lo", type_=772, mtu=65536)
    return root


def test_can_interfaces_parses_sysfs(fake_sys: Path):
    got = {i.name: i for i in can_interfaces(fake_sys)}
    assert sorted(got) == ["can0", "vcan0", "vcan1"]  # type 280 only
    v0, v1, c0 = got["vcan0"], got["vcan1"], got["can0"]
    assert (v0.mtu, v0.kind, v0.txqueuelen, v0.operstate, v0.up, v0.hardware) == \
        (72, "CAN FD", 1000, "unknown", True, False)
    assert (v1.mtu, v1.kind, v1.up) == (16, "classic CAN", False)
    assert (c0.txqueuelen, c0.up, c0.hardware) == (10, True, True)
    assert "MTU 72" in v0.describe() and "txqueuelen 1000" in v0.describe()


def test_can_interfaces_tolerates_missing_files(tmp_path: Path):
    assert can_interfaces(tmp_path / "nope") == []
    d = tmp_path / "class" / "net" / "vcan5"
    d.mkdir(parents=True)
    (d / "type").write_text("280\n")
    [i] = can_interfaces(tmp_path)
    assert (i.name, i.mtu, i.txqueuelen, i.up) == ("vcan5", -1, -1, False)


def test_interface_check_names_the_fixes(fake_sys: Path, tmp_path: Path):
    c = check_interfaces(can_interfaces(fake_sys), af_can=True, can_create=True)
    assert c.level == "warn"
    assert "vcan0: CAN FD (MTU 72)" in c.detail and "vcan1: classic CAN (MTU 16)" in c.detail
    assert "sudo ip link set up vcan1" in c.advice
    assert "sudo ip link set can0 txqueuelen 1000" in c.advice  # hardware with a 10-frame queue
    # a control bus (FD) on a classic-MTU vcan0
    root = tmp_path / "sys2"
    make_iface(root, "vcan0", mtu=16)
    c = check_interfaces(can_interfaces(root), af_can=True, can_create=True)
    assert c.level == "warn" and "sudo ip link set vcan0 mtu 72" in c.advice
    assert check_interfaces([], af_can=True, can_create=True).level == "ok"


def test_diagnose_on_a_fake_tree(fake_sys: Path, tmp_path: Path):
    proc = tmp_path / "proc"
    (proc / "self").mkdir(parents=True)
    (proc / "self" / "status").write_text("Name:\tx\nCapEff:\t0000000000000000\n")  # no CAP_NET_ADMIN
    (fake_sys / "module" / "vcan").mkdir(parents=True)
    checks = by_name(doctor.diagnose(sys_root=fake_sys, proc_root=proc, modules_root=tmp_path / "mods",
                                     release="9.9.9"))
    assert checks["vcan module"].level == "ok" and "loaded" in checks["vcan module"].detail
    perm = checks["permission to create interfaces"]
    assert perm.level == "warn" and "CAP_NET_ADMIN" in perm.detail
    for cmd in ("sudo ip link add dev vcan0 type vcan", "sudo ip link set vcan0 mtu 72",
                "sudo ip link add dev vcan1 type vcan", "sudo ip link set up vcan1"):
        assert cmd in perm.advice
    assert "can0" in checks["CAN interfaces"].detail


def test_effective_caps(tmp_path: Path):
    (tmp_path / "self").mkdir()
    (tmp_path / "self" / "status").write_text("CapInh:\t0\nCapEff:\t0000000000001000\n")
    caps = doctor.effective_caps(tmp_path)
    assert caps == 1 << 12 and doctor._has_cap(caps, doctor.CAP_NET_ADMIN)
    assert not doctor._has_cap(caps, doctor.CAP_SYS_NICE)


def test_vcan_module_states(tmp_path: Path):
    sys_root, mods = tmp_path / "sys", tmp_path / "lib" / "modules"
    (mods / "6.1.0-x").mkdir(parents=True)
    c, ok = check_vcan_module(sys_root, mods, "6.18-other")
    assert not ok and c.level == "warn" and "no " in c.detail and "6.1.0-x" in c.detail
    (mods / "6.18-other").mkdir()
    (mods / "6.18-other" / "modules.builtin").write_text("kernel/drivers/net/can/vcan.ko\n")
    c, ok = check_vcan_module(sys_root, mods, "6.18-other")
    assert ok and "built into" in c.detail
    (sys_root / "module" / "vcan").mkdir(parents=True)
    c, ok = check_vcan_module(sys_root, mods, "6.18-other")
    assert ok and c.detail == "vcan is loaded"


def test_af_can_check_matches_bus_module():
    c, ok = doctor.check_af_can()
    assert ok == busmod.kernel_has_af_can() == (c.level == "ok")
    if not hasattr(socket, "AF_CAN"):
        assert "without socket.AF_CAN" in c.detail
