"""The link contract, shaped like python-can's ``BusABC``: template ``send``/``recv`` in the base,
one small transport hook each (``encode``/``transmit``, ``_recv_internal``) per subclass.

A :class:`Link` never lets an ``OSError`` or a ``can.CanError`` out: a transport that failed (the peer
closed the pty, the device was unplugged, the interface went down) raises :class:`LinkClosed`; a
transmit buffer with no room in time drops frames (``counters.tx_dropped``) and ``send`` returns; a
bad received frame is counted in ``counters`` and skipped. So a caller needs one ``except
LinkClosed`` for "the link is gone" and nothing else.
"""
from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Sequence
from typing import Any

from ..counters import Counters
from ..messages import Handshake, Message
from ..scaling import ChannelScales


class LinkError(ConnectionError):
    """A link's transport could not be opened or failed; the OS or python-can error is the
    ``__cause__``. ``open_link`` raises it directly (an ``OSError``, as pyserial's own errors are)."""


class LinkClosed(LinkError):
    """The transport went away or failed (link closed here, peer closed the pty, device unplugged,
    interface down). What ``send`` and ``recv`` raise for every transport failure."""


#: What ``_recv_internal`` returns when it consumed input that completed no message yet (a frame of
#: a multi-frame set, a bad frame, half a serial frame): the template asks again with the time left.
MORE: Any = type("More", (), {"__repr__": lambda self: "MORE", "__slots__": ()})()

#: A frame as ``encode`` gives it and ``transmit`` takes it: ``bytes`` (one COBS frame with its 0x00
#: delimiter) on stream links, ``can.Message`` on CAN links.
Frame = Any


class Link(ABC):
    """A bidirectional message link for one ``role`` ("controller" or "amplifier").

    ``recv`` returns complete, decoded messages (with ``rx_time``) or None on timeout; bad frames are
    counted in ``counters`` and never raised. ``recv(0)`` is a cheap non-blocking poll; ``recv_all()``
    drains everything available now. ``send(msg, timeout)`` waits at most ``timeout`` s (default
    :attr:`write_timeout`) for room in the transmit buffer. ``scales`` are the full scales in use (set
    by the handshake). ``handshake`` is the last Handshake sent or received. ``peer_url`` is what the
    other process opens (pty links), else None.

    Subclasses give three hooks: ``encode(msg)`` -> frames, ``transmit(frames, timeout)`` and
    ``_recv_internal(timeout)``, plus ``_close()``. ``encode`` and ``transmit`` are public: a wrapper
    link (``firmware_protocol.faults.FaultyLink``) damages frames between the two.
    """

    role: str
    counters: Counters
    scales: ChannelScales
    peer_url: str | None = None
    url: str = ""
    handshake: Handshake | None = None
    closed: bool
    _write_timeout: float = 0.05

    def __init__(self) -> None:
        self._pending: deque[Message] = deque()  # decoded, not yet returned (a read completed several)
        self.closed = False  # an instance attribute: read on every poll

    # ------------------------------------------------------------------ transport hooks
    @abstractmethod
    def encode(self, msg: Message) -> Sequence[Frame]:
        """The frames of ``msg``, in transmit order (counts ``frames_sent``, ``bytes_sent``)."""

    @abstractmethod
    def transmit(self, frames: Sequence[Frame], timeout: float) -> None:
        """Put whole ``frames`` on the wire in order, waiting at most ``timeout`` s in all for room;
        frames that do not go out in time are dropped and counted in ``counters.tx_dropped``.
        Raises :class:`LinkClosed` if the transport failed."""

    @abstractmethod
    def _recv_internal(self, timeout: float | None) -> Message | None:
        """Read what arrives within ``timeout`` s (0: only what is there, None: wait) and decode it:
        a complete message, :data:`MORE` if input arrived but completed none, None if nothing came.
        Raises :class:`LinkClosed` if the transport failed; never anything else."""

    @abstractmethod
    def _close(self) -> None: ...

    # ------------------------------------------------------------------ the contract
    @property
    def write_timeout(self) -> float:
        """The longest one ``send`` may wait for room in the transmit buffer, s (finite, >= 0; 0: never
        wait). What has not gone out by then is dropped (``counters.tx_dropped``), so a peer that stops
        reading delays the sender at most this long per message. Stream links wait in ``select``;
        CAN links pass it to python-can's ``bus.send(frame, timeout)`` (frames of one message share
        it); pyserial ports without a file descriptor use it as the port's ``write_timeout``."""
        return self._write_timeout

    @write_timeout.setter
    def write_timeout(self, seconds: float) -> None:
        s = float(seconds)
        if not (math.isfinite(s) and s >= 0.0):
            raise ValueError(f"write_timeout must be a finite number of seconds >= 0, got {seconds!r}")
        self._write_timeout = s

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Encode and transmit ``msg`` (all its frames), waiting at most ``timeout`` s for room
        (None: :attr:`write_timeout`; unlike python-can, None never means "block")."""
        if self.closed:
            raise LinkClosed(f"{self.url}: link is closed")
        self.transmit(self.encode(msg), self._write_timeout if timeout is None else timeout)
        self.counters.messages_sent += 1
        if type(msg) is Handshake:
            self.handshake = msg

    def recv(self, timeout: float | None = None) -> Message | None:
        """The next complete message, waiting at most ``timeout`` s (None: forever, 0: poll)."""
        if self._pending:
            m = self._pending.popleft()
        elif self.closed:
            raise LinkClosed(f"{self.url}: link is closed")
        elif timeout == 0:  # the poll of every control cycle: no clock reads
            m = self._recv_internal(0)
            if m is None:  # nothing there: the common case, first
                return None
            while m is MORE:
                m = self._recv_internal(0)
                if m is None:
                    return None
        else:
            m = self._recv_until(timeout)
            if m is None:
                return None
        if type(m) is Handshake:
            self.handshake = m
        return m

    def _recv_until(self, timeout: float | None) -> Message | None:
        internal = self._recv_internal
        mono = time.monotonic
        deadline = None if timeout is None else mono() + timeout
        left = timeout
        while True:
            m = internal(left)
            if m is not None and m is not MORE:
                return m
            if deadline is not None:
                left = deadline - mono()
                if left <= 0:
                    return None

    def recv_all(self) -> list[Message]:
        """Every complete message available now, without blocking (what ``recv(0)`` would return
        call after call, in one call: the control loop's drain)."""
        pending = self._pending
        if pending:
            out = list(pending)
            pending.clear()
        elif self.closed:
            raise LinkClosed(f"{self.url}: link is closed")
        else:
            out = []
        internal = self._recv_internal
        m = internal(0)
        while m is not None:
            if m is not MORE:
                out.append(m)
                if pending:  # the rest of what that read completed
                    out.extend(pending)
                    pending.clear()
            m = internal(0)
        if out:
            for m in out:
                if type(m) is Handshake:
                    self.handshake = m
        return out

    def close(self) -> None:
        """Release the transport (idempotent)."""
        if not self.closed:
            self.closed = True
            self._close()

    def _failed(self, exc: BaseException) -> LinkClosed:
        """The :class:`LinkClosed` for an OS or python-can error of the transport (raise it ``from exc``)."""
        cause = f" ({exc.__cause__})" if exc.__cause__ is not None else ""  # python-can wraps the OSError
        return LinkClosed(f"{self.url or type(self).__name__}: {type(exc).__name__}: {exc}{cause}")

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url or ''} role={self.role}>"
