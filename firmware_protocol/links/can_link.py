"""CAN link over any python-can bus."""
from __future__ import annotations

import time

import can

from ..can_codec import CanCodec
from ..messages import Handshake, Message
from ..scaling import ChannelScales
from .base import Link, LinkClosed


class CanLink(Link):
    """Messages over a python-can ``bus`` (socketcan, udp_multicast, virtual, slcan, ...).

    Frames of the functions our own role sends are dropped on receive (udp_multicast echoes a
    sender's own frames). ``rx_time`` is the bus timestamp: the kernel's on socketcan and
    udp_multicast.
    """

    def __init__(self, bus: can.BusABC, role: str = "controller", node: int = 1, fd: bool = False,
                 scales: ChannelScales | None = None, url: str = "") -> None:
        super().__init__()
        self.bus = bus
        self.role = role
        self.url = url
        self.codec = CanCodec(role, node, fd=fd, scales=scales)
        self.counters = self.codec.counters
        self.scales = self.codec.scales
        self._recv = bus.recv
        self._decode = self.codec.decode

    def send(self, msg: Message) -> None:
        frames = self.codec.encode(msg)
        c = self.counters
        for f in frames:
            try:
                self.bus.send(f)
            except can.CanOperationError:
                # e.g. ENOBUFS on a full socketcan queue: count it, the loop must not block
                c.tx_dropped += 1
                continue
            c.frames_sent += 1
        c.messages_sent += 1
        self._note(msg)

    def recv(self, timeout: float | None = None) -> Message | None:
        if self._pending:
            return self._pending.popleft()
        if self.closed:
            raise LinkClosed("link is closed")
        recv, decode = self._recv, self._decode
        if timeout == 0:
            while True:
                frame = recv(0)
                if frame is None:
                    return None
                m = decode(frame)
                if m is not None:
                    return self._note(m) if type(m) is Handshake else m
        deadline = None if timeout is None else time.monotonic() + timeout
        left = timeout
        while True:
            frame = recv(left)
            if frame is not None:
                m = decode(frame)
                if m is not None:
                    return self._note(m) if type(m) is Handshake else m
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None

    def _close(self) -> None:
        self.bus.shutdown()

