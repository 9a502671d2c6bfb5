"""The bench piezo amplifier's output stage: clamp, first-order bandwidth and slew rate.

Each step the target voltage (already accepted by the safety logic) is clamped to the
channel's limit, passed through a first-order low-pass of -3 dB bandwidth ``fc`` (discretised
exactly for a target held over the step: ``alpha = 1 - exp(-2 pi fc dt)``) and the change per
step is limited to ``slew_rate * dt``. The result is held over the step (the plant's ZOH input)
and clamped again, so no code path can put more than the limit on a piezo.

Plain floats: an amplifier has a handful of channels and numpy's per-call overhead would cost
more than the arithmetic.
"""
from __future__ import annotations

import math
from typing import Sequence


class Amplifier:
    """``limits`` [V] per channel (> 0); ``slew_rate`` [V/s] (0 = unlimited); ``bandwidth``
    [Hz] (0 = unlimited); ``dt`` [s] the step."""

    def __init__(self, limits: Sequence[float], dt: float, slew_rate: float = 0.0,
                 bandwidth: float = 0.0):
        self.limits = [float(v) for v in limits]
        if not all(math.isfinite(v) and v > 0 for v in self.limits):
            raise ValueError(f"amplifier limits must be finite and > 0 V, got {limits!r}")
        self.m = len(self.limits)
        self.dt = float(dt)
        self.max_step = slew_rate * dt if slew_rate > 0 else math.inf  # [V per step]
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * bandwidth * dt) if bandwidth > 0 else 1.0
        self.output = [0.0] * self.m
        self.peak = 0.0  # largest |output| ever applied [V]

    def update(self, target: Sequence[float]) -> list[float]:
        """Advance one step towards ``target`` [V]; returns the output to hold [V]."""
        out, lim, a, ds = self.output, self.limits, self.alpha, self.max_step
        for j in range(self.m):
            t = target[j]
            L = lim[j]
            if not t <= L:  # also catches NaN: a NaN target drives 0 V
                t = L if t > L else 0.0
            elif t < -L:
                t = -L
            v = out[j]
            d = a * (t - v)
            if d > ds:
                d = ds
            elif d < -ds:
                d = -ds
            v += d
            # Defensive: rounding can never carry the output past its limit.
            if v > L:
                v = L
            elif v < -L:
                v = -L
            out[j] = v
            if abs(v) > self.peak:
                self.peak = abs(v)
        return out

    def zero(self) -> None:
        """Drop every output to 0 V at once (e-stop, watchdog: the output stage is disabled)."""
        for j in range(self.m):
            self.output[j] = 0.0
