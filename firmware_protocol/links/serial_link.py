"""Serial link: COBS + CRC-32 frames over a byte stream (any pyserial port, or a raw fd)."""
from __future__ import annotations

import os
import select
import time

from ..messages import Handshake, Message
from ..scaling import ChannelScales
from ..serial_codec import SerialCodec
from .base import Link, LinkClosed

READ_SIZE = 65536


class StreamLink(Link):
    """Common part of the serial and pty links: a codec over ``_read_nowait``/``_wait``/``_write``."""

    write_timeout = 0.05  #: s a full transmit buffer may delay a send before the rest is dropped

    def __init__(self, role: str, node: int, scales: ChannelScales | None, url: str) -> None:
        super().__init__()
        self.role = role
        self.url = url
        self.codec = SerialCodec(role, node, scales=scales)
        self.counters = self.codec.counters
        self.scales = self.codec.scales
        self._feed = self.codec.feed

    # transport hooks -----------------------------------------------------------------------
    def _read_nowait(self) -> bytes:
        raise NotImplementedError

    def _wait_read(self, timeout: float | None) -> bytes:
        """Wait up to ``timeout`` s for bytes and return them (b"" on timeout)."""
        raise NotImplementedError

    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    # Link ----------------------------------------------------------------------------------
    def send(self, msg: Message) -> None:
        data = self.codec.encode(msg)  # counts frames_sent
        self._write(data)
        self.counters.bytes_sent += len(data)
        self.counters.messages_sent += 1
        self._note(msg)

    def _take(self, data: bytes) -> Message | None:
        msgs = self._feed(data, time.time())
        if not msgs:
            return None
        for m in msgs:
            if type(m) is Handshake:
                self._note(m)
        if len(msgs) > 1:
            self._pending.extend(msgs[1:])
        return msgs[0]

    def recv(self, timeout: float | None = None) -> Message | None:
        if self._pending:
            return self._pending.popleft()
        if self.closed:
            raise LinkClosed("link is closed")
        while True:  # first drain what is already there: the cheap path for recv(0)
            data = self._read_nowait()
            if not data:
                break
            m = self._take(data)
            if m is not None:
                return m
        if timeout == 0:
            return None
        deadline = None if timeout is None else time.monotonic() + timeout
        left = timeout
        while True:
            data = self._wait_read(left)
            if data:
                m = self._take(data)
                if m is not None:
                    return m
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None


class FdStreamLink(StreamLink):
    """A stream on a non-blocking file descriptor (pyserial posix port, pty master)."""

    _fd: int

    def _read_nowait(self) -> bytes:
        try:
            data = os.read(self._fd, READ_SIZE)
        except BlockingIOError:
            return b""
        except OSError as exc:  # EIO: the other side of the pty is gone
            raise LinkClosed(f"{self.url}: {exc}") from exc
        return data  # b"" on a raw tty (VMIN=0) just means no bytes yet

    def _wait_read(self, timeout: float | None) -> bytes:
        if select.select((self._fd,), (), (), timeout)[0]:
            data = self._read_nowait()
            if not data:  # readable yet empty: hang-up (as pyserial's own read concludes)
                raise LinkClosed(f"{self.url}: device reports readiness but returned no data")
            return data
        return b""

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = None
        while view:
            try:
                n = os.write(self._fd, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if view:
                now = time.monotonic()
                deadline = deadline or now + self.write_timeout
                if now >= deadline or not select.select((), (self._fd,), (), deadline - now)[1]:
                    # the peer is not reading: drop the rest (the receiver resyncs at the next 0x00)
                    self.counters.tx_dropped += 1
                    return


class SerialLink(FdStreamLink):
    """Messages over a pyserial port (``serial.serial_for_url``): a device, ``loop://``, ``socket://``...

    Ports with a file descriptor (posix devices, ptys) are read and written on the fd directly with
    ``select`` (pyserial opened and configured it, raw, non-blocking); others go through pyserial's
    ``read``/``write``.
    """

    def __init__(self, port, role: str = "controller", node: int = 1, scales: ChannelScales | None = None,
                 url: str = "") -> None:
        super().__init__(role, node, scales, url)
        self.port = port
        try:
            self._fd = port.fileno()
        except Exception:  # loop://, socket:// ...: no fd of their own
            self._fd = -1
        if self._fd < 0:
            self._read_nowait = self._port_read  # type: ignore[method-assign]
            self._wait_read = self._port_wait_read  # type: ignore[method-assign]
            self._write = self._port_write  # type: ignore[method-assign]
            self._timeout: float | None = -1.0
        # an empty frame: flushes whatever half frame the peer may have buffered
        self._write(b"\x00")

    def _port_read(self) -> bytes:
        n = self.port.in_waiting
        return self.port.read(n) if n else b""

    def _port_wait_read(self, timeout: float | None) -> bytes:
        if timeout != self._timeout:  # pyserial may reconfigure the port on every timeout change
            self.port.timeout = timeout
            self._timeout = timeout
        data = self.port.read(1)
        if data:
            n = self.port.in_waiting
            if n:
                data += self.port.read(n)
        return data

    def _port_write(self, data: bytes) -> None:
        self.port.write(data)

    def _close(self) -> None:
        self.port.close()
