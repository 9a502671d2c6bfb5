"""Serial links: COBS + CRC-32 frames over a byte stream (a raw fd, or any pyserial port)."""
from __future__ import annotations

import os
import select
import time

import serial

from ..messages import Message
from ..scaling import ChannelScales
from ..serial_codec import SerialCodec
from .base import MORE, Link, LinkClosed

READ_SIZE = 65536


class StreamLink(Link):
    """Common part of the byte-stream links: the serial codec; subclasses move the bytes.

    A write cut short by ``write_timeout`` leaves half a frame at the peer; the next write starts
    with a 0x00 so that the half frame ends there (one bad frame) instead of spoiling the next one.
    """

    def __init__(self, role: str, node: int, scales: ChannelScales | None, url: str) -> None:
        super().__init__()
        self.role = role
        self.url = url
        self.codec = SerialCodec(role, node, scales=scales)
        self.counters = self.codec.counters
        self.scales = self.codec.scales
        self._feed = self.codec.feed
        self._frames_of = self.codec.frames_of
        self._torn = False  # the last write stopped inside a frame

    def encode(self, msg: Message) -> list[bytes]:
        frames = self._frames_of(msg)
        c = self.counters
        c.frames_sent += len(frames)
        c.bytes_sent += sum(map(len, frames))
        return frames

    def _bytes(self, frames) -> bytes:
        """The bytes of ``frames``, after a 0x00 that ends the last write's torn frame if any."""
        data = frames[0] if len(frames) == 1 else b"".join(frames)
        return b"\x00" + data if self._torn else data

    def _dropped(self, data, sent: int) -> None:
        """``data[sent:]`` did not go out: count its frames (each ends in a 0x00) as dropped; the
        peer now holds a torn frame if the write stopped inside one."""
        lead = 1 if sent == 0 and self._torn else 0  # the closing 0x00 of the old torn frame
        self.counters.tx_dropped += bytes(data[sent:]).count(0) - lead
        if sent > 0:  # nothing written: the peer holds what it held before
            self._torn = data[sent - 1] != 0

    def _take(self, data: bytes) -> Message | None:
        msgs = self._feed(data, time.time())
        if not msgs:
            return MORE
        if len(msgs) > 1:
            self._pending.extend(msgs[1:])
        return msgs[0]


class FdStreamLink(StreamLink):
    """A stream on a non-blocking file descriptor ``_fd`` (a pty master, a pyserial posix port)."""

    _fd: int

    def _recv_internal(self, timeout: float | None) -> Message | None:
        fd = self._fd
        try:
            data = os.read(fd, READ_SIZE)
        except BlockingIOError:
            data = b""
        except OSError as exc:  # EIO: the other side of the pty is gone
            raise self._failed(exc) from exc
        if not data:  # b"" on a raw tty (VMIN=0) just means no bytes yet
            if timeout == 0:
                return None
            try:
                if not select.select((fd,), (), (), timeout)[0]:
                    return None
                data = os.read(fd, READ_SIZE)
            except BlockingIOError:
                data = b""
            except OSError as exc:
                raise self._failed(exc) from exc
            if not data:  # readable yet empty: hang-up (as pyserial's own read concludes)
                raise LinkClosed(f"{self.url}: device reports readiness but returned no data")
        return self._take(data)

    def transmit(self, frames, timeout: float) -> None:
        data = self._bytes(frames)
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:  # EIO: the peer closed the pty; ENXIO: the device is gone
            raise self._failed(exc) from exc
        if n < len(data):
            self._write_rest(memoryview(data), n, timeout)
        else:
            self._torn = False

    def _write_rest(self, data: memoryview, sent: int, timeout: float) -> None:
        """The slow path: a full buffer. Wait for room until ``timeout`` s from now, then drop the
        rest (the receiver resyncs at the next 0x00)."""
        deadline = time.monotonic() + timeout
        fd = self._fd
        try:
            while sent < len(data):
                left = deadline - time.monotonic()
                if left <= 0 or not select.select((), (fd,), (), left)[1]:
                    self._dropped(data, sent)
                    return
                try:
                    sent += os.write(fd, data[sent:])
                except BlockingIOError:
                    pass
        except OSError as exc:
            raise self._failed(exc) from exc
        self._torn = False


class PortLink(StreamLink):
    """What the pyserial links share: they own ``port`` (``close`` closes it) and send an empty
    frame on open, which flushes whatever half frame the peer may have buffered."""

    def __init__(self, port: serial.SerialBase, role: str, node: int, scales: ChannelScales | None,
                 url: str) -> None:
        super().__init__(role, node, scales, url)
        self.port = port

    def _close(self) -> None:
        self.port.close()


class SerialLink(PortLink, FdStreamLink):
    """Messages over a pyserial port that has a file descriptor (a posix device, a pty's slave):
    pyserial opened and configured it (raw, non-blocking); bytes go through the fd with ``select``."""

    def __init__(self, port: serial.SerialBase, role: str = "controller", node: int = 1,
                 scales: ChannelScales | None = None, url: str = "") -> None:
        super().__init__(port, role, node, scales, url)
        self._fd = port.fileno()
        self.transmit([b"\x00"], self.write_timeout)


class SerialPortLink(PortLink):
    """Messages over a pyserial port without a file descriptor (``loop://``, ``socket://``,
    ``rfc2217://``...), through pyserial's ``read``/``write``. ``write_timeout`` is handed to the port
    as pyserial's ``write_timeout`` (so ``loop://`` fails writes longer than it at the simulated baud
    rate, as a real line would take that long)."""

    def __init__(self, port: serial.SerialBase, role: str = "controller", node: int = 1,
                 scales: ChannelScales | None = None, url: str = "") -> None:
        super().__init__(port, role, node, scales, url)
        self._rtimeout: float | None = -1.0  # what the port's read timeout is set to
        self._wtimeout: float | None = -1.0
        self.transmit([b"\x00"], self.write_timeout)

    def _recv_internal(self, timeout: float | None) -> Message | None:
        port = self.port
        try:
            n = port.in_waiting
            if n:
                data = port.read(n)
            elif timeout == 0:
                return None
            else:
                if timeout != self._rtimeout:  # pyserial may reconfigure the port on every change
                    port.timeout = timeout
                    self._rtimeout = timeout
                data = port.read(1)
                if not data:
                    return None
                n = port.in_waiting
                if n:
                    data += port.read(n)
        except (serial.SerialException, OSError) as exc:
            raise self._failed(exc) from exc
        return self._take(data)

    def transmit(self, frames, timeout: float) -> None:
        data = self._bytes(frames)
        port = self.port
        try:
            if timeout != self._wtimeout:
                port.write_timeout = timeout
                self._wtimeout = timeout
            n = port.write(data)
        except serial.SerialTimeoutException:
            self._dropped(data, 0)
            self._torn = True  # pyserial does not say how much went out: close it off to be safe
            return
        except (serial.SerialException, OSError) as exc:
            raise self._failed(exc) from exc
        if n is not None and n < len(data):  # socket:// with timeout 0 writes what fits
            self._dropped(data, n)
        else:
            self._torn = False


def serial_link(port: serial.SerialBase, role: str = "controller", node: int = 1,
                scales: ChannelScales | None = None, url: str = "") -> SerialLink | SerialPortLink:
    """The link class for ``port``, chosen by whether the port has a file descriptor."""
    try:
        has_fd = port.fileno() >= 0
    except Exception:  # loop://, socket:// ...: pyserial raises on fileno()
        has_fd = False
    return (SerialLink if has_fd else SerialPortLink)(port, role, node, scales=scales, url=url)
