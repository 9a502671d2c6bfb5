"""Reassembly of messages split over several frames.

One set in progress per message kind: a frame of another sequence number (or another channel count)
discards the partial set (counted as ``incomplete_dropped``) and starts a new one. A set is delivered
only when every part has arrived, all with one sequence number; duplicates of a received part
overwrite it with identical data.
"""
from __future__ import annotations

from .counters import Counters


class SetAssembler:
    """Collects the channel parts (and, for samples, the time part) of one channel set."""

    __slots__ = ("counters", "need_time", "seq", "n", "raw", "mask", "full", "time")

    def __init__(self, counters: Counters, need_time: bool) -> None:
        self.counters = counters
        self.need_time = need_time
        self.seq = -1
        self.n = 0
        self.raw: list[int] = []
        self.mask = 0
        self.full = 0
        self.time: int | None = None

    def discard(self) -> None:
        """Drop a partial set, if any (counted)."""
        if self.seq != -1:
            self.counters.incomplete_dropped += 1
            self.seq = -1
            self.mask = 0
            self.time = None

    def _start(self, seq: int, n: int) -> None:
        if self.seq != -1:
            self.counters.incomplete_dropped += 1
        self.seq = seq
        self.n = n
        self.raw = [0] * n
        self.mask = 0
        self.full = (1 << n) - 1
        self.time = None

    def _done(self) -> bool:
        return self.mask == self.full and (self.time is not None or not self.need_time)

    def add_channels(self, seq: int, first: int, n: int, values: tuple[int, ...]) -> bool:
        """Add channels ``first..first+len(values)-1``; True when the set is complete."""
        if seq != self.seq or n != self.n:
            self._start(seq, n)
        k = len(values)
        self.raw[first:first + k] = values
        self.mask |= ((1 << k) - 1) << first
        return self._done()

    def add_time(self, seq: int, n: int, time_us: int) -> bool:
        """Add the sample time part; True when the set is complete."""
        if seq != self.seq or n != self.n:
            self._start(seq, n)
        self.time = time_us
        return self._done()

    def take(self) -> tuple[int, list[int], int | None]:
        """(seq, raw counts, time) of the set just completed, and forget it."""
        out = (self.seq, self.raw, self.time)
        self.seq = -1
        self.mask = 0
        self.time = None
        return out


class PageAssembler:
    """Collects numbered pages (Status, Handshake) sharing one u8 sequence number."""

    __slots__ = ("counters", "seq", "pages")

    def __init__(self, counters: Counters) -> None:
        self.counters = counters
        self.seq = -1
        self.pages: dict[int, tuple] = {}

    def add(self, seq: int, page: int, fields: tuple) -> dict[int, tuple]:
        """Store a page; returns the pages collected so far for this sequence number."""
        if seq != self.seq:
            if self.pages:
                self.counters.incomplete_dropped += 1
            self.seq = seq
            self.pages = {}
        self.pages[page] = fields
        return self.pages

    def reset(self) -> None:
        self.seq = -1
        self.pages = {}
