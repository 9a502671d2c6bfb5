"""Independent references for the FE tests: exact Euler-Bernoulli solutions.

The transfer matrix of a uniform segment maps the state ``[y, theta, M, Q]`` (deflection,
slope, bending moment EI y'', shear EI y''') across its length exactly, using the Krylov
functions of ``beta x`` with ``beta^4 = rho A omega^2 / EI``. No FE code is used here.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import brentq


def segment_transfer(omega: float, EI: float, rhoA: float, L: float) -> np.ndarray:
    beta = (rhoA * omega**2 / EI) ** 0.25
    u = beta * L
    S = (np.cosh(u) + np.cos(u)) / 2
    T = (np.sinh(u) + np.sin(u)) / 2
    U = (np.cosh(u) - np.cos(u)) / 2
    V = (np.sinh(u) - np.sin(u)) / 2
    b = beta
    return np.array([
        [S, T / b, U / (b**2 * EI), V / (b**3 * EI)],
        [b * V, S, T / (b * EI), U / (b**2 * EI)],
        [EI * b**2 * U, EI * b * V, S, T / b],
        [EI * b**3 * T, EI * b**2 * U, b * V, S],
    ])


def cantilever_frequencies(segments: list[tuple[float, float, float]], n: int,
                           omega_max: float, grid: int = 20000) -> np.ndarray:
    """First ``n`` natural frequencies [rad/s] of a stepped cantilever clamped at x = 0.

    ``segments``: (EI [N m^2], rho A [kg/m], length [m]) from the clamp outwards.
    """
    def det(omega: float) -> float:
        T = np.eye(4)
        for EI, rhoA, L in segments:
            T = segment_transfer(omega, EI, rhoA, L) @ T
        # Clamp: y = theta = 0, unknown M0, Q0. Free end: M = Q = 0.
        sub = T[2:, 2:]
        d = np.linalg.det(sub)
        return d / (1.0 + np.abs(T).max() ** 2)  # tame cosh growth; keeps the sign

    w = np.linspace(omega_max * 1e-4, omega_max, grid)
    vals = np.array([det(x) for x in w])
    roots = []
    for i in np.flatnonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0):
        roots.append(brentq(det, w[i], w[i + 1], xtol=1e-12, rtol=1e-13))
        if len(roots) == n:
            break
    return np.array(roots)
