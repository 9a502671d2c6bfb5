"""Sensors read what the geometry says (static beam theory), then the ADC's noise, steps and
saturation."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from plant_emulator.model import rig as rigmod, truth as truthmod
from plant_emulator.model.composite import CompositeSection
from plant_emulator.model.rig import Sensor
from plant_emulator.model.sensors import ADC, SensorBank

ALL_STRAIN = tuple(Sensor("strain", element=e, surface=s) for e in (1, 2, 3) for s in ("bottom", "top"))
TIP = Sensor("displacement", node=4)


def _bank(name, refine=1):
    r = rigmod.load(name)
    T = truthmod.build(r, dataclasses.replace(r.emulator_config, refine=refine))
    return r, T, SensorBank(T, ALL_STRAIN + (TIP,))


def _static_q(T, volts=(), node_forces=None, tip_moment=0.0):
    """Static modal displacements q = g / w^2 (all modes kept, so exact)."""
    g = np.zeros(T.n_modes)
    if len(volts):
        g += T.Bv @ np.asarray(volts, float)
    if node_forces is not None:
        g += T.Bn @ np.asarray(node_forces, float)
    if tip_moment:
        g += T.modal.phi_full.T @ T.beam.load_vector(T.beam.n_nodes, moment=tip_moment)
    return g / T.omega**2


def _section_z(sec):
    """(D, t2): neutral axis height above the host's lower edge, host thickness."""
    if isinstance(sec, CompositeSection):
        return sec.neutral_axis, sec.host.thickness
    return sec.thickness / 2, sec.thickness


@pytest.mark.parametrize("refine", [1, 4])
def test_tip_moment_gives_uniform_moment_strains(refine):
    """A tip couple M0 bends every section with M = M0: curvature M0/EI_e (sagging), so the
    lower surface reads +D M0/EI and the upper one -(t2 - D) M0/EI, each with its own section."""
    r, T, bank = _bank("steel-cantilever", refine)
    M0 = 1e-3
    true = bank.C @ _static_q(T, tip_moment=M0)
    for i, s in enumerate(ALL_STRAIN):
        sec = T.beam.sections[(s.element - 1) * refine]
        D, t2 = _section_z(sec)
        z = -D if s.surface == "bottom" else t2 - D
        assert true[i] == pytest.approx(-z * M0 / sec.rigidity, rel=1e-9)
    assert true[0] > 0  # sagging stretches the lower surface


def test_tip_force_on_bare_cantilever():
    """Tip force P: y_tip = P L^3 / (3 EI); element e's mean curvature P (L - x_mid) / EI."""
    r, T, bank = _bank("steel-cantilever-bare")
    P, L = 0.1, 0.15
    EI = T.beam.sections[0].rigidity
    t = r.beam.segments[0].thickness
    true = bank.C @ _static_q(T, node_forces=[0, 0, 0, P])
    assert true[-1] == pytest.approx(P * L**3 / (3 * EI), rel=1e-9)
    for i, s in enumerate(ALL_STRAIN):
        x_mid = (s.element - 0.5) * L / 3
        kappa = P * (L - x_mid) / EI
        expect = (t / 2) * kappa if s.surface == "bottom" else -(t / 2) * kappa
        assert true[i] == pytest.approx(expect, rel=1e-9)


@pytest.mark.parametrize("refine", [1, 3])
def test_positive_voltage_hogs_its_element_only(refine):
    """The actuator on element 1 of the clamped beam: uniform curvature -Mf/EI_1 there, none
    beyond; the rest of the beam is carried rigidly: y_tip = k L1^2 / 2 + k L1 (L - L1)."""
    r, T, bank = _bank("steel-cantilever", refine)
    V = 100.0
    sec = T.beam.sections[0]
    Mf = sec.moment_per_volt * V
    k = -Mf / sec.rigidity
    true = bank.C @ _static_q(T, volts=[V])
    D, t2 = _section_z(sec)
    assert true[0] == pytest.approx(D * k, rel=1e-9)  # element 1 bottom: compressed
    assert true[0] < 0
    assert true[1] == pytest.approx(-(t2 - D) * k, rel=1e-9)
    assert np.allclose(true[2:6], 0.0, atol=1e-12 * abs(true[0]))
    L1, L = 0.05, 0.15
    assert true[-1] == pytest.approx(k * L1**2 / 2 + k * L1 * (L - L1), rel=1e-9)


def test_displacement_sensor_reads_nodal_deflection():
    r, T, bank = _bank("steel-cantilever")
    q = np.linspace(1e-5, -3e-6, T.n_modes)
    full = T.modal.phi_full @ q
    got = SensorBank(T, tuple(Sensor("displacement", node=n) for n in (1, 2, 3, 4))).C @ q
    assert np.allclose(got, full[0::2], rtol=0, atol=1e-15)


@pytest.mark.parametrize("wide", [False, True])
def test_adc_quantises_and_saturates(wide, monkeypatch):
    if wide:  # the numpy path for wide sensor banks must read the same
        monkeypatch.setattr(ADC, "VECTOR_MIN", 0)
    adc = ADC([0.0, 0.0, 0.0], [1e-3, 0.0, 0.25], [1.0, 1.0, 2.0])
    x = np.array([0.12345, 0.12345, 0.3])
    out = adc.convert(x)
    assert out[0] == pytest.approx(0.123, abs=1e-15)
    assert out[1] == 0.12345  # no declared resolution: unrounded
    assert out[2] == 0.25
    out = adc.convert(np.array([3.0, -7.0, -2.6]))
    assert list(out) == [1.0, -1.0, -2.0] and adc.saturated == 3
    rng = np.random.default_rng(1)
    xs = rng.uniform(-0.9, 0.9, 2000)
    errs = [adc.convert(np.array([v, 0, 0]))[0] - v for v in xs]
    assert max(abs(e) for e in errs) <= 0.5e-3 + 1e-15  # round to nearest step


@pytest.mark.parametrize("wide", [False, True])
def test_adc_noise_has_the_declared_rms(wide, monkeypatch):
    if wide:
        monkeypatch.setattr(ADC, "VECTOR_MIN", 0)
    adc = ADC([1e-3, 2e-3], [0.0, 0.0], [1.0, 1.0], seed=7)
    vals = np.array([adc.convert(np.zeros(2)) for _ in range(20000)])
    # Sample std of 20000 Gaussian draws: relative standard error 1/sqrt(2 N) = 0.5 %; 3 % is 6 sigma.
    assert np.std(vals, axis=0) == pytest.approx([1e-3, 2e-3], rel=0.03)
    assert np.abs(np.mean(vals, axis=0)).max() < 6 * 2e-3 / np.sqrt(20000)
