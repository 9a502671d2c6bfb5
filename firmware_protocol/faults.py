"""Fault injection on any link: a wrapper, not a fork of the link code.

``wrap(link, "loss=0.01,burst=0.001:20,delay=0.0002,jitter=0.0001,dup=0.001,reorder=0.001,flip=1e-4,die=5")``
returns a :class:`FaultyLink` that behaves as ``link`` except that what it *transmits* is damaged,
(delay and jitter excepted: they hold what it receives, see below)
frame by frame, on the transport's write path (after encoding, so the peer's decoders meet the damage:
COBS, CRC-32, delimiter resync, reassembly and field checks):

- stream links (serial, pty): the link's ``_write`` is wrapped; a frame is one COBS packet with its
  ``0x00`` delimiter;
- CAN links: the link's ``bus`` is wrapped; a frame is one ``can.Message``.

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
import math
import random
import time
from dataclasses import asdict, dataclass, fields

from .links.base import LinkClosed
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


class FaultyLink:
    """``inner`` with faults injected on its transmit path (see the module docstring).

    Everything not overridden is the inner link's (``counters``, ``scales``, ``handshake``,
    ``peer_url``, ``url``, ``role``...)."""

    def __init__(self, inner, spec: FaultSpec | str):
        self.__dict__["inner"] = inner  # before anything touches __getattr__
        self.spec = parse_spec(spec) if isinstance(spec, str) else spec
        self.faults = FaultCounters()
        self.rng = random.Random(self.spec.seed)
        self._flipper = _BitFlipper(self.spec.flip, self.rng)
        self._rx_rng = random.Random(f"{self.spec.seed}-rx")  # delays: independent of the tx draws
        self._t0 = time.monotonic()
        self._die_at = self._t0 + self.spec.die
        self._dead = False
        self._burst_left = 0
        self._held = None  # a frame held back for reordering
        self._queue: list = []  # (release time, order, message) of delayed received messages
        self._delaying = bool(self.spec.delay or self.spec.jitter)
        self._order = 0
        self._last_release = 0.0
        if hasattr(inner, "bus"):  # CAN
            self._kind = "can"
            self._bus = inner.bus
            inner.bus = _BusProxy(inner.bus, self)
            self._raw_write = self._bus.send
        elif hasattr(inner, "_write"):  # stream: serial / pty
            self._kind = "stream"
            self._raw_write = inner._write
            inner._write = self._write_stream
        else:
            raise TypeError(f"cannot inject faults into {type(inner).__name__}: no _write or bus")

    # ------------------------------------------------------------------ pass-through
    def __getattr__(self, name):  # only for attributes not found on the wrapper itself
        return getattr(self.__dict__["inner"], name)

    @property
    def write_timeout(self) -> float:
        return self.inner.write_timeout

    @write_timeout.setter
    def write_timeout(self, v: float) -> None:
        self.inner.write_timeout = v

    @property
    def dead(self) -> bool:
        return self._check_death()

    def __repr__(self) -> str:
        return f"<FaultyLink {self.spec} on {self.inner!r}>"

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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

    # ------------------------------------------------------------------ Link
    def send(self, msg: Message) -> None:
        if self._check_death():
            if self.spec.die_mode == "close":
                raise LinkClosed(f"{self.inner.url}: link died (fault injection)")
            self.faults.dead_dropped_tx += 1
            return
        self.faults.messages += 1
        self.inner.send(msg)

    def recv(self, timeout: float | None = None):
        if self._check_death():
            return self._dead_recv(timeout)
        if not self._delaying:
            return self.inner.recv(timeout)
        q, mono, inner = self._queue, time.monotonic, self.inner
        end = None if timeout is None else mono() + timeout
        while True:
            now = mono()
            while True:  # take in what has arrived, each with its release time
                m = inner.recv(0)
                if m is None:
                    break
                self._hold(m, now)
            if q and q[0][0] <= now:
                t, _, m = heapq.heappop(q)
                return m
            if end is not None and now >= end:
                return None
            wait = None if end is None else end - now
            if q:
                wait = q[0][0] - now if wait is None else min(wait, q[0][0] - now)
            m = inner.recv(max(0.0, wait) if wait is not None else None)
            if m is not None:
                self._hold(m, mono())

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

    def recv_all(self) -> list:
        if self._check_death():
            self._dead_recv(0)
            return []
        if not self._delaying:
            return self.inner.recv_all()
        out = []
        while True:
            m = self.recv(0)
            if m is None:
                return out
            out.append(m)

    def _dead_recv(self, timeout: float | None):
        """A dead link: discard whatever arrives, deliver nothing (close mode: raise)."""
        if self.spec.die_mode == "close":
            raise LinkClosed(f"{self.inner.url}: link died (fault injection)")
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                m = self.inner.recv(0)
            except LinkClosed:
                raise
            if m is not None:
                self.faults.dead_dropped_rx += 1
                continue
            if end is not None and time.monotonic() >= end:
                return None
            time.sleep(min(0.001, max(0.0, end - time.monotonic())) if end is not None else 0.001)

    def close(self) -> None:
        self._queue.clear()
        self._held = None
        self.inner.close()

    # ------------------------------------------------------------------ the write path
    def _write_stream(self, data: bytes) -> None:
        parts = bytes(data).split(b"\x00")
        tail = parts.pop()  # b"" for whole frames (the encoder writes only whole frames)
        frames = [p + b"\x00" for p in parts]
        if tail:
            frames.append(tail)
        out: list[bytes] = []
        for f in frames:
            self._frame(f, out)
        if out:
            self._raw_write(b"".join(out))

    def _send_can(self, frame, timeout=None) -> None:
        out: list = []
        self._frame(frame, out)
        for f in out:
            self._raw_write(f)

    def _flip(self, frame):
        if self._kind == "stream":
            pos = self._flipper.positions(8 * len(frame))
            if pos:
                frame = flip_bits(frame, pos)
        else:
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


class _BusProxy:
    """A python-can bus whose ``send`` goes through the fault wrapper."""

    def __init__(self, bus, owner: FaultyLink):
        self._bus = bus
        self._owner = owner

    def send(self, msg, timeout=None) -> None:
        self._owner._send_can(msg, timeout)

    def __getattr__(self, name):
        return getattr(self._bus, name)


def wrap(link, spec: FaultSpec | str | None):
    """``link`` with the faults of ``spec`` injected, or ``link`` itself when there are none."""
    if spec is None:
        return link
    s = parse_spec(spec) if isinstance(spec, str) else spec
    if not s.active:
        return link
    return FaultyLink(link, s)


def spec_fields() -> list[str]:
    return [f.name for f in fields(FaultSpec)]
