"""Amplifier output stage: clamp, slew rate and first-order bandwidth against closed forms."""
from __future__ import annotations

import math

import pytest

from plant_emulator.amplifier import Amplifier


def test_slew_rate_limits_the_ramp():
    amp = Amplifier([4200.0], dt=1e-4, slew_rate=1e5)  # 10 V per step
    outs = [amp.update([1000.0])[0] for _ in range(120)]
    assert outs[:3] == pytest.approx([10.0, 20.0, 30.0])
    assert outs[99] == pytest.approx(1000.0) and outs[-1] == pytest.approx(1000.0)
    assert max(b - a for a, b in zip([0.0] + outs, outs)) <= 10.0 + 1e-9


def test_bandwidth_is_a_first_order_lag():
    fc, dt = 1000.0, 1e-5
    amp = Amplifier([100.0], dt=dt, bandwidth=fc)
    outs = [amp.update([50.0])[0] for _ in range(400)]
    tau = 1 / (2 * math.pi * fc)
    for k in (1, 10, 100, 399):
        # Step response of 1 / (tau s + 1) sampled at (k + 1) dt: exact for a held target.
        assert outs[k] == pytest.approx(50.0 * (1 - math.exp(-(k + 1) * dt / tau)), rel=1e-12)


def test_clamp_and_nan_are_safe():
    amp = Amplifier([4200.0, 100.0], dt=2e-4)
    assert amp.update([1e9, -1e9]) == [4200.0, -100.0]
    assert amp.update([float("nan"), float("inf")]) == [0.0, 100.0]
    assert amp.peak == 4200.0
    amp.zero()
    assert amp.output == [0.0, 0.0]


def test_slew_and_bandwidth_together_never_overshoot_the_limit():
    amp = Amplifier([10.0], dt=1e-3, slew_rate=1e3, bandwidth=5.0)
    for k in range(2000):
        v = amp.update([1e6 if (k // 100) % 2 else -1e6])[0]
        assert abs(v) <= 10.0
