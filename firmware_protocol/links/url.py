"""``open_link(url)``: links named by URL.

- ``can://INTERFACE/CHANNEL?key=value`` -> ``can.Bus(interface=INTERFACE, channel=CHANNEL, **kw)``;
  values that look like int/float/bool are converted. Our own keys: ``node`` (default 1), ``fd``
  (CAN FD frames; also passed to the bus), ``brs`` (FD bit-rate switch, default true).
  ``can://slcan//dev/ttyACM0?bitrate=1000000`` gives channel ``/dev/ttyACM0``.
- ``serial://DEVICE?baudrate=...`` or any pyserial URL (``loop://``, ``socket://host:port``,
  ``rfc2217://...``, ``spy://...``) or a device path (``/dev/ttyUSB0``) -> ``serial.serial_for_url``.
- ``pty`` -> a :class:`PtyLink` (this process serves; the peer opens ``link.peer_url``).
- ``auto`` -> ``can://socketcan/vcan0`` if vcan0 exists and is up, else ``pty``.
"""
from __future__ import annotations

from urllib.parse import parse_qsl, urlencode

from ..scaling import ChannelScales
from .base import Link, LinkError

PYSERIAL_SCHEMES = ("loop://", "socket://", "rfc2217://", "spy://", "alt://", "hwgrep://", "cp2110://")


def parse_value(v: str):
    """'3' -> 3, '0x10' -> 16, '1.5' -> 1.5, 'true'/'false' -> bool, else the string."""
    low = v.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    try:
        return int(v, 0)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


def _split_query(s: str) -> tuple[str, dict]:
    if "?" not in s:
        return s, {}
    head, q = s.split("?", 1)
    return head, {k: parse_value(v) for k, v in parse_qsl(q, keep_blank_values=True)}


def parse_can_url(url: str) -> tuple[str, str | None, dict]:
    """``can://INTERFACE/CHANNEL?k=v`` -> (interface, channel or None, kwargs)."""
    rest, kw = _split_query(url[len("can://"):])
    interface, _, channel = rest.partition("/")
    if not interface:
        raise ValueError(f"{url!r}: no python-can interface (can://INTERFACE/CHANNEL)")
    return interface, (channel or None), kw


def vcan0_up() -> bool:
    """True if the SocketCAN interface vcan0 exists and is administratively up (``IFF_UP``; a vcan's
    ``operstate`` reads "unknown" when up, so the flag is the one test). The one vcan0 check:
    ``auto``, ``piezohil control --link auto``, the demo and the benchmarks use it."""
    try:
        with open("/sys/class/net/vcan0/flags") as f:
            return bool(int(f.read().strip(), 16) & 0x1)  # IFF_UP
    except (OSError, ValueError):
        return False


def open_link(url: str, role: str = "controller", *, scales: ChannelScales | None = None, **kw) -> Link:
    """Open a link for ``role`` ("controller" or "amplifier"). ``kw`` override URL query values.
    ValueError for a bad URL or value; :class:`LinkError` (an ``OSError``) if the transport cannot be
    opened (no such device or interface, python-can's ``CanInitializationError``...)."""
    try:
        return _open(url, role, scales, kw)
    except LinkError:
        raise
    except Exception as exc:
        import can  # python-can is a dependency either way; imported here only when something failed

        if isinstance(exc, (OSError, can.CanError)):
            raise LinkError(f"{type(exc).__name__}: {exc}") from exc
        raise


def _open(url: str, role: str, scales: ChannelScales | None, kw: dict) -> Link:
    if url == "auto":
        url = "can://socketcan/vcan0" if vcan0_up() else "pty"
    if url == "pty":
        from .pty_link import PtyLink

        return PtyLink(role, int(kw.pop("node", 1)), scales)
    if url.startswith("can://"):
        import can

        from .can_link import CanLink

        interface, channel, q = parse_can_url(url)
        q.update(kw)
        node = int(q.pop("node", 1))
        brs = bool(q.pop("brs", True))
        fd = bool(q.get("fd", False))
        if not fd:
            q.pop("fd", None)
        bus = can.Bus(interface=interface, channel=channel, **q)
        return CanLink(bus, role, node, fd=fd, brs=brs, scales=scales, url=url)
    if url.startswith("serial://"):
        url_rest = url[len("serial://"):]
    elif url.startswith(PYSERIAL_SCHEMES) or url.startswith("/"):
        url_rest = url
    else:
        raise ValueError(f"unknown link URL {url!r} (can://, serial://, a pyserial URL, pty or auto)")
    import serial

    from .serial_link import serial_link

    target, q = _split_query(url_rest)
    q.update(kw)
    node = int(q.pop("node", 1))
    if "://" in target:  # a pyserial URL: its handler parses its own query
        if q:
            target = f"{target}?{urlencode({k: str(v).lower() if isinstance(v, bool) else v for k, v in q.items()})}"
        port = serial.serial_for_url(target, timeout=0)
    else:
        q.setdefault("timeout", 0)
        port = serial.serial_for_url(target, **q)
    return serial_link(port, role, node, scales=scales, url=url)
