"""Excitation sources: what each holds over a step carries the continuous load's impulse."""
from __future__ import annotations

import math

import numpy as np
import pytest

from plant_emulator.excitation import Chirp, Excitation, Impulse, Random, Sine


@pytest.mark.parametrize("dt", [2e-4, 3e-4, 1e-4 / 3])
def test_impulse_carries_its_impulse_at_any_rate(dt):
    p = Impulse(node=4, amplitude=0.1, start=0.00037, duration=1e-3)
    total = sum(p.force(k * dt, dt) * dt for k in range(int(0.01 / dt)))
    assert total == pytest.approx(0.1 * 1e-3, rel=1e-12)
    assert max(p.force(k * dt, dt) for k in range(100)) <= 0.1 + 1e-15


def test_sine_step_means_integrate_exactly():
    f, A, dt = 137.0, 0.2, 2e-4
    s = Sine(node=2, amplitude=A, start=0.001, duration=0.05, frequency=f)
    acc, ref = 0.0, []
    for k in range(0, 400):
        acc += s.force(k * dt, dt) * dt
        t = (k + 1) * dt - 0.001
        t = min(max(t, 0.0), 0.05)
        ref.append((acc, A * (1 - math.cos(2 * math.pi * f * t)) / (2 * math.pi * f)))
    assert all(a == pytest.approx(b, abs=1e-15) for a, b in ref)


def test_chirp_sweeps_its_band():
    c = Chirp(node=4, amplitude=1.0, start=0.0, duration=1.0, frequency=10.0, frequency_end=110.0)
    dt = 1e-5
    x = np.array([c.force(k * dt, dt) for k in range(100000)])
    # A linear sweep 10 -> 110 Hz over 1 s makes (10 + 110) / 2 = 60 cycles: 120 zero crossings.
    crossings = np.count_nonzero(np.diff(np.signbit(x)))
    assert abs(crossings - 120) <= 1


def test_random_is_band_limited_with_the_declared_rms():
    dt, fc, A = 1e-4, 200.0, 0.05
    r = Random(node=4, amplitude=A, frequency=fc, dt=dt, seed=3)
    x = np.array([r.force(k * dt, dt) for k in range(200000)])
    # 200000 samples of noise correlated over ~1/(2 fc) = 25 steps: ~8000 independent ones,
    # relative standard error of the RMS ~ 1/sqrt(2 * 8000) < 1 %; 5 % is safe.
    assert np.sqrt(np.mean(x * x)) == pytest.approx(A, rel=0.05)
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(len(x), dt)
    # 4th-order Butterworth: -48 dB at 4 fc; the power above 4 fc is a tiny fraction.
    assert spec[f > 4 * fc].sum() < 1e-3 * spec.sum()


@pytest.mark.parametrize("fc, dt", [(200.0, 1e-4), (500.0, 2e-4), (2400.0, 2e-4), (5000.0, 2e-4), (5.0, 1e-4)])
def test_random_filter_is_scipys_butterworth_without_scipy(fc, dt):
    """The closed-form design (no scipy in the emulator's loop) equals scipy's ``butter(4)``:
    the same frequency response, and the exact noise gain equals the sum of scipy's squared
    impulse response. Tolerances: rounding (1e-12); 1e-9 for the 5 Hz filter, whose poles sit
    within 3e-3 of z = 1 (the Lyapunov solve loses digits by its condition number, ~1e6)."""
    from scipy import signal

    from plant_emulator.excitation import butter4_sos, noise_gain

    sos = butter4_sos(fc, dt)
    ref = signal.butter(4, min(fc, 0.95 * 0.5 / dt) / (0.5 / dt), output="sos")
    _, h = signal.sosfreqz(sos, 2048)
    _, h_ref = signal.sosfreqz(ref, 2048)
    tol = 1e-9 if fc < 10 else 1e-12
    assert np.max(np.abs(h - h_ref)) < tol
    imp = np.zeros(1 << 18)
    imp[0] = 1.0
    g = signal.sosfilt(ref, imp)
    assert noise_gain(sos) == pytest.approx(float(np.sum(g * g)), rel=1e3 * tol)


def test_a_random_command_does_not_stall_the_emulator():
    """Designing the RANDOM filter is a closed form: well under a period's worth of work per
    command, and scipy is not imported (it took 0.5 s inside the emulator's loop)."""
    import subprocess
    import sys

    code = ("import sys, time; from plant_emulator.excitation import Random; t = time.perf_counter(); "
            "Random(4, 0.1, 0.0, 1.0, 500.0, 2e-4, 0); print(time.perf_counter() - t, 'scipy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[1] == "False"
    assert float(out[0]) < 0.05  # measured 0.1-1 ms (scipy: 0.5 s); 50 ms leaves room for a loaded host


def test_excitation_writes_node_forces_and_retires_finished_sources():
    ex = Excitation(n_nodes=4, dt=1e-3)
    ex.add(Impulse(node=4, amplitude=0.1, start=0.0, duration=2e-3))
    ex.add(Impulse(node=2, amplitude=-0.3, start=0.001, duration=1e-3))
    out = [9.0] * 4
    assert ex.forces(0.0, out) == pytest.approx(0.1) and out == [0.0, 0.0, 0.0, 0.1]
    ex.forces(0.001, out)
    assert out == [0.0, -0.3, 0.0, 0.1]
    ex.forces(0.002, out)
    assert out == [0.0, 0.0, 0.0, 0.0] and not ex.sources
    with pytest.raises(ValueError):
        ex.add(Impulse(node=5, amplitude=1.0))
