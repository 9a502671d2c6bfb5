"""Payload encode/decode shared by the CAN and serial codecs: message <-> (CAN ID, payload bytes).

The decoder is on the control loop's hot path: a dict lookup by ID, one precompiled ``struct`` unpack
per frame, and no exceptions on bad input (every drop is counted in :class:`Counters`).
"""
from __future__ import annotations

import math
import struct
from typing import Callable

from . import layout as L
from .counters import Counters
from .messages import (PROTOCOL_VERSION, Command, CommandCode, Handshake, InputChannel, InputKind, Message,
                       OutputChannel, Sample, Setpoint, State, Status)
from .reassembly import PageAssembler, SetAssembler
from .scaling import ChannelScales, encode_q15, round_sat, round_sat_u

# Header + k int16 channels, precompiled per k (k <= 30 for a 64-byte frame).
_SET = [struct.Struct("<HBB" + "h" * k) for k in range(L.channels_per_frame(L.FD_LEN) + 1)]
_SP = [struct.Struct("<HHBB" + "h" * k) for k in range(L.setpoint_channels_per_frame(L.FD_LEN) + 1)]
_I16 = [struct.Struct("<" + "h" * k) for k in range(L.channels_per_frame(L.FD_LEN) + 1)]
_F32 = struct.Struct("<f")

_STATES = {int(s): s for s in State}
_CODES = {int(c): c for c in CommandCode}
_KINDS = {int(k): k for k in InputKind}

_AMP_GAIN = L.Q15 / L.COMMAND_AMPLITUDE_FS
_AMP_STEP = L.COMMAND_AMPLITUDE_FS / L.Q15
_FREQ_GAIN = 1.0 / L.COMMAND_FREQUENCY_LSB  # 10.0 exactly
_DUR_GAIN = 1.0 / L.COMMAND_DURATION_LSB  # 1000.0 exactly
_F32_MAX = 3.4028234663852886e38


def float32(x: float) -> float:
    """``x`` rounded to the nearest float32 (what a full scale becomes on the wire)."""
    return _F32.unpack(_F32.pack(x))[0]


def _check_role(role: str) -> str:
    if role not in L.ROLES:
        raise ValueError(f"role must be one of {L.ROLES}, got {role!r}")
    return role


def _valid_fs(fs: float) -> bool:
    return math.isfinite(fs) and 0.0 < fs <= _F32_MAX


class PayloadEncoder:
    """Encodes messages into ``(can_id, payload)`` parts for one role and node.

    ``max_len`` is the largest payload (8 classic CAN, 64 CAN FD and serial); channel sets are split
    into frames of ``(max_len - 4) // 2`` channels. Misuse (a message the role does not send, a channel
    count out of range, a bad full scale) raises ValueError: that is a bug on our side, unlike bad
    input on the receive side. Scaled values saturate; sequence numbers and counters wrap (modulo).
    """

    def __init__(self, role: str, node: int, scales: ChannelScales, max_len: int) -> None:
        self.role = _check_role(role)
        if not 0 <= node <= L.MAX_NODE:
            raise ValueError(f"node must be 0..{L.MAX_NODE}, got {node}")
        self.node = node
        self.scales = scales
        self.cpp = L.channels_per_frame(max_len)
        self.sp_cpp = L.setpoint_channels_per_frame(max_len)
        sends = L.SENDS[role]
        self._ids = {f: L.can_id(f, node) for f in L.Function}
        self._allowed: dict[type, Callable[[Message], list[tuple[int, bytes]]]] = {}
        if L.Function.SETPOINT in sends:
            self._allowed[Setpoint] = self._setpoint
            self._allowed[Command] = self._command
        else:
            self._allowed[Sample] = self._sample
            self._allowed[Handshake] = self._handshake
        self._allowed[Status] = self._status
        self._status_id = self._ids[L.Function.STATUS_CTRL if role == "controller" else L.Function.STATUS_AMP]

    def encode(self, msg: Message) -> list[tuple[int, bytes]]:
        """All parts of ``msg`` as ``(can_id, payload)``, in send order."""
        fn = self._allowed.get(type(msg))
        if fn is None:
            raise ValueError(f"a {self.role} does not send {type(msg).__name__}")
        return fn(msg)

    def _channels(self, fid: int, seq: int, values, gains) -> list[tuple[int, bytes]]:
        n = len(values)
        if not 1 <= n <= L.MAX_CHANNELS:
            raise ValueError(f"1..{L.MAX_CHANNELS} channels per set, got {n}")
        raw = encode_q15(values, gains)
        seq &= 0xFFFF
        cpp = self.cpp
        if n <= cpp:
            return [(fid, _SET[n].pack(seq, 0, n, *raw))]
        return [(fid, _SET[min(cpp, n - f)].pack(seq, f, n, *raw[f:f + cpp])) for f in range(0, n, cpp)]

    def _setpoint(self, m: Setpoint) -> list[tuple[int, bytes]]:
        fid = self._ids[L.Function.SETPOINT]
        n = len(m.voltages)
        if not 1 <= n <= L.MAX_CHANNELS:
            raise ValueError(f"1..{L.MAX_CHANNELS} channels per set, got {n}")
        raw = encode_q15(m.voltages, self.scales.out_gain)
        seq, ses = m.seq & 0xFFFF, m.session & 0xFFFF
        cpp = self.sp_cpp
        if n <= cpp:
            return [(fid, _SP[n].pack(seq, ses, 0, n, *raw))]
        return [(fid, _SP[min(cpp, n - f)].pack(seq, ses, f, n, *raw[f:f + cpp])) for f in range(0, n, cpp)]

    def _sample(self, m: Sample) -> list[tuple[int, bytes]]:
        fid = self._ids[L.Function.SAMPLE]
        parts = self._channels(fid, m.seq, m.readings, self.scales.in_gain)
        t = L.SAMPLE_TIME.pack(m.seq & 0xFFFF, L.TIME_PART, len(m.readings), m.device_time_us & 0xFFFFFFFF)
        return [(fid, t), *parts]

    def _status(self, m: Status) -> list[tuple[int, bytes]]:
        seq = m.seq & 0xFF
        return [
            (self._status_id, L.STATUS_P0.pack(0, seq, m.version & 0xFF, int(m.state), m.faults & 0xFFFFFFFF)),
            (self._status_id, L.STATUS_P1.pack(1, seq, m.rx_ok & 0xFFFF, m.rx_bad & 0xFFFF, m.rejected & 0xFFFF)),
            (self._status_id, L.STATUS_P2.pack(2, seq, m.session & 0xFFFF, m.ack_seq & 0xFFFF, 0)),
        ]

    def _command(self, m: Command) -> list[tuple[int, bytes]]:
        if not 0 <= m.node <= 255:
            raise ValueError(f"command node must be 0..255, got {m.node}")
        if int(m.code) < L.FIRST_EXCITATION_CODE:
            return [(self._ids[L.Function.COMMAND], L.COMMAND_STATE.pack(
                int(m.code), m.node, m.session & 0xFFFF, m.key & 0xFFFF, 0))]
        return [(self._ids[L.Function.COMMAND], L.COMMAND.pack(
            int(m.code), m.node,
            round_sat(m.amplitude * _AMP_GAIN, L.Q15),
            round_sat_u(m.frequency * _FREQ_GAIN, 0xFFFF),
            round_sat_u(m.duration * _DUR_GAIN, 0xFFFF)))]

    def _handshake(self, m: Handshake) -> list[tuple[int, bytes]]:
        n_out, n_in = len(m.outputs), len(m.inputs)
        if n_out > L.HS_MAX_CHANNELS or n_in > L.HS_MAX_CHANNELS:
            raise ValueError(f"a handshake declares at most {L.HS_MAX_CHANNELS} outputs and inputs")
        if not 0 <= m.node_id <= L.MAX_NODE:
            raise ValueError(f"node_id must be 0..{L.MAX_NODE}")
        fid = self._ids[L.Function.HANDSHAKE]
        seq = m.seq & 0xFF
        parts = [(fid, L.HS_HEADER.pack(L.HS_PAGE_HEADER, seq, m.version & 0xFF, m.node_id, n_out, n_in,
                                        max(0, min(0xFFFF, int(m.rate_hz))))),
                 (fid, L.HS_LINK.pack(L.HS_PAGE_LINK, seq, m.session & 0xFFFF,
                                      max(0, min(0xFFFF, int(m.watchdog_ms))),
                                      max(0, min(0xFFFF, int(m.heartbeat_ms)))))]
        out_fs, in_fs = [], []
        for i, ch in enumerate(m.outputs):
            if not _valid_fs(ch.full_scale):
                raise ValueError(f"output {i}: bad full scale {ch.full_scale!r}")
            fs = float32(ch.full_scale)
            out_fs.append(fs)
            limit = round_sat_u(ch.limit / fs * L.HS_LIMIT_FULL, L.HS_LIMIT_FULL)
            parts.append((fid, L.HS_OUTPUT.pack(L.HS_PAGE_OUTPUT + i, seq, limit, fs)))
        for i, ch in enumerate(m.inputs):
            if not _valid_fs(ch.full_scale):
                raise ValueError(f"input {i}: bad full scale {ch.full_scale!r}")
            fs = float32(ch.full_scale)
            in_fs.append(fs)
            parts.append((fid, L.HS_INPUT.pack(L.HS_PAGE_INPUT + i, seq, int(ch.kind), 0, fs)))
        # The amplifier now scales with exactly what the controller will decode.
        self.scales.set(out_fs, in_fs)
        return parts


class PayloadDecoder:
    """Decodes ``(can_id, payload)`` frames for one role and node into complete messages.

    ``decode`` returns a message when a frame completes one, else None; it never raises on bad input.
    A received Handshake sets ``scales`` (shared with the encoder) to the declared full scales.
    """

    def __init__(self, role: str, node: int, scales: ChannelScales, counters: Counters) -> None:
        self.role = _check_role(role)
        self.node = node
        self.scales = scales
        self.c = counters
        self._sp = SetAssembler(counters, need_time=False)
        self._sa = SetAssembler(counters, need_time=True)
        self._st = PageAssembler(counters)
        self._hs = PageAssembler(counters)
        handlers = {
            L.Function.COMMAND: self._command,
            L.Function.SETPOINT: self._setpoint,
            L.Function.SAMPLE: self._sample,
            L.Function.STATUS_CTRL: self._status,
            L.Function.STATUS_AMP: self._status,
            L.Function.HANDSHAKE: self._handshake,
        }
        own = L.SENDS[role]
        self._table: dict[int, Callable] = {
            L.can_id(f, node): (self._own if f in own else handlers[f]) for f in L.Function}
        self._functions = frozenset(int(f) for f in L.Function)

    def decode(self, cid: int, data, t: float | None) -> Message | None:
        """One frame in; a complete message or None. ``t``: receive time (s) for ``rx_time``."""
        h = self._table.get(cid)
        if h is None:
            if 0 <= cid <= 0x7FF and (cid >> L.NODE_BITS) in self._functions:
                self.c.other_node += 1
            else:
                self.c.unknown_id += 1
            return None
        return h(data, t)

    # -- handlers: each validates lengths and fields, counts drops, returns a message or None --
    def _own(self, data, t):
        self.c.own_dropped += 1
        return None

    def _set_part(self, data, asm: SetAssembler):
        """Validate a channel part; returns (seq, first, n, values) or None (counted)."""
        size = len(data)
        if size < 6:
            self.c.truncated += 1
            return None
        seq, first, n = L.SET_HEADER.unpack_from(data)
        if first >= n:
            self.c.bad_field += 1
            return None
        k = (size - 4) >> 1
        if k > n - first:
            k = n - first
        return seq, first, n, _I16[k].unpack_from(data, 4)

    def _setpoint(self, data, t):
        size = len(data)
        if size < L.SETPOINT_HEADER_LEN + 2:
            self.c.truncated += 1
            return None
        seq, ses, first, n = L.SETPOINT_HEADER.unpack_from(data)
        if first >= n:
            self.c.bad_field += 1
            return None
        k = (size - L.SETPOINT_HEADER_LEN) >> 1
        if k > n - first:
            k = n - first
        values = _I16[k].unpack_from(data, L.SETPOINT_HEADER_LEN)
        asm = self._sp
        if first == 0 and k == n:  # the whole set in one frame: no reassembly state
            if asm.seq != -1:
                asm.discard()
            raw = values
        # the session joins the seq as the reassembly key: parts of two sessions never mix
        elif asm.add_channels(seq | ses << 16, first, n, values):
            key, raw, _ = asm.take()
            seq = key & 0xFFFF
        else:
            return None
        self.c.messages_received += 1
        step = self.scales.out_step
        return Setpoint(seq, tuple([r * s for r, s in zip(raw, step)]), ses, t)

    def _sample(self, data, t):
        asm = self._sa
        if len(data) >= 3 and data[2] == L.TIME_PART:
            if len(data) < 8:
                self.c.truncated += 1
                return None
            seq, _, n, time_us = L.SAMPLE_TIME.unpack_from(data)
            if n == 0:
                self.c.bad_field += 1
                return None
            done = asm.add_time(seq, n, time_us)
        else:
            part = self._set_part(data, asm)
            if part is None:
                return None
            seq, first, n, values = part
            done = asm.add_channels(seq, first, n, values)
        if not done:
            return None
        seq, raw, time_us = asm.take()
        self.c.messages_received += 1
        step = self.scales.in_step
        return Sample(seq, time_us, tuple([r * s for r, s in zip(raw, step)]), t)

    def _status(self, data, t):
        if len(data) < 8:
            self.c.truncated += 1
            return None
        page = data[0]
        if page == 0:
            _, seq, version, state, faults = L.STATUS_P0.unpack_from(data)
            st = _STATES.get(state)
            if st is None:
                self.c.bad_field += 1
                return None
            if version != PROTOCOL_VERSION:
                # Negotiation: page 0 has this layout in every version; report it alone.
                self._st.reset()
                self.c.messages_received += 1
                return Status(seq, st, faults, version=version, rx_time=t)
            fields = (version, st, faults)
        elif page == 1 or page == 2:
            _, seq, a, b, c = L.STATUS_P1.unpack_from(data)
            fields = (a, b, c)
        else:
            self.c.bad_field += 1
            return None
        pages = self._st.add(seq, page, fields)
        if len(pages) < L.STATUS_PAGES:
            return None
        self._st.reset()
        (version, st, faults), (ok, bad, rej), (ses, ack, _) = pages[0], pages[1], pages[2]
        self.c.messages_received += 1
        return Status(seq, st, faults, ok, bad, rej, version, ses, ack, t)

    def _command(self, data, t):
        if len(data) < 8:
            self.c.truncated += 1
            return None
        code = data[0]
        cc = _CODES.get(code)
        if cc is None:
            self.c.bad_field += 1
            return None
        self.c.messages_received += 1
        if code < L.FIRST_EXCITATION_CODE:
            _, node, ses, key, _ = L.COMMAND_STATE.unpack_from(data)
            return Command(cc, node, session=ses, key=key, rx_time=t)
        _, node, amp, freq, dur = L.COMMAND.unpack_from(data)
        return Command(cc, node, amp * _AMP_STEP, freq * L.COMMAND_FREQUENCY_LSB,
                       dur * L.COMMAND_DURATION_LSB, rx_time=t)

    def _handshake(self, data, t):
        if len(data) < 8:
            self.c.truncated += 1
            return None
        page, seq = data[0], data[1]
        if page == L.HS_PAGE_HEADER:
            _, _, version, node_id, n_out, n_in, rate = L.HS_HEADER.unpack_from(data)
            if n_out > L.HS_MAX_CHANNELS or n_in > L.HS_MAX_CHANNELS or node_id > L.MAX_NODE:
                self.c.bad_field += 1
                return None
            if version != PROTOCOL_VERSION:
                # Negotiation: the header has this layout in every version; report it alone
                # (no channels, scales untouched) so the controller can refuse it by name.
                self._hs.reset()
                self.c.messages_received += 1
                return Handshake((), (), rate, node_id, seq, version, rx_time=t)
            fields = (version, node_id, n_out, n_in, rate)
        elif page == L.HS_PAGE_LINK:
            fields = L.HS_LINK.unpack_from(data)[2:]
            if fields[0] == 0 or fields[1] == 0:  # session 0 is never valid; a watchdog is mandatory
                self.c.bad_field += 1
                return None
        elif L.HS_PAGE_OUTPUT <= page < L.HS_PAGE_INPUT:
            _, _, limit, fs = L.HS_OUTPUT.unpack_from(data)
            if not _valid_fs(fs):
                self.c.bad_field += 1
                return None
            fields = (OutputChannel(fs, limit * fs / L.HS_LIMIT_FULL),)
        elif L.HS_PAGE_INPUT <= page < L.HS_PAGE_INPUT + L.HS_MAX_CHANNELS:
            _, _, kind, _, fs = L.HS_INPUT.unpack_from(data)
            k = _KINDS.get(kind)
            if k is None or not _valid_fs(fs):
                self.c.bad_field += 1
                return None
            fields = (InputChannel(k, fs),)
        else:
            self.c.bad_field += 1
            return None
        pages = self._hs.add(seq, page, fields)
        head = pages.get(L.HS_PAGE_HEADER)
        if head is None:
            return None
        link = pages.get(L.HS_PAGE_LINK)
        if link is None:
            return None
        version, node_id, n_out, n_in, rate = head
        if len(pages) < 2 + n_out + n_in:
            return None
        try:
            outs = tuple(pages[L.HS_PAGE_OUTPUT + i][0] for i in range(n_out))
            ins = tuple(pages[L.HS_PAGE_INPUT + i][0] for i in range(n_in))
        except KeyError:  # extra pages beyond the declared counts; wait for the missing ones
            return None
        self._hs.reset()
        self.scales.set([o.full_scale for o in outs], [i.full_scale for i in ins])
        self.c.messages_received += 1
        session, watchdog_ms, heartbeat_ms = link
        return Handshake(outs, ins, rate, node_id, seq, version, session, watchdog_ms, heartbeat_ms, t)
