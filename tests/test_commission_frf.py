"""The FRF estimator against analytic responses: one mode, the exact sampled (ZOH) model with its
one-sample delay, a pure delay, dropped segments, and Welch's H1 with random excitation."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from controller.commission import frf as frfmod
from plant_emulator.model.modal_model import ModalModel
from controller.commission.sweep_signals import MAX_CLAMP_FRACTION, Plan

DT = 2e-4  # 5 kHz, the built-in rigs' loop rate


def one_mode(f_hz=150.0, zeta=0.01, b=2.0, c=(1e-6, -3e-7)) -> ModalModel:
    return ModalModel([2 * np.pi * f_hz], [zeta], [[b]], np.array(c).reshape(-1, 1))


def simulate(model: ModalModel, u: np.ndarray) -> np.ndarray:
    """The exact ZOH response (scipy's dlsim, an independent stepper): ``y_k = C x_k`` with ``u_k``
    held over ``[t_k, t_k+1)``, so ``y`` lags ``u`` by one sample."""
    A, B, C = model.discrete(DT)
    _, y, _ = signal.dlsim(signal.StateSpace(A, B, C, np.zeros((C.shape[0], B.shape[1])), dt=DT), u)
    return y


@pytest.mark.parametrize("kind", ["multisine", "chirp"])
def test_periodic_h1_is_the_exact_sampled_response(kind):
    """Periodic excitation, whole periods, rectangular window: H1 equals C (zI - A)^-1 B on every
    excited line (magnitude and phase) to round-off once the transient has decayed. The transient
    decays as exp(-zeta w t): with zeta 0.02 at 150 Hz over the 2 discarded periods (0.4 s) it is
    down by exp(-7.5) ~ 5e-4, so 1e-3 relative is the tolerance."""
    m = one_mode(zeta=0.02)
    plan = Plan(kind, DT, 1000, (20.0, 1000.0), 100.0, 200, 2, 3)
    v = plan.voltages()
    assert np.max(np.abs(v)) == pytest.approx(100.0)
    y = simulate(m, v)
    est = frfmod.estimate(plan, v, y, np.ones(len(v), bool))
    ref = m.frf(est.f, DT)
    err = np.abs(est.H - ref) / np.max(np.abs(ref))
    assert np.max(err) < 1e-3, np.max(err)
    # Against the continuous response the sampled one lags by the hold's half sample, -180 f dt
    # degrees (-36 deg at 1 kHz; exact to O((w dt)^2) away from the resonance): the phase is the
    # sampled system's, not the continuous one's.
    hi = est.f > 600
    cont = m.frf(est.f[hi])
    lag = np.degrees(np.angle(est.H[hi, 0, 0] / cont[:, 0, 0]))
    np.testing.assert_allclose(lag, -180 * est.f[hi] * DT, atol=1.5)
    assert np.nanmin(est.coherence) > 0.999
    assert est.segments == [3] and est.dropped == [0]


def test_pure_delay_phase():
    """y_k = u_k-1 (a one-sample delay) has H = exp(-j w dt): unit magnitude, phase -360 f dt degrees."""
    plan = Plan("multisine", DT, 500, (10.0, 2400.0), 1.0, 0, 1, 2)  # one period settles the delay line
    v = plan.voltages()
    y = np.vstack([[0.0], v[:-1]])
    est = frfmod.estimate(plan, v, y, np.ones(len(v), bool))
    np.testing.assert_allclose(np.abs(est.H[:, 0, 0]), 1.0, atol=1e-9)
    np.testing.assert_allclose(est.H[:, 0, 0], np.exp(-2j * np.pi * est.f * DT), atol=1e-9)


def test_missed_samples_are_left_out_not_filled():
    """30 % of the samples lost at random (a loaded host): each position of the period is averaged
    over the periods that measured it, so H stays exact; a position lost in every period is a
    hole, counted. Corrupting the lost samples' values changes nothing (they are never read)."""
    m = one_mode(zeta=0.05)
    plan = Plan("multisine", DT, 1000, (20.0, 1000.0), 10.0, 100, 1, 6)
    v = plan.voltages()
    y = simulate(m, v)
    rng = np.random.default_rng(1)
    ok = rng.random(len(v)) > 0.3
    first = plan.blocks[0][0]
    for p in range(6):
        ok[first + p * 1000 + 123] = False  # one position lost in every period
    y_bad = y.copy()
    y_bad[~ok] = np.nan
    est = frfmod.estimate(plan, v, y_bad, ok)
    assert est.segments == [6] and est.dropped[0] >= 1
    y_bad[~ok] = 1e3
    est2 = frfmod.estimate(plan, v, y_bad, ok)
    np.testing.assert_array_equal(est.H, est2.H)
    ref = m.frf(est.f, DT)
    # The one filled hole (of 1000 positions) is the only error: below 1e-3 of the peak.
    assert np.max(np.abs(est.H - ref)) < 1e-3 * np.abs(ref).max()
    est_all = frfmod.estimate(plan, v, y, np.ones(len(v), bool))
    assert est_all.dropped == [0]
    np.testing.assert_allclose(est_all.H, ref, atol=1e-9 * np.abs(ref).max())


def test_welch_h1_with_random_excitation():
    """Random excitation, Hann window, 50 % overlap: leakage biases H1 near a resonance by about
    the window's spread over the half-power band, a bias that falls with the line spacing: on a
    mode with zeta 0.05 (half-power band 15 Hz) it measured 12 % of the peak with 5 Hz lines, 4 %
    with 2.5 Hz, 2.4 % with 1.25 Hz lines (used here, 12 lines in the half-power band). Noise-free,
    the coherence of a linear system is 1 up to that leakage."""
    m = one_mode(zeta=0.05)
    plan = Plan("random", DT, 4000, (20.0, 1000.0), 50.0, 200, 1, 15, seed=3)
    v = plan.voltages()
    y = simulate(m, v)
    est = frfmod.estimate(plan, v, y, np.ones(len(v), bool))
    ref = m.frf(est.f, DT)
    inner = (est.f > 40) & (est.f < 900)
    err = np.abs(est.H - ref)[inner] / np.max(np.abs(ref))
    assert np.max(err) < 0.035, np.max(err)
    assert np.min(est.coherence[inner]) > 0.95


def test_plan_never_exceeds_its_level_and_ramps():
    for kind in ("multisine", "chirp", "random"):
        plan = Plan(kind, DT, 800, (50.0, 900.0), 42.0, 300, 1, 2, m=2)
        v = plan.voltages()
        assert np.max(np.abs(v)) <= 42.0 + 1e-12
        assert v[0].tolist() == [0.0, 0.0] and np.all(np.abs(v[-1]) < 1e-3 * 42)
        assert np.max(np.abs(v[:20])) < 0.02 * 42  # ramped in (raised cosine over 300 samples)
    assert 0 < MAX_CLAMP_FRACTION <= 0.5


def test_modal_model_response_matches_python_control():
    """ModalModel.frf (closed form per mode) against python-control's frequency response of the
    same discrete state space (an independent evaluation of C (zI - A)^-1 B), and the continuous
    one against control.ss of the continuous modal model."""
    import control

    m = ModalModel(2 * np.pi * np.array([150.0, 800.0, 1700.0]), [0.003, 0.01, 0.02],
                   [[1.5, -0.2], [-3.0, 0.7], [0.4, 2.0]], np.array([[1e-6, 2e-7, -5e-7], [3e-6, -1e-6, 4e-7]]))
    f = np.array([10.0, 149.0, 151.0, 640.0, 1700.0, 2400.0])
    A, B, C = m.discrete(DT)
    ref = control.ss(A, B, C, np.zeros((2, 2)), DT).frequency_response(2 * np.pi * f).complex  # (p, m, nf)
    np.testing.assert_allclose(m.frf(f, DT), np.moveaxis(ref, 2, 0), rtol=1e-9, atol=1e-20)
    n = 3
    Ac = np.block([[np.zeros((n, n)), np.eye(n)], [-np.diag(m.omega**2), -np.diag(2 * m.zeta * m.omega)]])
    refc = control.ss(Ac, np.vstack([np.zeros((n, 2)), m.Bv]), np.hstack([m.C, np.zeros((2, n))]),
                      np.zeros((2, 2))).frequency_response(2 * np.pi * f).complex
    np.testing.assert_allclose(m.frf(f), np.moveaxis(refc, 2, 0), rtol=1e-9, atol=1e-20)


def test_known_force_psd_is_the_emulators_random_force():
    """The force-to-sensor magnitude of `sweep --control on` divides the readings' PSD by the
    emulator's RANDOM force PSD, computed, not measured: check it against the Welch PSD of the
    emulator's own source over 100 s (400 segments of 0.5 s: 5 % standard error per line, so 15 %
    on the median over the band's lines is far outside chance)."""
    from plant_emulator.excitation import Random

    src = Random(1, 0.05, 0.0, float("inf"), 800.0, DT, seed=4)
    x = np.array([src.force(k * DT, DT) for k in range(500_000)])
    f, S, used = frfmod.output_psd(x[:, None], np.ones(len(x), bool), 2500, DT)
    ref = frfmod.random_force_psd(f, 0.05, 800.0, DT)
    band = (f > 20) & (f < 700)
    ratio = S[band, 0] / ref[band]
    assert abs(np.median(ratio) - 1) < 0.03, np.median(ratio)
    assert np.all(np.abs(ratio - 1) < 0.3)
    assert np.sqrt(np.sum(S[:, 0]) * (f[1] - f[0])) == pytest.approx(0.05, rel=0.03)  # the RMS is the amplitude


def test_modal_model_discretisation_is_the_matrix_exponential():
    """The closed-form ZOH the reference responses above are built on equals the matrix
    exponential of the continuous modal model (scipy's expm, plant_emulator.model.discretize.zoh), for
    three damped modes and two actuators at the loop's step: an independent check, to 1e-12."""
    from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh

    w = 2 * np.pi * np.array([150.0, 800.0, 1700.0])
    zeta = np.array([0.003, 0.01, 0.05])
    Bv = np.array([[1.0, -0.5], [0.3, 2.0], [-1.2, 0.7]])
    m = ModalModel(w, zeta, Bv, np.eye(3))
    A, B, _ = m.discrete(DT)
    Ae, Be = zoh(modal_state_matrix(w, zeta), modal_input_matrix(Bv), DT)
    np.testing.assert_allclose(A, Ae, rtol=0, atol=1e-12 * np.abs(Ae).max())
    np.testing.assert_allclose(B, Be, rtol=0, atol=1e-12 * np.abs(Be).max())
