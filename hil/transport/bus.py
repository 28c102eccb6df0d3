"""The one place that turns a bus spec into a `can.BusABC`.

Specs: `socketcan` (vcanN created when missing and permitted; kernel receive filters),
`udp` (python-can's udp_multicast format pinned to loopback, see `hil.transport.udp`), `auto`
(socketcan where the kernel has AF_CAN, else udp), or any python-can interface as
`INTERFACE[:CHANNEL]` (`pcan:PCAN_USBBUS1`, `socketcan:can0`, `slcan:/dev/ttyACM0`).
"""

from __future__ import annotations

import errno
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import can

from hil.config import BusConfig
from hil.errors import BusError
from hil.logfile.names import bus_kind
from hil.protocol.frame import CAN_ERR_FLAG, Frame

CAN_FD_MTU = 72
CAN_MTU = 16


def to_message(frame) -> can.Message:
    """A bench frame (`hil.protocol.frame.Frame`) as python-can sends it: the one place the
    bench's frames become the transport's type."""
    return can.Message(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id,
                       is_extended_id=frame.is_extended_id, is_remote_frame=frame.is_remote_frame,
                       is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch, dlc=frame.dlc,
                       data=frame.data, check=False)


def from_message(msg: can.Message) -> Frame:
    """A frame python-can received, as the bench's Frame: the one place the transport's type
    becomes the bench's on the way in (its receive time kept; its data not copied)."""
    return Frame(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                 msg.is_remote_frame, msg.dlc, msg.timestamp)


def send_frame(bus: can.BusABC, frame: Frame) -> None:
    """Send a bench frame: the udp backend packs it itself (`LoopbackUdpBus.send_frame`, the
    datagram python-can would make of it); any other interface gets it as a can.Message."""
    own = getattr(bus, "send_frame", None)
    if own is not None:
        own(frame)
    else:
        bus.send(to_message(frame))


# A full transmit queue: the kernel's qdisc refused the frame (ENOBUFS: more frames queued than
# the interface's txqueuelen), the socket's send buffer is full (EAGAIN), or python-can's own
# wait for it ran out (its words, with no errno). The frame is not on the bus; a later one may be.
TX_FULL_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN})
TX_FULL_TEXT = "Transmit buffer full"
TX_RETRY_S = 5e-5  # between two tries: a classic frame takes 50-250 us on a 0.5-1 Mbit/s bus


def tx_full(exc: can.CanError) -> bool:
    """The send failed only because the interface's transmit queue was full."""
    return exc.error_code in TX_FULL_ERRNOS or (exc.error_code is None and str(exc) == TX_FULL_TEXT)


def send_within(bus: can.BusABC, frame: Frame, patience_s: float) -> bool:
    """Send `frame`, trying again while the transmit queue is full, for up to `patience_s`.
    True once sent; False if the queue stayed full (the frame is not on the bus). Any other
    failure raises its can.CanError."""
    deadline = None
    while True:
        try:
            send_frame(bus, frame)
            return True
        except can.CanError as exc:
            if not tx_full(exc):
                raise
        now = time.monotonic()
        if deadline is None:
            deadline = now + patience_s
        if now >= deadline:
            return False
        time.sleep(min(TX_RETRY_S, deadline - now))


def recv_frame(bus: can.BusABC, timeout: float | None) -> Frame | None:
    """The bus's next frame as a Frame, waiting up to `timeout`; None if none came. The udp
    backend builds the Frame itself (`LoopbackUdpBus.recv_frame`: no can.Message made); any
    other interface's message is converted (`from_message`). Error frames are skipped: they
    are a CAN controller's reports, not traffic, and their class bits sit where an ID would
    (python-can's socketcan receives them whatever the ID filters: CAN_ERR_TX_TIMEOUT | ACK is
    0x021, drive node 1's Heartbeat), so a core never reads one as data; they are counted,
    per bus (`error_frames`)."""
    own = getattr(bus, "recv_frame", None)
    return own(timeout) if own is not None else recv_converted(bus, timeout)


def stamp_ns(timestamp: float) -> int:
    """A frame's receive time (s on the wall clock, python-can's `timestamp`) in ns; one the
    transport left unstamped (0) counts as received now."""
    return int(timestamp * 1e9) if timestamp else time.time_ns()


def skipped_error(bus: can.BusABC, t_ns: int, class_bits: int, data: bytes) -> None:
    """Count an error frame a receive path skipped, on the bus object (`error_frames`: the udp
    backend has it; any other python-can bus gets it at its first), and keep it, received at
    `t_ns` with its class bits and data, where the bus has an `error_log` (the recorder's
    buses: it logs them)."""
    bus.error_frames = getattr(bus, "error_frames", 0) + 1
    log = getattr(bus, "error_log", None)
    if log is not None:
        log.append((t_ns, class_bits, bytes(data)))


def recv_converted(bus: can.BusABC, timeout: float | None) -> Frame | None:
    """`recv_frame` through python-can's `recv`: its Message converted, error frames skipped."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        msg = bus.recv(timeout=timeout)
        if msg is None:
            return None
        if not msg.is_error_frame:
            return from_message(msg)
        skipped_error(bus, stamp_ns(msg.timestamp), msg.arbitration_id & ~CAN_ERR_FLAG, msg.data)
        if deadline is not None:
            timeout = max(0.0, deadline - time.monotonic())


def udp_group(bus: str) -> str:
    """The udp backend's default group of a bus: sim .9, control .10, drive .11, drive<N> .11 + N,
    control<N> .100 + N."""
    kind = bus_kind(bus)
    n = int(bus[len(kind):] or 0)
    return f"239.74.163.{ {'sim': 9, 'control': 100 + n if n else 10, 'drive': 11 + n}[kind]}"


def kernel_has_af_can() -> bool:
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except OSError:
        return False


@dataclass(frozen=True)
class ResolvedBus:
    name: str  # "control", "drive" or "drive<N>"
    backend: str  # socketcan | udp | <python-can interface>
    channel: str
    fd: bool
    bitrate: int
    data_bitrate: int | None
    port: int = 0
    notice: str = ""

    def describe(self) -> str:
        where = f"{self.channel}:{self.port}" if self.backend == "udp" else self.channel
        rate = f"{self.bitrate // 1000} kbit/s" + (f" / FD {self.data_bitrate // 1_000_000} Mbit/s"
                                                    if self.fd and self.data_bitrate else "")
        return f"{self.name}={self.backend}:{where} ({rate})"


def parse_udp_channel(name: str, chan: str, default_port: int) -> tuple[str, int]:
    """`udp` specs: `udp`, `udp:GROUP`, `udp:GROUP:PORT` or `udp::PORT` (the default group)."""
    group, sep, port = chan.partition(":")
    if not sep:
        return group, default_port
    try:
        value = int(port)
    except ValueError:
        value = 0
    if not 1024 <= value <= 65535:
        raise BusError(f"--bus {name}=udp:{chan}: expected udp:GROUP:PORT with a port in 1024..65535")
    return group, value


def resolve(name: str, cfg: BusConfig, spec: str | None = None) -> ResolvedBus:
    spec = spec or cfg.spec
    fd = cfg.data_bitrate is not None
    iface, _, chan = spec.partition(":")
    notice = ""
    if iface == "auto":
        if kernel_has_af_can():
            iface, notice = "socketcan", f"{name} bus: auto chose socketcan (the kernel has AF_CAN)"
        else:
            iface, notice = "udp", f"{name} bus: auto chose udp on loopback (this kernel has no AF_CAN)"
    if iface == "udp":
        group, port = parse_udp_channel(name, chan, cfg.udp_port)
        return ResolvedBus(name, "udp", group or udp_group(name), fd, cfg.bitrate, cfg.data_bitrate, port,
                           notice)
    return ResolvedBus(name, iface, chan or cfg.channel, fd, cfg.bitrate, cfg.data_bitrate, 0, notice)


def vcan_commands(channel: str, fd: bool) -> list[str]:
    # The MTU is always set: vcan's default is CAN FD (72) on current kernels, and a classic
    # bus must refuse FD frames as real classic hardware does.
    return ["modprobe vcan", f"ip link add dev {channel} type vcan",
            f"ip link set {channel} mtu {CAN_FD_MTU if fd else CAN_MTU}", f"ip link set up {channel}"]


def _tool(name: str) -> str | None:
    """`ip`/`modprobe` live in /usr/sbin, which a normal user's PATH often lacks."""
    return shutil.which(name) or next((p for d in ("/usr/sbin", "/sbin", "/usr/bin", "/bin")
                                       if os.access(p := f"{d}/{name}", os.X_OK)), None)


def _may_admin_net() -> bool:
    """CAP_NET_ADMIN in the effective set (root in a container may lack it; a user may have it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> 12 & 1)
    except (OSError, ValueError, IndexError):
        pass
    return os.geteuid() == 0


def ensure_vcan(channel: str, fd: bool) -> None:
    """Create vcanN (FD-capable MTU for the FD bus) when it is missing and we may; bring it up."""
    dev = Path("/sys/class/net") / channel
    if dev.exists():
        mtu = int((dev / "mtu").read_text())
        if fd and mtu < CAN_FD_MTU:
            raise BusError(f"{channel} exists with MTU {mtu}, not CAN FD; run: "
                           f"sudo ip link set {channel} down; sudo ip link set {channel} mtu {CAN_FD_MTU}; "
                           f"sudo ip link set up {channel}")
        if channel.startswith("vcan") and not int((dev / "flags").read_text(), 16) & 0x1:  # IFF_UP
            steps = [f"ip link set up {channel}"]
        else:
            return
    elif not channel.startswith("vcan"):
        raise BusError(f"CAN interface {channel} does not exist (check the adapter and `ip link`)")
    else:
        steps = vcan_commands(channel, fd)
    fix = "; ".join(f"sudo {c}" for c in steps)
    for cmd in steps:
        argv = cmd.split()
        exe = _tool(argv[0])
        if exe is None:
            if argv[0] == "modprobe":  # optional: `ip link add` loads vcan on its own
                continue
            raise BusError(f"cannot set up {channel}: `{argv[0]}` (iproute2) is not installed; "
                           f"install it and run: {fix}")
        r = subprocess.run([exe, *argv[1:]], capture_output=True, text=True)
        if r.returncode == 0 or argv[0] == "modprobe":
            continue
        err = r.stderr.strip().replace("\n", " ")
        if argv[:3] == ["ip", "link", "add"] and dev.exists():
            continue  # another process created it meanwhile
        if "not permitted" in err or "Permission denied" in err or not _may_admin_net():
            why = "permission denied (this process lacks CAP_NET_ADMIN; root has it)"
        elif "Unknown device type" in err:
            why = f"this kernel has no vcan driver (CONFIG_CAN_VCAN) [{err}]"
        else:
            why = err or f"`{cmd}` exited with {r.returncode}"
        raise BusError(f"cannot {'create' if argv[2] == 'add' else 'set up'} {channel}: {why}; "
                       f"run as root: {fix}")


RCVBUF = 16 * 1024 * 1024  # receive queue per socket (both backends): a lagging reader must not lose frames
SO_RCVBUFFORCE, SO_MEMINFO, SK_MEMINFO_DROPS = 33, 55, 8
_socketcan_cls: type | None = None


def socket_drops(sock: socket.socket) -> int:
    """Frames the kernel dropped for this socket because its receive queue was full."""
    try:
        info = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * 9)
        return struct.unpack_from("9I", info)[SK_MEMINFO_DROPS]
    except (OSError, struct.error):
        return 0


def _socketcan_class() -> type:
    """python-can's SocketcanBus with a large receive queue (`rcvbuf`, 16 MiB by default) and
    `rx_dropped` (the kernel's drop count, read with SO_MEMINFO, as the udp backend reports
    it). python-can's own default queue (rmem_default, ~200 kB) holds only a few hundred
    frames and drops silently."""
    global _socketcan_cls
    if _socketcan_cls is None:
        from can.interfaces.socketcan import SocketcanBus

        class HilSocketcanBus(SocketcanBus):
            def __init__(self, *args, rcvbuf: int = RCVBUF, **kwargs):
                super().__init__(*args, **kwargs)
                for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):  # FORCE needs CAP_NET_ADMIN
                    try:
                        self.socket.setsockopt(socket.SOL_SOCKET, opt, rcvbuf)
                        break
                    except OSError:
                        pass

            @property
            def rx_dropped(self) -> int:
                return socket_drops(self.socket)

        _socketcan_cls = HilSocketcanBus
    return _socketcan_cls


def open_bus(rb: ResolvedBus, can_filters: list[dict] | None = None, rcvbuf: int = RCVBUF,
             error_frames: bool = True) -> can.BusABC:
    """`rcvbuf` sizes the kernel receive queue on our own backends (udp, socketcan).
    `error_frames=False`: socketcan sets no error mask on the socket, so the kernel never
    wakes it for a controller's error frames (an error storm repeats at the bus's pace)."""
    try:
        if rb.backend == "udp":
            return can.Bus(interface="hil_udp", channel=rb.channel, port=rb.port, fd=rb.fd,
                           can_filters=can_filters, rcvbuf=rcvbuf)
        if rb.backend == "socketcan":
            if not kernel_has_af_can():
                raise BusError(f"{rb.name} bus: this kernel has no SocketCAN (AF_CAN); use --bus udp "
                               "or run `hil doctor`")
            ensure_vcan(rb.channel, rb.fd)
            return _socketcan_class()(channel=rb.channel, fd=rb.fd, can_filters=can_filters, rcvbuf=rcvbuf,
                                      ignore_rx_error_frames=not error_frames)
        kw = {"bitrate": rb.bitrate}
        if rb.fd and rb.data_bitrate:
            kw.update(fd=True, data_bitrate=rb.data_bitrate)
        return can.Bus(interface=rb.backend, channel=rb.channel, can_filters=can_filters, **kw)
    except BusError:
        raise
    except Exception as exc:  # python-can raises many types; one clear line
        raise BusError(f"cannot open {rb.describe()}: {exc}") from exc


SEND_ONLY_ID = 0x7FF  # the filter of a send-only handle: an ID no bench node sends


def exact_filters(ids: list[int]) -> list[dict]:
    """python-can receive filters that pass exactly these arbitration ids (above 0x7FF: 29-bit)."""
    return [{"can_id": i, "can_mask": 0x1FFFFFFF if i > 0x7FF else 0x7FF, "extended": i > 0x7FF} for i in ids]


def open_for(rb: ResolvedBus, ids: list[int] | None = None, rcvbuf: int = RCVBUF) -> can.BusABC:
    """Open one of a run's buses, with exact-ID receive filters when `ids` is given (a core's
    subscriptions): the kernel then wakes a node only for the frames it takes, and for no
    error frame. Without `ids` (the recorder: all traffic), error frames too, to count."""
    return open_bus(rb, None if ids is None else exact_filters(ids), rcvbuf, error_frames=ids is None)


def open_send_only(rb: ResolvedBus) -> can.BusABC:
    """A send-only handle: its filter passes one ID (SEND_ONLY_ID) that no bench node sends."""
    return open_for(rb, [SEND_ONLY_ID], rcvbuf=1 << 16)


# ------------------------------------------------------------------ a bus in use
LISTEN_S = 0.3  # the bench's nodes heartbeat every 10 ms and the drives every 100 ms
_claims: dict[str, socket.socket] = {}  # held until this process exits


def spec_of(rb: ResolvedBus) -> str:
    """The `--bus NAME=SPEC` that selects exactly this bus (udp: group and port)."""
    if rb.backend == "udp":
        return f"{rb.backend}:{rb.channel}:{rb.port}"
    return f"{rb.backend}:{rb.channel}"


def _another(rb: ResolvedBus) -> str:
    """A `--bus` option for a free-looking alternative, for the refusal message."""
    if rb.backend == "udp":
        return f"--bus {rb.name}=udp:{rb.channel}:{rb.port + 2 if rb.port + 2 <= 65535 else 1024}"
    head = rb.channel.rstrip("0123456789")
    if rb.backend == "socketcan" and head == "vcan" and rb.channel != head:
        return f"--bus {rb.name}=socketcan:vcan{int(rb.channel[len(head):]) + 2}"
    return f"--bus {rb.name}={rb.backend}:CHANNEL"


def busy_message(rb: ResolvedBus, why: str) -> str:
    """The one line that refuses a bus in use: which bus, why, and how to choose another."""
    return (f"{rb.name} bus {spec_of(rb)} is in use ({why}); stop that bench or choose another "
            f"{'group:port' if rb.backend == 'udp' else 'channel'}, e.g. {_another(rb)}")


def claim(rb: ResolvedBus) -> None:
    """Hold this bus for this process's life, so that a second `hil up` on the same host (and
    network namespace, the scope of loopback multicast and of vcan) is refused even when both
    start at the same instant, before either has sent a frame. The claim is an abstract unix
    socket named after the bus: the kernel frees it when the process ends, however it ends.
    Raises BusError (`busy_message`) when another process holds it."""
    key = spec_of(rb)
    if key in _claims or not sys.platform.startswith("linux"):
        return
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        sock.bind(b"\0hil-bench-bus:" + key.encode())
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise BusError(busy_message(rb, "another `hil up` on this host holds it")) from None
        return  # no abstract sockets here: the listening check still applies
    _claims[key] = sock


def release(rb: ResolvedBus) -> None:
    sock = _claims.pop(spec_of(rb), None)
    if sock is not None:
        sock.close()


def listen(buses: dict[str, can.BusABC], seconds: float = LISTEN_S,
           allow: dict[str, set[int]] | None = None) -> dict[str, Frame]:
    """Listen on open buses together for `seconds`: the first frame heard on each, but for the
    ids `allow`ed on it (a bus that is quiet is left out). A bench's own nodes are not started
    yet, so a frame is someone else's."""
    allow = allow or {}
    heard: dict[str, Frame] = {}
    deadline = time.monotonic() + seconds
    while len(heard) < len(buses):
        left = deadline - time.monotonic()
        if left <= 0:
            break
        quiet = [n for n in buses if n not in heard]
        step = min(left, 0.01) if len(quiet) > 1 else left
        for name in quiet:
            msg = recv_frame(buses[name], step)  # an error frame is no one's traffic
            if msg is not None and msg.arbitration_id not in allow.get(name, ()):
                heard[name] = msg
    return heard


def heard_message(rb: ResolvedBus, msg: Frame, seconds: float = LISTEN_S) -> str:
    return busy_message(rb, f"heard frame 0x{msg.arbitration_id:X} within {seconds:g} s before starting")
