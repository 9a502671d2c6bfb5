"""Serial codec: the CAN payloads framed for a byte stream.

Frame on the wire: ``COBS(id_lo, id_hi, payload..., crc32 LE) 0x00`` where ``id`` is the 11-bit CAN ID
(u16 little-endian), ``payload`` is the CAN FD layout without padding (1..64 bytes) and ``crc32`` is
``zlib.crc32`` (CRC-32/ISO-HDLC) over id and payload. ``0x00`` delimits frames, so after garbage the
decoder resynchronises at the next ``0x00``. Partial reads are buffered.
"""
from __future__ import annotations

import time
import zlib

from cobs import cobs

from . import layout as L
from .counters import Counters
from .messages import Message
from .payload import PayloadDecoder, PayloadEncoder
from .scaling import ChannelScales

#: Largest unencoded frame: id (2) + payload (64) + CRC (4).
MAX_RAW = 2 + L.FD_LEN + 4
#: Largest COBS-encoded frame (without the delimiter): one overhead byte per 254 data bytes.
MAX_ENCODED = MAX_RAW + (MAX_RAW + 253) // 254
MIN_RAW = 2 + 1 + 4

_crc32 = zlib.crc32
_cobs_encode = cobs.encode
_cobs_decode = cobs.decode
_DecodeError = cobs.DecodeError


def frame_bytes(cid: int, payload: bytes) -> bytes:
    """One serial frame, delimiter included, for CAN ID ``cid`` and ``payload``."""
    raw = bytes((cid & 0xFF, cid >> 8)) + payload
    return _cobs_encode(raw + _crc32(raw).to_bytes(4, "little")) + b"\x00"


class SerialCodec:
    """Encode messages to bytes and decode a byte stream fed in arbitrary pieces, for one ``role``."""

    def __init__(self, role: str, node: int = 1, scales: ChannelScales | None = None,
                 counters: Counters | None = None) -> None:
        self.role = role
        self.node = node
        self.scales = scales if scales is not None else ChannelScales()
        self.counters = counters if counters is not None else Counters()
        self.encoder = PayloadEncoder(role, node, self.scales, L.FD_LEN)
        self.decoder = PayloadDecoder(role, node, self.scales, self.counters)
        self._decode = self.decoder.decode
        self._buf = b""
        self._skipping = False  # inside an oversize run: drop bytes up to the next 0x00

    def encode(self, msg: Message) -> bytes:
        """All frames of ``msg``, concatenated (write them with one call)."""
        parts = self.encoder.encode(msg)
        self.counters.frames_sent += len(parts)
        return b"".join([frame_bytes(cid, p) for cid, p in parts])

    def frames_of(self, msg: Message) -> list[bytes]:
        """The frames of ``msg`` one by one (for tests and vector files)."""
        return [frame_bytes(cid, p) for cid, p in self.encoder.encode(msg)]

    def feed(self, data: bytes, t: float | None = None) -> list[Message]:
        """Consume received bytes; returns the messages they complete. Never raises on bad input."""
        c = self.counters
        c.bytes_received += len(data)
        if self._skipping:
            i = data.find(0)
            if i < 0:
                return []
            data = data[i + 1:]
            self._skipping = False
        if 0 not in data:
            buf = self._buf + data
            if len(buf) > MAX_ENCODED:
                c.oversize += 1
                self._buf = b""
                self._skipping = True
            else:
                self._buf = buf
            return []
        parts = (self._buf + data).split(b"\x00")
        rest = parts.pop()
        if len(rest) > MAX_ENCODED:
            c.oversize += 1
            rest = b""
            self._skipping = True
        self._buf = rest
        if t is None:
            t = time.time()
        out = []
        for p in parts:
            if p:
                m = self._frame(p, t)
                if m is not None:
                    out.append(m)
        return out

    def _frame(self, p: bytes, t: float) -> Message | None:
        c = self.counters
        c.frames_received += 1
        if len(p) > MAX_ENCODED:
            c.oversize += 1
            return None
        try:
            raw = _cobs_decode(p)
        except _DecodeError:
            c.bad_cobs += 1
            return None
        if len(raw) < MIN_RAW:
            c.truncated += 1
            return None
        if _crc32(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            c.bad_crc += 1
            return None
        return self._decode(raw[0] | (raw[1] << 8), raw[2:-4], t)

    def reset(self) -> None:
        """Forget buffered bytes (e.g. after reopening the port)."""
        self._buf = b""
        self._skipping = False
