"""Fault injection on any link: a wrapper, not a fork of the link code.

``wrap(link, "loss=0.01,burst=0.001:20,delay=0.0002,jitter=0.0001,dup=0.001,reorder=0.001,flip=1e-4,die=5")``
returns a :class:`FaultyLink`, itself a :class:`~firmware_protocol.links.Link`, that behaves as ``link``
except that what it *transmits* is damaged (delay and jitter excepted: they hold what it receives, see
below), frame by frame, between the inner link's ``encode`` and its ``transmit`` (the link contract's
transmit hook: after encoding, so the peer's decoders meet the damage: COBS, CRC-32, delimiter resync,
reassembly and field checks). A frame is one COBS packet with its ``0x00`` delimiter on stream links
(serial, pty), one ``can.Message`` on CAN links. Wrappers compose: ``wrap(wrap(link, a), b)`` applies
``b``'s damage, then ``a``'s.

Faults, each applied independently per frame in this order, with one seeded ``random.Random``:

=============== ==================================================================================
``loss=P``      each frame dropped with probability P
``burst=P:N``   with probability P a frame starts a burst: it and the next N-1 frames are dropped
``flip=P``      every transmitted bit flipped with probability P (independently; serial: all bytes of
                the encoded frame, delimiter included; CAN: the 11 ID bits and the data bytes)
``dup=P``       the frame sent twice, back to back, with probability P
``reorder=P``   with probability P the frame is held back and sent right after the next frame
``delay=S``     every *received* message held S seconds, plus ``jitter=S`` times a uniform [0, 1)
                draw, before ``recv`` returns it (its ``rx_time`` moved on by the same); order is
                kept (a message never overtakes the one before it). On the receive side, because a
                held transmit frame could only go out when the sender next calls into the link (a
                release thread would fight a spinning loop for the GIL), which would round every
                delay up to the sender's loop period; the receiver's own polling is what a slow
                link looks like to it anyway
``die=S``       S seconds after the wrapper is made the link dies (``die_after=N``: after N messages
                sent). ``die_mode=silent`` (default): nothing passes either way (sends are
                swallowed, received bytes discarded), as a cut cable; ``close``: the transport is
                closed and ``send``/``recv`` raise ``LinkClosed``
``seed=N``      the RNG seed (default 0)
=============== ==================================================================================

What was injected is counted in ``FaultyLink.faults`` (:class:`FaultCounters`); the wrapped link's
own ``counters`` stay what the codec saw. Nothing here imports the controller or the emulator.
"""
from __future__ import annotations

import heapq
from collections import deque
import math
import random
import time
from dataclasses import asdict, dataclass

from .links.base import MORE, Link, LinkClosed
from .messages import Message

__all__ = ["FaultSpec", "FaultCounters", "FaultyLink", "parse_spec", "wrap", "flip_bits"]


@dataclass
class FaultSpec:
    """Fault rates (probabilities per frame or per bit) and times [s]; see the module docstring."""

    loss: float = 0.0
    burst: float = 0.0
    burst_len: int = 0
    flip: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    die: float = math.inf
    die_after: int = 0  # messages; 0 = never
    die_mode: str = "silent"
    seed: int = 0

    @property
    def active(self) -> bool:
        return bool(self.loss or self.burst or self.flip or self.dup or self.reorder or self.delay
                    or self.jitter or self.die != math.inf or self.die_after)

    def __str__(self) -> str:
        parts = []
        for k, v in (("loss", self.loss), ("flip", self.flip), ("dup", self.dup),
                     ("reorder", self.reorder), ("delay", self.delay), ("jitter", self.jitter)):
            if v:
                parts.append(f"{k}={v:g}")
        if self.burst:
            parts.append(f"burst={self.burst:g}:{self.burst_len}")
        if self.die != math.inf:
            parts.append(f"die={self.die:g}")
        if self.die_after:
            parts.append(f"die_after={self.die_after}")
        if self.die != math.inf or self.die_after:
            parts.append(f"die_mode={self.die_mode}")
        parts.append(f"seed={self.seed}")
        return ",".join(parts)


_PROBS = ("loss", "flip", "dup", "reorder")


def parse_spec(text: str) -> FaultSpec:
    """``"loss=0.01,burst=0.001:20,flip=1e-4,die=5,seed=3"`` -> :class:`FaultSpec`; ValueError
    naming the bad item otherwise. An empty string is no faults."""
    s = FaultSpec()
    for item in filter(None, (p.strip() for p in text.split(","))):
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq:
            raise ValueError(f"fault spec item {item!r}: expected KEY=VALUE")
        try:
            if key in _PROBS:
                p = float(val)
                if not 0.0 <= p <= 1.0:
                    raise ValueError("a probability must be in [0, 1]")
                setattr(s, key, p)
            elif key == "burst":
                p, colon, n = val.partition(":")
                s.burst = float(p)
                s.burst_len = int(n) if colon else 10
                if not 0.0 <= s.burst <= 1.0 or s.burst_len < 1:
                    raise ValueError("burst=P:N needs P in [0, 1] and N >= 1")
            elif key in ("delay", "jitter", "die"):
                t = float(val)
                if not t >= 0.0:
                    raise ValueError("a time must be >= 0 s")
                setattr(s, key, t)
            elif key == "die_after":
                s.die_after = int(val)
                if s.die_after < 0:
                    raise ValueError("must be >= 0")
            elif key == "die_mode":
                if val not in ("silent", "close"):
                    raise ValueError("die_mode is silent or close")
                s.die_mode = val
            elif key == "seed":
                s.seed = int(val)
            else:
                raise ValueError("unknown fault (known: loss, burst, flip, dup, reorder, delay, jitter, "
                                 "die, die_after, die_mode, seed)")
        except ValueError as exc:
            raise ValueError(f"fault spec item {item!r}: {exc}") from None
    return s


@dataclass
class FaultCounters:
    """What the wrapper did. ``frames`` counts frames the link offered for transmission; the rest
    count injected faults (a frame can be both flipped and duplicated); ``delayed`` counts received
    messages held."""

    messages: int = 0
    frames: int = 0
    frames_out: int = 0  # frames actually handed to the transport (duplicates included)
    lost: int = 0  # single losses
    bursts: int = 0
    burst_lost: int = 0
    flipped_frames: int = 0
    flipped_bits: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0  # received messages held
    delay_s_total: float = 0.0  # sum of the holds [s]
    died: bool = False
    died_at_s: float | None = None  # since the wrapper was made
    died_monotonic_s: float | None = None  # CLOCK_MONOTONIC (system-wide: other processes compare)
    dead_dropped_tx: int = 0  # messages swallowed after death
    dead_dropped_rx: int = 0  # messages (or byte chunks) discarded after death

    def as_dict(self) -> dict:
        return asdict(self)


def flip_bits(data: bytes, positions: list[int]) -> bytes:
    """``data`` with the bits at ``positions`` (0 = LSB of byte 0) inverted."""
    b = bytearray(data)
    for p in positions:
        b[p >> 3] ^= 1 << (p & 7)
    return bytes(b)


class _BitFlipper:
    """A Bernoulli(p) process over the stream of transmitted bits: the gap to the next flip is
    geometric, so a frame costs O(1) draws however small p is."""

    def __init__(self, p: float, rng: random.Random):
        self.p = p
        self.rng = rng
        self._log1p = math.log1p(-p) if 0 < p < 1 else None
        self.gap = self._draw() if p > 0 else math.inf

    def _draw(self) -> float:
        if self.p >= 1:
            return 0
        u = self.rng.random()
        if not self._log1p:  # p below double resolution: the next flip is beyond any stream
            return math.inf
        g = math.log1p(-u) / self._log1p  # failures before the next success
        return int(g) if math.isfinite(g) else math.inf

    def positions(self, nbits: int) -> list[int]:
        """Bit positions to flip among the next ``nbits`` bits."""
        if self.gap >= nbits:
            self.gap -= nbits
            return []
        out = []
        pos = self.gap
        while pos < nbits:
            out.append(int(pos))
            pos += 1 + self._draw()
        self.gap = pos - nbits
        return out


class FaultyLink(Link):
    """``inner`` (any :class:`Link`, a FaultyLink too) with faults injected between its ``encode``
    and its ``transmit`` and on what its ``recv`` returns (see the module docstring).

    A Link itself: ``send``/``recv``/``recv_all`` are the base templates over this wrapper's
    hooks. The state of the link (``counters``, ``scales``, ``handshake``, ``closed``, ``role``,
    ``url``, ``peer_url``, ``write_timeout``) is the inner link's; other attributes (``codec``...) are
    looked up on the inner link."""

    def __init__(self, inner: Link, spec: FaultSpec | str):
        # not Link.__init__: ``closed`` and ``handshake`` are the inner link's (properties here)
        self._pending: deque = deque()
        self.inner = inner
        self.spec = parse_spec(spec) if isinstance(spec, str) else spec
        self.faults = FaultCounters()
        self.rng = random.Random(self.spec.seed)
        self._flipper = _BitFlipper(self.spec.flip, self.rng)
        self._rx_rng = random.Random(f"{self.spec.seed}-rx")  # delays: independent of the tx draws
        self._t0 = time.monotonic()
        self._die_at = self._t0 + self.spec.die
        self._dead = False
        self._burst_left = 0
        self._held: list | None = None  # frames held back for reordering
        self._queue: list = []  # (release time, order, message) of delayed received messages
        self._delaying = bool(self.spec.delay or self.spec.jitter)
        self._order = 0
        self._last_release = 0.0

    # ------------------------------------------------------------------ the inner link's state
    def __getattr__(self, name):  # only for attributes not found on the wrapper itself
        if name == "inner":  # not set yet (during __init__) or gone: no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    role = property(lambda self: self.inner.role)
    url = property(lambda self: self.inner.url)
    peer_url = property(lambda self: self.inner.peer_url)
    counters = property(lambda self: self.inner.counters)
    scales = property(lambda self: self.inner.scales)
    closed = property(lambda self: self.inner.closed)

    @property
    def handshake(self):
        return self.inner.handshake

    @handshake.setter
    def handshake(self, hs) -> None:
        self.inner.handshake = hs

    @property
    def write_timeout(self) -> float:
        return self.inner.write_timeout

    @write_timeout.setter
    def write_timeout(self, s: float) -> None:
        self.inner.write_timeout = s

    @property
    def _write_timeout(self) -> float:  # what the base send template reads
        return self.inner.write_timeout

    def __repr__(self) -> str:
        return f"<FaultyLink {self.spec} on {self.inner!r}>"

    def close(self) -> None:
        self._queue.clear()
        self._held = None
        self.inner.close()

    def _close(self) -> None:  # close() above does it all
        pass

    # ------------------------------------------------------------------ death
    def _check_death(self) -> bool:
        if self._dead:
            return True
        s = self.spec
        if time.monotonic() >= self._die_at or (s.die_after and self.faults.messages >= s.die_after):
            self._dead = True
            f = self.faults
            f.died = True
            f.died_monotonic_s = time.monotonic()
            f.died_at_s = f.died_monotonic_s - self._t0
            self._queue.clear()
            self._held = None
            if s.die_mode == "close":
                self.inner.close()
        return self._dead

    def _died(self) -> LinkClosed:
        return LinkClosed(f"{self.inner.url}: link died (fault injection)")

    # ------------------------------------------------------------------ the transmit path
    def encode(self, msg: Message) -> list:
        return self.inner.encode(msg)

    def transmit(self, frames, timeout: float) -> None:
        """One message's frames through the faults, then what survives to the inner link."""
        if self._check_death():
            if self.spec.die_mode == "close":
                raise self._died()
            self.faults.dead_dropped_tx += 1
            return
        self.faults.messages += 1
        out: list = []
        for f in frames:
            self._frame(f, out)
        if out:
            self.inner.transmit(out, timeout)

    def _flip(self, frame):
        if type(frame) is bytes:  # a stream frame: every bit, the delimiter's too
            pos = self._flipper.positions(8 * len(frame))
            if pos:
                frame = flip_bits(frame, pos)
        else:  # a can.Message: the 11 ID bits, then the data bytes
            n = len(frame.data)
            pos = self._flipper.positions(11 + 8 * n)
            if pos:
                import can

                cid = frame.arbitration_id
                data = bytearray(frame.data)
                for p in pos:
                    if p < 11:
                        cid ^= 1 << p
                    else:
                        q = p - 11
                        data[q >> 3] ^= 1 << (q & 7)
                frame = can.Message(arbitration_id=cid, is_extended_id=False, data=bytes(data),
                                    is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch, check=False)
        if pos:
            self.faults.flipped_frames += 1
            self.faults.flipped_bits += len(pos)
        return frame

    def _frame(self, frame, out: list) -> None:
        """One frame through the faults; what goes out now is appended to ``out``."""
        s, f, rnd = self.spec, self.faults, self.rng.random
        f.frames += 1
        if self._burst_left:
            self._burst_left -= 1
            f.burst_lost += 1
            return
        if s.burst and rnd() < s.burst:
            f.bursts += 1
            f.burst_lost += 1
            self._burst_left = s.burst_len - 1
            return
        if s.loss and rnd() < s.loss:
            f.lost += 1
            return
        if s.flip:
            frame = self._flip(frame)
        copies = [frame]
        if s.dup and rnd() < s.dup:
            f.duplicated += 1
            copies.append(frame)
        if s.reorder:
            if self._held is not None:
                copies.extend(self._held)  # the held frame goes right after this one
                self._held = None
            elif rnd() < s.reorder:
                f.reordered += 1
                self._held = copies
                return
        f.frames_out += len(copies)
        out.extend(copies)

    # ------------------------------------------------------------------ the receive path
    def _recv_internal(self, timeout: float | None):
        if self._check_death():
            return self._dead_recv(timeout)
        inner = self.inner
        if not self._delaying:
            return inner.recv(timeout)
        q, mono = self._queue, time.monotonic
        now = mono()
        m = inner.recv(0)
        while m is not None:  # take in what has arrived, each with its release time
            self._hold(m, now)
            m = inner.recv(0)
        if q and q[0][0] <= now:
            return heapq.heappop(q)[2]
        if timeout == 0:
            return None
        wait = timeout if not q else q[0][0] - now if timeout is None else min(timeout, q[0][0] - now)
        m = inner.recv(wait)
        if m is not None:
            self._hold(m, mono())
        return MORE  # the template asks again with the time left

    def _hold(self, m, now: float) -> None:
        s, f = self.spec, self.faults
        d = s.delay + s.jitter * self._rx_rng.random()
        t = max(now + d, self._last_release)  # order kept
        self._last_release = t
        f.delayed += 1
        f.delay_s_total += t - now
        if m.rx_time is not None:
            m.rx_time += t - now  # as if it had arrived then
        self._order += 1
        heapq.heappush(self._queue, (t, self._order, m))

    def _dead_recv(self, timeout: float | None):
        """A dead link: take whatever arrives off the wire and discard it (close mode: raise)."""
        if self.spec.die_mode == "close":
            raise self._died()
        m = self.inner.recv(timeout)
        if m is None:
            return None
        self.faults.dead_dropped_rx += 1
        return MORE

    def recv_all(self) -> list:
        if self._delaying or self._check_death():
            return super().recv_all()
        return self.inner.recv_all()  # nothing held on receive: the inner link's own drain


def wrap(link: Link, spec: FaultSpec | str | None) -> Link:
    """``link`` with the faults of ``spec`` injected, or ``link`` itself when there are none."""
    if spec is None:
        return link
    s = parse_spec(spec) if isinstance(spec, str) else spec
    if not s.active:
        return link
    return FaultyLink(link, s)
