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
        # Closed form, no scipy: a RANDOM command designs this inside the emulator's loop, where
        # importing scipy.signal and filtering a 32768-sample impulse stalled it for 0.5 s.
        self._sos = butter4_sos(self.frequency, self.dt)
        self._state = [[0.0, 0.0] for _ in self._sos]
        self._rng = random.Random(self.seed)
        self._gain = self.amplitude / math.sqrt(noise_gain(self._sos))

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


def butter4_sos(frequency: float, dt: float) -> list[tuple[float, ...]]:
    """A 4th-order Butterworth low-pass at ``frequency`` [Hz] (at most 0.95 of Nyquist) for the
    step ``dt`` [s], as two biquads ``(b0, b1, b2, 1, a1, a2)`` (scipy's ``sos`` layout): the
    analog prototype's pole pairs ``s^2 + 2 sin(theta) s + 1``, ``theta = pi/8, 3 pi/8``, through
    the bilinear transform with the cutoff pre-warped (``K = tan(pi f dt)``), unit gain at DC."""
    nyq = 0.5 / dt
    K = math.tan(math.pi * min(frequency, 0.95 * nyq) * dt)
    out = []
    for theta in (math.pi / 8, 3 * math.pi / 8):
        a = 2.0 * math.sin(theta)
        n = 1.0 / (1.0 + a * K + K * K)
        b0 = K * K * n
        out.append((b0, 2.0 * b0, b0, 1.0, 2.0 * (K * K - 1.0) * n, (1.0 - a * K + K * K) * n))
    return out


def noise_gain(sos) -> float:
    """The sum of the squared impulse response of a cascade of biquads (the output variance for
    unit white noise), exact: ``D^2 + C P C'`` with ``P = A P A' + B B'`` of its state space."""
    A = np.zeros((0, 0))
    B = np.ones((0,))
    C = np.zeros((0,))
    D = 1.0
    for b0, b1, b2, _a0, a1, a2 in sos:
        # One biquad in transposed direct form II: y = s0 + b0 u, s0' = -a1 s0 + s1 + (b1 - a1 b0) u,
        # s1' = -a2 s0 + (b2 - a2 b0) u; fed by the cascade so far (x' = A x + B u, y = C x + D u).
        As = np.array([[-a1, 1.0], [-a2, 0.0]])
        Bs = np.array([b1 - a1 * b0, b2 - a2 * b0])
        n = A.shape[0]
        A2 = np.zeros((n + 2, n + 2))
        A2[:n, :n] = A
        A2[n:, :n] = np.outer(Bs, C)
        A2[n:, n:] = As
        A, B = A2, np.concatenate([B, Bs * D])
        C, D = np.concatenate([b0 * C, [1.0, 0.0]]), b0 * D
    n = A.shape[0]
    P = np.linalg.solve(np.eye(n * n) - np.kron(A, A), np.outer(B, B).ravel()).reshape(n, n)
    return float(D * D + C @ P @ C)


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
