"""Run small bash scripts inside a virtme-ng microVM (real kernel with vcan).

The host kernel has no AF_CAN/vcan, so CAN tests boot Debian's kernel under
QEMU (TCG, no KVM) via virtme-ng and run there as root.  The guest sees the
host filesystem read-only, except the working directory (mounted read-write
at the same path, so log files written in the VM are visible on the host).

Usage:
    from tests.vm.vmrun import vm_available, run_in_vm
    ok, why = vm_available()
    res = run_in_vm("modprobe vcan && ip link add dev vcan0 type vcan")
    res.returncode, res.stdout, res.stderr

Inside the script: $VMRUN_PYTHON is the caller's interpreter, `sys.executable` as
the caller sees it (a venv's bin/python stays the venv's, so its site-packages come
along), its directory is first on PATH (python3), cwd is the host cwd, stdin is
/dev/null.  In a venv, $VIRTUAL_ENV is set, and the venv (plus any sys.path entry
under a directory the guest mounts fresh, such as /tmp) is shared read-only, since
those are not the host's inside the guest.  The caller's PYTHONPATH is passed on.
No pytest dependency; `python tests/vm/vmrun.py` runs a self-check.
"""

from __future__ import annotations

import glob
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time

VNG_FLAGS = ["--disable-kvm", "--force-9p", "--memory", "1G", "--cpus", "2"]
# A boot that has not started the script by then has hung (seen once in CI: a TCG guest
# silent for 30 min, where a boot takes 1-2 min even on a slow day): it is killed and the VM
# booted once more, within the same overall timeout
BOOT_TIMEOUT_S = float(os.environ.get("VMRUN_BOOT_TIMEOUT", "600"))
BOOTS = 2


def _kernel() -> str | None:
    env = os.environ.get("VMRUN_KERNEL")
    if env:
        return env if os.access(env, os.R_OK) else None
    kernels = sorted(k for k in glob.glob("/boot/vmlinuz-*") if os.access(k, os.R_OK))
    return kernels[-1] if kernels else None


# Guest directories virtme-ng mounts as fresh tmpfs: host files under them are not visible.
_GUEST_FRESH = ("/tmp", "/var/tmp", "/var/log", "/var/cache", "/run", "/dev/shm")


def _interpreter() -> str:
    """The caller's interpreter, NOT resolved: a venv's bin/python is a symlink to the base
    interpreter, and only the unresolved path makes Python find the venv's pyvenv.cfg (and so
    its site-packages)."""
    return os.path.abspath(sys.executable) if sys.executable else os.path.realpath(sys.argv[0])


def _under(path: str, top: str) -> bool:
    return path == top or path.startswith(top.rstrip("/") + "/")


def _shared_dirs(rw: list[str]) -> list[str]:
    """Host dirs the guest must see for this interpreter's environment, beyond `rw` (shared
    read-write anyway): the venv, if any (wherever it is: /tmp and /home are not the host's
    in the guest, or are overlays), and sys.path / PYTHONPATH directories under a
    fresh-tmpfs guest dir (e.g. an editable install's source under /tmp)."""
    want = []
    if sys.prefix != sys.base_prefix:
        want.append(sys.prefix)
    paths = list(sys.path) + os.environ.get("PYTHONPATH", "").split(os.pathsep)
    for p in paths:
        if p and os.path.isdir(p) and any(_under(os.path.abspath(p), t) for t in _GUEST_FRESH):
            want.append(p)
    out: list[str] = []
    for p in sorted({os.path.abspath(p) for p in want}, key=len):
        if not any(_under(p, d) for d in out + rw):
            out.append(p)
    return out


def vm_available() -> tuple[bool, str]:
    """(True, "") if vng, qemu-system-x86_64 and a readable kernel exist."""
    missing = [b for b in ("vng", "qemu-system-x86_64") if not shutil.which(b)]
    if missing:
        return False, "not found on PATH: " + ", ".join(missing)
    if _kernel() is None:
        return False, "no readable /boot/vmlinuz-* (or $VMRUN_KERNEL)"
    return True, ""


def _kill_group(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGTERM, 3), (signal.SIGKILL, 10)):
        try:
            os.killpg(proc.pid, sig)  # own session => pgid == pid
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            pass


class _BootHung(Exception):
    pass


def run_in_vm(
    script: str, timeout: float = 300, cwd: str | None = None
) -> subprocess.CompletedProcess:
    """Boot a VM, run `script` with bash as root, return its stdout/stderr/rc.

    Raises subprocess.TimeoutExpired (after killing the VM) on timeout and
    RuntimeError if the VM tooling is unavailable.  If the VM dies before the
    script finishes, returncode is vng's (or 255) and a note goes to stderr.
    A boot that has not started the script within BOOT_TIMEOUT_S is killed and
    tried once more (a note goes to stderr), all within `timeout`.
    """
    ok, why = vm_available()
    if not ok:
        raise RuntimeError("VM not available: " + why)
    deadline = time.monotonic() + timeout
    notes = ""
    for boot in range(1, BOOTS + 1):
        try:
            res = _boot_and_run(script, deadline, cwd, last=boot == BOOTS)
        except _BootHung as hung:
            notes += f"[vmrun] boot {boot} hung: {hung}; booting again\n"
            continue
        res.stderr = notes + res.stderr
        return res
    raise AssertionError("unreachable: the last boot is not retried")


def _boot_and_run(script: str, deadline: float, cwd: str | None, last: bool) -> subprocess.CompletedProcess:
    cwd = os.path.realpath(cwd or os.getcwd())
    py = _interpreter()
    with tempfile.TemporaryDirectory(prefix="vmrun-") as tmp:
        ro = _shared_dirs([cwd, tmp])
        user_sh, rc_file = os.path.join(tmp, "script.sh"), os.path.join(tmp, "rc")
        with open(user_sh, "w") as f:
            f.write(script)
        # Long scripts can't go on the kernel cmdline (vng passes --exec there),
        # so the wrapper runs the script from a shared dir and records its rc.
        wrapper, started = os.path.join(tmp, "wrapper.sh"), os.path.join(tmp, "started")
        with open(wrapper, "w") as f:
            q = shlex.quote
            env = ""
            if sys.prefix != sys.base_prefix:
                env += f"export VIRTUAL_ENV={q(sys.prefix)}\n"
            if os.environ.get("PYTHONPATH"):
                env += f"export PYTHONPATH={q(os.environ['PYTHONPATH'])}\n"
            f.write(
                f": > {q(started)}\n"  # booted: the guest runs the script
                f"export VMRUN_PYTHON={q(py)}\n"
                f"export PATH={q(os.path.dirname(py))}:/usr/local/sbin:/usr/local/bin:"
                "/usr/sbin:/usr/bin:/sbin:/bin\n"
                + env +
                f"cd {q(cwd)} || exit 254\n"
                f"bash --noprofile --norc {q(user_sh)} </dev/null\n"
                f"echo $? > {q(rc_file)}\n"
            )
        cmd = ["vng", "-r", _kernel(), *VNG_FLAGS,
               f"--rwdir={cwd}", f"--rwdir={tmp}", *(f"--rodir={d}" for d in ro), "--cwd", cwd,
               "--exec", f"bash --noprofile --norc {shlex.quote(wrapper)}"]
        # Pipes, not files: QEMU opens /proc/self/fd/1 twice with O_TRUNC,
        # which clobbers output when stdout is a regular file.
        proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                start_new_session=True)
        t_boot = time.monotonic()
        try:
            while True:
                try:  # a retried communicate() loses no output
                    out, err = proc.communicate(timeout=min(5.0, max(0.1, deadline - time.monotonic())))
                    break
                except subprocess.TimeoutExpired as e:
                    now = time.monotonic()
                    if not last and now - t_boot > BOOT_TIMEOUT_S and not os.path.exists(started):
                        _kill_group(proc)
                        proc.communicate()
                        raise _BootHung(f"the script had not started {now - t_boot:.0f} s after the boot began") from e
                    if now >= deadline:
                        _kill_group(proc)
                        out, err = proc.communicate()
                        raise subprocess.TimeoutExpired(cmd, now - t_boot, out, err) from e
        except BaseException:
            _kill_group(proc)
            raise
        finally:
            _kill_group(proc)
        out_s = out.decode("utf-8", "replace")
        err_s = err.decode("utf-8", "replace")
        try:
            with open(rc_file) as f:
                rc = int(f.read().strip())
        except (OSError, ValueError):
            rc = proc.returncode or 255
            err_s += f"\n[vmrun] script exit status not recorded (vng rc={proc.returncode})\n"
        return subprocess.CompletedProcess(cmd, rc, out_s, err_s)


_SELFCHECK = r"""
c() { if [ "$2" = 0 ]; then echo "CHECK $1 PASS"; else echo "CHECK $1 FAIL"; fi; }
modprobe vcan; c modprobe_vcan $?
ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set up vcan0
c vcan0_up_mtu72 $?
ip -d link show vcan0 | grep -q 'mtu 72'; c vcan0_mtu_is_72 $?
candump -n 1 -T 5000 vcan0 > /tmp/dump.txt & dpid=$!
sleep 1; cansend vcan0 '123##1.11.22.33.44.55.66.77.88.99.AA.BB.CC'; wait $dpid
cat /tmp/dump.txt; grep -Eq '123 +\[12\] +11 22 33 44 55 66 77 88 99 AA BB CC' /tmp/dump.txt
c candump_cansend_fd $?
python3 - <<'EOF'
import sys, can
import os
want = os.environ["VMRUN_PYTHON"]  # the caller's interpreter, unresolved (python3 is its sibling)
assert os.path.dirname(sys.executable) == os.path.dirname(want), (sys.executable, want)
assert os.path.realpath(sys.executable) == os.path.realpath(want), (sys.executable, want)
print("python:", sys.executable, "prefix", sys.prefix, "python-can", can.__version__, can.__file__)
assert sys.prefix == os.environ["VMRUN_PROBE_PREFIX"], (sys.prefix, os.environ["VMRUN_PROBE_PREFIX"])
assert can.__file__.startswith(sys.prefix + "/") or sys.prefix == sys.base_prefix, can.__file__
rx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
tx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
msg = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_fd=True,
                  bitrate_switch=True, data=bytes(range(64)))
tx.send(msg)
got = rx.recv(timeout=5)
print("received:", got)
assert got is not None and got.is_fd and bytes(got.data) == bytes(range(64))
assert got.arbitration_id == 0x1ABCDE
tx.shutdown(); rx.shutdown()
EOF
c python_can_fd $?
out=$(setpriv --reuid=65534 --regid=65534 --clear-groups ip link add dev vcan9 type vcan 2>&1)
r=$?; echo "nonroot: rc=$r $out"
[ $r != 0 ] && echo "$out" | grep -q 'Operation not permitted'; c nonroot_eperm $?
echo "written-in-vm" > "$VMRUN_PROBE"; c write_probe $?
echo to-stderr >&2
exit 42
"""


if __name__ == "__main__":
    import time

    ok, why = vm_available()
    if not ok:
        print("FAIL vm_available:", why)
        sys.exit(1)
    probe = os.path.join(os.getcwd(), f".vmrun-probe-{os.getpid()}")
    t0 = time.monotonic()
    try:
        res = run_in_vm(f"export VMRUN_PROBE='{probe}' VMRUN_PROBE_PREFIX='{sys.prefix}'\n" + _SELFCHECK,
                        timeout=600)
        dt = time.monotonic() - t0
        print(res.stdout, end="")
        checks = [l.split()[1:] for l in res.stdout.splitlines() if l.startswith("CHECK ")]
        try:
            with open(probe) as f:
                visible = f.read().strip() == "written-in-vm"
        except OSError:
            visible = False
    finally:
        if os.path.exists(probe):
            os.unlink(probe)
    checks.append(["rwdir_visible_on_host", "PASS" if visible else "FAIL"])
    checks.append(["exit_code_propagates(42)", "PASS" if res.returncode == 42 else "FAIL"])
    checks.append(["stderr_separate", "PASS" if "to-stderr" in res.stderr
                   and "to-stderr" not in res.stdout else "FAIL"])
    print("---- stderr ----\n" + res.stderr.strip())
    print(f"---- results (VM run took {dt:.1f}s) ----")
    for name, status in checks:
        print(f"{status} {name}")
    expected = {"modprobe_vcan", "vcan0_up_mtu72", "vcan0_mtu_is_72", "candump_cansend_fd",
                "python_can_fd", "nonroot_eperm", "write_probe"}
    seen = {name for name, _ in checks}
    for name in sorted(expected - seen):
        print(f"FAIL {name} (no result)")
    sys.exit(0 if expected <= seen and all(s == "PASS" for _, s in checks) else 1)
