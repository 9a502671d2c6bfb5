"""CAN codec: messages <-> python-can ``Message`` frames (11-bit IDs, classic CAN or CAN FD).

Classic frames are always 8 bytes (unused bytes 0). FD frames carry up to 30 channels (29 for a
SETPOINT) and are padded with zeros to a valid FD length: every frame of one message to the same
length, the padded length of its longest frame, so a DBC states the length the wire carries. Both
decode with the same rules, so an FD bus may mix them.
"""
from __future__ import annotations

import time

import can

from . import layout as L
from .counters import Counters
from .messages import Message
from .payload import PayloadDecoder, PayloadEncoder
from .scaling import ChannelScales

_ZEROS = bytes(64)


class CanCodec:
    """Encode and decode for one ``role`` ("controller" or "amplifier") and CAN ``node`` (0..15).

    ``fd``: send CAN FD frames (with bit-rate switch when ``brs``). ``scales`` are shared by encoder
    and decoder; a Handshake sent or received replaces them.
    """

    def __init__(self, role: str, node: int = 1, fd: bool = False, brs: bool = True,
                 scales: ChannelScales | None = None, counters: Counters | None = None) -> None:
        self.role = role
        self.node = node
        self.fd = fd
        self.brs = brs and fd
        self.scales = scales if scales is not None else ChannelScales()
        self.counters = counters if counters is not None else Counters()
        self.encoder = PayloadEncoder(role, node, self.scales, L.FD_LEN if fd else L.CLASSIC_LEN)
        self.decoder = PayloadDecoder(role, node, self.scales, self.counters)
        self._decode = self.decoder.decode

    def encode(self, msg: Message) -> list[can.Message]:
        """The frames of ``msg`` in send order."""
        out = []
        parts = self.encoder.encode(msg)
        if self.fd:
            size = L.fd_padded_len(max(len(p) for _, p in parts))
        else:
            size = L.CLASSIC_LEN
        for cid, payload in parts:
            n = len(payload)
            if size != n:
                payload = payload + _ZEROS[:size - n]
            out.append(can.Message(arbitration_id=cid, is_extended_id=False, data=payload,
                                   is_fd=self.fd, bitrate_switch=self.brs, check=False))
        return out

    def decode(self, frame: can.Message) -> Message | None:
        """One received frame; a complete message or None (counted, never raises).

        ``rx_time`` is ``frame.timestamp`` (kernel time on socketcan) or, when 0, the time now.
        """
        c = self.counters
        c.frames_received += 1
        if frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame:
            c.unknown_id += 1
            return None
        return self._decode(frame.arbitration_id, frame.data, frame.timestamp or time.time())
