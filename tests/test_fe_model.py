"""FE model against analytic and independent references (issue 2)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate

from plant_emulator.model import beam as bm, modal
from plant_emulator.model.composite import CompositeSection, Section
from plant_emulator.model.materials import ALUMINIUM, PZT, STEEL, KYNAR, G1278

from beam_reference import cantilever_frequencies

W, T, L = 0.0125, 0.0021, 0.15
BETA_L = np.array([1.875104, 4.694091, 7.854757, 10.995541])


def uniform(n_el: int, mass: str, supports=(bm.Support(1),), material=STEEL) -> bm.BeamSpec:
    return bm.BeamSpec(W, (bm.Segment(L, T, material, n_el),), tuple(supports), (), mass)


def analytic_cantilever_hz(material=STEEL) -> np.ndarray:
    EI = material.youngs_modulus * W * T**3 / 12
    rhoA = material.density * W * T
    return BETA_L**2 / L**2 * np.sqrt(EI / rhoA) / (2 * np.pi)


@pytest.mark.parametrize("n_el", [20, 40])
def test_consistent_cantilever_matches_beta_l(n_el):
    f = modal.analyse(bm.build(uniform(n_el, "consistent")), 4).frequencies_hz
    # Hermite elements converge as h^4; 20 elements are far inside 0.1 % for mode 4.
    np.testing.assert_allclose(f, analytic_cantilever_hz(), rtol=1e-3)


def test_lumped_converges_from_below():
    exact = analytic_cantilever_hz()
    prev = np.zeros(4)
    for n_el in (8, 16, 32, 64):
        f = modal.analyse(bm.build(uniform(n_el, "lumped")), 4).frequencies_hz
        assert np.all(f < exact), (n_el, f, exact)
        assert np.all(f > prev), (n_el, f, prev)
        prev = f
    # At 64 elements the lumped model is within 0.5 % of the exact first four modes.
    np.testing.assert_allclose(prev, exact, rtol=5e-3)


def test_simply_supported_against_closed_form():
    spec = uniform(30, "consistent", supports=(bm.Support(1, ("y",)), bm.Support(31, ("y",))),
                   material=ALUMINIUM)
    f = modal.analyse(bm.build(spec), 4).omega
    EI = ALUMINIUM.youngs_modulus * W * T**3 / 12
    rhoA = ALUMINIUM.density * W * T
    n = np.arange(1, 5)
    exact = n**2 * np.pi**2 * np.sqrt(EI / (rhoA * L**4))
    np.testing.assert_allclose(f, exact, rtol=1e-4)


def test_modes_are_mass_normalised_and_diagonalise_k():
    spec = bm.BeamSpec(W, (bm.Segment(L, T, STEEL, 6),), (bm.Support(1),),
                       (bm.Actuator(2, PZT, 0.001), bm.Actuator(5, G1278, 0.002)), "consistent")
    model = bm.build(spec)
    mm = modal.analyse(model)
    np.testing.assert_allclose(mm.phi.T @ model.M_free @ mm.phi, np.eye(mm.n_modes), atol=1e-10)
    np.testing.assert_allclose(mm.phi.T @ model.K_free @ mm.phi, np.diag(mm.omega**2),
                               rtol=1e-9, atol=1e-9 * mm.omega.max() ** 2)
    assert np.all(np.diff(mm.omega) > 0)
    # B is the modal projection of the couple vectors: +1 at theta of the first node, -1 at the next.
    b = np.zeros(model.n_dof)
    b[bm.dof_index(2, "theta")], b[bm.dof_index(3, "theta")] = 1.0, -1.0
    np.testing.assert_allclose(mm.B[:, 0], mm.phi_full.T @ b)


@pytest.mark.parametrize("piezo,t1", [(PZT, 0.000525), (PZT, 0.0042), (KYNAR, 0.0042), (G1278, 0.0021)])
def test_composite_section_against_integration(piezo, t1):
    """Neutral axis, rigidity and moment per volt by integrating over the section's height."""
    sec = CompositeSection(Section(W, T, STEEL), piezo, t1)
    E = lambda z: piezo.youngs_modulus if z > T else STEEL.youngs_modulus  # noqa: E731
    first = sum(integrate.quad(lambda z: E(z) * z, a, b)[0] for a, b in [(0, T), (T, T + t1)])
    area = sum(integrate.quad(E, a, b)[0] for a, b in [(0, T), (T, T + t1)])
    D = first / area  # force balance, eq. (4)
    assert sec.neutral_axis == pytest.approx(D, rel=1e-12)
    EI = W * sum(integrate.quad(lambda z: E(z) * (z - D) ** 2, a, b)[0] for a, b in [(0, T), (T, T + t1)])
    assert sec.rigidity == pytest.approx(EI, rel=1e-10)
    # Eq. (7) equals the piezo stress E1 (d/t1) v times its area b t1 times its lever arm.
    v = 1.0
    stress = piezo.youngs_modulus * piezo.d31 / t1 * v
    lever = T + t1 / 2 - D
    assert sec.moment_per_volt == pytest.approx(stress * W * t1 * lever, rel=1e-12)


def test_voltage_limits_follow_table_1():
    # PZT 4.2 mm: depolarisation 1 MV/m * 4.2 mm = 4200 V; strength 45 MPa * t1 / (E1 d) = 11054 V.
    sec = CompositeSection(Section(W, T, STEEL), PZT, 0.0042)
    assert sec.voltage_limit == pytest.approx(4200.0)
    assert sec.voltage_limit_kind == "depolarisation"
    # Kynar: 30 MV/m * 4.2 mm = 126 kV, strength 33 MPa * 4.2 mm / (2 GPa * 23 pm/V) = 3.013 MV:
    # depolarisation binds too. G1278: 0.7 MV/m vs 47.5 MPa / (60 GPa * 270 pm/V) = 2.93 MV/m.
    assert CompositeSection(Section(W, T, STEEL), KYNAR, 0.0042).voltage_limit == pytest.approx(126e3)
    assert CompositeSection(Section(W, T, STEEL), G1278, 0.001).voltage_limit == pytest.approx(700.0)
    weak = PZT.__class__("weak", 139e9, 7500, d31=123e-12, max_field=1e9, tensile_strength=45e6)
    s = CompositeSection(Section(W, T, STEEL), weak, 0.001)
    assert s.voltage_limit == pytest.approx(45e6 * 0.001 / (139e9 * 123e-12))
    assert s.voltage_limit_kind == "strength"


def test_actuator_couple_gives_uniform_hogging_curvature():
    """Actuators on every element with equal moment M bend a cantilever to uniform curvature
    -M/EI: tip deflection -M L^2 / (2 EI), tip slope -M L / EI (exact for Hermite elements)."""
    n = 5
    acts = tuple(bm.Actuator(e, PZT, 0.001) for e in range(1, n + 1))
    model = bm.build(bm.BeamSpec(W, (bm.Segment(L, T, STEEL, n),), (bm.Support(1),), acts, "consistent"))
    M = 1e-3
    load = model.actuator_loads @ np.full(n, M)
    delta = np.zeros(model.n_dof)
    delta[model.free] = np.linalg.solve(model.K_free, load[model.free])
    EI = model.sections[0].rigidity
    assert delta[bm.dof_index(n + 1, "y")] == pytest.approx(-M * L**2 / (2 * EI), rel=1e-10)
    assert delta[bm.dof_index(n + 1, "theta")] == pytest.approx(-M * L / EI, rel=1e-10)


def test_stepped_two_material_beam_against_transfer_matrix():
    """A cantilever of a thick steel step then a thin aluminium step, against the exact
    transfer-matrix solution written in tests/beam_reference.py."""
    b = W
    s1 = (0.08, 0.003, STEEL)
    s2 = (0.07, 0.0015, ALUMINIUM)
    spec = bm.BeamSpec(b, (bm.Segment(s1[0], s1[1], s1[2], 30), bm.Segment(s2[0], s2[1], s2[2], 30)),
                       (bm.Support(1),), (), "consistent")
    fe = modal.analyse(bm.build(spec), 4).omega
    segs = [(m.youngs_modulus * b * t**3 / 12, m.density * b * t, length) for length, t, m in (s1, s2)]
    exact = cantilever_frequencies(segs, 4, omega_max=fe[3] * 1.1)
    assert exact.size == 4
    np.testing.assert_allclose(fe, exact, rtol=1e-4)


def test_transfer_matrix_reference_reproduces_beta_l():
    EI = STEEL.youngs_modulus * W * T**3 / 12
    rhoA = STEEL.density * W * T
    w = cantilever_frequencies([(EI, rhoA, L / 2), (EI, rhoA, L / 2)], 4, omega_max=2 * np.pi * 8000)
    np.testing.assert_allclose(w / (2 * np.pi), analytic_cantilever_hz(), rtol=1e-6)


def test_lumped_mass_is_the_papers_eq_12():
    spec = bm.BeamSpec(W, (bm.Segment(L, T, STEEL, 3),), (bm.Support(1),), (bm.Actuator(2, PZT, 0.0021),), "lumped")
    model = bm.build(spec)
    wb = STEEL.density * W * T
    wf = PZT.density * W * 0.0021
    Le = L / 3
    m = np.diag(model.M)
    # Node 2 takes half of element 1 (bare) and half of element 2 (with film).
    assert m[bm.dof_index(2, "y")] == pytest.approx((wb * Le + (wb + wf) * Le) / 2)
    assert m[bm.dof_index(2, "theta")] == pytest.approx((wb * Le**3 + (wb + wf) * Le**3) / 12)
    assert m[bm.dof_index(4, "theta")] == pytest.approx(wb * Le**3 / 12)
    assert m[0::2].sum() == pytest.approx(model.total_mass())
    assert np.count_nonzero(model.M - np.diag(m)) == 0


def test_refined_spec_keeps_the_structure():
    spec = bm.BeamSpec(W, (bm.Segment(L, T, STEEL, 3),), (bm.Support(1), bm.Support(3, ("y",))),
                       (bm.Actuator(2, PZT, 0.001),), "consistent")
    fine = spec.refined(4)
    assert fine.n_elements == 12
    assert fine.supports[1].node == 9
    assert [a.element for a in fine.actuators] == [5, 6, 7, 8]
    f0 = modal.analyse(bm.build(spec), 2).frequencies_hz
    f1 = modal.analyse(bm.build(fine), 2).frequencies_hz
    np.testing.assert_allclose(f0, f1, rtol=0.03)  # same beam, finer mesh: close but not equal


def test_free_beam_is_refused():
    model = bm.build(bm.BeamSpec(W, (bm.Segment(L, T, STEEL, 3),), (bm.Support(1, ("y",)),), (), "lumped"))
    with pytest.raises(ValueError, match="rigid-body"):
        modal.analyse(model)
