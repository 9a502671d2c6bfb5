"""Voltage excitations for a commissioning sweep: periodic multisine, periodic chirp, random.

A plan is a sampled voltage sequence per actuator at the loop rate: the value ``s[j]`` is the
voltage held over ``[t_j, t_j+1)`` (the runtime commands it after sample ``j - 1``). Periodic
signals (multisine with Schroeder phases, linear chirp repeated) put their power on the lines
``k / T`` of one period ``T``, so whole periods analysed with a rectangular window have no leakage
(structural-dynamics practice for lightly damped structures). Random excitation is band-limited
Gaussian noise, analysed with a Hann window and 50 % overlap (Welch).

Every signal is ramped in and out (raised cosine) and scaled so its largest value is exactly
``level`` [V]; the level may not exceed :data:`MAX_CLAMP_FRACTION` of the actuator's clamp.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

KINDS = ("multisine", "chirp", "random")

#: The largest peak excitation, as a fraction of the actuator's voltage clamp.
MAX_CLAMP_FRACTION = 0.5


@dataclass
class Plan:
    """``kind``; ``dt`` [s]; ``period`` samples per period (segment length for random); ``band``
    (f1, f2) [Hz]; ``level`` peak [V]; ``ramp`` samples of fade in/out; ``settle`` periods discarded
    after the ramp (transient); ``periods`` periods analysed; ``m`` actuators (periodic signals drive
    them in turn, random drives all at once with independent noise)."""

    kind: str
    dt: float
    period: int
    band: tuple[float, float]
    level: float
    ramp: int
    settle: int
    periods: int
    m: int = 1
    seed: int = 0
    blocks: list = field(default_factory=list)  # per block: (first, last analysed sample, actuator or -1)

    @property
    def df(self) -> float:
        return 1.0 / (self.period * self.dt)

    def block_length(self) -> int:
        return 2 * self.ramp + (self.settle + self.periods) * self.period

    def voltages(self) -> np.ndarray:
        """The whole sequence (N, m) [V], ``s[0] = 0``; fills :attr:`blocks`."""
        rng = np.random.default_rng(self.seed)
        L = self.block_length()
        self.blocks = []
        if self.kind == "random":
            out = np.zeros((L + 1, self.m))
            for a in range(self.m):
                out[1:, a] = self.level * _envelope(L, self.ramp) * _unit(random_noise(L, self.dt, self.band, rng))
            first = 1 + self.ramp + self.settle * self.period
            self.blocks.append((first, first + self.periods * self.period, -1))
            return out
        one = multisine(self.period, self.dt, self.band, rng) if self.kind == "multisine" else \
            periodic_chirp(self.period, self.dt, self.band)
        reps = int(np.ceil(L / self.period)) + 1
        # Start the periodic signal so that the analysed periods begin on a period boundary.
        offset = (-(self.ramp + 1)) % self.period
        tiled = np.tile(one, reps + 1)[offset:offset + L]
        block = self.level * _envelope(L, self.ramp) * tiled / np.max(np.abs(one))
        out = np.zeros((self.m * L + 1, self.m))
        for a in range(self.m):
            start = 1 + a * L
            out[start:start + L, a] = block
            first = start + self.ramp + self.settle * self.period
            self.blocks.append((first, first + self.periods * self.period, a))
        return out


def excited_lines(period: int, dt: float, band: tuple[float, float]) -> np.ndarray:
    """Indices ``k`` of the DFT lines ``k / (period dt)`` inside ``band`` (never DC or Nyquist)."""
    df = 1.0 / (period * dt)
    k = np.arange(1, period // 2)
    f = k * df
    return k[(f >= band[0]) & (f <= band[1])]


def multisine(period: int, dt: float, band: tuple[float, float], rng=None) -> np.ndarray:
    """One period of a flat-spectrum multisine on the band's lines, Schroeder phases (low crest factor)."""
    k = excited_lines(period, dt, band)
    if k.size == 0:
        raise ValueError("the band holds no frequency line of the period: widen the band or lengthen the period")
    K = len(k)
    X = np.zeros(period // 2 + 1, complex)
    X[k] = np.exp(-1j * np.pi * np.arange(K) * (np.arange(K) + 1) / K)
    return np.fft.irfft(X, n=period)


def periodic_chirp(period: int, dt: float, band: tuple[float, float]) -> np.ndarray:
    """One period of a linear sweep from band[0] to band[1]; repeated, it is periodic."""
    T = period * dt
    t = np.arange(period) * dt
    f0, f1 = band
    # Integer cycles per period keep the repetition continuous.
    ph = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / T * t**2)
    cycles = np.round((f0 + f1) / 2 * T)
    return np.sin(ph * cycles / max((f0 + f1) / 2 * T, 1e-12))


def random_noise(n: int, dt: float, band: tuple[float, float], rng) -> np.ndarray:
    """Gaussian noise band-limited to ``band`` (an ideal FFT mask over the whole record)."""
    x = rng.standard_normal(n)
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(n, dt)
    X[(f < band[0]) | (f > band[1])] = 0.0
    return np.fft.irfft(X, n=n)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.max(np.abs(x))


def _envelope(n: int, ramp: int) -> np.ndarray:
    e = np.ones(n)
    if ramp > 0:
        r = 0.5 - 0.5 * np.cos(np.pi * np.arange(ramp) / ramp)
        e[:ramp] = r
        e[n - ramp:] = r[::-1]
    return e
