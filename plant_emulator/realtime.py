"""The fixed-rate loop kernel, shared by the controller (``controller.runtime.loop``) and the emulator
(``plant_emulator.emulator.serve``): deadlines on an injectable monotonic clock, sleep-then-spin,
the overrun policy (skip and count, never burst), microsecond histograms, a frozen-gc context,
real-time set-up, the exit reasons, and the small guard policies the supervision is built from.

It imports nothing else from piezohil (only the standard library and numpy), so both sides of
the link can use it and ``piezohil control FILE.npz`` stays free of scipy and the FE code.
Every policy is O(1) per cycle, allocates nothing in the loop, and takes its time from the
clock it is given, so it is unit-tested on :class:`FakeClock`.
"""
from __future__ import annotations

import enum
import gc
import math
import time
from contextlib import contextmanager

import numpy as np

#: Longest single sleep [s]: a wait for a far deadline (a huge ``dt``) is cut into slices this
#: long, between which the loop's ``stop()`` is asked, so a signal is acted on within it.
MAX_SLEEP = 0.05


# ====================================================================== exit reasons

class ExitReason(str, enum.Enum):
    """Why a loop ended. The value is what summaries, logs and tests spell."""

    DURATION = "duration"
    STOPPED = "stopped"  # Ctrl-C, SIGTERM, SIGHUP, stop()
    LINK_LOSS = "link_loss"  # no sample for the design's loss time
    LINK_CLOSED = "link_closed"
    AMPLIFIER_FAULT = "amplifier_fault"  # the amplifier reports FAULT or ESTOP
    AMPLIFIER_DISARMED = "amplifier_disarmed"  # it left ARMED without being asked
    STATUS_LOST = "status_lost"  # samples come, the amplifier's status does not
    HANDSHAKE = "handshake"  # no handshake or a mismatch at start-up
    HANDSHAKE_CHANGED = "handshake_changed"  # a new handshake mid-run that does not match
    NOT_ARMED = "not_armed"
    LAW_ERROR = "law_error"
    SATURATED = "saturated"  # too many clamped commands in a sliding window
    DIVERGING = "diverging"  # commanded voltage growing exponentially
    ADC_SATURATED = "adc_saturated"  # sensors reading at full scale
    OVERRUN = "overrun"  # too many missed cycles

    def __str__(self) -> str:
        return self.value

    @property
    def fault(self) -> bool:
        """Whether this end is a fault (exit 3), not a normal end (exit 0)."""
        return self not in (ExitReason.DURATION, ExitReason.STOPPED)


FAULTS = tuple(r.value for r in ExitReason if r.fault)


# ====================================================================== clocks and waiting

class MonotonicClock:
    """``time.monotonic_ns`` with sleep-then-spin: the kernel's wake-up is late by tens of
    microseconds, so the last ``spin_ns`` before a deadline are spun."""

    def __init__(self, spin_ns: int = 60_000):
        self.spin_ns = spin_ns
        self.now_ns = time.monotonic_ns

    def sleep_until(self, deadline_ns: int, stop=None) -> bool:
        """Wait for ``deadline_ns``; False if ``stop()`` became true first (asked every
        :data:`MAX_SLEEP` of sleeping, not while spinning)."""
        now = self.now_ns
        slice_ns = int(MAX_SLEEP * 1e9)
        while True:
            left = deadline_ns - now() - self.spin_ns
            if left <= 0:
                break
            time.sleep(min(left, slice_ns) * 1e-9)
            if left > slice_ns and stop is not None and stop():
                return False
        while now() < deadline_ns:
            pass
        return True


class FakeClock:
    """A clock for tests: time moves only when slept through or :meth:`advance`-d."""

    def __init__(self, t_ns: int = 0):
        self.t = t_ns
        self.spin_ns = 0

    def now_ns(self) -> int:
        return self.t

    def advance(self, ns: int) -> None:
        self.t += ns

    def sleep_until(self, deadline_ns: int, stop=None) -> bool:
        while self.t < deadline_ns:
            step = min(deadline_ns - self.t, int(MAX_SLEEP * 1e9))
            self.t += step
            if self.t < deadline_ns and stop is not None and stop():
                return False
        return True


def sleep_until(deadline_ns: int, spin_ns: int) -> None:
    """Wait for the monotonic clock to reach ``deadline_ns``, sleeping until ``spin_ns`` before it."""
    MonotonicClock(spin_ns).sleep_until(deadline_ns)


class Rate:
    """Absolute deadlines ``t0 + k period`` and the overrun policy: a cycle that starts a whole
    period or more late skips the missed cycles (``k`` jumps, ``missed`` counts them), never
    bursts to catch up. ``wait()`` returns the lateness [ns] of the cycle that starts."""

    def __init__(self, period_ns: int, clock=None, t0_ns: int | None = None):
        if period_ns <= 0:
            raise ValueError("period must be positive")
        self.period = int(period_ns)
        self.clock = clock or MonotonicClock()
        self.t0 = self.clock.now_ns() if t0_ns is None else int(t0_ns)
        self.k = 0  # index of the cycle that runs (or is waited for)
        self.missed = 0  # cycles skipped in all
        self.skipped = 0  # cycles skipped by the last wait()
        self.start = self.t0  # clock when the last cycle started

    @property
    def deadline(self) -> int:
        return self.t0 + self.k * self.period

    def wait(self, stop=None) -> int | None:
        """Sleep to cycle ``k``'s deadline and apply the overrun policy; the lateness [ns], or
        None if ``stop()`` ended the wait."""
        if not self.clock.sleep_until(self.t0 + self.k * self.period, stop):
            return None
        self.start = start = self.clock.now_ns()
        late = start - (self.t0 + self.k * self.period)
        self.skipped = 0
        if late >= self.period:
            self.skipped = skip = late // self.period
            self.missed += skip
            self.k += skip
            late -= skip * self.period
        return late

    def tick(self) -> None:
        """The cycle is done: the next deadline is one period on."""
        self.k += 1


# ====================================================================== histograms

class Histogram:
    """Counts of whole microseconds in 1 us bins up to ``bins`` - 1 (the last bin holds all
    above): O(1) per sample, no allocation; nearest-rank percentiles on demand."""

    BINS = 20000  #: up to 20 ms

    def __init__(self, bins: int = BINS):
        self.counts = np.zeros(bins, dtype=np.int64)
        self._top = bins - 1
        self.n = 0
        self.max_us = 0

    def add_ns(self, ns: int) -> None:
        us = ns // 1000 if ns > 0 else 0
        if us > self.max_us:
            self.max_us = us
        self.counts[us if us < self._top else self._top] += 1
        self.n += 1

    def percentile(self, p: float) -> float | None:
        """The nearest-rank ``p``-th percentile [us] (the bin of the ceil(p n / 100)-th smallest
        value), None when empty."""
        if self.n == 0:
            return None
        rank = max(1, math.ceil(p / 100.0 * self.n))
        return float(np.searchsorted(np.cumsum(self.counts), rank))

    def summary(self) -> dict:
        return {"p50": self.percentile(50), "p99": self.percentile(99), "p999": self.percentile(99.9),
                "max": float(self.max_us) if self.n else None}


# ====================================================================== process set-up

@contextmanager
def frozen_gc():
    """Collect once, then freeze what exists (never scanned again: shorter collections in the
    loop); unfreeze on every way out. Collect before arming: a full collection of a big process
    takes longer than an amplifier's watchdog."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def timer_slack(ns: int = 1000) -> bool:
    """Set this thread's timer slack [ns] (Linux ``PR_SET_TIMERSLACK``; the default 50 us lets
    every sleep wake up to 50 us late, which a sleep-then-spin loop would have to spin through).
    False where it cannot be set. SCHED_FIFO threads have no slack anyway."""
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl(29, int(ns), 0, 0, 0) == 0  # 29: PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def realtime(priority: int | None = 50, cpu: int | None = None, lock: bool = True) -> dict:
    """Ask for real-time treatment: SCHED_FIFO at ``priority`` (None: leave the policy), pinning
    to ``cpu`` and locked memory. Each is tried on its own and reported as granted (its value or
    True) or ``"refused: why"``."""
    import ctypes
    import os

    got: dict = {}
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            got["sched_fifo"] = priority
        except (OSError, AttributeError) as exc:
            got["sched_fifo"] = f"refused: {exc}"
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got["cpu"] = cpu
        except (OSError, ValueError) as exc:
            got["cpu"] = f"refused: {exc}"
    if lock:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            MCL_CURRENT, MCL_FUTURE = 1, 2
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            got["mlockall"] = True
        except (OSError, AttributeError) as exc:
            got["mlockall"] = f"refused: {exc}"
    return got


# ====================================================================== guard policies
# Each guard is fed once per cycle (or per event) and answers whether it tripped; ``reason`` is
# the ExitReason it ends the loop with and ``message()`` one line saying why, in SI units.

class WindowCount:
    """Trips when at least ``limit`` of the last ``window`` events were true (a sliding window,
    a ring of 0/1). ``window = limit = N`` is "N in a row"."""

    def __init__(self, window: int, limit: int, reason: ExitReason, what: str = "events", dt: float = 0.0):
        if not 1 <= limit <= window:
            raise ValueError(f"need 1 <= limit ({limit}) <= window ({window})")
        self.window, self.limit, self.reason, self.what, self.dt = window, limit, reason, what, dt
        self._ring = bytearray(window)
        self._i = 0
        self.count = 0
        self.total = 0

    def add(self, event: bool) -> bool:
        i, ring = self._i, self._ring
        if event:
            self.total += 1
            if not ring[i]:
                ring[i] = 1
                self.count += 1
        elif ring[i]:  # the common case (no event, none leaving the window) writes nothing
            ring[i] = 0
            self.count -= 1
        i += 1
        self._i = i if i < self.window else 0
        return self.count >= self.limit

    def message(self) -> str:
        span = f" ({self.window * self.dt * 1e3:.3g} ms)" if self.dt else ""
        return f"{self.count} of the last {self.window} {self.what}{span} (limit {self.limit})"


class BlockFraction:
    """Trips when more than ``fraction`` of the periods in a block of ``window`` periods were
    events (e.g. missed cycles): ``add(events, periods)`` per executed cycle."""

    def __init__(self, window: int, fraction: float, reason: ExitReason, what: str = "periods", dt: float = 0.0):
        if window < 1 or not 0.0 < fraction <= 1.0:
            raise ValueError("need window >= 1 and 0 < fraction <= 1")
        self.window, self.fraction, self.reason, self.what, self.dt = window, fraction, reason, what, dt
        self.events = self.periods = 0
        self.last = 0.0

    def add(self, events: int, periods: int) -> bool:
        self.events += events
        self.periods += periods
        if self.periods < self.window:
            return False
        self.last = self.events / self.periods
        self.events = self.periods = 0
        return self.last > self.fraction

    def message(self) -> str:
        return (f"{self.last:.0%} of {self.window} periods ({self.window * self.dt:.3g} s) {self.what} "
                f"(limit {self.fraction:.0%})")


class Growth:
    """Trips on exponential growth of a magnitude: the peak over each block of ``window``
    cycles is compared with the previous block's, and ``runs`` consecutive blocks whose peak
    grew by at least ``ratio`` and exceeds ``floor`` trip it. A bounded external load can make a
    stable loop's response grow only about linearly from rest (block peaks 1, 2, 3, ...: ratios
    2, 1.5, 1.33, ...), so ``runs`` blocks in a row each ``ratio`` x larger mean the loop itself
    is unstable."""

    def __init__(self, window: int, ratio: float, runs: int, floor: float, reason: ExitReason,
                 what: str = "peak", unit: str = "", dt: float = 0.0):
        if window < 1 or runs < 1 or not ratio > 1.0:
            raise ValueError("need window >= 1, runs >= 1, ratio > 1")
        self.window, self.ratio, self.runs, self.floor = window, ratio, runs, floor
        self.reason, self.what, self.unit, self.dt = reason, what, unit, dt
        self._n = 0
        self._peak = 0.0
        self.prev = math.inf
        self.streak = 0
        self.history: list[float] = []  # the peaks of the streak (for the message)

    def add(self, x: float) -> bool:
        if x > self._peak:
            self._peak = x
        self._n += 1
        if self._n < self.window:
            return False
        peak, self._n, self._peak = self._peak, 0, 0.0
        if peak >= self.ratio * self.prev and peak > self.floor:
            self.streak += 1
            self.history.append(peak)
            if len(self.history) > self.runs + 1:
                del self.history[0]
        else:
            self.streak = 0
            self.history = [peak]
        self.prev = peak
        return self.streak >= self.runs

    def message(self) -> str:
        peaks = ", ".join(f"{p:.4g}" for p in self.history)
        span = f"{self.window * self.dt * 1e3:.3g} ms" if self.dt else f"{self.window} cycles"
        return (f"{self.what} grew at least {self.ratio:g}x in each of {self.runs} blocks of {span} "
                f"(peaks {peaks}{self.unit})")


class Timeout:
    """Trips when nothing was :meth:`feed`-ed for more than ``timeout`` of a count that only
    grows: the clock's nanoseconds, or events of another kind (e.g. samples received, so that a
    stall of this process, in which both stopped, does not count). ``unit`` [s] per count is for
    the message."""

    def __init__(self, timeout: int, reason: ExitReason, what: str = "event", now: int = 0,
                 unit: float = 1e-9, per: str = ""):
        self.timeout, self.reason, self.what, self.unit, self.per = int(timeout), reason, what, unit, per
        self.last = now

    def feed(self, now: int) -> None:
        self.last = now

    def expired(self, now: int) -> bool:
        return now - self.last > self.timeout

    def message(self) -> str:
        per = f" ({self.timeout} {self.per})" if self.per else ""
        return f"no {self.what} for more than {self.timeout * self.unit:.3g} s{per}"


class Periodic:
    """A housekeeping slot: ``due(now)`` is true once every ``every_ns`` (never more often,
    never bursting after a stall), e.g. a heartbeat to the amplifier."""

    def __init__(self, every_ns: int, now_ns: int = 0):
        self.every = int(every_ns)
        self.next = now_ns + self.every
        self.fired = 0

    def due(self, now_ns: int) -> bool:
        if now_ns < self.next:
            return False
        self.next += self.every
        if self.next <= now_ns:  # after a stall: once now, then a whole period on
            self.next = now_ns + self.every
        self.fired += 1
        return True
