"""The loopback-pinned udp backend: wire format, pinning, kernel-side ID filters."""


import can
import pytest

from tests.conftest import netns_prefix

pytestmark = pytest.mark.skipif(not netns_prefix(), reason="needs unshare -n to stay off shared ports")


def _run_in_netns(code: str) -> str:
    import subprocess
    import sys

    r = subprocess.run([*netns_prefix(), sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_pinned_to_loopback_with_ttl_0():
    out = _run_in_netns("""
import can, socket
b = can.Bus(interface="hil_udp", channel="239.74.163.50", port=45001)
ttl = b._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL)
ifaddr = socket.inet_ntoa(b._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4))
print(ttl, ifaddr, b._tx.getsockname()[0])
b.shutdown()
""")
    assert out.split() == ["0", "127.0.0.1", "127.0.0.1"]


def test_frames_cross_in_python_can_wire_format_and_own_frames_are_not_echoed():
    out = _run_in_netns("""
import can, socket
from can.interfaces.udp_multicast.utils import unpack_message
a = can.Bus(interface="hil_udp", channel="239.74.163.51", port=45002)
b = can.Bus(interface="hil_udp", channel="239.74.163.51", port=45002)
spy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
spy.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
spy.bind(("239.74.163.51", 45002))
spy.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton("239.74.163.51") + socket.inet_aton("127.0.0.1"))
a.send(can.Message(arbitration_id=0x123, data=bytes(range(20)), is_fd=True, bitrate_switch=True))
m = b.recv(1.0)
raw = unpack_message(spy.recv(1024))  # python-can's own decoder reads our datagram
print(hex(m.arbitration_id), m.is_fd, len(m.data), hex(raw.arbitration_id), a.recv(0.2) is None)
""")
    assert out.split() == ["0x123", "True", "20", "0x123", "True"]


def test_exact_id_filters_run_in_the_kernel():
    out = _run_in_netns("""
import can, socket
tx = can.Bus(interface="hil_udp", channel="239.74.163.52", port=45003)
rx = can.Bus(interface="hil_udp", channel="239.74.163.52", port=45003,
             can_filters=[{"can_id": 0x101, "can_mask": 0x7FF, "extended": False},
                          {"can_id": 0x1FFF0001, "can_mask": 0x1FFFFFFF, "extended": True}])
for i in (0x100, 0x101, 0x05, 0x1FFF0001, 0x1FFF0002, 0xC8):
    tx.send(can.Message(arbitration_id=i, is_extended_id=i > 0x7FF, data=b"x"))
tx.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=b"end"))  # in order: the last
rx._rx.settimeout(30)  # a bound: the sentinel ends the wait
got = []
while True:
    d = __import__("msgpack").unpackb(rx._rx.recv(1024))  # below python-can's user-space filter
    if d["data"] == b"end":
        break
    got.append(hex(d["arbitration_id"]))
print(" ".join(got))
""")
    assert out.split() == ["0x101", "0x1fff0001"]


def test_exact_id_filters_in_user_space_are_one_lookup_and_match_python_cans():
    """Past the kernel (or without its filter), python-can's filter semantics: an exact id
    passes, an id of the other kind (standard/extended) only where the filter leaves it open."""
    out = _run_in_netns("""
import can
filters = [{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x120, "can_mask": 0x7FF}]
tx = can.Bus(interface="hil_udp", channel="239.74.163.53", port=45004)
rx = can.Bus(interface="hil_udp", channel="239.74.163.53", port=45004, can_filters=filters)
rx._rx.setsockopt(__import__("socket").SOL_SOCKET, 27, 0)  # SO_DETACH_FILTER: user space decides alone
ref = can.Bus(interface="virtual", channel="ref", can_filters=filters)  # python-can's own filter
sent = [(0x100, False), (0x101, False), (0x101, True), (0x120, False), (0x120, True), (0x7FF, False)]
for i, ext in sent:
    tx.send(can.Message(arbitration_id=i, is_extended_id=ext, data=b"x"))
got = []
while (m := rx.recv(0.2)) is not None:
    got.append((m.arbitration_id, m.is_extended_id))
want = [f for f in sent if ref._matches_filters(can.Message(arbitration_id=f[0], is_extended_id=f[1]))]
print(got == want, len(got), rx._exact is not None)
""")
    assert out.split() == ["True", "3", "True"]


def test_rejects_non_multicast_channel():
    with pytest.raises(can.CanInitializationError):
        can.Bus(interface="hil_udp", channel="10.0.0.1", port=45004)


def test_bulk_receive_gives_what_recv_gives():
    """recv_frames (the recorder's path) and recv see the same frames, fields and kernel
    receive times; a bus's own frames are skipped by both."""
    out = _run_in_netns("""
import can, json, select, time
from hil.recorder.node import queued_frames
a, b, c = (can.Bus(interface="hil_udp", channel="239.74.163.54", port=45005) for _ in range(3))
# the kernel turns on receive timestamps for the stack (not per socket) asynchronously, once a
# socket asks: a datagram before that is stamped per socket as each reads it. Warm it up first.
a.send(can.Message(arbitration_id=0x7ED, data=b"warm", is_extended_id=False))
time.sleep(0.2)
while b.recv(timeout=0.2) is not None:
    pass
c.recv_frames(100)
msgs = [can.Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=bytes(range(64)), is_extended_id=True, is_fd=True,
                    bitrate_switch=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False, is_fd=True, bitrate_switch=False)]
for m in msgs:
    a.send(m)
c.send(can.Message(arbitration_id=0x55, data=b"x"))  # c's own: b gets it, c does not
a.send(can.Message(arbitration_id=0x7EE, data=b"end"))  # in order: the last; ends the waits below
slow = []
while (m := b.recv(timeout=30)) is not None and m.arbitration_id != 0x7EE:
    slow.append((m.timestamp * 1e9, m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch,
                 bytes(m.data).hex()))
bulk, t_end = [], time.monotonic() + 30  # a bound
while not any(f[1] == 0x7EE for f in bulk) and time.monotonic() < t_end:
    select.select([c.fileno()], [], [], 1.0)
    bulk += [(t, i, e, f, s, d.hex()) for t, i, e, f, s, d in queued_frames(c, 100)]
bulk = [f for f in bulk if f[1] != 0x7EE]
print(json.dumps({"slow": slow, "bulk": bulk, "left": len(c.recv_frames(100))}))
for x in (a, b, c):
    x.shutdown()
""")
    import json

    got = json.loads(out)
    slow, bulk = got["slow"], got["bulk"]
    assert [f[1] for f in slow] == [0x123, 0x1ABCDE, 0x7FF, 0x55]
    assert [f[1:] for f in bulk] == [f[1:] for f in slow[:3]]  # c skipped its own 0x55
    assert bulk[1][1:] == [0x1ABCDE, True, True, True, bytes(range(64)).hex()]
    # one kernel timestamp per datagram (taken before it is cloned to each socket)
    assert all(abs(x[0] - y[0]) < 1e3 for x, y in zip(bulk, slow))
    assert got["left"] == 0


def test_udp_spec_takes_group_and_port():
    from hil.config import BusConfig
    from hil.errors import BusError
    from hil.transport.bus import resolve, spec_of, udp_group

    cfg = BusConfig(channel="vcan0", udp_port=43120, data_bitrate=5_000_000)
    rb = resolve("control", cfg, "udp:239.74.163.60:45010")
    assert (rb.channel, rb.port, spec_of(rb)) == ("239.74.163.60", 45010, "udp:239.74.163.60:45010")
    assert (resolve("control", cfg, "udp:239.74.163.60").port, resolve("control", cfg, "udp").port) == (43120, 43120)
    assert resolve("control", cfg, "udp::45011").channel == udp_group("control")
    assert resolve("control", cfg, spec_of(rb)) == rb  # what `hil up` hands its nodes selects the same bus
    for bad in ("udp:239.74.163.60:80", "udp:239.74.163.60:x"):
        with pytest.raises(BusError, match="udp:GROUP:PORT"):
            resolve("control", cfg, bad)


def test_a_bus_in_use_is_heard_and_a_claimed_bus_refused():
    """`listen` hears another talker (but not an allowed id); `claim` refuses a second claimer of
    the same group:port, in another process, and frees the bus when its holder exits."""
    out = _run_in_netns("""
import can, subprocess, sys
from hil.config import BusConfig
from hil.errors import BusError
from hil.transport import bus as hb
rb = hb.resolve("control", BusConfig(channel="vcan0", udp_port=45020, data_bitrate=5_000_000), "udp:239.74.163.61")
b = hb.open_bus(rb)
print(hb.listen({"control": b}, 0.2) == {})
talker = hb.open_bus(rb)
talker.send(can.Message(arbitration_id=0x700, data=bytes(12), is_fd=True))
talker.send(can.Message(arbitration_id=0x720, data=bytes(12), is_fd=True))
heard = hb.listen({"control": b}, 0.2)
print(hex(heard["control"].arbitration_id))
talker.send(can.Message(arbitration_id=0x720, data=bytes(12), is_fd=True))
print(hb.listen({"control": b}, 0.2, allow={"control": {0x720}}) == {})
print(hb.heard_message(rb, heard["control"]))
hb.claim(rb)
hb.claim(rb)  # again in the same process: it is ours
code = ("from hil.config import BusConfig; from hil.transport import bus as hb; "
        "rb = hb.resolve('control', BusConfig(channel='vcan0', udp_port=45020, data_bitrate=5_000_000), "
        "'udp:239.74.163.61'); hb.claim(rb)")
r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
print(r.returncode != 0, r.stderr.strip().splitlines()[-1])
hb.release(rb)
print(subprocess.run([sys.executable, "-c", code]).returncode)
""").splitlines()
    assert out[:3] == ["True", "0x700", "True"]
    assert out[3] == ("control bus udp:239.74.163.61:45020 is in use (heard frame 0x700 within 0.3 s before "
                      "starting); stop that bench or choose another group:port, e.g. "
                      "--bus control=udp:239.74.163.61:45022")
    assert out[4].startswith("True ") and "control bus udp:239.74.163.61:45020 is in use (another `hil up` on this " \
        "host holds it)" in out[4]
    assert out[5] == "0"


def test_a_received_frame_is_what_python_can_receives():
    """`recv_frame` (the bench's receive path: a Frame built from the datagram, no can.Message)
    gives every field python-can's `recv` gives for the same datagram, the kernel's receive time
    included; through exact-ID filters, masked ones (python-can's user-space test) and none. A
    wait that hears only filtered-out frames still ends at its timeout, with None."""
    out = _run_in_netns("""
import can, json, time
from hil.protocol.frame import Frame
from hil.transport.bus import exact_filters, recv_frame
kw = dict(interface="hil_udp", channel="239.74.163.56", port=45007)
tx, ref = can.Bus(**kw), can.Bus(**kw)
exact = can.Bus(**kw, can_filters=exact_filters([0x123, 0x1ABCDE, 0x7EE]))
masked = can.Bus(**kw, can_filters=[{"can_id": 0x100, "can_mask": 0x700}, {"can_id": 0x7EE, "can_mask": 0x7FF}])
plain = can.Bus(**kw)
tx.send(can.Message(arbitration_id=0x7ED, data=b"warm", is_extended_id=False))  # kernel stamps on (see above)
time.sleep(0.2)
for b in (ref, exact, masked, plain):
    while recv_frame(b, 0.2) is not None:
        pass
sent = [can.Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=bytes(range(64)), is_extended_id=True, is_fd=True, bitrate_switch=True),
        can.Message(arbitration_id=0x222, is_extended_id=False, is_remote_frame=True, dlc=8),
        can.Message(arbitration_id=0x7EE, data=b"end", is_extended_id=False)]
for m in sent:
    tx.send(m)
def fields(f):
    return [f.arbitration_id, bytes(f.data).hex(), f.is_extended_id, f.is_fd, f.bitrate_switch, f.is_remote_frame,
            f.dlc, round(f.timestamp * 1e9)]
out = {"ref": [], "exact": [], "masked": [], "plain": [], "types": set()}
for name, b in (("ref", ref), ("exact", exact), ("masked", masked), ("plain", plain)):
    while True:
        f = b.recv(30) if name == "ref" else recv_frame(b, 30)
        if name != "ref":
            out["types"].add(type(f).__name__)
        out[name].append(fields(f))
        if f.arbitration_id == 0x7EE:
            break
tx.send(can.Message(arbitration_id=0x555, data=b"x", is_extended_id=False))  # exact does not take it
t = time.monotonic()
none = recv_frame(exact, 0.3)
out["timeout"] = [none is None, time.monotonic() - t]
out["types"] = sorted(out["types"])
print(json.dumps(out))
""")
    import json

    got = json.loads(out)
    ref = got["ref"]
    assert [f[0] for f in ref] == [0x123, 0x1ABCDE, 0x222, 0x7EE]
    assert got["plain"] == ref
    assert got["exact"] == [f for f in ref if f[0] in (0x123, 0x1ABCDE, 0x7EE)]
    assert got["masked"] == [f for f in ref if f[0] in (0x123, 0x7EE)]  # 0x1ABCDE & 0x700 != 0x100
    assert ref[2][5:7] == [True, 8]  # the RTR request and its asked length
    assert got["types"] == ["Frame"]
    assert got["timeout"][0] and 0.29 <= got["timeout"][1] < 10, got["timeout"]


def test_a_frame_sent_is_the_datagram_python_can_makes_of_it():
    """`send_frame` puts on the wire exactly what python-can's `pack_message` makes of the same
    frame as a can.Message (the bench's frames as the codecs build them: FD, extended, an RTR
    request), so python-can's udp_multicast tools read the bench's traffic."""
    out = _run_in_netns("""
import can, socket
from can.interfaces.udp_multicast.utils import pack_message
from hil.protocol.frame import Frame
from hil.transport.bus import send_frame, to_message
tx = can.Bus(interface="hil_udp", channel="239.74.163.57", port=45008)
spy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
spy.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
spy.bind(("239.74.163.57", 45008))
spy.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton("239.74.163.57") + socket.inet_aton("127.0.0.1"))
spy.settimeout(30)
frames = [Frame(0x120, bytearray(range(20)), False, True, True), Frame(0x1ABCDE, bytearray(b"xy"), True),
          Frame(0x0A9, b"", is_remote_frame=True, dlc=8), Frame(0x7FF, bytearray(8), timestamp=12.5)]
same = []
for f in frames:
    send_frame(tx, f)
    same.append(spy.recv(1024) == pack_message(to_message(f)))
print(same)
""")
    assert out.split() == ["[True,", "True,", "True,", "True]"]


def test_a_datagram_that_is_not_a_frame_is_not_received():
    """Anything else on the group (not msgpack, or not python-can's layout) is skipped, never
    handed on as a frame and never a crash; the frames around it still come."""
    out = _run_in_netns("""
import can, msgpack, socket
from hil.transport.bus import recv_frame
kw = dict(interface="hil_udp", channel="239.74.163.58", port=45009)
tx, rx = can.Bus(**kw), can.Bus(**kw)
junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
tx.send(can.Message(arbitration_id=0x101, data=b"a", is_extended_id=False))
for d in (b"\\xc1garbage", msgpack.packb([1, 2]), msgpack.packb({"arbitration_id": 5}), b""):
    junk.sendto(d, ("239.74.163.58", 45009))
tx.send(can.Message(arbitration_id=0x102, data=b"b", is_extended_id=False))
got = [hex(f.arbitration_id) for f in iter(lambda: recv_frame(rx, 2.0), None)]
print(" ".join(got))
""")
    assert out.split() == ["0x101", "0x102"]


def test_an_error_frame_on_the_group_is_not_a_frame_for_the_bench():
    """python-can's udp_multicast carries error frames too (`is_error_frame`); `recv_frame`
    skips them, with exact-ID filters or none, and a poll still gets the frame behind one; the
    recorder's bulk read skips them too; each receiver counts what it skipped."""
    out = _run_in_netns("""
import can
from hil.transport.bus import exact_filters, recv_frame
kw = dict(interface="hil_udp", channel="239.74.163.59", port=45010)
tx, plain, exact = can.Bus(**kw), can.Bus(**kw), can.Bus(**kw, can_filters=exact_filters([0x021]))
bulk = can.Bus(**kw)
tx.send(can.Message(arbitration_id=0x021, is_error_frame=True, data=bytes(8), is_extended_id=False))
tx.send(can.Message(arbitration_id=0x021, data=b"ok", is_extended_id=False))
out = []
for b in (plain, exact):
    first = recv_frame(b, 5.0)
    out.append(bytes(first.data).decode())
    out.append(str(recv_frame(b, 0.1)))
tx.send(can.Message(arbitration_id=0x021, is_error_frame=True, data=bytes(8), is_extended_id=False))
tx.send(can.Message(arbitration_id=0x021, data=b"ok", is_extended_id=False))
recv_frame(plain, 30.0)  # in order to every socket of the group: once plain has both, so has exact
out.append(bytes(recv_frame(exact, 0.0).data).decode())  # a poll, past the error frame
out += [bytes(f[5]).decode() for f in bulk.recv_frames(10)]
out += [str(b.error_frames) for b in (plain, exact, bulk)]
print(" ".join(out))
""")
    assert out.split() == ["ok", "None", "ok", "None", "ok", "ok", "ok", "2", "2", "2"]
