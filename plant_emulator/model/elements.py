"""Euler-Bernoulli beam element matrices, DOFs ordered ``[y_i, theta_i, y_i+1, theta_i+1]``.

``theta`` is dy/dx (positive counter-clockwise). Units: forces N, moments N m, lengths m.
"""
from __future__ import annotations

import numpy as np


def stiffness(rigidity: float, length: float) -> np.ndarray:
    """Element stiffness matrix [N/m, N, N m] of eq. (9) for rigidity EI [N m^2], length L [m]."""
    L = length
    return (rigidity / L**3) * np.array(
        [
            [12.0, 6 * L, -12.0, 6 * L],
            [6 * L, 4 * L**2, -6 * L, 2 * L**2],
            [-12.0, -6 * L, 12.0, -6 * L],
            [6 * L, 2 * L**2, -6 * L, 4 * L**2],
        ]
    )


def lumped_mass(mass_per_length: float, length: float) -> np.ndarray:
    """The paper's diagonal lumped mass, eq. (12), for one element.

    Each end node gets half the element's mass w L / 2 and a rotary inertia w L^3 / 12
    (the ``/2`` printed in J_1 is a typo for ``/12``: J_i sums w L^3 / 12 over adjacent elements).
    """
    w, L = mass_per_length, length
    m, j = w * L / 2.0, w * L**3 / 12.0
    return np.diag([m, j, m, j])


def consistent_mass(mass_per_length: float, length: float) -> np.ndarray:
    """Consistent (cubic Hermite) mass matrix for one element [kg, kg m, kg m^2]."""
    w, L = mass_per_length, length
    return (w * L / 420.0) * np.array(
        [
            [156.0, 22 * L, 54.0, -13 * L],
            [22 * L, 4 * L**2, 13 * L, -3 * L**2],
            [54.0, 13 * L, 156.0, -22 * L],
            [-13 * L, -3 * L**2, -22 * L, 4 * L**2],
        ]
    )


MASS_MATRICES = {"lumped": lumped_mass, "consistent": consistent_mass}

# Couple of a bonded actuator per unit moment (eq. 9): +Mf on the first node's rotation,
# -Mf on the second's. Positive moment = positive voltage = piezo expands = hogging.
ACTUATOR_COUPLE = np.array([0.0, 1.0, 0.0, -1.0])
