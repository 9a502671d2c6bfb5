"""Frame layouts: CAN IDs, byte layouts (little-endian, precompiled ``struct.Struct``), fixed scalings.

The CAN codec, the serial codec, the DBC export, the C vectors and README.md all follow this module.
"""
from __future__ import annotations

import enum
import struct


class Function(enum.IntEnum):
    """Upper 7 bits of the 11-bit CAN ID: ``can_id = (function << 4) | node``.

    Lower IDs win CAN arbitration, so commands (e-stop) go first, then the control traffic.
    """

    COMMAND = 0x01  #: controller -> amplifier
    SETPOINT = 0x02  #: controller -> amplifier
    SAMPLE = 0x03  #: amplifier -> controller
    STATUS_CTRL = 0x05  #: controller -> amplifier heartbeat
    STATUS_AMP = 0x06  #: amplifier -> controller heartbeat
    HANDSHAKE = 0x07  #: amplifier -> controller


NODE_BITS = 4
NODE_MASK = (1 << NODE_BITS) - 1
MAX_NODE = NODE_MASK

ROLES = ("controller", "amplifier")
#: Functions each role sends (and so drops when it hears them back, e.g. on udp_multicast).
SENDS: dict[str, frozenset[Function]] = {
    "controller": frozenset({Function.COMMAND, Function.SETPOINT, Function.STATUS_CTRL}),
    "amplifier": frozenset({Function.SAMPLE, Function.STATUS_AMP, Function.HANDSHAKE}),
}


def can_id(function: int, node: int) -> int:
    """11-bit CAN ID of ``function`` for ``node`` (0..15)."""
    return (int(function) << NODE_BITS) | (node & NODE_MASK)


# ---- payload sizes -----------------------------------------------------------------------------
CLASSIC_LEN = 8
FD_LEN = 64
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_padded_len(n: int) -> int:
    """Smallest valid CAN FD data length >= n."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise ValueError(f"payload of {n} bytes exceeds CAN FD's 64")


# ---- channel sets: SETPOINT and SAMPLE ---------------------------------------------------------
#: seq u16, first channel u8, total channels u8
SET_HEADER = struct.Struct("<HBB")
SET_HEADER_LEN = SET_HEADER.size  # 4
#: first-channel value marking the SAMPLE time part
TIME_PART = 0xFF
#: SAMPLE time part body: device time u32 us
SAMPLE_TIME = struct.Struct("<HBBI")
MAX_CHANNELS = 255  # first < n <= 255, so first never equals 0xFF (the time part)


#: SETPOINT header (version 2): seq u16, session u16, first channel u8, total channels u8
SETPOINT_HEADER = struct.Struct("<HHBB")
SETPOINT_HEADER_LEN = SETPOINT_HEADER.size  # 6


def channels_per_frame(payload_len: int) -> int:
    """int16 SAMPLE channels one frame of ``payload_len`` bytes holds (2 classic, 30 FD)."""
    return (payload_len - SET_HEADER_LEN) // 2


def setpoint_channels_per_frame(payload_len: int) -> int:
    """int16 SETPOINT channels one frame of ``payload_len`` bytes holds (1 classic, 29 FD): the
    setpoint header also carries the session."""
    return (payload_len - SETPOINT_HEADER_LEN) // 2


Q15 = 32767  #: int16 full scale; -32768 is never sent (saturation is symmetric)

# ---- STATUS: three 8-byte pages ----------------------------------------------------------------
#: page 0: page u8 (=0), seq u8, version u8, state u8, faults u32. Byte 2 is the version in every
#: protocol version (the negotiation rule), so a peer of any version can read it.
STATUS_P0 = struct.Struct("<BBBBI")
#: page 1: page u8 (=1), seq u8, rx_ok u16, rx_bad u16, rejected u16
STATUS_P1 = struct.Struct("<BBHHH")
#: page 2: page u8 (=2), seq u8, session u16, ack_seq u16, reserved u16 (0)
STATUS_P2 = struct.Struct("<BBHHH")
STATUS_PAGES = 3

# ---- COMMAND: one 8-byte frame -----------------------------------------------------------------
#: excitation commands (codes 16..31): code u8, node u8, amplitude i16, frequency u16, duration u16
COMMAND = struct.Struct("<BBhHH")
#: state commands (codes 1..15): code u8, node u8 (0), session u16, key u16, reserved u16 (0)
COMMAND_STATE = struct.Struct("<BBHHH")
FIRST_EXCITATION_CODE = 16
#: ``Command.key`` that CLEAR_FAULT must carry to release an ESTOP latch (the deliberate step)
ESTOP_RELEASE_KEY = 0x5AFE
COMMAND_AMPLITUDE_FS = 10.0  #: N at int16 +-32767
COMMAND_FREQUENCY_LSB = 0.1  #: Hz per count
COMMAND_DURATION_LSB = 1e-3  #: s per count

# ---- HANDSHAKE: 8-byte pages -------------------------------------------------------------------
HS_PAGE_HEADER = 0x00
HS_PAGE_LINK = 0x01  #: version 2: session, watchdog and heartbeat periods
HS_PAGE_OUTPUT = 0x40  #: + output index (0..63)
HS_PAGE_INPUT = 0x80  #: + input index (0..63)
HS_MAX_CHANNELS = 64
#: header: page u8 (=0), seq u8, version u8, node_id u8, n_out u8, n_in u8, rate u16 Hz
HS_HEADER = struct.Struct("<BBBBBBH")
#: link: page u8 (=1), seq u8, session u16, watchdog_ms u16, heartbeat_ms u16
HS_LINK = struct.Struct("<BBHHH")
#: output: page u8, seq u8, limit u16 (fraction of full scale, /65535), full scale f32 V
HS_OUTPUT = struct.Struct("<BBHf")
#: input: page u8, seq u8, kind u8, reserved u8 (0), full scale f32 (SI)
HS_INPUT = struct.Struct("<BBBBf")
HS_LIMIT_FULL = 65535
