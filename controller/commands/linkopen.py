"""Opening a link for a command: the URL, the role, the node id and optional injected faults,
with every failure turned into a one-line usage error."""
from __future__ import annotations


def open_cli_link(url: str, role: str, node: int, faults: str | None = None):
    """``open_link(url, role, node)``, wrapped in ``firmware_protocol.faults`` when ``faults`` is a
    spec string; :class:`~controller.errors.UsageError` on a bad URL, device or spec."""
    from controller.errors import UsageError
    from firmware_protocol.links import open_link

    try:
        link = open_link(url, role=role, node=node)
    except (ValueError, OSError) as exc:
        raise UsageError(f"cannot open link {url!r}: {exc}") from None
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

    try:
        load = link_load(url, n_out, n_in, rate_hz, amp_heartbeat_hz)
    except ValueError as exc:
        raise UsageError(f"link {url!r}: {exc}") from None
    if not load.fits:
        raise UsageError(f"the link cannot carry this loop: {load.describe()}; lower the rate (--rate) "
                         "or use a faster link")
    return load
