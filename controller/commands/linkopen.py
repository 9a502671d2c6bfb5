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
