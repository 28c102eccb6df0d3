"""A CAN (FD) frame as the bench handles it: what the codecs build, and what the cores, the
engines, the fault plan, the wire model and the recorder read.

python-can's `can.Message` is the transport's type, not the bench's. It appears only at the
transport's edge (`hil.transport.bus`): a runner sends and receives Frames (`send_frame`,
`recv_frame`); the udp backend packs and unpacks its datagrams from and to them directly,
any other interface's frames are converted (`to_message`, `from_message`).
"""

from __future__ import annotations


class Frame:
    __slots__ = ("arbitration_id", "data", "is_extended_id", "is_fd", "bitrate_switch", "is_remote_frame", "dlc",
                 "timestamp")

    def __init__(self, arbitration_id: int, data: bytearray | bytes = b"", is_extended_id: bool = False,
                 is_fd: bool = False, bitrate_switch: bool = False, is_remote_frame: bool = False,
                 dlc: int | None = None, timestamp: float = 0.0):
        self.arbitration_id = arbitration_id
        self.data = data  # a bytearray from the codecs: the fault plan may flip a byte of it
        self.is_extended_id = is_extended_id
        self.is_fd = is_fd
        self.bitrate_switch = bitrate_switch
        self.is_remote_frame = is_remote_frame
        self.dlc = len(data) if dlc is None else dlc  # the payload's length; an RTR request's asked length
        self.timestamp = timestamp  # s: its receive time (the runner's or the engine's clock), 0 until then

    def __repr__(self) -> str:
        flags = "".join(c for c, on in (("x", self.is_extended_id), ("f", self.is_fd), ("b", self.bitrate_switch),
                                        ("r", self.is_remote_frame)) if on)
        return f"Frame(0x{self.arbitration_id:X}{' ' + flags if flags else ''} [{self.dlc}] {bytes(self.data).hex()})"


# An error frame's class bits (linux/can/error.h): set in its can_id where a frame's ID would
# be; its 8 data bytes refine them (data[1] the controller's state, data[2..3] the protocol
# violation, data[6..7] the error counters).
CAN_ERR_FLAG = 0x20000000
ERROR_CLASSES = {0x001: "tx_timeout", 0x002: "lost_arbitration", 0x004: "controller", 0x008: "protocol",
                 0x010: "transceiver", 0x020: "no_ack", 0x040: "bus_off", 0x080: "bus_error",
                 0x100: "restarted", 0x200: "counters"}


def error_classes(can_id: int) -> list[str]:
    """The classes an error frame's can_id reports, in bit order (linux/can/error.h)."""
    return [name for bit, name in ERROR_CLASSES.items() if can_id & bit]
