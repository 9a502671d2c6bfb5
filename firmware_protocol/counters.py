"""Link and decoder counters: every dropped frame is counted by kind, never raised."""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(slots=True)
class Counters:
    """Counts kept by a codec/link. Frame-level drops add up to ``frames_dropped``.

    frames_sent / frames_received: CAN frames or serial frames (one COBS packet each).
    messages_sent / messages_received: complete messages encoded / delivered.
    bytes_sent / bytes_received: serial only.
    bad_crc, bad_cobs, oversize (serial frame longer than the largest valid one), truncated (payload
    shorter than its layout), unknown_id (ID outside our scheme, extended, remote or error frame),
    bad_field (enum or field value out of range, inconsistent set header), own_dropped (a frame of a
    function our own role sends, e.g. our own frames echoed by udp_multicast), other_node (our scheme,
    another node id): dropped frames.
    incomplete_dropped: partly received channel sets / status / handshakes discarded because a frame
    of another sequence number arrived first (their frames were counted as received, not dropped).
    tx_dropped: frames the transport would not take in time (full send buffer); not sent.
    """

    frames_sent: int = 0
    frames_received: int = 0
    messages_sent: int = 0
    messages_received: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    bad_crc: int = 0
    bad_cobs: int = 0
    oversize: int = 0
    truncated: int = 0
    unknown_id: int = 0
    bad_field: int = 0
    own_dropped: int = 0
    other_node: int = 0
    incomplete_dropped: int = 0
    tx_dropped: int = 0

    @property
    def frames_dropped(self) -> int:
        """All frames dropped as bad or not for us."""
        return (self.bad_crc + self.bad_cobs + self.oversize + self.truncated + self.unknown_id
                + self.bad_field + self.own_dropped + self.other_node)

    @property
    def frames_bad(self) -> int:
        """Frames dropped as damaged or malformed: what STATUS ``rx_bad`` reports and the COMM
        fault counts. Not own echoes (a multicast sender hears itself) nor other nodes' frames."""
        return (self.bad_crc + self.bad_cobs + self.oversize + self.truncated + self.unknown_id
                + self.bad_field)

    def as_dict(self) -> dict[str, int]:
        d = asdict(self)
        d["frames_dropped"] = self.frames_dropped
        d["frames_bad"] = self.frames_bad
        return d
