"""Fine meshes load (issue 14): the structural rigid-body check replaces the relative eigenvalue
test that refused 40- and 60-element cantilevers; refined rigs match their exact references."""
from __future__ import annotations

import numpy as np
import pytest

from plant_emulator.model import modal, rig as rigmod
from plant_emulator.model.beam import Support, build
from plant_emulator.model.materials import ALUMINIUM, STEEL

from beam_reference import cantilever_frequencies

W, T, L = 0.0125, 0.0021, 0.15
BETA_L = np.array([1.875104, 4.694091, 7.854757, 10.995541])


def uniform_rig(n_el: int, supports: str = "[[support]]\nnode = 1\n", extra: str = "") -> str:
    return f"""
[beam]
width = {W}
mass_matrix = "consistent"
[[beam.segment]]
length = {L}
thickness = {T}
material = "steel"
elements = {n_el}
{supports}
{extra}
"""


@pytest.mark.parametrize("n_el", [40, 60, 100, 200])
def test_fine_uniform_cantilevers_load_and_match_beta_l(n_el):
    r = rigmod.loads(uniform_rig(n_el))
    f = modal.analyse(build(r.beam), 4).frequencies_hz
    EI = STEEL.youngs_modulus * W * T**3 / 12
    rhoA = STEEL.density * W * T
    exact = BETA_L**2 / L**2 * np.sqrt(EI / rhoA) / (2 * np.pi)
    # Hermite elements converge as h^4: at 40 elements mode 4 is inside 1e-5; 1e-4 leaves room for
    # the six-digit beta L values and the eigen-solver's round-off at 400 DOFs.
    np.testing.assert_allclose(f, exact, rtol=1e-4)


def test_papers_beam_with_pzt_on_element_1_at_22_elements_loads():
    r = rigmod.loads(uniform_rig(22, extra='[[actuator]]\nelement = 1\nmaterial = "PZT"\nthickness = 0.0042\n'))
    assert r.beam.n_elements == 22 and r.beam.actuators[0].element == 1


def test_stepped_steel_aluminium_36_elements_matches_the_transfer_matrix():
    text = f"""
[beam]
width = {W}
mass_matrix = "consistent"
[[beam.segment]]
length = 0.08
thickness = 0.003
material = "steel"
elements = 18
[[beam.segment]]
length = 0.07
thickness = 0.0015
material = "aluminium"
elements = 18
[[support]]
node = 1
"""
    r = rigmod.loads(text)
    fe = modal.analyse(build(r.beam), 4).omega
    segs = [(m.youngs_modulus * W * t**3 / 12, m.density * W * t, length)
            for length, t, m in ((0.08, 0.003, STEEL), (0.07, 0.0015, ALUMINIUM))]
    exact = cantilever_frequencies(segs, 4, omega_max=fe[3] * 1.1)
    # 18 Hermite elements per step: mode 4 inside 1e-4 of the exact solution (h^4 convergence).
    np.testing.assert_allclose(fe, exact, rtol=1e-4)


@pytest.mark.parametrize("n_el", [3, 200])
@pytest.mark.parametrize("supports, left", [
    ([Support(1)], 0),  # cantilever
    ([Support(1, ("y",)), Support(-1, ("y",))], 0),  # simply supported
    ([Support(1, ("y",))], 1),  # pinned at one end: turns about it
    ([Support(1, ("theta",))], 1),  # slides
    ([Support(1, ("theta",)), Support(-1, ("theta",))], 1),  # slides, however many theta restraints
    ([], 2),
])
def test_rigid_body_motions_counted_structurally(n_el, supports, left):
    x = np.linspace(0.0, L, n_el + 1)
    sup = [Support(s.node if s.node > 0 else n_el + 1, s.fix) for s in supports]
    assert rigmod.rigid_body_motions(x, sup) == left


def test_one_pin_is_refused_and_two_close_pins_are_refused():
    with pytest.raises(rigmod.RigError, match="rigid-body"):
        rigmod.loads(uniform_rig(60, '[[support]]\nnode = 1\nfix = ["y"]\n'))
    # Pins 1 um apart on a 0.15 m beam (a 1 um first segment): a near-mechanism (design's LinAlgError).
    close = uniform_rig(10, '[[support]]\nnode = 1\nfix = ["y"]\n[[support]]\nnode = 2\nfix = ["y"]\n').replace(
        "[[beam.segment]]", '[[beam.segment]]\nlength = 1e-6\nthickness = 0.0021\nmaterial = "steel"\n'
                            'elements = 1\n[[beam.segment]]', 1)
    with pytest.raises(rigmod.RigError, match="pins are"):
        rigmod.loads(close)
    # ... while pins at both ends of the same mesh load.
    rigmod.loads(uniform_rig(500, '[[support]]\nnode = 1\nfix = ["y"]\n[[support]]\nnode = 501\nfix = ["y"]\n'))
