"""Pure codecs for the two buses: bytes in, dicts out. Nothing here touches a bus.

Every layout comes from the DBC templates in `dbc/` through cantools. The templates
define each per-joint (control) or per-axis (drive) message once; `resolve_*_db`
clones them for the configured joints / node ids, and the resolved databases are
what the bench encodes with, decodes with and attaches to every log.

Control frames end in an 8-bit rolling counter and a CRC-8 (SAE J1850, as AUTOSAR
E2E profile 2) over the run's data ID (when the run has one; CRC'd, not transmitted), the
frame ID and the bytes before the CRC.
"""

from __future__ import annotations

import copy
import functools
import math
import secrets
import struct
from dataclasses import dataclass, field, replace
from enum import IntEnum
from pathlib import Path

import cantools
import crcmod
from cantools.database.can import Database, Message

from dbc import CONTROL_DBC, DRIVE_DBC, SIM_DBC
from hil.errors import CrcError, DecodeError, EncodeError, ParseError
from hil.protocol.frame import Frame

# Offsets of the resolved copies. Joint j's per-joint frames sit at template ID + j.
MAX_JOINTS = 16
NODE_CONTROLLER = 0
NODE_EMULATOR = 0x20
NODE_RECORDER = 0x21
PER_JOINT = ("TorqueRef", "AccRef", "JointState")
GROUPED = {"MonitorJoint": 7, "SimTruth": 5}  # joints per frame: slot i of group g is joint g * size + i


CAN_CLASSIC_MAX = 8


def servo_node(joint: int) -> int:
    return 1 + joint


# --------------------------------------------------------------------------- CRC
# CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor-out 0xFF; check value 0x4B), through crcmod's
# C extension: a pure-Python table loop costs ~6 us on a 64-byte FD frame.
crc8_j1850 = crcmod.mkCrcFun(0x11D, initCrc=0x00, rev=False, xorOut=0xFF)

# The per-frame path calls crcmod's table function itself, on the raw register (before the
# final xor), so that a layout's fixed prefix ([data ID +] frame ID) is CRC'd once, when the
# codec is built (`_Layout.crc_init`), and a frame feeds only its payload, with no
# concatenation and no Python wrapper: crc8_j1850(prefix + p) == 0xFF ^ _crc8_raw(p, init, T)
# with init = _crc8_raw(prefix, 0xFF, T). The table is derived from crc8_j1850 itself.
_CRC_T = bytes(0xFF ^ crc8_j1850(bytes([b]), 0xFF) for b in range(256))
try:
    from crcmod._crcfunext import _crc8 as _crc8_raw
except ImportError:  # crcmod without its C extension: its pure-Python loop, same contract
    from crcmod._crcfunpy import _crc8 as _crc8_raw
if not (0xFF ^ _crc8_raw(b"123456789", 0xFF, _CRC_T) == crc8_j1850(b"123456789") == 0x4B):
    raise ImportError("CRC-8 SAE J1850: the raw table function disagrees with crc8_j1850")


# A per-run E2E data ID (16 bits, as AUTOSAR E2E profiles 1 and 11 have) is CRC'd ahead of the
# frame ID but never transmitted: a frame of another run (another bench on the same bus) then
# fails the check and counts as corrupt, never applied. No data ID: the CRC is the pre-data-ID one.
DATA_ID_BITS = 16


def data_id_bytes(data_id: int | None) -> bytes:
    """The data ID as the E2E CRC covers it (little-endian, like the frame ID); b"" for none."""
    if data_id is None:
        return b""
    if not 0 <= data_id < 1 << DATA_ID_BITS:
        raise ValueError(f"data ID must be in 0..0x{(1 << DATA_ID_BITS) - 1:X}, got {data_id!r}")
    return data_id.to_bytes(DATA_ID_BITS // 8, "little")


def new_data_id() -> int:
    """A fresh data ID for one run (`hil up`): random, so two benches started at the same
    instant differ (but for a 1 in 65536 chance, which the bus claim of `hil up` covers)."""
    return secrets.randbits(DATA_ID_BITS)


def parse_data_id(text: str) -> int:
    """`--data-id` text (decimal or 0x hex) as a data ID; ValueError names the range."""
    try:
        value = int(text, 0)
    except ValueError:
        value = -1
    if not 0 <= value < 1 << DATA_ID_BITS:
        raise ValueError(f"--data-id {text}: expected a {DATA_ID_BITS}-bit number, "
                         f"0..0x{(1 << DATA_ID_BITS) - 1:X}")
    return value


# ------------------------------------------------------------------ resolution
def _load(path: Path) -> Database:
    """The DBC at `path`, parsed once a process while the file is unchanged (a node resolves
    each template for several buses). The result is a template: read, never changed."""
    try:
        st = Path(path).stat()
    except OSError as exc:
        raise ParseError(f"cannot load DBC {path}: {exc.strerror}") from exc
    return _parse(str(path), st.st_mtime_ns, st.st_size)


@functools.cache
def _parse(path: str, mtime_ns: int, size: int) -> Database:
    try:
        return cantools.database.load_file(path, strict=True)
    except Exception as exc:  # cantools raises several types; one error for the user
        raise ParseError(f"cannot load DBC {path}: {exc}") from exc


def _clone(msg: Message, frame_id: int, name: str) -> Message:
    """A copy of a template message under another ID and name. Shallow: the copies share the
    template's signals, which nothing changes once loaded (a deep copy was three quarters of
    a node's DBC set-up); the database's refresh gives each its own codec."""
    new = copy.copy(msg)
    new.frame_id = frame_id
    new.name = name
    return new


def _database(template: Database, messages: list[Message]) -> Database:
    db = Database(
        messages=messages,
        nodes=template.nodes,
        buses=template.buses,
        version=template.version,
        dbc_specifics=template.dbc,
    )  # its constructor refreshes every message
    return db


def resolve_control_db(n_joints: int, template: Path = CONTROL_DBC) -> Database:
    if not 1 <= n_joints <= MAX_JOINTS:
        raise ParseError(f"the bench supports 1..{MAX_JOINTS} joints, got {n_joints}")
    tdb = _load(template)
    msgs = []
    for m in tdb.messages:
        base_id = m.frame_id
        if m.name in PER_JOINT:
            msgs += [_clone(m, base_id + j, f"{m.name}_J{j}") for j in range(n_joints)]
        elif m.name in GROUPED:
            groups = -(-n_joints // GROUPED[m.name])
            msgs += [_clone(m, base_id + g, f"{m.name}_G{g}") for g in range(groups)]
        elif m.name == "NodeStatus":
            nodes = [NODE_CONTROLLER, *(servo_node(j) for j in range(n_joints)),
                     NODE_EMULATOR, NODE_RECORDER]
            msgs += [_clone(m, base_id + n, f"NodeStatus_{n}") for n in nodes]
        else:
            msgs.append(copy.copy(m))
    return _database(tdb, msgs)


def subset_db(db: Database, keep) -> Database:
    """The messages of a resolved database for which `keep(message)` holds (one bus's share)."""
    return _database(db, [copy.copy(m) for m in db.messages if keep(m)])


def resolve_sim_db(n_joints: int) -> Database:
    """The sim channel's DBC for `n_joints`: SimTruth groups, SimTick (resolved as the control DBC is)."""
    return resolve_control_db(n_joints, SIM_DBC)


def resolve_drive_db(node_ids: list[int], template: Path = DRIVE_DBC) -> Database:
    if len(set(node_ids)) != len(node_ids) or not all(0 <= n < 64 for n in node_ids):
        raise ParseError(f"drive node ids must be unique and in 0..63, got {node_ids}")
    tdb = _load(template)
    msgs = [
        _clone(m, (n << 5) | m.frame_id, f"Axis{n}_{m.name}")
        for n in node_ids
        for m in tdb.messages
    ]
    return _database(tdb, msgs)


def dbc_text(db: Database) -> str:
    return db.as_dbc_string()


def _value_table(template: Path, message: str, signal: str) -> dict[str, int]:
    sig = _load(template).get_message_by_name(message).get_signal_by_name(signal)
    return {str(name).upper(): int(value) for value, name in sig.choices.items()}


# NodeStatus roles and states: their home is the DBC's value tables
NodeRole = IntEnum("NodeRole", _value_table(CONTROL_DBC, "NodeStatus", "Role"))
NodeState = IntEnum("NodeState", _value_table(CONTROL_DBC, "NodeStatus", "State"))


# ---------------------------------------------------------------------- codecs
_STRUCT = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I",
           (32, True): "i", (64, False): "Q", (64, True): "q"}

def _frame_src(extended: bool, fd: bool, length: int) -> str:
    """Source lines (indented one level) returning the Frame of payload `_d`, id `_fid`."""
    return f"    return _Frame(_fid, _d, {extended}, {fd}, {fd}, False, {length})\n"


_CODE: dict[str, object] = {}  # generated source -> code object: the joints' / axes' copies of a template share it


def _literal(x: str) -> bool:
    return x in ("0", "0.0")


def _run(src: str, ns: dict, filename: str) -> dict:
    code = _CODE.get(src)
    if code is None:
        code = _CODE[src] = compile(src, filename, "exec")
    exec(code, ns)
    return ns


class CompiledLayout:
    """One DBC message compiled, at load time, into Python encoders and decoders of one
    `struct` call each: what cantools' generic per-signal loop does, a few times faster.
    Signals missing from the values encode as 0 (flags, reserved).

    Byte-aligned little-endian signals of 8/16/32/64 bits become struct fields; flag bits
    that share one byte become one synthetic byte field. Integer values saturate at the
    signal's raw range (an out-of-range command never wraps around).

    `encode`, `decode` and `values` work on payloads alone. The codecs build whole frames with
    `builder_src` (values as a dict or positional, with the E2E counter and CRC, returning the
    Frame) and check and decode them with `decoder_src`; the source is generated per
    layout and compiled once per distinct source (`_run`: the joints' copies share it)."""

    def __init__(self, msg: Message):
        if any(s.byte_order != "little_endian" or s.multiplexer_ids for s in msg.signals):
            raise ValueError(f"{msg.name}: only little-endian, non-multiplexed layouts compile")
        self.name, self.length = msg.name, msg.length
        self.frame_id, self.is_extended, self.is_fd = msg.frame_id, msg.is_extended_frame, msg.is_fd
        self.names = tuple(sg.name for sg in msg.signals)  # DBC signal order, as values() returns them
        self.signals = {sg.name: sg for sg in msg.signals}
        self.crc_byte = self.signals["CRC"].start // 8 if "CRC" in self.signals else None
        items = []  # (byte offset, struct code, [signals])
        bitbytes: dict[int, list] = {}
        for sg in msg.signals:
            code = ("f" if sg.length == 32 else "d") if sg.is_float else _STRUCT.get((sg.length, sg.is_signed))
            if code and sg.start % 8 == 0:
                items.append((sg.start // 8, code, [sg]))
            elif sg.start // 8 == (sg.start + sg.length - 1) // 8 and not sg.is_signed and not sg.is_float:
                bitbytes.setdefault(sg.start // 8, []).append(sg)
            else:
                raise ValueError(f"{msg.name}.{sg.name}: a layout the compiler does not handle")
        items += [(byte, "B", sigs) for byte, sigs in bitbytes.items()]
        items.sort(key=lambda it: it[0])
        pos = 0
        consts: dict = {"_error": struct.error}
        dec = {}  # signal -> decoded value, from the field locals x<i>
        for i, (byte, code, sigs) in enumerate(items):
            if byte < pos:
                raise ValueError(f"{msg.name}: overlapping signals at byte {byte}")
            pos = byte + struct.calcsize("<" + code)
            if self._single(i, items):
                sg = sigs[0]
                consts[f"_s{i}"], consts[f"_o{i}"] = sg.scale, sg.offset
                if sg.scale == 1 and sg.offset == 0:
                    dec[sg.name] = f"x{i}"
                elif sg.offset == 0 and sg.scale > 0 and not sg.is_float:  # + 0 changes no such product
                    dec[sg.name] = f"x{i} * _s{i}"
                else:
                    dec[sg.name] = f"x{i} * _s{i} + _o{i}"
            else:  # flag bits packed into one byte
                for sg in sigs:
                    sh, mask = sg.start % 8, (1 << sg.length) - 1
                    dec[sg.name] = f"(x{i} >> {sh}) & {mask}" if sh else f"x{i} & {mask}"
        self._items, self._consts, self._dec = items, consts, dec
        self.fmt = self._fmt(items, 0, self.length)
        get = self._get
        # the common case packs unclamped; struct refuses an out-of-range value, and only
        # then does the saturating path run
        src = (f"def encode(v):\n"
               f"    try:\n        return bytearray(_pack({self._args(items, get, False)}))\n"
               f"    except (_error, TypeError):\n        return bytearray(_pack({self._args(items, get, True)}))\n"
               f"def decode(d):\n{self._unpack_src()}    return {self._dict_src()}\n"
               f"def values(d):\n{self._unpack_src()}    return ({''.join(dec[n] + ', ' for n in self.names)})\n")
        st = struct.Struct(self.fmt)
        ns = _run(src, {**consts, "_pack": st.pack, "_unpack": st.unpack_from}, f"<dbc {msg.name}>")
        # decode: {signal: value}; values: the same values as a tuple in DBC signal order
        self.encode, self.decode, self.values = ns["encode"], ns["decode"], ns["values"]

    # ------------------------------------------------------------- source pieces
    @staticmethod
    def _single(i: int, items: list) -> bool:
        _, code, sigs = items[i]
        return len(sigs) == 1 and code != "B" or (code == "B" and sigs[0].start % 8 == 0 and sigs[0].length == 8)

    @staticmethod
    def _fmt(items: list, start: int, end: int) -> str:
        fmt, pos = "<", start
        for byte, code, _ in items:
            fmt += "x" * (byte - pos) + code
            pos = byte + struct.calcsize("<" + code)
        return fmt + "x" * (end - pos)

    @staticmethod
    def _get(sg) -> str:
        return f"v.get({sg.name!r}, {'0.0' if sg.is_float else '0'})"

    def _field(self, i: int, value, clamp: bool) -> str:
        """The raw value of field i, from `value(signal)` (the source text of a signal's value).
        The unclamped form is the common case's; where it raises struct.error or TypeError, the
        clamped form runs. A part whose value is a literal (a signal not given) is computed here."""
        sigs = self._items[i][2]
        if not self._single(i, self._items):
            parts = []
            for sg in sigs:
                x, mask, sh = value(sg), (1 << sg.length) - 1, sg.start % 8
                # unclamped: an int or bool as it is (a float raises TypeError: then int() of it)
                part = f"({x} & {mask})" if not clamp and not _literal(x) else f"(int({x}) & {mask})"
                parts.append(self._fold(part + (f" << {sh}" if sh else ""), x))
            return " | ".join(parts)
        sg = sigs[0]
        x, s, o = value(sg), sg.scale, sg.offset
        if x == "_c" and not sg.is_float and not sg.is_signed and sg.length >= 8 and s == 1 and o == 0:
            return "_c"  # the E2E counter, already masked to 0..255
        if sg.is_float:
            if s == 1 and o == 0:  # struct converts what (x - 0) / 1 would
                return self._fold(x, x)
            return self._fold(f"{x} / _s{i}" if o == 0 else f"({x} - _o{i}) / _s{i}", x)
        if s == 1 and o == 0 and sg.length <= 32:  # round((x - 0) / 1) == round(x) for all it can pack
            core = f"round({x})"
        else:
            core = f"round({x} / _s{i})" if o == 0 else f"round(({x} - _o{i}) / _s{i})"
        if not clamp:
            return self._fold(core, x)
        lo = -(1 << (sg.length - 1)) if sg.is_signed else 0
        hi = (1 << (sg.length - 1)) - 1 if sg.is_signed else (1 << sg.length) - 1
        return self._fold(f"min(max({core}, {lo}), {hi})", x)

    def _fold(self, expr: str, x: str) -> str:
        """`expr` as a literal when its value `x` is one (and the result is a finite number)."""
        if not _literal(x):
            return expr
        r = eval(expr, {**self._consts, "__builtins__": {"round": round, "min": min, "max": max, "int": int}})
        return repr(r) if isinstance(r, int) or (isinstance(r, float) and math.isfinite(r)) else expr

    def _args(self, idx, value, clamp: bool) -> str:
        """The arguments of a pack over the fields `idx` (indices, or the items themselves)."""
        idx = [i if isinstance(i, int) else self._items.index(i) for i in idx]
        return ", ".join(self._field(i, value, clamp) for i in idx)

    def _unpack_src(self) -> str:
        return f"    {''.join(f'x{i}, ' for i in range(len(self._items)))}= _unpack(d)\n" if self._items else ""

    def _dict_src(self) -> str:
        return "{" + ", ".join(f"{n!r}: {e}" for n, e in self._dec.items()) + "}"

    # --------------------------------------------------------------- frame builders
    def builder_src(self, fname: str, form: str, args: tuple[str, ...] = (), e2e: bool = False,
                    params: list[str] | None = None, prelude: str = "") -> tuple[str, dict]:
        """Source of a function `fname` that builds this message's Frame, and the globals it
        needs besides `namespace()`. form "dict": fname(values, counter=0); "pos":
        fname([counter,] *values) with the values of the signals `args`, in that order. Signals
        not given encode as 0; values of other names are ignored. With e2e, the Counter is the counter's low byte and the CRC is computed over the
        bytes before it, from the state `_init` (the layout's id bytes CRC'd); without, the
        counter is ignored. Raises EncodeError as `_Codec.encode` does. `params` and `prelude`
        (lines that set a0, a1, ...) replace the positional parameters (`ControlCodec.grouped`)."""
        own = [n for n in self.names if not (e2e and n in ("Counter", "CRC"))]
        default = {n: "0.0" if self.signals[n].is_float else "0" for n in own}
        head = ["_c"] if e2e else []
        if form == "dict":
            params, value = ["v", "_c=0"], self._get
        elif form == "pos":
            params = params or head + [f"a{k}" for k in range(len(args))]
            value = lambda sg: f"a{args.index(sg.name)}" if sg.name in args else default[sg.name]
        else:
            raise ValueError(f"builder form {form!r}")
        if e2e:
            inner = value
            value = lambda sg: "_c" if sg.name == "Counter" else "0" if sg.name == "CRC" else inner(sg)
        items, L, ns = self._items, self.length, {}
        K = self.crc_byte if e2e else None
        split = K is not None and any(b == K and self._single(i, items) and s[0].name == "CRC"
                                      for i, (b, _, s) in enumerate(items))
        if split:  # pack the bytes the CRC covers, CRC them, append the CRC and what follows it
            before = [it for it in items if it[0] < K]
            after = [it for it in items if it[0] > K]
            ns["_head"] = struct.Struct(self._fmt(before, 0, K)).pack
            parts = [("_p = _head", before)]
            if after:
                ns["_tail"] = struct.Struct(self._fmt(after, K + 1, L)).pack
                parts.append(("_q = _tail", after))
            finish = "    _d = bytearray(_p)\n    _d.append(255 ^ _crc(_p, _init, _T))\n"
            if after:
                finish += "    _d += _q\n"
            elif K + 1 < L:
                ns["_zeros"] = bytes(L - K - 1)
                finish += "    _d += _zeros\n"
        else:
            ns["_all"] = struct.Struct(self.fmt).pack
            parts = [("_p = _all", items)]
            finish = "    _d = bytearray(_p)\n"
            if K is not None:
                finish += f"    _d[{K}] = 255 ^ _crc(_p[:{K}], _init, _T)\n"
        fast = "".join(f"            {lhs}({self._args(its, value, False)})\n" for lhs, its in parts)
        slow = "".join(f"            {lhs}({self._args(its, value, True)})\n" for lhs, its in parts)
        src = (f"def {fname}({', '.join(params)}):\n" + prelude
               + ("    _c = _c & 255\n" if e2e else "")
               + f"    try:\n        try:\n{fast}        except (_error, TypeError):\n{slow}"
               f"    except (TypeError, ValueError, OverflowError, _error) as _x:\n"  # inf: OverflowError
               f"        raise _EncodeError(f'{{_name}}: {{_x!r}}') from _x\n"
               + finish + _frame_src(self.is_extended, self.is_fd, L))
        return src, ns

    def decoder_src(self, exact: bool, need: int, e2e: bool) -> str:
        """Source of `decode(d)` -> (`_lay`, {signal: value}) and `check(d)` -> `_lay`: the length
        check (exactly the DBC length, or `need`..8 bytes, a short payload read zero-padded), the
        E2E CRC (from `_init`), as `_Codec.layout_for` and `crc_ok` do; DecodeError / CrcError."""
        L = self.length
        if exact:
            test = (f"    _n = len(d)\n    if _n != {L}:\n"
                    f"        raise _DecodeError(f'{{_name}}: length {{_n}}, DBC says {L}')\n")
        else:
            test = (f"    _n = len(d)\n    if not {need} <= _n <= {CAN_CLASSIC_MAX}:\n"
                    f"        raise _DecodeError(f'{{_name}}: length {{_n}}, its signals need {need}..{CAN_CLASSIC_MAX}')\n")
        if e2e:
            K = self.crc_byte
            test += (f"    if d[{K}] != 255 ^ _crc(d[:{K}], _init, _T):\n"
                     f"        raise _CrcError(_name + ': CRC mismatch')\n")
        pad = f"    if _n < {L}:\n        d = bytes(d).ljust({L}, b'\\0')\n" if not exact and need < L else ""
        return (f"def decode(d):\n{test}{pad}{self._unpack_src()}    return _lay, {self._dict_src()}\n"
                f"def check(d):\n{test}    return _lay\n")

    def namespace(self) -> dict:
        st = struct.Struct(self.fmt)
        return {**self._consts, "_unpack": st.unpack_from, "_crc": _crc8_raw, "_T": _CRC_T,
                "_Frame": Frame, "_EncodeError": EncodeError,
                "_DecodeError": DecodeError, "_CrcError": CrcError, "_name": self.name, "_fid": self.frame_id}


@dataclass(frozen=True)
class _Layout:
    msg: Message
    base: str  # template name, e.g. "JointState"
    index: int  # joint index, node index or ODrive node id
    counter_byte: int | None
    crc_byte: int | None
    fast: CompiledLayout
    id_bytes: bytes  # what the E2E CRC covers ahead of the payload: [data ID +] frame id
    need: int  # payload bytes the signals cover (little-endian): the shortest frame that carries them all
    frame: dict  # what every frame of it has (its id and flags): cantools' properties, read once
    crc_init: int = field(init=False, repr=False, compare=False)  # the CRC register after id_bytes

    def __post_init__(self):
        object.__setattr__(self, "crc_init", _crc8_raw(self.id_bytes, 0xFF, _CRC_T))


class _Codec:
    """Shared machinery: lookup by name or frame id, encode with E2E, decode with check.

    Every layout gets, compiled when the codec is built, a frame builder from a dict of values
    (`encode`) and a checking decoder (`decode`, `check`); the typed builders of the subclasses
    (`acc_ref`, `joint_state`, ...) use positional or keyword builders of their messages."""

    e2e = False
    exact_length = True  # control bus: a frame is exactly its DBC length (then the CRC is checked)
    _prefix = b""  # what the E2E CRC covers ahead of the frame id (ControlCodec: the run's data ID)

    def __init__(self, db: Database):
        self.db = db
        self._by_id: dict[int, _Layout] = {}
        self._by_name: dict[str, _Layout] = {}
        self._enc: dict[str, object] = {}  # message name -> frame(values, counter)
        self._dec: dict[int, object] = {}  # frame id -> decode(data) -> (layout, values)
        self._chk: dict[int, object] = {}  # frame id -> check(data) -> layout
        for m in db.messages:
            base, index = self._split(m)
            sig = {s.name: s for s in m.signals}
            crc = sig["CRC"].start // 8 if "CRC" in sig else None
            lay = self._adjust(_Layout(
                m, base, index,
                sig["Counter"].start // 8 if "Counter" in sig else None,
                crc,
                CompiledLayout(m),
                (self._prefix if crc is not None else b"") + m.frame_id.to_bytes(4, "little"),
                max(((sg.start + sg.length + 7) // 8 for sg in m.signals), default=0),
                {"arbitration_id": m.frame_id, "is_extended_id": m.is_extended_frame, "is_fd": m.is_fd,
                 "bitrate_switch": m.is_fd},
            ))
            self._by_id[m.frame_id] = lay
            self._by_name[m.name] = lay
            fast, e2e = lay.fast, crc is not None
            src, extra = fast.builder_src("frame", "dict", e2e=e2e)
            ns = _run(src + fast.decoder_src(self.exact_length, lay.need, e2e),
                      {**fast.namespace(), **extra, "_lay": lay, "_init": lay.crc_init}, f"<dbc {m.name}>")
            self._enc[m.name], self._dec[m.frame_id], self._chk[m.frame_id] = ns["frame"], ns["decode"], ns["check"]

    @staticmethod
    def _split(m: Message) -> tuple[str, int]:
        raise NotImplementedError

    def _adjust(self, lay: _Layout) -> _Layout:
        """A subclass's last word on a layout, before its functions are compiled."""
        return lay

    def _builders(self, base: str, form: str, args: tuple[str, ...] = ()) -> dict[int, object]:
        """index -> a frame builder (`CompiledLayout.builder_src`) for each message of `base`."""
        out = {}
        for lay in self._by_name.values():
            if lay.base == base and form == "dict":
                out[lay.index] = self._enc[lay.msg.name]  # the one `encode` uses
            elif lay.base == base:
                e2e = lay.crc_byte is not None
                src, extra = lay.fast.builder_src("build", form, args, e2e)
                ns = _run(src, {**lay.fast.namespace(), **extra, "_init": lay.crc_init}, f"<dbc {lay.msg.name}>")
                out[lay.index] = ns["build"]
        return out

    def message(self, name: str) -> Message:
        return self._by_name[name].msg

    def encode(self, name: str, signals: dict, counter: int = 0) -> Frame:
        frame = self._enc.get(name)
        if frame is None:
            raise EncodeError(f"no message {name!r} in the resolved DBC")
        return frame(signals, counter)

    def lookup(self, frame_id: int) -> _Layout | None:
        return self._by_id.get(frame_id)

    def request_of(self, frame_id: int, data: bytes, is_remote: bool = False) -> _Layout | None:
        """The message a frame requests (a drive's Get_*, see `DriveCodec`); None on this bus."""
        return None

    def kind_of(self, frame_id: int, length: int) -> str:
        """What a frame of this id and payload length is, before any E2E check: "message" (its
        DBC message, to decode), "request" (an empty frame asking a drive for that message),
        "malformed" (a known id at a length its message refuses: never decoded as it) or
        "unknown" (an id the DBC does not know). The recorder and the analysis sort by this."""
        if frame_id not in self._by_id:
            return "unknown"
        if length == 0 and self.request_of(frame_id, b"") is not None:
            return "request"
        try:
            self.layout_for(frame_id, length)
        except DecodeError:
            return "malformed"
        return "message"

    def decode(self, frame_id: int, data: bytes) -> tuple[_Layout, dict]:
        """Decode one frame. Raises DecodeError (CrcError on a failed E2E check)."""
        dec = self._dec.get(frame_id)
        if dec is None:
            raise DecodeError(f"unknown frame id 0x{frame_id:X}")
        return dec(data)

    def check(self, frame_id: int, data: bytes) -> _Layout:
        """The layout of a frame that passes the length and E2E checks; raises DecodeError."""
        chk = self._chk.get(frame_id)
        if chk is None:
            raise DecodeError(f"unknown frame id 0x{frame_id:X}")
        return chk(data)

    def layout_for(self, frame_id: int, length: int) -> _Layout:
        """The layout of a frame of this id and payload length, whose E2E check (`crc_ok`) is
        all that is left; raises DecodeError for an unknown id or a length the DBC refuses."""
        lay = self._by_id.get(frame_id)
        if lay is None:
            raise DecodeError(f"unknown frame id 0x{frame_id:X}")
        m = lay.msg
        if self.exact_length:
            if length != m.length:
                raise DecodeError(f"{m.name}: length {length}, DBC says {m.length}")
        elif not lay.need <= length <= CAN_CLASSIC_MAX:
            raise DecodeError(f"{m.name}: length {length}, its signals need {lay.need}..{CAN_CLASSIC_MAX}")
        return lay


def crc_ok(lay: _Layout, data: bytes) -> bool:
    """The frame's E2E CRC byte matches (a layout with a CRC, of a checked length)."""
    k = lay.crc_byte
    return data[k] == 0xFF ^ _crc8_raw(data[:k], lay.crc_init, _CRC_T)


class ControlCodec(_Codec):
    """Control bus (CAN FD): AccRef, JointState, monitoring, heartbeats, sim-only truth."""

    @staticmethod
    def _split(m: Message) -> tuple[str, int]:
        base, _, idx = m.name.rpartition("_")
        if idx[:1] in ("J", "G") and idx[1:].isdigit():
            return base, int(idx[1:])
        if base == "NodeStatus":
            return base, int(idx)
        return m.name, 0

    def __init__(self, db: Database, data_id: int | None = None, n_joints: int | None = None):
        # the run's data ID leads every frame's CRC input (not transmitted)
        self._prefix = data_id_bytes(data_id)
        super().__init__(db)
        # the joints its grouped frames' builders are made for now (a DB without AccRef, the sim
        # channel's, says how many)
        self.n_joints = sum(1 for lay in self._by_id.values() if lay.base == "AccRef") if n_joints is None else n_joints
        self.data_id = data_id
        self._acc = self._builders("AccRef", "pos", ("AccRef", "Hold"))
        self._tau = self._builders("TorqueRef", "pos", ("TauRef", "Hold"))
        self._js = self._builders("JointState", "dict")  # from the keywords' dict as it comes
        self._ns = self._builders("NodeStatus", "pos", ("Role", "State", "Cycle", "Misses", "Stale"))
        # grouped messages: a builder per (message, group, joints in it, signals given), made on first use
        self._gbuild: dict[tuple, object] = {}
        for base, size in GROUPED.items():  # the usual call, every joint's values of every signal, made now
            first = self._by_name.get(f"{base}_G0")
            if first is None:
                continue
            prefixes = tuple(dict.fromkeys(n.rpartition("_")[0] for n in first.fast.names if n not in ("Counter", "CRC")))
            for g in range(-(-self.n_joints // size)):
                self._group_builder(base, g, min(size, self.n_joints - g * size), prefixes)

    # builders: pure, return a Frame ready to send
    def acc_ref(self, j: int, acc_ref: float, counter: int, hold: bool = False) -> Frame:
        build = self._acc.get(j)
        if build is None:
            return self.encode(f"AccRef_J{j}", {"AccRef": acc_ref, "Hold": int(hold)}, counter)
        return build(counter, acc_ref, int(hold))

    def torque_ref(self, j: int, tau_ref: float, counter: int, hold: bool = False) -> Frame:
        build = self._tau.get(j)
        if build is None:
            return self.encode(f"TorqueRef_J{j}", {"TauRef": tau_ref, "Hold": int(hold)}, counter)
        return build(counter, tau_ref, int(hold))

    def joint_state(self, j: int, counter: int, **signals) -> Frame:
        build = self._js.get(j)
        if build is None:
            return self.encode(f"JointState_J{j}", signals, counter)
        return build(signals, counter)

    def grouped(self, base: str, counter: int, **per_joint) -> list[Frame]:
        """The frames of a grouped message: per_joint maps a signal to one value per joint."""
        size = GROUPED[base]
        n = len(next(iter(per_joint.values())))
        out = []
        for g in range(-(-n // size)):
            m = min(size, n - g * size)
            key = (base, g, m, tuple(per_joint))
            build = self._gbuild.get(key) or self._group_builder(base, g, m, key[3])
            if build is None:  # not in the resolved DBC: encode says so
                sig = {f"{name}_{i}": float(vals[g * size + i]) for name, vals in per_joint.items() for i in range(m)}
                out.append(self.encode(f"{base}_G{g}", sig, counter))
                continue
            out.append(build(counter, *per_joint.values()))
        return out

    def _group_builder(self, base: str, g: int, m: int, names: tuple[str, ...]):
        """build(counter, *value lists): group g's frame from joints g * size .. + m of each signal
        `names` (float() of each value, in that order, before anything is encoded, as a dict of
        them would be); None if the DBC has no such group."""
        lay = self._by_name.get(f"{base}_G{g}")
        if lay is None:
            return None
        lo = g * GROUPED[base]
        args = tuple(f"{name}_{i}" for name in names for i in range(m))  # a0, a1, ... in this order
        prelude = "".join(f"    a{j * m + i} = float(v{j}[{lo + i}])\n" for j in range(len(names)) for i in range(m))
        src, extra = lay.fast.builder_src("build", "pos", args, lay.crc_byte is not None,
                                          ["_c", *(f"v{j}" for j in range(len(names)))], prelude)
        ns = _run(src, {**lay.fast.namespace(), **extra, "_init": lay.crc_init}, f"<dbc {lay.msg.name}>")
        build = self._gbuild[(base, g, m, names)] = ns["build"]
        return build

    def node_status(self, node: int, role: int, state: int, cycle: int, misses: int,
                    stale: int, counter: int) -> Frame:
        build = self._ns.get(node)
        if build is None:
            return self.encode(
                f"NodeStatus_{node}",
                {"Role": role, "State": state, "Cycle": cycle & 0xFFFFFFFF,
                 "Misses": min(misses, 0xFFFF), "Stale": min(stale, 0xFFFF)},
                counter,
            )
        return build(counter, role, state, cycle & 0xFFFFFFFF, min(misses, 0xFFFF), min(stale, 0xFFFF))


class DriveCodec(_Codec):
    """Drive bus (classic CAN): ODrive CANSimple 0.6. No counters or CRCs: the protocol has none.

    Frames are encoded at the DBC length (ODrive's: 8-byte commands). A received frame decodes
    when its payload covers the message's signals, whatever the extra length, as the firmware
    reads it: ODrive's own examples send a 4-byte Set_Axis_State, DBC-based clients 8 bytes. A
    shorter payload reads as zero-padded. A Get_* message (one the drive sends) addressed to a
    drive as an RTR frame, or as an empty data frame, is a request: see `request_of`."""

    exact_length = False
    # signals a command may leave out (they read as 0): feedforwards, and Identify, which
    # 0.5-era clients (ODrive's 0.5 DBC: Clear_Errors is 0 bytes) do not send
    OPTIONAL = {"Set_Input_Pos": ("Vel_FF", "Torque_FF"), "Set_Input_Vel": ("Input_Torque_FF",),
                "Clear_Errors": ("Identify",)}

    def __init__(self, db: Database):
        super().__init__(db)
        # what a drive sends (cyclic, or on request), by the DBC's senders; the rest are commands to it
        self.drive_tx = frozenset(lay.base for lay in self._by_id.values() if DRIVE_SENDER in lay.msg.senders)
        self._torque = self._builders("Set_Input_Torque", "pos", ("Input_Torque",))
        self._state = self._builders("Set_Axis_State", "pos", ("Axis_Requested_State",))
        self._mode = self._builders("Set_Controller_Mode", "pos", ("Control_Mode", "Input_Mode"))
        self._estimates = self._builders("Get_Encoder_Estimates", "pos", ("Pos_Estimate", "Vel_Estimate"))
        self._hb = self._builders("Heartbeat", "pos", ("Axis_Error", "Axis_State", "Procedure_Result",
                                                       "Trajectory_Done_Flag"))

    def _adjust(self, lay: _Layout) -> _Layout:
        opt = self.OPTIONAL.get(lay.base, ())
        need = max(((sg.start + sg.length + 7) // 8 for sg in lay.msg.signals if sg.name not in opt), default=0)
        if need < lay.msg.length:  # a short payload may arrive: decode it zero-padded
            lay = replace(lay, need=need, fast=_padded(lay.fast))
        return lay

    @staticmethod
    def _split(m: Message) -> tuple[str, int]:
        head, _, base = m.name.partition("_")
        return base, int(head[len("Axis"):])

    def _axis(self, node: int, base: str, signals: dict | None = None) -> Frame:
        return self.encode(f"Axis{node}_{base}", signals or {})

    def request_of(self, frame_id: int, data: bytes, is_remote: bool = False) -> _Layout | None:
        """The layout of a drive-to-master message (Heartbeat, Get_*) that this frame requests:
        an RTR frame, or an empty data frame (the firmware answers `msg.rtr || msg.len == 0`).
        None for anything else."""
        lay = self._by_id.get(frame_id)
        if lay is None or lay.base not in self.drive_tx or not (is_remote or len(data) == 0):
            return None
        return lay

    # Master -> drive
    def set_axis_state(self, node: int, state: int) -> Frame:
        build = self._state.get(node)
        if build is None:
            return self._axis(node, "Set_Axis_State", {"Axis_Requested_State": state})
        return build(state)

    def set_controller_mode(self, node: int, control_mode: int, input_mode: int) -> Frame:
        build = self._mode.get(node)
        if build is None:
            return self._axis(node, "Set_Controller_Mode",
                              {"Control_Mode": control_mode, "Input_Mode": input_mode})
        return build(control_mode, input_mode)

    def set_input_torque(self, node: int, torque_nm: float) -> Frame:
        build = self._torque.get(node)
        if build is None:
            return self._axis(node, "Set_Input_Torque", {"Input_Torque": torque_nm})
        return build(torque_nm)

    def clear_errors(self, node: int) -> Frame:
        return self._axis(node, "Clear_Errors", {"Identify": 0})

    def estop(self, node: int) -> Frame:
        return self._axis(node, "Estop")

    def request(self, node: int, base: str) -> Frame:
        """An RTR request for a drive-to-master message, e.g. "Get_Iq"."""
        m = self.message(f"Axis{node}_{base}")
        return Frame(m.frame_id, b"", m.is_extended_frame, is_remote_frame=True, dlc=m.length)

    # drive -> master
    def heartbeat(self, node: int, axis_error: int, axis_state: int, procedure_result: int = 0,
                  trajectory_done: int = 0) -> Frame:
        build = self._hb.get(node)
        if build is None:
            return self._axis(node, "Heartbeat", {"Axis_Error": axis_error, "Axis_State": axis_state,
                                                  "Procedure_Result": procedure_result,
                                                  "Trajectory_Done_Flag": trajectory_done})
        return build(axis_error, axis_state, procedure_result, trajectory_done)

    def encoder_estimates(self, node: int, pos_rev: float, vel_rev_s: float) -> Frame:
        build = self._estimates.get(node)
        if build is None:
            return self._axis(node, "Get_Encoder_Estimates",
                              {"Pos_Estimate": pos_rev, "Vel_Estimate": vel_rev_s})
        return build(pos_rev, vel_rev_s)

    def answer(self, node: int, base: str, signals: dict) -> Frame:
        """Any drive-to-master message from its signals (e.g. `Axis.answer(base)`)."""
        return self._axis(node, base, signals)


DRIVE_SENDER = "ODrive"  # the drive's node name in ODrive's CANSimple DBC (the other is Master)


def _padded(fast: CompiledLayout) -> CompiledLayout:
    """The same layout, decoding a payload shorter than its DBC length as zero-padded."""
    out = copy.copy(fast)
    n, decode, values = fast.length, fast.decode, fast.values
    out.decode = lambda d: decode(d if len(d) >= n else bytes(d).ljust(n, b"\0"))
    out.values = lambda d: values(d if len(d) >= n else bytes(d).ljust(n, b"\0"))
    return out
