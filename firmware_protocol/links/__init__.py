"""Links: one small interface over python-can buses, pyserial ports and pseudo-terminals.

The contract is :class:`Link` (``base.py``): ``send(msg, timeout)``, ``recv(timeout)``,
``recv_all()``, ``close()``, ``write_timeout``, ``counters``; every transport failure surfaces as
:class:`LinkClosed`, never as an ``OSError`` or a ``can.CanError``; ``open_link`` raises
:class:`LinkError` (their base, an ``OSError``) when the transport cannot be opened.
"""
from .base import Link, LinkClosed, LinkError
from .url import open_link, vcan0_up

__all__ = ["Link", "LinkClosed", "LinkError", "open_link", "vcan0_up"]
