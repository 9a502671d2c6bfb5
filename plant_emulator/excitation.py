"""External loads on the beam: impulse, sine, chirp and band-limited random at a rig node.

Every source gives the force [N] to hold over a step ``[t, t + dt)``, chosen so the held
(zero-order-hold) force carries what the continuous load would over that step:
- impulse: the rectangle's overlap with the step over ``dt`` (so its impulse ``A T`` [N s] is
  exact at any rate, even when ``T`` is not a multiple of ``dt``);
- sine: the exact mean of ``A sin(2 pi f t)`` over the step;
- chirp (linear sweep ``f0 -> f1`` over ``T``): the value at the step's midpoint;
- random: Gaussian white noise through a 4th-order Butterworth low-pass at ``f`` Hz, scaled so its
  RMS is ``A``, held (the noise is generated at the step rate, as a DAC would).
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Source:
    """A load at ``node`` (1-based rig node) from ``start`` [s] for ``duration`` [s] (inf =
    until stopped)."""

    node: int
    amplitude: float
    start: float = 0.0
    duration: float = math.inf

    def active(self, t: float, dt: float) -> bool:
        return t + dt > self.start and t < self.start + self.duration

    def finished(self, t: float) -> bool:
        return t >= self.start + self.duration

    def force(self, t: float, dt: float) -> float:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass
class Impulse(Source):
    """Rectangular pulse of ``amplitude`` [N] for ``duration`` [s]."""

    duration: float = 1e-3

    def force(self, t: float, dt: float) -> float:
        lo = max(t, self.start)
        hi = min(t + dt, self.start + self.duration)
        return self.amplitude * max(0.0, hi - lo) / dt


@dataclass
class Sine(Source):
    """``amplitude`` [N] sine at ``frequency`` [Hz], phase 0 at ``start``."""

    frequency: float = 100.0

    def force(self, t: float, dt: float) -> float:
        lo = max(t, self.start) - self.start
        hi = min(t + dt, self.start + self.duration) - self.start
        if hi <= lo:
            return 0.0
        w = 2.0 * math.pi * self.frequency
        # Mean over the whole step of the part of the sine inside it.
        return self.amplitude * (math.cos(w * lo) - math.cos(w * hi)) / (w * dt)


@dataclass
class Chirp(Source):
    """Linear sweep from ``frequency`` to ``frequency_end`` [Hz] over ``duration`` [s]."""

    duration: float = 1.0
    frequency: float = 100.0
    frequency_end: float = 1000.0

    def force(self, t: float, dt: float) -> float:
        tm = t + 0.5 * dt - self.start
        if not 0.0 <= tm < self.duration:
            return 0.0
        k = (self.frequency_end - self.frequency) / self.duration
        return self.amplitude * math.sin(2.0 * math.pi * (self.frequency * tm + 0.5 * k * tm * tm))


@dataclass
class Random(Source):
    """Band-limited Gaussian noise of RMS ``amplitude`` [N] below ``frequency`` [Hz]; ``dt``
    [s] is the rate it is generated at (the emulator's step)."""

    frequency: float = 100.0
    dt: float = 2e-4
    seed: int = 0
    _sos: list = field(default_factory=list, repr=False)
    _state: list = field(default_factory=list, repr=False)
    _rng: random.Random = field(default=None, repr=False)
    _gain: float = field(default=1.0, repr=False)

    def __post_init__(self) -> None:
        from scipy import signal

        nyq = 0.5 / self.dt
        fc = min(self.frequency, 0.95 * nyq)
        sos = signal.butter(4, fc / nyq, output="sos")
        self._sos = [tuple(float(c) for c in row) for row in sos]
        self._state = [[0.0, 0.0] for _ in self._sos]
        self._rng = random.Random(self.seed)
        # Output RMS of unit white noise = sqrt(sum of the impulse response squared).
        imp = np.zeros(1 << 15)
        imp[0] = 1.0
        h = signal.sosfilt(sos, imp)
        self._gain = self.amplitude / math.sqrt(float(np.sum(h * h)))

    def force(self, t: float, dt: float) -> float:
        if not self.active(t, dt):
            return 0.0
        x = self._rng.gauss(0.0, 1.0) * self._gain
        for (b0, b1, b2, _a0, a1, a2), s in zip(self._sos, self._state):
            # Transposed direct form II, one biquad per section.
            y = b0 * x + s[0]
            s[0] = b1 * x - a1 * y + s[1]
            s[1] = b2 * x - a2 * y
            x = y
        return x


def from_rig(ex, node: int, dt: float) -> Source | None:
    """The rig's ``[excitation]`` as a source (``None`` for kind "none"). Sine and random run
    until stopped; ``duration`` is the pulse length of an impulse and the sweep of a chirp."""
    kind = ex.kind
    if kind == "none":
        return None
    if kind == "impulse":
        return Impulse(node, ex.amplitude, ex.start, ex.duration)
    if kind == "sine":
        return Sine(node, ex.amplitude, ex.start, math.inf, ex.frequency)
    if kind == "chirp":
        return Chirp(node, ex.amplitude, ex.start, ex.duration, ex.frequency, ex.frequency_end)
    if kind == "random":
        return Random(node, ex.amplitude, ex.start, math.inf, ex.frequency, dt, ex.seed)
    raise ValueError(f"unknown excitation kind {kind!r}")


class Excitation:
    """The active sources; writes the nodal forces to hold over each step."""

    def __init__(self, n_nodes: int, dt: float):
        self.n_nodes, self.dt = n_nodes, dt
        self.sources: list[Source] = []
        self.started = 0  # sources ever added
        self._dirty = False  # forces are nonzero somewhere and must be cleared

    def add(self, source: Source) -> None:
        if not 1 <= source.node <= self.n_nodes:
            raise ValueError(f"node {source.node} does not exist (nodes 1..{self.n_nodes})")
        self.sources.append(source)
        self.started += 1

    def stop(self) -> None:
        """Stop every source (STOP_EXCITATION)."""
        self.sources.clear()

    def forces(self, t: float, out, dt: float | None = None) -> float:
        """Write the forces [N] per node (0-based index = node - 1) to hold over ``[t, t + dt)``
        (default: one step) into ``out``; returns their sum (for logging)."""
        dt = self.dt if dt is None else dt
        if not self.sources:
            if self._dirty:
                for i in range(self.n_nodes):
                    out[i] = 0.0
                self._dirty = False
            return 0.0
        for i in range(self.n_nodes):
            out[i] = 0.0
        total = 0.0
        keep = []
        for s in self.sources:
            f = s.force(t, dt)
            out[s.node - 1] += f
            total += f
            if not s.finished(t + dt):
                keep.append(s)
        self.sources = keep
        self._dirty = True
        return total
