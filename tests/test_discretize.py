"""Exact discretisation against the closed-form single-mode solution."""
import numpy as np
import pytest

from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh


@pytest.mark.parametrize("zeta", [0.0, 0.02, 0.3])
def test_zoh_matches_analytic_step_and_free_response(zeta):
    w, dt = 2 * np.pi * 137.0, 1e-4
    A = modal_state_matrix(np.array([w]), zeta)
    Ad, Bd = zoh(A, modal_input_matrix(np.array([[1.0]])), dt)
    wd = w * np.sqrt(1 - zeta**2)
    e = np.exp(-zeta * w * dt)
    # Free response from u(0)=1, u'(0)=0 and from u(0)=0, u'(0)=1 (textbook).
    u_from_u = e * (np.cos(wd * dt) + zeta * w / wd * np.sin(wd * dt))
    u_from_v = e * np.sin(wd * dt) / wd
    assert Ad[0, 0] == pytest.approx(u_from_u, rel=1e-12)
    assert Ad[0, 1] == pytest.approx(u_from_v, rel=1e-12)
    # Step response to a unit modal force from rest: (1 - e (cos + zeta w/wd sin)) / w^2.
    assert Bd[0, 0] == pytest.approx((1 - u_from_u) / w**2, rel=1e-10)
    assert Bd[1, 0] == pytest.approx(u_from_v, rel=1e-10)
