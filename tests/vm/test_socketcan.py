"""SocketCAN tier: the bench on real vcan interfaces, inside one virtme-ng microVM boot.

The host kernel has no AF_CAN, so one VM boot (tests/vm/vmrun.py) runs `_IN_VM` as root,
which does all the in-kernel work and writes its findings (and the MCAP) into a temp dir
under logs/ in the repo, shared read-write with the host. The tests below then assert one
check each, on the host, from that result file.

Without a VM this module skips, with the reason; with CI set (CI=true), a missing VM or one
that does not boot fails instead. HIL_VM_KEEP=1 keeps the result dir for a look,
HIL_VM_TIMEOUT (s) bounds the whole VM run.

The VM runs under TCG (no KVM), 10-50x slower than the host. The full `hil up` therefore
runs paper-fig15 with its wall-clock liveness limits raised (SLOW_VM_OVERRIDES in the config,
and two supervisor constants in UP); nothing that decides which frames are sent or recorded
is changed. The non-root `hil up` is the plain command. The stock ODrive client
(tests/odrive_client.py) runs last, against a stand-alone emulator at 50 Hz (ODRIVE_VM_OVERRIDES:
at 1 kHz it cannot keep real time under TCG), with its timeouts and setpoint phases lengthened (--scale, --hold).
"""

from __future__ import annotations

import collections
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from tests.conftest import inspect_json
from tests.vm.vmrun import run_in_vm, vm_available

pytestmark = pytest.mark.vm

REPO = Path(__file__).resolve().parents[2]
VM_TIMEOUT_S = float(os.environ.get("HIL_VM_TIMEOUT", "1800"))
BUS_OF = {"vcan0": "control", "vcan1": "drive", "vcan2": "drive1", "vcansim": "sim"}  # the default plan's
RECORDER_STATUS_ID = 0x700 + 0x21  # NodeStatus (control.dbc, 0x700) + node index 0x21, the recorder
# Appended to paper-fig15 for the full `hil up` in the VM. Software emulation (TCG, 2 vCPUs,
# 8 processes) is 10-50x slower than the host, and with the defaults (2 s heartbeat) the run
# fails with "recorder heartbeat silent for 2.1 s since cycle 0": the recorder runs at nice
# 19 and starves. Only liveness timeouts change; the scenario and the frames stay the same.
SLOW_VM_OVERRIDES = """\
runtime: {heartbeat_timeout_s: 300.0, lockstep_timeout_s: 120.0}
servo: {bringup_timeout_s: 60.0}
"""

# The stand-alone emulator of the ODrive-client step: paper-fig15 at 50 Hz. Under TCG one
# plant period (4 substeps of Pinocchio's ABA) costs about 9 ms, ~300x the host: at the
# scenario's 1 kHz the free-running emulator falls behind, integrates the missed periods, and
# falls further behind (each skipped period costs what a period costs: it never catches up).
# At 100 Hz it had 10 % to spare, and on a busy host it fell behind too (its log: skipped 8,
# 22, 41, 93, 166 ... periods, the client's encoder estimates a second apart); at 50 Hz with
# 4 substeps it kept real time on 2026-12-18 and fell behind for good on a slower 2026-12-24
# (skipped 17, 35, 87, ... 1045), so it integrates in 2 substeps, half the ABA calls; slower
# periods fail ODrive's own velocity and position loops (20 and 33 Hz tried on the host). The
# encoder PLL is slowed to stay stable at 2 substeps, the heartbeat is
# ODrive's default 100 ms, and the watchdog is 0.5 s, not 0.1 s (a 100 ms stall of the client
# under TCG would trip it). On the host the client's checks pass with these settings as they do
# with the scenario's (tests/test_odrive_client.py). Most of that cost was the braked joints'
# reduced dynamics (two of the three axes stay unarmed), since made 5x cheaper, and an emulator
# still slower than real time now moves its schedule (`slipped`) instead of falling behind.
ODRIVE_VM_OVERRIDES = {"period_s": 0.02,
                       "emulator": {"pll_bandwidth": 50.0, "substeps": 2, "heartbeat_period_s": 0.1,
                                    "drive": {"watchdog_timeout_s": 0.5}}}


def _odrive_scenario(text: str) -> str:
    import yaml

    d = yaml.safe_load(text)
    for k, v in ODRIVE_VM_OVERRIDES.items():
        if isinstance(v, dict):
            d.setdefault(k, {})
            for k2, v2 in v.items():
                d[k][k2] = {**d[k].get(k2, {}), **v2} if isinstance(v2, dict) else v2
        else:
            d[k] = v
    return yaml.safe_dump(d, sort_keys=False)


# Runs inside the VM as root, with the host's python: `python3 driver.py OUTDIR`.
_IN_VM = r'''
import json, os, shutil, signal, socket, struct, subprocess, sys, time
from pathlib import Path

out = Path(sys.argv[1])
R = {}
HIL = [sys.executable, "-m", "hil.cli"]
USER_PATH = os.path.dirname(sys.executable) + ":/usr/local/bin:/usr/bin:/bin"  # no sbin, like a user's


def save():
    (out / "result.json").write_text(json.dumps(R, indent=1, default=str))


def run(argv, timeout=600, **kw):
    t0 = time.monotonic()
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **kw)
        rc, so, se = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as e:
        rc, so, se = "timeout", str(e.stdout), str(e.stderr)
    except OSError as e:
        rc, so, se = "oserror", "", str(e)
    return {"argv": argv, "rc": rc, "stdout": so, "stderr": se, "s": round(time.monotonic() - t0, 2)}


def quiet(path, quiet_s=2.0, limit_s=60.0):
    """Wait until `path` has not grown for `quiet_s` (at most `limit_s`): a reader writing
    it (candump) has drained what it was sent; under TCG it can trail a run by seconds. The
    seconds it took, or None at the limit."""
    t0 = since = time.monotonic()
    size = -1
    while (now := time.monotonic()) - t0 < limit_s:
        grown = path.stat().st_size
        if grown != size:
            size, since = grown, now
        elif now - since >= quiet_s:
            return round(now - t0, 1)
        time.sleep(0.2)
    return None


def step(name):
    def deco(fn):
        t0 = time.monotonic()
        try:
            R[name] = fn()
        except Exception as e:  # a crash of one step must not hide the others
            import traceback
            R[name] = {"crash": traceback.format_exc()}
        R[name]["step_s"] = round(time.monotonic() - t0, 2)
        save()
        return fn
    return deco


cfg = out / "paper-fig15.yaml"  # written by the host: the scenario plus SLOW_VM_OVERRIDES


def ifaces():
    return sorted(d.name for d in Path("/sys/class/net").iterdir()
                  if (d / "type").read_text().strip() == "280")


R["boot"] = {"uname": os.uname().release, "euid": os.geteuid(), "cpus": os.cpu_count(),
             "can_ifaces": ifaces(), "vcan_loaded": Path("/sys/module/vcan").exists()}
save()


def nonroot():
    # Root with CAP_NET_ADMIN dropped (bounding and inheritable sets, so exec can't regain it)
    # and a user's PATH without /usr/sbin. Its own channels, so that it can run beside the
    # main `hil up` and still find no interface.
    if shutil.which("setpriv"):
        drop = ["setpriv", "--inh-caps=-net_admin", "--bounding-set=-net_admin", "--"]
    else:
        drop = ["capsh", "--drop=cap_net_admin", "--"]
    env = dict(os.environ, PATH=USER_PATH)
    before = ifaces()
    caps = run(drop + ["grep", "CapEff", "/proc/self/status"], env=env)
    r = run(drop + HIL + ["up", "paper-fig15", "--lockstep", "--bus", "control=socketcan:vcan7",
                          "--bus", "drive=socketcan:vcan8", "--bus", "drive1=socketcan:vcan9",
                          "--bus", "sim=socketcan:vcan6", "--duration", "0.3",
                          "--out", str(out / "nonroot")], env=env, timeout=600)
    return {"drop": drop, "ifaces_before": before, "capeff": caps["stdout"].strip(), "run": r,
            "ifaces_after": ifaces()}


def side_jobs(res):
    # Python start-up is the slow part under TCG, and `hil up` starts its nodes one at a
    # time, so these two use the other vCPU meanwhile.
    res["doctor"] = run(HIL + ["doctor"])
    res["nonroot"] = nonroot()


# `hil up` with two wall-clock limits of the supervisor that are constants, not config,
# raised for TCG: 60 s for a node to start (a node needs 20-60 s to import its stack here,
# more on a loaded host), and 0.8 s from SIGTERM to SIGKILL (the recorder, which runs at
# SCHED_IDLE, is still catching up when the bench stops and was killed before finalizing).
UP = [sys.executable, "-c", "import sys, hil.bench.supervisor as s\n"
      "f = s.Supervisor._wait_ready\n"
      "if f.__defaults__ == (60.0,): f.__defaults__ = (900.0,)\n"
      "s.STOP_GRACE_S = max(s.STOP_GRACE_S, 120.0)\n"
      "from hil.cli import main\nmain()", "up"]


ERROR_FRAMES = 20  # sent on vcan1 (the drive bus) while the bench records
CAN_ERR_FLAG, CAN_ERR_ACK = 0x20000000, 0x00000020  # linux/can.h, linux/can/error.h


def send_error_frames(res):
    """Once the recorder has its sockets open (its MCAP exists), ERROR_FRAMES error frames on
    vcan1, as a controller reports a missing ACK: the kernel delivers them to every socket
    with an error mask (python-can sets one), and the bench must count and skip them."""
    t_end = time.monotonic() + 1200
    while not list((out / "run").glob("*.mcap")) and time.monotonic() < t_end:
        time.sleep(0.2)
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.bind(("vcan1",))
        for _ in range(ERROR_FRAMES):
            s.send(struct.pack("=IB3x8s", CAN_ERR_FLAG | CAN_ERR_ACK, 8, bytes(8)))
        s.close()
        res["sent"] = ERROR_FRAMES
    except OSError as e:
        res["error"] = str(e)
    # which sockets take error frames: the kernel lists them (net/can/proc.c), one line each
    # ("device can_id can_mask function userdata matches ident"); the most seen per device
    most: dict[str, int] = {}
    while not res.get("run_over"):
        try:
            lines = Path("/proc/net/can/rcvlist_err").read_text().splitlines()
        except OSError as e:
            res["rcvlist_error"] = str(e)
            break
        now: dict[str, int] = {}
        for f in map(str.split, lines):
            if len(f) >= 7 and f[0].startswith("vcan"):
                now[f[0]] = now.get(f[0], 0) + 1
        most = {d: max(most.get(d, 0), now.get(d, 0)) for d in {*most, *now}}
        time.sleep(0.1)
    res["error_receivers"] = most


@step("up")
def _():
    import threading
    before = ifaces()
    dump = open(out / "candump.log", "w")
    # `any`: bound to every CAN interface, also the ones hil creates after candump started.
    cd = subprocess.Popen(["candump", "-L", "-d", "-r", "8388608", "any"], stdout=dump,
                          stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    started = cd.poll() is None
    side, err = {}, {}
    t = threading.Thread(target=side_jobs, args=(side,))
    t.start()
    te = threading.Thread(target=send_error_frames, args=(err,), daemon=True)
    te.start()
    # paper-fig15 with the liveness timeouts relaxed: under TCG emulation the nice-19 recorder
    # can starve past the default 2 s heartbeat timeout (see SLOW_VM_OVERRIDES).
    r = run(UP + [str(cfg), "--lockstep", "--bus", "socketcan", "--duration", "0.3",
                  "--out", str(out / "run")], timeout=1500)
    drained_s = quiet(out / "candump.log")  # candump drains its socket before it is stopped
    cd.send_signal(signal.SIGINT)
    try:
        cd.wait(10)
    except subprocess.TimeoutExpired:
        cd.kill()
        cd.wait()
    dump.close()
    err["run_over"] = True
    links = {n: {k: (Path("/sys/class/net") / n / k).read_text().strip()
                 for k in ("mtu", "tx_queue_len", "operstate", "flags")} for n in ifaces()}
    t.join()
    te.join(5.0)
    R["doctor"], R["nonroot"] = side["doctor"], side["nonroot"]
    return {"ifaces_before": before, "candump_started": started, "candump_rc": cd.returncode,
            "candump_drained_s": drained_s, "error_frames": err,
            "candump_stderr": cd.stderr.read(), "run": r, "links": links,
            "ip_link": run(["ip", "-d", "link", "show", "vcan0"])["stdout"]}


import can  # noqa: E402  (after the hil runs: importing can here costs the VM ~10 s)


@step("fd")
def _():
    tx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    rx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    data = bytes((7 * i + 3) & 0xFF for i in range(64))
    tx.send(can.Message(arbitration_id=0x1A5, is_extended_id=False, is_fd=True, bitrate_switch=True,
                        data=data))
    got = rx.recv(5.0)
    res = {"received": got is not None}
    if got is not None:
        res.update(id=got.arbitration_id, is_fd=got.is_fd, brs=got.bitrate_switch, len=len(got.data),
                   data_ok=bytes(got.data) == data)
    # The classic drive bus (MTU 16) must refuse an FD frame.
    c = can.Bus(interface="socketcan", channel="vcan1", fd=True)
    try:
        c.send(can.Message(arbitration_id=0x1A5, is_fd=True, data=data))
        res["classic_bus_refused_fd"] = False
    except can.CanError as e:
        res["classic_bus_refused_fd"] = True
        res["classic_bus_error"] = str(e)
    for b in (tx, rx, c):
        b.shutdown()
    return res


@step("filters")
def _():
    want = 0x123
    flt = [{"can_id": want, "can_mask": 0x7FF, "extended": False}]
    rx = can.Bus(interface="socketcan", channel="vcan1", can_filters=flt)
    every = can.Bus(interface="socketcan", channel="vcan1")
    tx = can.Bus(interface="socketcan", channel="vcan1")
    sent = [0x120, 0x121, 0x122, 0x123, 0x124, 0x223, 0x123, 0x7FF]
    for i, cid in enumerate(sent):
        tx.send(can.Message(arbitration_id=cid, is_extended_id=False, data=bytes([i] * 8)))
    tx.send(can.Message(arbitration_id=0x123 | 0x1000, is_extended_id=True, data=b"ext"))  # 29-bit
    time.sleep(0.5)

    def drain_raw(bus):  # read the raw socket: what the kernel delivered, no python-can filtering
        s = bus.socket
        s.setblocking(False)
        ids = []
        while True:
            try:
                frame = s.recv(72)
            except BlockingIOError:
                return ids
            ids.append(struct.unpack_from("=I", frame)[0])

    got = drain_raw(rx)
    all_ids = drain_raw(every)
    kernel = rx.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 64)
    for b in (rx, every, tx):
        b.shutdown()
    return {"sent": sent + [0x80000000 | 0x1123], "filtered": got, "unfiltered": all_ids,
            "kernel_filter": kernel.hex() if isinstance(kernel, bytes) else kernel}


@step("drops")
def _():
    # hil's socketcan bus: a 16 MiB receive queue, and kernel drops counted (SO_MEMINFO).
    import hil.transport.bus as hb
    from hil.config import BusConfig
    rb = hb.resolve("drive", BusConfig(channel="vcan1", udp_port=50000), "socketcan")
    big = hb.open_bus(rb)
    rcvbuf = big.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    small = hb.open_bus(rb)
    small.socket.setsockopt(socket.SOL_SOCKET, 33, 4096)  # SO_RCVBUFFORCE
    tx = can.Bus(interface="socketcan", channel="vcan1")
    for i in range(200):
        tx.send(can.Message(arbitration_id=0x300, is_extended_id=False, data=i.to_bytes(2, "little")))
    res = {"rcvbuf": rcvbuf, "big_dropped": big.rx_dropped, "small_dropped": small.rx_dropped}
    for b in (big, small, tx):
        b.shutdown()
    return res


@step("bring_up")
def _():
    # An existing but down vcan: open_bus brings it up rather than failing on send.
    import hil.transport.bus as hb
    subprocess.run(["ip", "link", "set", "vcan1", "down"], check=True)
    down = int(Path("/sys/class/net/vcan1/flags").read_text(), 16) & 1
    hb.ensure_vcan("vcan1", False)
    up = int(Path("/sys/class/net/vcan1/flags").read_text(), 16) & 1
    return {"was_up": bool(down), "now_up": bool(up)}


@step("tx_full")
def _():
    # A vcan whose qdisc holds 3 frames for 200 ms (netem): past that the kernel refuses a frame
    # (ENOBUFS), as a CAN adapter's txqueuelen does. The runner's Transmitter against it.
    import hil.transport.bus as hb
    from hil.config import BusConfig
    from hil.errors import NodeFault
    from hil.protocol.frame import Frame
    from hil.runtime.lifecycle import Node
    from hil.runtime.transmit import Transmitter

    for argv in (["modprobe", "sch_netem"], ["ip", "link", "add", "dev", "vcanq", "type", "vcan"],
                 ["ip", "link", "set", "up", "vcanq"],
                 ["tc", "qdisc", "add", "dev", "vcanq", "root", "netem", "delay", "200ms", "limit", "3"]):
        subprocess.run(argv, check=True, capture_output=True)
    rb = hb.resolve("drive", BusConfig(channel="vcanq", udp_port=50000), "socketcan")
    tx_bus, rx_bus = hb.open_bus(rb), hb.open_bus(rb)
    buses = {"drive": tx_bus}
    res = {}
    impatient = Transmitter(patience_s=0.0)
    for i in range(8):
        impatient.send(buses, "drive", Frame(0x100 + i, bytes([i])))
    impatient.report()
    res["impatient_refused"] = dict(impatient.refused.get("drive", {}))
    res["impatient_events"] = [e.fields() for e in impatient.events]
    time.sleep(0.5)
    patient = Transmitter(patience_s=2.0)
    for i in range(8):
        patient.send(buses, "drive", Frame(0x200 + i, bytes([i])))
    res["patient_refused"] = dict(patient.refused.get("drive", {}))
    time.sleep(0.5)
    got = []
    while (m := rx_bus.recv(0.5)) is not None:
        got.append(m.arbitration_id)
    res["received"] = got
    # a queue that does not drain: every frame refused, a fault once TX_STALL_S has passed
    subprocess.run(["tc", "qdisc", "change", "dev", "vcanq", "root", "netem", "delay", "10s", "limit", "1"],
                   check=True, capture_output=True)
    stalled, why, t0 = Transmitter(patience_s=0.0), None, time.monotonic()
    while why is None and time.monotonic() - t0 < 5.0:
        why = stalled.send(buses, "drive", Frame(0x300, b"\x00"))
        time.sleep(0.005)
    res["stall"] = why
    res["stall_after_s"] = round(time.monotonic() - t0, 3)
    subprocess.run(["ip", "link", "set", "vcanq", "down"], check=True)
    node = Node(stop=False)
    node.name = "servo0"
    try:
        node.transmit(buses, "drive", Frame(0x301, b"\x00"))
        res["down"] = "sent"
    except NodeFault as f:
        res["down"] = str(f)
    for b in (tx_bus, rx_bus):
        b.shutdown()
    return res


# A stock ODrive client (tests/odrive_client.py: ODrive's DBC and cantools only) against a
# stand-alone free-running emulator on vcan1, with candump -L watching the RTR ids of node 0
# (kernel filters, so it wakes only for the requests and their answers). The client starts
# once the emulator is ready; its timeouts are scaled for TCG
# (ODRIVE_SCALE), its setpoint phases are not. The emulator runs paper-fig15 at 50 Hz
# (ODRIVE_VM_OVERRIDES, written by the host): at 1 kHz it cannot keep real time here.
ODRIVE_SCALE = 40
ODRIVE_HOLD = 3  # the emulator samples only some periods here (it integrates the others): hold longer
ODRIVE_RTR_IDS = (0x014, 0x017, 0x000, 0x015, 0x01C, 0x01D, 0x003)  # node 0: Get_Iq .. Get_Error


@step("odrive")
def _():
    client = str(Path("tests/odrive_client.py").resolve())
    emu_log = open(out / "odrive_emulator.log", "w")
    emu = subprocess.Popen(HIL + ["node", "emulator", str(out / "odrive-fig15.yaml"),
                                  "--bus", "drive=socketcan:vcan1", "--bus", "control=socketcan:vcan0",
                                  "--free-run"],
                           stdout=emu_log, stderr=subprocess.STDOUT)
    dump = open(out / "odrive_candump.log", "w")
    flt = ",".join(f"{i:03X}:7FF" for i in ODRIVE_RTR_IDS)
    cd = subprocess.Popen(["candump", "-L", "vcan1," + flt], stdout=dump, stderr=subprocess.PIPE, text=True)
    # the client is a drive's client, not a test of start-up: it starts once the emulator is
    # ready (its imports took from 20 s to over 80 s under TCG, the client's whole wait)
    t_ready = time.monotonic() + 600
    while '"ready"' not in (out / "odrive_emulator.log").read_text() and emu.poll() is None \
            and time.monotonic() < t_ready:
        time.sleep(0.5)
    r = run([sys.executable, client, "socketcan", "vcan1", "--scale", str(ODRIVE_SCALE),
             "--hold", str(ODRIVE_HOLD)], timeout=600)
    res = {"client": r, "scale": ODRIVE_SCALE, "emu_running": emu.poll() is None,
           "candump_running": cd.poll() is None}
    t0 = time.monotonic()
    for p in (cd, emu):
        p.send_signal(signal.SIGINT)
    for p in (cd, emu):
        try:
            p.wait(120)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    res.update(emu_rc=emu.returncode, stop_s=round(time.monotonic() - t0, 2), candump_rc=cd.returncode,
               candump_stderr=cd.stderr.read())
    emu_log.close()
    dump.close()
    res["emu_log"] = (out / "odrive_emulator.log").read_text()[-3000:]
    return res


R["done"] = True
save()
'''


def _strict() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _unavailable(why: str):
    msg = f"SocketCAN VM tier not run: {why}"
    print(msg)
    if _strict():
        pytest.fail(msg + " (CI is set, so this fails instead of skipping)", pytrace=False)
    pytest.skip(msg)


@pytest.fixture(scope="module")
def vm():
    ok, why = vm_available()
    if not ok:
        _unavailable(why)
    (REPO / "logs").mkdir(exist_ok=True)
    out = Path(tempfile.mkdtemp(prefix="vm-socketcan-", dir=REPO / "logs"))
    (out / "driver.py").write_text(_IN_VM)
    from hil.config import load

    _, text = load("paper-fig15")
    (out / "paper-fig15.yaml").write_text(text.rstrip("\n") + "\n" + SLOW_VM_OVERRIDES)
    (out / "odrive-fig15.yaml").write_text(_odrive_scenario(text))
    script = f'python3 {out / "driver.py"} {out}\n'
    t0 = time.monotonic()
    try:
        try:
            res = run_in_vm(script, timeout=VM_TIMEOUT_S, cwd=str(REPO))
        except subprocess.TimeoutExpired as e:
            _unavailable(f"the VM did not finish within {VM_TIMEOUT_S:.0f} s: {str(e.stderr)[-800:]}")
        dt = time.monotonic() - t0
        print(f"\nSocketCAN VM run took {dt:.1f} s (one boot)")
        path = out / "result.json"
        if not path.is_file():
            _unavailable(f"the VM produced no result (rc {res.returncode}); stderr: {res.stderr[-1500:]}")
        r = json.loads(path.read_text())
        r["_dir"], r["_vm_s"], r["_vm"] = out, dt, res
        if not r.get("done"):
            pytest.fail(f"the in-VM script stopped early (rc {res.returncode}); stderr: {res.stderr[-1500:]}",
                        pytrace=False)
        yield r
    finally:
        if os.environ.get("HIL_VM_KEEP"):
            print(f"kept {out}")
        else:
            shutil.rmtree(out, ignore_errors=True)


def _step(vm, name: str) -> dict:
    s = vm[name]
    assert "crash" not in s, s["crash"]
    return s


def _fmt(run: dict) -> str:
    return f"rc={run['rc']} ({run['s']} s)\nstdout:\n{run['stdout'][-3000:]}\nstderr:\n{run['stderr'][-3000:]}"


def _mcap(vm) -> Path:
    run = _step(vm, "up")["run"]
    assert run["rc"] == 0, _fmt(run)
    path = Path(run["stdout"].strip().splitlines()[-1])
    assert path.is_file(), f"{path} not on the host"
    return path


def _mcap_frames(path: Path) -> collections.Counter:
    from mcap.reader import make_reader

    frames = collections.Counter()
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(topics=[f"/can/{b}" for b in BUS_OF.values()]):
            f = json.loads(msg.data)
            cid = f["id"] | (0x80000000 if f["is_extended"] else 0)
            frames[(ch.topic.removeprefix("/can/"), cid, bool(f["is_fd"]), bytes(f["data"]).hex())] += 1
    return frames


def parse_candump_L(text: str) -> tuple[collections.Counter, list[str]]:
    """candump -L lines `(ts) ifname ID#DATA` (classic) / `ID##F DATA` (FD) -> Counter, plus other lines."""
    frames, other = collections.Counter(), []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) != 3 or not parts[0].startswith("(") or "#" not in parts[2]:
            if line.strip():
                other.append(line)
            continue
        ifname, frame = parts[1], parts[2]
        cid_s, _, rest = frame.partition("#")
        cid = int(cid_s, 16) | (0x80000000 if len(cid_s) == 8 else 0)
        is_fd = rest.startswith("#")
        data = rest[2:] if is_fd else rest  # skip '#' and the flags nibble
        frames[(BUS_OF.get(ifname, ifname), cid, is_fd, data.lower())] += 1
    return frames, other


def test_parse_candump_L():
    c, other = parse_candump_L("(1.000000) vcan1 021#0011\n(1.1) vcan0 12345678##1AABB\nDROPCOUNT: x\n")
    assert c == {("drive", 0x21, False, "0011"): 1, ("control", 0x12345678 | 0x80000000, True, "aabb"): 1}
    assert other == ["DROPCOUNT: x"]


# --------------------------------------------------------------- the checks
def test_vm_boots_without_vcan(vm):
    print(f"VM: kernel {vm['boot']['uname']}, {vm['boot']['cpus']} CPUs, run took {vm['_vm_s']:.1f} s")
    assert vm["boot"]["euid"] == 0
    assert vm["boot"]["can_ifaces"] == [], "vcan interfaces exist at boot; the checks assume they don't"


def test_doctor_says_socketcan_ready(vm):
    r = _step(vm, "doctor")
    assert r["rc"] == 0, _fmt(r)
    lines = {ln.split("]", 1)[1].split(":", 1)[0].strip(): ln for ln in r["stdout"].splitlines()
             if ln.startswith("[")}
    assert lines["AF_CAN (SocketCAN)"].startswith("[ok"), r["stdout"]
    # "loadable" at boot; "loaded" if the side-by-side non-root run's modprobe came first
    assert lines["vcan module"].startswith("[ok") and "load" in lines["vcan module"], r["stdout"]
    assert lines["permission to create interfaces"].startswith("[ok"), r["stdout"]
    assert lines["backend auto"].startswith("[ok") and "picks socketcan" in lines["backend auto"], r["stdout"]


def test_up_without_cap_net_admin_names_the_ip_link_commands(vm):
    s = _step(vm, "nonroot")
    r = s["run"]
    assert not {"vcan6", "vcan7", "vcan8", "vcan9"} & set(s["ifaces_before"]), s
    cap_eff = int(s["capeff"].split()[-1], 16)
    assert not cap_eff >> 12 & 1, f"CAP_NET_ADMIN was not dropped: {s['capeff']}"
    assert r["rc"] not in (0, "timeout", "oserror"), _fmt(r)
    assert "Traceback" not in r["stderr"] + r["stdout"], _fmt(r)
    errors = [ln for ln in r["stderr"].splitlines() if ln.startswith("hil: error:")]
    assert len(errors) == 1, _fmt(r)
    err = errors[0]
    for cmd in ("ip link add dev vcan7 type vcan", "ip link set vcan7 mtu 72", "ip link set up vcan7"):
        assert cmd in err, err
    assert "CAP_NET_ADMIN" in err, err
    assert not {"vcan6", "vcan7", "vcan8", "vcan9"} & set(s["ifaces_after"]), \
        "an interface was created without CAP_NET_ADMIN"


def test_up_creates_its_vcans_fd_and_classic_and_completes(vm):
    s = _step(vm, "up")
    assert s["ifaces_before"] == [], s
    assert s["run"]["rc"] == 0, _fmt(s["run"])
    links = s["links"]
    assert set(links) == set(BUS_OF), links
    assert links["vcan0"]["mtu"] == links["vcansim"]["mtu"] == "72", links  # CAN FD
    assert links["vcan1"]["mtu"] == links["vcan2"]["mtu"] == "16", links  # classic, although vcan's default is 72
    for name, ln in links.items():
        assert int(ln["flags"], 16) & 1, f"{name} is not up: {ln}"


def test_mcap_readable_on_host_with_frames_on_both_buses(vm):
    path = _mcap(vm)
    r = subprocess.run([sys.executable, "-m", "hil.cli", "inspect", "--json", str(path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["cycles"] == 300, rep["cycles"]
    assert rep["run"]["buses"]["control"]["backend"] == "socketcan", rep["run"]["buses"]
    assert rep["buses"]["control"]["frames"] > 0 and rep["buses"]["drive"]["frames"] > 0, rep["buses"]
    assert rep["frames"]["lost"] == 0 and rep["frames"]["kernel_dropped"] == 0, rep["frames"]
    frames = _mcap_frames(path)
    fd_control = sum(n for (bus, _, fd, _), n in frames.items() if bus == "control" and fd)
    fd_drive = sum(n for (bus, _, fd, _), n in frames.items() if bus == "drive" and fd)
    assert fd_control > 0, "no CAN FD frames on the control bus"
    assert fd_drive == 0, "CAN FD frames on the classic drive bus"


def test_error_frames_on_the_real_stack_are_counted_and_never_logged(vm):
    """A CAN controller's error frames (CAN_ERR_FLAG, here a missing ACK sent on vcan1 while the
    bench ran) reach the bench's sockets through the kernel; the run still completes, the
    recorder counts them on the drive bus, and no frame of their ID is in the log."""
    sent = _step(vm, "up")["error_frames"]
    assert sent.get("sent"), sent
    path = _mcap(vm)
    rep = inspect_json(str(path))
    counts = {bus: b.get("error_frames") for bus, b in rep["buses"].items()}
    assert counts[BUS_OF["vcan1"]] == sent["sent"], counts
    assert all(n == 0 for bus, n in counts.items() if bus != BUS_OF["vcan1"]), counts
    assert rep["frames"]["error_frames"] == sent["sent"], rep["frames"]
    assert {k: n for k, n in rep["buses"][BUS_OF["vcan1"]]["error_classes"].items() if n} == {"no_ack": sent["sent"]}
    assert not [k for k in _mcap_frames(path) if k[:2] == (BUS_OF["vcan1"], 0x20)], "logged as data"  # CAN_ERR_ACK
    # logged apart, on their bus's error topic, class bits named, read by the mcap library
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        errs = [(ch.topic, json.loads(msg.data)) for _, ch, msg in make_reader(fh).iter_messages()
                if ch.topic.startswith("/hil/errors/")]
    assert errs == [(f"/hil/errors/{BUS_OF['vcan1']}", {"can_id": 0x020, "classes": ["no_ack"],  # CAN_ERR_ACK
                                                        "data": [0] * 8})] * sent["sent"], errs[:3]


def test_only_the_recorder_takes_error_frames(vm):
    """The control nodes' sockets set no error mask, so an error storm never wakes a servo,
    the controller or the emulator: the kernel's own list of error-frame receivers holds one
    socket on each of the run's vcans while the bench runs, the recorder's (which counts them)."""
    err = _step(vm, "up")["error_frames"]
    assert "rcvlist_error" not in err, err
    assert err["error_receivers"] == {ifname: 1 for ifname in BUS_OF}, err


def _candump_vs_mcap(vm) -> tuple[collections.Counter, collections.Counter]:
    s = _step(vm, "up")
    assert s["candump_started"], s["candump_stderr"]
    dump, other = parse_candump_L((vm["_dir"] / "candump.log").read_text())
    assert not [ln for ln in other if "DROPCOUNT" in ln], other  # candump -d: it lost nothing
    return dump, _mcap_frames(_mcap(vm))


def _per_id(frames: collections.Counter) -> collections.Counter:
    out = collections.Counter()
    for (bus, cid, _, _), n in frames.items():
        out[(bus, hex(cid))] += n
    return out


def test_candump_sees_the_frames_the_mcap_holds(vm):
    """candump (started before `hil up`, stopped after) and the MCAP: same counts per id, same
    payloads. The recorder's own NodeStatus is left out here (see the next test)."""
    dump, mcap = _candump_vs_mcap(vm)
    own = lambda c: collections.Counter({k: n for k, n in c.items() if k[:2] != ("control", RECORDER_STATUS_ID)})  # noqa: E731
    dump, mcap = own(dump), own(mcap)
    ids_d, ids_m = _per_id(dump), _per_id(mcap)
    why = _stderr_tail(vm)
    assert ids_d == ids_m, ({"only_candump": ids_d - ids_m, "only_mcap": ids_m - ids_d}, why)
    assert dump == mcap, ({"only_candump": list((dump - mcap).items())[:5],
                           "only_mcap": list((mcap - dump).items())[:5]}, why)
    print(f"candump and MCAP agree on {sum(mcap.values())} frames of {len(ids_m)} ids")


def test_mcap_holds_the_recorders_own_frames(vm):
    dump, mcap = _candump_vs_mcap(vm)
    key = ("control", hex(RECORDER_STATUS_ID))
    assert _per_id(dump)[key] > 0, "the recorder sent no NodeStatus"
    assert _per_id(mcap)[key] == _per_id(dump)[key], _stderr_tail(vm)


def _stderr_tail(vm) -> str:
    """How `hil up` ended (the recorder's frames and what it lost), for a failure message."""
    return "\n".join(_step(vm, "up")["run"]["stderr"].splitlines()[-4:])


def test_socketcan_bus_counts_kernel_drops(vm):
    s = _step(vm, "drops")
    assert s["rcvbuf"] >= 16 * 1024 * 1024, s  # the kernel reports twice what was set
    assert s["big_dropped"] == 0 and s["small_dropped"] > 0, s


def test_kernel_receive_filters(vm):
    s = _step(vm, "filters")
    assert s["filtered"] == [0x123, 0x123], s  # the two 11-bit 0x123 frames, nothing else
    assert len(s["unfiltered"]) == len(s["sent"]), s  # all frames were on the bus


def test_fd_64_byte_frame_with_brs_crosses_vcan0(vm):
    s = _step(vm, "fd")
    assert s["received"], s
    assert (s["id"], s["is_fd"], s["brs"], s["len"], s["data_ok"]) == (0x1A5, True, True, 64, True), s
    assert s["classic_bus_refused_fd"], s


def test_open_bus_brings_a_down_vcan_up(vm):
    s = _step(vm, "bring_up")
    assert (s["was_up"], s["now_up"]) == (False, True), s


def test_a_full_transmit_queue_is_waited_on_counted_and_a_stalled_one_is_a_fault(vm):
    """The kernel's ENOBUFS, from a vcan whose netem qdisc holds 3 frames 200 ms: without patience the
    runner refuses the rest of a burst of 8 and counts them by ID; with it, all 8 reach the bus;
    a queue that never drains is a fault after TX_STALL_S that names the fix; the interface down
    is a fault at once, in the kernel's words."""
    from hil.runtime.transmit import TX_STALL_S

    s = _step(vm, "tx_full")
    assert "crash" not in s, s
    refused = s["impatient_refused"]
    assert sum(refused.values()) >= 3 and "0x100" not in refused, s  # the first ones fit the queue
    assert s["impatient_events"][-1]["frames"] == sum(refused.values()), s
    assert s["patient_refused"] == {}, s
    sent_first = [0x100 + i for i in range(8) if f"0x{0x100 + i:x}" not in refused]
    assert s["received"] == sent_first + [0x200 + i for i in range(8)], s
    assert s["stall"] and "the drive bus (socketcan channel 'vcanq') refused every frame for" in s["stall"], s
    assert "sudo ip link set vcanq txqueuelen 1000" in s["stall"], s
    assert TX_STALL_S <= s["stall_after_s"] < 5.0, s
    assert "cannot send on the drive bus (socketcan channel 'vcanq')" in s["down"], s
    assert "Network is down" in s["down"], s


def _odrive(vm) -> dict:
    s = _step(vm, "odrive")
    r = s["client"]
    assert r["rc"] == 0, _fmt(r) + "\nemulator:\n" + s["emu_log"]
    return s


def test_a_dbc_client_drives_an_emulated_odrive_over_socketcan(vm):
    """tests/odrive_client.py on vcan1 against `hil node emulator --free-run`: the checks of
    tests/test_odrive_client.py (udp), on real SocketCAN."""
    from hil import config
    from tests.odrive_client import check

    s = _odrive(vm)
    assert s["emu_running"], "the emulator ended before the client did:\n" + s["emu_log"]
    seen = json.loads(s["client"]["stdout"])
    cfg, _ = config.load(str(vm["_dir"] / "odrive-fig15.yaml"))
    # a sample only every ~0.2 s under TCG: the control figures and the watchdog's time loosely
    check(seen, cfg, slack=10.0)
    assert s["emu_rc"] == 0, s["emu_log"]  # Ctrl-C: a clean stop
    print(f"ODrive client on vcan1: {s['client']['s']} s (with its start-up), watchdog seen after "
          f"{seen['watchdog_s']:.2f} s; emulator stopped in {s['stop_s']} s")


def test_candump_sees_the_rtr_requests_and_their_answers(vm):
    """The wire, seen from outside: each of the client's RTR reads is an `R` frame on vcan1,
    answered by a data frame of the same id, which ODrive's DBC decodes to what the client got."""
    from tests.odrive_client import RTR_READS, load_db

    s = _odrive(vm)
    assert s["candump_running"] and s["candump_rc"] in (0, 130, -2), s["candump_stderr"]
    seen = json.loads(s["client"]["stdout"])
    db = load_db()
    frames: dict[int, list[tuple[str, bytes]]] = collections.defaultdict(list)  # id -> [(kind, data)]
    for line in (vm["_dir"] / "odrive_candump.log").read_text().splitlines():
        parts = line.split()
        if len(parts) != 3 or parts[1] != "vcan1" or "#" not in parts[2]:
            continue
        cid_s, _, data = parts[2].partition("#")
        frames[int(cid_s, 16)].append(("R", b"") if data.startswith("R") else ("D", bytes.fromhex(data)))
    for name in RTR_READS:
        m = db.get_message_by_name(f"Axis0_{name}")
        got = frames.get(m.frame_id, [])
        kinds = "".join(k for k, _ in got)
        assert "R" in kinds and "D" in kinds[kinds.index("R"):], f"{name} ({m.frame_id:#05x}): {kinds!r}"
        answer = next(d for k, d in got[kinds.index("R"):] if k == "D")
        assert m.decode(answer, decode_choices=False) == pytest.approx(seen[name]), name
    version = db.get_message_by_name("Axis0_Get_Version")
    answer = next(d for k, d in frames[version.frame_id] if k == "D")
    assert db.decode_message(version.frame_id, answer)["Fw_Version_Minor"] == 6


# --------------------------------------------------------------- host-side: the error message logic
@pytest.fixture
def fake_ip(monkeypatch):
    """ensure_vcan against a fake `ip` that fails like iproute2 without CAP_NET_ADMIN."""
    import hil.transport.bus as hb

    calls: list[list[str]] = []

    def run(argv, **kw):
        calls.append(argv)
        return subprocess.CompletedProcess(argv, 2, "", "RTNETLINK answers: Operation not permitted\n")

    monkeypatch.setattr(hb.subprocess, "run", run)
    monkeypatch.setattr(hb, "_tool", lambda name: f"/usr/sbin/{name}")
    return hb, calls


def test_ensure_vcan_eperm_names_the_ip_link_commands_even_as_root(fake_ip):
    hb, calls = fake_ip
    chan = "vcan97"  # does not exist (the host has no CAN interfaces at all)
    with pytest.raises(hb.BusError) as ei:
        hb.ensure_vcan(chan, fd=True)
    msg = str(ei.value)
    assert "\n" not in msg and "CAP_NET_ADMIN" in msg
    for cmd in hb.vcan_commands(chan, True):
        assert f"sudo {cmd}" in msg
    assert calls[0][0] == "/usr/sbin/modprobe"  # found outside a user's PATH; its failure is ignored


def test_ensure_vcan_classic_bus_gets_mtu_16():
    from hil.transport.bus import vcan_commands

    assert "ip link set vcan1 mtu 16" in vcan_commands("vcan1", False)
    assert "ip link set vcan0 mtu 72" in vcan_commands("vcan0", True)


def test_ensure_vcan_without_iproute2(monkeypatch):
    import hil.transport.bus as hb

    monkeypatch.setattr(hb, "_tool", lambda name: None)
    with pytest.raises(hb.BusError, match=r"`ip` \(iproute2\) is not installed.*sudo ip link add dev vcan96"):
        hb.ensure_vcan("vcan96", fd=False)
