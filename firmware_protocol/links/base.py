"""The link interface (shaped like python-can's ``BusABC``): send, recv with timeout, close, counters."""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque

from ..counters import Counters
from ..messages import Handshake, Message
from ..scaling import ChannelScales


class LinkClosed(ConnectionError):
    """The transport went away (peer closed the pty, device unplugged). Raised by ``recv``."""


class Link(ABC):
    """A bidirectional message link for one ``role`` ("controller" or "amplifier").

    ``recv`` returns complete, decoded messages (with ``rx_time``) or None on timeout; bad frames are
    counted in ``counters`` and never raised. ``recv(0)`` is a cheap non-blocking poll; ``recv_all()``
    drains everything available now. ``scales`` are the full scales in use (set by the handshake).
    ``handshake`` is the last Handshake sent or received. ``peer_url`` is what the other process opens
    (pty links), else None.
    """

    role: str
    counters: Counters
    scales: ChannelScales
    peer_url: str | None = None
    url: str = ""

    def __init__(self) -> None:
        self._pending: deque[Message] = deque()
        self.handshake: Handshake | None = None
        self.closed = False

    @abstractmethod
    def send(self, msg: Message) -> None:
        """Encode and send ``msg`` (all its frames)."""

    @abstractmethod
    def recv(self, timeout: float | None = None) -> Message | None:
        """The next complete message, waiting at most ``timeout`` s (None: forever, 0: poll)."""

    def recv_all(self) -> list[Message]:
        """Every complete message available now, without blocking."""
        out = []
        while True:
            m = self.recv(0)
            if m is None:
                return out
            out.append(m)

    def _note(self, msg: Message) -> Message:
        if type(msg) is Handshake:
            self.handshake = msg
        return msg

    @abstractmethod
    def _close(self) -> None: ...

    def close(self) -> None:
        """Release the transport (idempotent)."""
        if not self.closed:
            self.closed = True
            self._close()

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url or ''} role={self.role}>"
