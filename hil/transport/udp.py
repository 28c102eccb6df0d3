"""`hil_udp`: python-can's udp_multicast wire format, pinned to loopback.

Plain udp_multicast joins its group on the default interface and uses TTL 1, so frames
can reach the LAN. This backend sends with IP_MULTICAST_IF = 127.0.0.1 and TTL 0 and
joins the group on 127.0.0.1 only: nothing can leave the host. The payload is exactly
python-can's msgpack layout (`can.interfaces.udp_multicast.utils.pack_message`), so
python-can's own udp_multicast tools can read it on the same host.

Registered as the python-can interface `hil_udp` (entry point), imported lazily by
`can.Bus(interface="hil_udp", ...)`.
"""

from __future__ import annotations

import ctypes
import ipaddress
import select
import socket
import struct
import time
from typing import TYPE_CHECKING, Any

import can
from can import BusABC, CanProtocol
from can.interfaces.udp_multicast.utils import pack_message
from msgpack import packb, unpackb

from hil.protocol.frame import Frame

if TYPE_CHECKING:
    from hil.logfile.model import RawFrame

LOOPBACK = "127.0.0.1"
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
SO_RCVBUFFORCE = 33
_ANC = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
SO_ATTACH_FILTER, SO_DETACH_FILTER = 26, 27

# Offsets in the UDP datagram as the socket filter sees it (8-byte UDP header first) of
# python-can's msgpack layout: {"timestamp": float64, "arbitration_id": int, ...}.
_OFF_MAP, _OFF_TS_TYPE, _OFF_ID_TYPE, _OFF_ID = 8, 8 + 11, 8 + 35, 8 + 36


# the keys of python-can's layout (`pack_message`), as `_read` unpacks them
_KEYS = frozenset((b"timestamp", b"arbitration_id", b"is_extended_id", b"is_remote_frame", b"is_error_frame",
                   b"channel", b"dlc", b"data", b"is_fd", b"bitrate_switch", b"error_state_indicator"))


def id_filter_program(ids: list[int]) -> list[tuple[int, int, int, int]]:
    """Classic BPF that passes only datagrams whose arbitration_id is in `ids`.

    Any datagram not in the expected msgpack layout is passed up, so python-can's
    user-space filter still decides: the kernel filter only ever removes work.
    """
    LDB, LDH, LDW, JEQ, JGT, JA, RET = 0x30, 0x28, 0x20, 0x15, 0x25, 0x05, 0x06
    prog: list[list] = []  # [code, jt, jf, k] with symbolic jump targets resolved below

    def emit(code, k=0, jt=0, jf=0):
        prog.append([code, jt, jf, k])

    emit(LDB, _OFF_MAP)
    emit(JEQ, 0x8B, 0, "accept")  # a fixmap of 11 entries
    emit(LDB, _OFF_TS_TYPE)
    emit(JEQ, 0xCB, 0, "accept")  # timestamp is a float64
    emit(LDB, _OFF_ID_TYPE)
    emit(JGT, 0x7F, 0, "cmp")  # positive fixint: A already holds the id
    emit(JEQ, 0xCC, 0, 2)
    emit(LDB, _OFF_ID)
    emit(JA, "cmp")
    emit(JEQ, 0xCD, 0, 2)
    emit(LDH, _OFF_ID)
    emit(JA, "cmp")
    emit(JEQ, 0xCE, 0, "accept")
    emit(LDW, _OFF_ID)
    cmp_at = len(prog)
    for i in ids:
        emit(JEQ, i, "accept", 0)
    emit(RET, 0)
    accept_at = len(prog)
    emit(RET, 0x40000)
    labels = {"cmp": cmp_at, "accept": accept_at}
    out = []
    for pc, (code, jt, jf, k) in enumerate(prog):
        if code == JA and isinstance(k, str):
            k = labels[k] - pc - 1
        jt = labels[jt] - pc - 1 if isinstance(jt, str) else jt
        jf = labels[jf] - pc - 1 if isinstance(jf, str) else jf
        if not (0 <= jt < 256 and 0 <= jf < 256):
            raise ValueError("too many filter ids for one BPF program")
        out.append((code, jt, jf, k))
    return out


class LoopbackUdpBus(BusABC):
    def __init__(self, channel: str = "239.74.163.2", port: int = 43113, fd: bool = True,
                 receive_own_messages: bool = False, rcvbuf: int = 16 * 1024 * 1024, **kwargs: Any):
        try:
            group = ipaddress.IPv4Address(channel)
        except ValueError:
            raise can.CanInitializationError(f"hil_udp channel must be an IPv4 multicast group, got {channel!r}")
        if not group.is_multicast:
            raise can.CanInitializationError(f"hil_udp channel {channel} is not a multicast group (224.0.0.0/4)")
        self._addr = (str(group), int(port))
        self._own = receive_own_messages
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.rx_dropped = 0  # kernel drop count (SO_RXQ_OVFL), cumulative
        self.error_frames = 0  # error frames skipped by recv_frame and recv_frames: counted, never delivered
        try:
            rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            rx.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            try:
                rx.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, rcvbuf)
            except OSError:
                rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            rx.bind(self._addr)
            rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                          socket.inet_aton(self._addr[0]) + socket.inet_aton(LOOPBACK))
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            tx.bind((LOOPBACK, 0))
        except OSError as exc:
            raise can.CanInitializationError(f"hil_udp {channel}:{port}: {exc}") from exc
        self._rx, self._tx = rx, tx
        self._tx_port = tx.getsockname()[1]
        super().__init__(channel, **kwargs)
        self.channel_info = f"hil_udp {channel}:{port} (loopback, TTL 0)"

    def _apply_filters(self, filters) -> None:
        """Exact-ID filters also go into the kernel as a socket filter, as socketcan's do,
        so a node is not woken for frames it would discard; and user space tests a frame
        against them as one set lookup (`_exact`), not python-can's walk of the filter list,
        whose cost grows with it (an emulated drive answers some 30 ids an axis)."""
        self._bpf = None
        self._exact: frozenset[tuple[int, bool]] | None = None
        try:
            self._rx.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
        except OSError:
            pass
        if not filters:
            return
        ids = []
        for f in filters:
            full = 0x1FFFFFFF if f.get("extended") else 0x7FF
            if f["can_mask"] & full != full:
                return  # a masked range: leave it to the user-space filter
            ids.append(f["can_id"] & full)
        # (id, extended); a filter that does not say "extended" passes both kinds, as python-can's
        self._exact = frozenset((i, ext) for i, f in zip(ids, filters)
                                for ext in ((bool(f["extended"]),) if "extended" in f else (False, True)))
        try:
            insns = id_filter_program(sorted(set(ids)))
        except ValueError:
            return
        buf = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in insns))
        self._bpf = buf  # the kernel copies it, but keep it alive while attaching
        self._rx.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER,
                            struct.pack("HL", len(insns), ctypes.addressof(buf)))

    def fileno(self) -> int:
        return self._rx.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send(msg.is_fd, pack_message(msg))

    def send_frame(self, frame: Frame) -> None:
        """`send` of a bench Frame (`hil.transport.bus.send_frame`): the datagram `pack_message`
        makes of the same frame as a can.Message, byte for byte, without making the Message."""
        self._send(frame.is_fd, packb({
            "timestamp": frame.timestamp, "arbitration_id": frame.arbitration_id,
            "is_extended_id": frame.is_extended_id, "is_remote_frame": frame.is_remote_frame,
            "is_error_frame": False, "channel": None, "dlc": frame.dlc, "data": frame.data, "is_fd": frame.is_fd,
            "bitrate_switch": frame.bitrate_switch, "error_state_indicator": False}, use_bin_type=True))

    def _send(self, fd: bool, datagram: bytes) -> None:
        if fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send a CAN FD frame on a classic hil_udp bus")
        try:
            self._tx.sendto(datagram, self._addr)
        except OSError as exc:
            raise can.CanOperationError(f"hil_udp send: {exc}", exc.errno) from exc

    def _read(self, block: bool) -> dict | None:
        """One datagram, unpacked with its keys as bytes (`raw`: no key decoded), and the kernel's
        receive time in ns under b"t_ns"; None when nothing is queued (non-blocking), it was our
        own frame, looped back by the kernel, or it is not a frame in python-can's layout."""
        if block:
            data, anc, _flags, src = self._rx.recvmsg(512, _ANC)
        else:
            data, anc, _flags, src = self._rx.recvmsg(512, _ANC, socket.MSG_DONTWAIT)  # BlockingIOError
        if src[1] == self._tx_port and src[0] == LOOPBACK and not self._own:
            return None
        try:
            d = unpackb(data, raw=True)
        except (ValueError, TypeError):  # msgpack's errors: not a frame at all
            return None
        if type(d) is not dict or not _KEYS <= d.keys():  # nor is a datagram of another layout
            return None
        d[b"t_ns"] = None
        for level, typ, val in anc:
            if level == socket.SOL_SOCKET and typ == SO_TIMESTAMPNS:
                sec, nsec = struct.unpack("qq", val)
                d[b"t_ns"] = sec * 1_000_000_000 + nsec
            elif level == socket.SOL_SOCKET and typ == SO_RXQ_OVFL:
                self.rx_dropped = struct.unpack("I", val)[0]
        if d[b"is_fd"] and self._can_protocol is not CanProtocol.CAN_FD:
            return None
        return d

    def _next(self, timeout: float | None, skip_errors: bool = False) -> dict | None:
        """The next datagram that passes the exact-ID filter (and, with `skip_errors`, is not an
        error frame): `_read`'s dict, its receive time in s under b"timestamp"; None by `timeout`.
        What it passes over (our own frames, others' ids, what is not a frame) is as if not
        received: the wait goes on to its deadline."""
        deadline = time.monotonic() + timeout if timeout else None  # a poll (0.0) needs none
        while True:
            # a frame already queued is taken without a select(): one syscall, not two
            try:
                d = self._read(block=False)
            except BlockingIOError:
                if timeout == 0.0:
                    return None  # a poll: no select() to learn what recvmsg just said
                if deadline is not None:
                    left = deadline - time.monotonic()
                    if left <= 0 or not select.select([self._rx], [], [], left)[0]:
                        return None
                d = self._read(block=True)
            if d is None:
                continue
            exact = self._exact
            if exact is not None and (d[b"arbitration_id"], d[b"is_extended_id"]) not in exact:
                continue
            if skip_errors and d[b"is_error_frame"]:  # see `hil.transport.bus.recv_frame`
                self._skipped_error(d)
                continue
            t_ns = d[b"t_ns"]
            if t_ns is not None:
                d[b"timestamp"] = t_ns * 1e-9
            return d

    @staticmethod
    def _t_ns(d: dict) -> int:
        """A datagram's receive time (ns): the kernel's, else the sender's python-can timestamp."""
        return d[b"t_ns"] if d[b"t_ns"] is not None else int(d[b"timestamp"] * 1e9)

    def _skipped_error(self, d: dict) -> None:
        from hil.transport.bus import skipped_error

        skipped_error(self, self._t_ns(d), d[b"arbitration_id"], d[b"data"])

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        d = self._next(timeout)
        if d is None:
            return None, False
        channel = d[b"channel"]
        return can.Message(
            timestamp=d[b"timestamp"], arbitration_id=d[b"arbitration_id"], is_extended_id=d[b"is_extended_id"],
            is_remote_frame=d[b"is_remote_frame"], is_error_frame=d[b"is_error_frame"],
            channel=channel.decode() if isinstance(channel, bytes) else channel, dlc=d[b"dlc"], data=d[b"data"],
            is_fd=d[b"is_fd"], bitrate_switch=d[b"bitrate_switch"], error_state_indicator=d[b"error_state_indicator"],
            check=False), self._exact is not None

    def recv_frame(self, timeout: float | None) -> Frame | None:
        """`recv`, as the bench's Frame (`hil.transport.bus.recv_frame`), built from the datagram
        with no can.Message in between. Masked (not exact-ID) filters: through `recv`."""
        if self._exact is None and self._filters:
            from hil.transport.bus import recv_converted

            return recv_converted(self, timeout)
        d = self._next(timeout, skip_errors=True)
        return None if d is None else Frame(d[b"arbitration_id"], d[b"data"], d[b"is_extended_id"], d[b"is_fd"],
                                            d[b"bitrate_switch"], d[b"is_remote_frame"], d[b"dlc"], d[b"timestamp"])

    def recv_frames(self, limit: int) -> list[RawFrame]:
        """Up to `limit` queued frames, without blocking, as (receive time ns, arbitration_id,
        is_extended_id, is_fd, bitrate_switch, data), with no can.Message built per frame: the
        recorder's bulk path (measured 4.1 against 6.6 us a frame through `recv`). Only the
        kernel's id filter applies here, not python-can's user-space one. Error frames are
        skipped and counted (`error_frames`), as by `recv_frame`."""
        out = []
        while len(out) < limit:
            try:
                d = self._read(block=False)
            except BlockingIOError:
                break
            if d is not None and d[b"is_error_frame"]:
                self._skipped_error(d)
            elif d is not None:
                out.append((self._t_ns(d), d[b"arbitration_id"], d[b"is_extended_id"], d[b"is_fd"],
                            d[b"bitrate_switch"], d[b"data"]))
        return out

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._rx.close()
            self._tx.close()
        super().shutdown()
