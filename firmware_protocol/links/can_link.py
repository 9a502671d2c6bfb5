"""CAN link over any python-can bus."""
from __future__ import annotations

import errno
import time

import can

from ..can_codec import CanCodec
from ..messages import Message
from ..scaling import ChannelScales
from .base import MORE, Link

#: errnos that mean "no room in the transmit queue now" (socketcan's ENOBUFS on a full queue)
_FULL = frozenset({errno.ENOBUFS, errno.EAGAIN})


def _errno(exc: BaseException) -> int | None:
    """The OS error number behind a python-can error (its ``error_code`` or its cause's), if any."""
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    if code is None and isinstance(exc.__cause__, OSError):
        code = exc.__cause__.errno
    return code


def tx_full(exc: BaseException) -> bool:
    """True if ``exc`` from ``bus.send`` says the frame found no room in time (drop it), False if the
    bus failed. python-can reports a full queue as ``CanTimeoutError``, as ENOBUFS/EAGAIN, or (socketcan
    after its wait, virtual) as a ``CanOperationError`` without an errno."""
    if isinstance(exc, TimeoutError):  # can.CanTimeoutError, socket.timeout
        return True
    code = _errno(exc)
    if code is None:
        return isinstance(exc, can.CanOperationError)
    return code in _FULL


class CanLink(Link):
    """Messages over a python-can ``bus`` (socketcan, udp_multicast, virtual, slcan, ...).

    Frames of the functions our own role sends are dropped on receive (udp_multicast echoes a
    sender's own frames). ``rx_time`` is the bus timestamp: the kernel's on socketcan and
    udp_multicast. The link owns the bus (``close`` shuts it down).
    """

    def __init__(self, bus: can.BusABC, role: str = "controller", node: int = 1, fd: bool = False,
                 scales: ChannelScales | None = None, url: str = "", brs: bool = True) -> None:
        super().__init__()
        self.bus = bus
        self.role = role
        self.url = url
        self.codec = CanCodec(role, node, fd=fd, brs=brs, scales=scales)
        self.counters = self.codec.counters
        self.scales = self.codec.scales
        self._bus_recv = bus.recv
        self._bus_send = bus.send
        self._decode = self.codec.decode

    def encode(self, msg: Message) -> list[can.Message]:
        frames = self.codec.encode(msg)
        self.counters.frames_sent += len(frames)
        return frames

    def transmit(self, frames, timeout: float) -> None:
        send = self._bus_send
        # one deadline for the whole message; a poll (0) or a single frame needs no clock
        end = None if timeout == 0 or len(frames) == 1 else time.monotonic() + timeout
        for f in frames:
            try:
                send(f, timeout if end is None else max(0.0, end - time.monotonic()))
            except (can.CanError, OSError) as exc:
                if not tx_full(exc):
                    raise self._failed(exc) from exc
                self.counters.tx_dropped += 1  # the loop must not block: count it, go on

    def _recv_internal(self, timeout: float | None) -> Message | None:
        try:
            frame = self._bus_recv(timeout)
        except (can.CanError, OSError) as exc:
            if _errno(exc) is not None or not isinstance(exc, can.CanOperationError):
                raise self._failed(exc) from exc
            # no errno: python-can could not unpack what arrived (a stray udp_multicast datagram)
            c = self.counters
            c.frames_received += 1
            c.unknown_id += 1
            return MORE
        if frame is None:
            return None
        m = self._decode(frame)
        return MORE if m is None else m

    def _close(self) -> None:
        self.bus.shutdown()
