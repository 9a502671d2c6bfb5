"""Codec helpers shared by the protocol tests: a sender and a receiver of any kind, and the
transfer of one message through them."""
from __future__ import annotations

from firmware_protocol.can_codec import CanCodec
from firmware_protocol.scaling import ChannelScales
from firmware_protocol.serial_codec import SerialCodec

KINDS = ("can", "canfd", "serial")
PEER = {"controller": "amplifier", "amplifier": "controller"}


def make_codec(kind: str, role: str, scales: ChannelScales | None = None, node: int = 1):
    if kind == "serial":
        return SerialCodec(role, node, scales=scales)
    return CanCodec(role, node, fd=(kind == "canfd"), scales=scales)


def transfer(kind: str, tx, rx, msg) -> list:
    """Encode ``msg`` with ``tx``, decode every frame with ``rx``; the messages delivered."""
    out = []
    if kind == "serial":
        out.extend(rx.feed(tx.encode(msg)))
    else:
        for frame in tx.encode(msg):
            m = rx.decode(frame)
            if m is not None:
                out.append(m)
    return out


def pair(kind: str, sender_role: str, out_fs=(), in_fs=()):
    """(sender, receiver) codecs that agree on the given full scales."""
    tx = make_codec(kind, sender_role, ChannelScales(tuple(out_fs), tuple(in_fs)))
    rx = make_codec(kind, PEER[sender_role], ChannelScales(tuple(out_fs), tuple(in_fs)))
    return tx, rx

