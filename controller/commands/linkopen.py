"""Opening a link for a command: the URL, the role, the node id and optional injected faults,
with every failure turned into a one-line usage error."""
from __future__ import annotations


def open_cli_link(url: str, role: str, node: int, faults: str | None = None):
    """``open_link(url, role, node)``, wrapped in ``firmware_protocol.faults`` when ``faults`` is a
    spec string; :class:`~controller.errors.UsageError` on a bad URL, device or spec."""
    from controller.errors import UsageError
    from firmware_protocol.links import open_link

    _check_url(url)
    try:
        link = open_link(url, role=role, node=node)
    except Exception as exc:
        # ValueError/OSError from our links and pyserial; python-can's CanError family
        # (CanInterfaceNotImplementedError for an unknown interface, CanInitializationError for a
        # port that is not an adapter) is the user's too: one line, exit 2.
        if not (isinstance(exc, (ValueError, OSError)) or _is_can_error(exc)):
            raise
        raise UsageError(f"cannot open link {url!r}: {type(exc).__name__}: {exc}") from None
    if faults:
        from firmware_protocol import faults as faultmod

        try:
            link = faultmod.wrap(link, faults)
        except ValueError as exc:
            link.close()
            raise UsageError(f"--faults: {exc}") from None
    return link


def link_capacity(url: str, n_out: int, n_in: int, rate_hz: float, amp_heartbeat_hz: float = 50.0):
    """The loop's load on ``url`` (firmware_protocol.capacity); UsageError, naming the highest
    rate that fits, when the link cannot carry it. pty, udp_multicast, virtual and vcan links are
    exempt (the returned Load says so)."""
    from controller.errors import UsageError
    from firmware_protocol.capacity import link_load

    _check_url(url)  # an unknown interface is named as such, not given a load
    try:
        load = link_load(url, n_out, n_in, rate_hz, amp_heartbeat_hz)
    except ValueError as exc:
        raise UsageError(f"link {url!r}: {exc}") from None
    if not load.fits:
        raise UsageError(f"link {url!r} cannot carry this loop: {load.describe()}; lower the rate (--rate) "
                         "or use a faster link")
    return load
def _is_can_error(exc: BaseException) -> bool:
    import sys

    can = sys.modules.get("can")
    return can is not None and isinstance(exc, can.CanError)


def _check_url(url: str) -> None:
    """What python-can reports only as "could not create or configure socket"."""
    import ipaddress

    from controller.errors import UsageError
    from firmware_protocol.links.url import parse_can_url

    if not url.startswith("can://"):
        return
    try:
        interface, channel, _ = parse_can_url(url)
    except ValueError as exc:
        raise UsageError(f"cannot open link {url!r}: {exc}") from None
    import can

    if interface not in can.interfaces.VALID_INTERFACES:
        raise UsageError(f"cannot open link {url!r}: python-can has no interface {interface!r} "
                         f"(it has {', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
    if interface == "udp_multicast" and channel:
        try:
            addr = ipaddress.ip_address(channel)
        except ValueError:
            raise UsageError(f"link {url!r}: udp_multicast needs a multicast group address as its channel "
                             f"(e.g. 239.74.163.2), got {channel!r}") from None
        if not addr.is_multicast:
            raise UsageError(f"link {url!r}: {channel} is not a multicast address (224.0.0.0/4 or ff00::/8); "
                             "udp_multicast needs a group, e.g. 239.74.163.2")
