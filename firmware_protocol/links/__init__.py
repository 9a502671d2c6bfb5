"""Links: one small interface over python-can buses, pyserial ports and pseudo-terminals.

The contract is :class:`Link` (``base.py``): ``send(msg, timeout)``, ``recv(timeout)``,
``recv_all()``, ``close()``, ``write_timeout``, ``counters``; every transport failure surfaces as
:class:`LinkClosed`, never as an ``OSError`` or a ``can.CanError``.
"""
from .base import Link, LinkClosed
from .url import open_link, vcan0_up

__all__ = ["Link", "LinkClosed", "open_link", "vcan0_up"]
