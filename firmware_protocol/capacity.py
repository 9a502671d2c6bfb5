"""Link capacity: can this link carry a control loop of ``n_out`` outputs and ``n_in`` inputs at
``rate_hz``? Wire knowledge only (frame counts and lengths from :mod:`layout`), no timing measured.

Per loop cycle the wire carries one SETPOINT set and one SAMPLE set; on top, the heartbeats
(STATUS_AMP at the amplifier's rate, 50 Hz by default, and STATUS_CTRL at 10 Hz, 3 frames each).

- **Classic CAN** (one shared bus, both directions add up): a frame of ``s`` data bytes with an
  11-bit ID takes ``47 + 8 s`` bits plus at most ``floor((34 + 8 s - 1) / 4)`` stuff bits (the
  worst case: a stuff bit after every 4 bits of the 34 + 8 s stuffed ones; Davis et al., 2007),
  so an 8-byte frame is 111 bits nominal, 135 worst case: 7,407 frames/s at 1 Mbit/s.
- **CAN FD** (ISO 11898-1:2015, 11-bit ID): 17 arbitration bits (SOF to BRS) and 13 closing bits
  (CRC delimiter, ACK, EOF, IFS) at the nominal rate; ESI, DLC, the data, the stuff count (4) and
  the CRC (17 bits up to 16 bytes, 21 above) at the data rate (the nominal one without bit-rate
  switch), with the fixed stuff bits of the CRC field (one per 4 bits) and the worst-case dynamic
  stuff bits of SOF..data (``floor((22 + 8 s - 1) / 4)``; 4 of them counted in the arbitration
  phase, the rest at the data rate).
- **Serial** (full duplex: each direction on its own): a frame is ``payload + 8`` bytes (CAN ID 2,
  CRC-32 4, COBS overhead 1 per 254 bytes, the 0x00 delimiter), payloads unpadded, at 10 bits a
  byte (8N1) on the configured baud rate; the busier direction (the amplifier's SAMPLE sets)
  decides.

A loop fits when the worst-case load is at most 100 % of the link. Links without a wire rate are
exempt (stated in the result): ``pty`` and pseudo-terminals (a kernel buffer, no baud rate),
``udp_multicast``, ``virtual`` and SocketCAN ``vcan*`` (no bus timing), pyserial ``loop://`` and
``socket://``. Rates come from the URL: ``bitrate`` (default 1 Mbit/s, the classic maximum, stated
as assumed) and ``data_bitrate`` (default 2 Mbit/s) for CAN, ``baudrate`` for serial (a serial URL
without one is not checked: a USB CDC port's speed is not its baud rate).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from . import layout as L

AMP_HEARTBEAT_HZ = 50.0  #: STATUS_AMP rate assumed when the handshake is not known
CTRL_HEARTBEAT_HZ = 10.0  #: STATUS_CTRL rate (README, heartbeats)
STATUS_FRAMES = 3
DEFAULT_BITRATE = 1_000_000
DEFAULT_DATA_BITRATE = 2_000_000
SERIAL_BITS_PER_BYTE = 10  #: 8N1: start + 8 data + stop


def classic_frame_bits(data_bytes: int = 8) -> tuple[int, int]:
    """(nominal, worst case with bit stuffing) bits of a classic 11-bit-ID frame with ``data_bytes``."""
    nominal = 47 + 8 * data_bytes
    return nominal, nominal + (34 + 8 * data_bytes - 1) // 4


def fd_frame_time(data_bytes: int, bitrate: float, data_bitrate: float) -> float:
    """Worst-case duration [s] of a CAN FD 11-bit-ID frame of ``data_bytes`` (a valid FD length)."""
    crc = 17 if data_bytes <= 16 else 21
    dynamic = (22 + 8 * data_bytes - 1) // 4
    arb = 17 + 13 + min(4, dynamic)
    data = 1 + 4 + 8 * data_bytes + 4 + crc + math.ceil((4 + crc) / 4) + max(0, dynamic - 4)
    return arb / bitrate + data / data_bitrate


def set_frames(kind: str, n_out: int, n_in: int) -> tuple[list[int], list[int]]:
    """Payload lengths [bytes] of one SETPOINT set and one SAMPLE set on ``kind`` ("can",
    "canfd", "serial"): classic frames are 8 bytes, FD frames padded to one length, serial unpadded."""
    fd = kind != "can"
    size = L.FD_LEN if fd else L.CLASSIC_LEN
    sp_cpp, sa_cpp = L.setpoint_channels_per_frame(size), L.channels_per_frame(size)
    sp = [L.SETPOINT_HEADER_LEN + 2 * min(sp_cpp, n_out - f) for f in range(0, n_out, sp_cpp)]
    sa = [L.SAMPLE_TIME.size] + [L.SET_HEADER_LEN + 2 * min(sa_cpp, n_in - f) for f in range(0, n_in, sa_cpp)]
    if kind == "can":
        return [L.CLASSIC_LEN] * len(sp), [L.CLASSIC_LEN] * len(sa)
    if kind == "canfd":  # every frame of a message padded to the padded length of its longest
        return [L.fd_padded_len(max(sp))] * len(sp), [L.fd_padded_len(max(sa))] * len(sa)
    return sp, sa


@dataclass
class Load:
    """The load a loop puts on a link. ``utilisation``: worst-case fraction of the link's time
    (the busier direction on serial); ``max_rate_hz``: the highest whole loop rate that fits;
    ``exempt``: why the link was not checked ("" when it was); ``detail``: per-second figures."""

    kind: str
    rate_hz: float
    utilisation: float = 0.0
    max_rate_hz: int = 0
    fits: bool = True
    exempt: str = ""
    assumed: list[str] = field(default_factory=list)
    detail: dict = field(default_factory=dict)

    def describe(self) -> str:
        if self.exempt:
            return f"link capacity not checked: {self.exempt}"
        d = self.detail
        if self.kind == "serial":
            what = (f"{d['bytes_per_s_to_controller']:.0f} B/s amplifier->controller, "
                    f"{d['bytes_per_s_to_amplifier']:.0f} B/s back, at {d['baudrate']:.0f} baud "
                    f"({SERIAL_BITS_PER_BYTE} bits/byte)")
        else:
            what = (f"{d['frames_per_s']:.0f} frames/s at {d['bitrate'] / 1e6:g} Mbit/s"
                    + (f", data {d['data_bitrate'] / 1e6:g} Mbit/s" if self.kind == "canfd" else ""))
        assumed = f" (assumed: {', '.join(self.assumed)})" if self.assumed else ""
        return (f"{self.kind} link load at {self.rate_hz:g} Hz: {what}: {100 * self.utilisation:.0f} % worst case"
                f"{assumed}; the highest loop rate that fits is {self.max_rate_hz} Hz")


def loop_load(kind: str, n_out: int, n_in: int, rate_hz: float, bitrate: float = DEFAULT_BITRATE,
              data_bitrate: float = DEFAULT_DATA_BITRATE, baudrate: float = 0.0,
              amp_heartbeat_hz: float = AMP_HEARTBEAT_HZ, ctrl_heartbeat_hz: float = CTRL_HEARTBEAT_HZ) -> Load:
    """Worst-case load of the loop on a link of ``kind`` ("can", "canfd", "serial")."""
    sp, sa = set_frames(kind, n_out, n_in)
    hb = STATUS_FRAMES * (amp_heartbeat_hz + ctrl_heartbeat_hz)  # status frames/s, both ways
    out = Load(kind, rate_hz)
    if kind == "serial":
        per = lambda sizes: sum(s + 8 for s in sizes)  # noqa: E731  id 2 + crc 4 + cobs 1 + delimiter 1
        status = 8 + 8
        up = per(sa) * rate_hz + STATUS_FRAMES * status * amp_heartbeat_hz  # B/s to the controller
        down = per(sp) * rate_hz + STATUS_FRAMES * status * ctrl_heartbeat_hz
        cap = baudrate / SERIAL_BITS_PER_BYTE  # B/s each way
        out.utilisation = max(up, down) / cap
        worst, fixed = max((per(sa), STATUS_FRAMES * status * amp_heartbeat_hz),
                           (per(sp), STATUS_FRAMES * status * ctrl_heartbeat_hz))
        out.max_rate_hz = max(0, math.floor((cap - fixed) / worst))
        out.detail = {"bytes_per_s_to_controller": up, "bytes_per_s_to_amplifier": down, "baudrate": baudrate,
                      "bytes_per_cycle": {"sample": per(sa), "setpoint": per(sp)}}
    else:
        if kind == "can":
            t = lambda s: classic_frame_bits(s)[1] / bitrate  # noqa: E731
        else:
            t = lambda s: fd_frame_time(s, bitrate, data_bitrate)  # noqa: E731
        per_cycle = sum(t(s) for s in sp) + sum(t(s) for s in sa)
        fixed = hb * t(8)
        out.utilisation = per_cycle * rate_hz + fixed
        out.max_rate_hz = max(0, math.floor((1.0 - fixed) / per_cycle))
        out.detail = {"frames_per_cycle": len(sp) + len(sa), "frames_per_s": (len(sp) + len(sa)) * rate_hz + hb,
                      "bitrate": bitrate, "data_bitrate": data_bitrate if kind == "canfd" else None,
                      "worst_case_frame_us": {str(s): t(s) * 1e6 for s in sorted(set(sp + sa + [8]))}}
    out.fits = out.utilisation <= 1.0
    return out


def link_load(url: str, n_out: int, n_in: int, rate_hz: float, amp_heartbeat_hz: float = AMP_HEARTBEAT_HZ) -> Load:
    """:func:`loop_load` for a link URL (its kind and rates from the URL), or an exempt Load."""
    from .links.url import _split_query, parse_can_url

    if url in ("pty", "auto") or url.startswith(("loop://", "socket://", "serial://loop://",
                                                  "serial://socket://")) or "/dev/pts/" in url:
        return Load("serial", rate_hz, exempt=f"{url}: a pseudo-terminal or socket has no wire rate")
    if url.startswith("can://"):
        interface, channel, q = parse_can_url(url)
        if interface in ("udp_multicast", "virtual") or (interface == "socketcan" and (channel or "").startswith("vcan")):
            return Load("can", rate_hz, exempt=f"{url}: {interface} {channel or ''} has no bus timing".replace("  ", " "))
        fd = bool(q.get("fd", False))
        assumed = []
        bitrate = q.get("bitrate")
        if not bitrate:
            bitrate = DEFAULT_BITRATE
            assumed.append(f"bitrate {DEFAULT_BITRATE / 1e6:g} Mbit/s")
        data = q.get("data_bitrate") if q.get("brs", True) else bitrate
        if fd and not data:
            data = DEFAULT_DATA_BITRATE
            assumed.append(f"data_bitrate {DEFAULT_DATA_BITRATE / 1e6:g} Mbit/s")
        load = loop_load("canfd" if fd else "can", n_out, n_in, rate_hz, float(bitrate), float(data or bitrate),
                         amp_heartbeat_hz=amp_heartbeat_hz)
        load.assumed = assumed
        return load
    rest = url[len("serial://"):] if url.startswith("serial://") else url
    _, q = _split_query(rest)
    baud = q.get("baudrate")
    if not baud:
        return Load("serial", rate_hz, exempt=f"{url}: no baudrate in the URL (a USB CDC port's speed is not a baud rate)")
    return loop_load("serial", n_out, n_in, rate_hz, baudrate=float(baud), amp_heartbeat_hz=amp_heartbeat_hz)
