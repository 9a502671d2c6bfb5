"""Links: one small interface over python-can buses, pyserial ports and pseudo-terminals."""
from .base import Link, LinkClosed
from .url import open_link

__all__ = ["Link", "LinkClosed", "open_link"]
