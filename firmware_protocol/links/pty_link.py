"""The serving end of a pseudo-terminal pair: the other process opens ``peer_url``."""
from __future__ import annotations

import os
import tty

from ..scaling import ChannelScales
from .serial_link import FdStreamLink


class PtyLink(FdStreamLink):
    """Opens ``os.openpty()``; this process uses the master, the peer opens ``peer_url``
    (``serial:///dev/pts/N``), which is a :class:`~.serial_link.SerialLink` on the slave.

    The slave is put in raw mode at once (before any byte is written) so the line discipline neither
    echoes nor translates bytes, and it stays open here so the master never sees EIO while the peer
    has not opened it yet or reopens it.
    """

    def __init__(self, role: str = "amplifier", node: int = 1, scales: ChannelScales | None = None) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._fd = master
        self._slave = slave
        self.slave_path = os.ttyname(slave)
        super().__init__(role, node, scales, url="pty")
        self.peer_url = f"serial://{self.slave_path}"

    def _close(self) -> None:
        os.close(self._fd)
        os.close(self._slave)
