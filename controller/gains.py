"""Modal LQR gains of the IMSC closed form, eqs. (21)-(23).

For one mode ``u'' + w^2 u = f`` with state ``z = [w u, u']`` and cost
``int (w^2 |z|^2 + R f^2) dt`` the Riccati solution is ``P = [[., g1], [g1, g2]]`` and the optimal
force is ``f = -(g1 w u + g2 u') / R`` with

    g1 = -w R + sqrt((w R)^2 + w^2 R)                       (22)
    g2 = sqrt(2 R w g1 + w^2 R)                             (23, w_1 read as w_i)

The closed loop is ``u'' + (g2/R) u' + (w^2 + g1 w / R) u = 0``.
"""
from __future__ import annotations

import numpy as np


def modal_gains(omega: np.ndarray, R: float) -> tuple[np.ndarray, np.ndarray]:
    """(g1, g2) per mode for frequencies ``omega`` [rad/s] and weighting ``R`` (> 0)."""
    w = np.asarray(omega, float)
    if R <= 0:
        raise ValueError(f"weighting factor R must be positive, got {R}")
    # -wR + sqrt(w^2R^2 + w^2 R) written without cancellation for large R.
    g1 = w * R / (1.0 + np.sqrt(1.0 + 1.0 / R)) * (1.0 / R)
    g2 = np.sqrt(2 * R * w * g1 + w**2 * R)
    return g1, g2


def feedback_rows(omega: np.ndarray, R: float) -> tuple[np.ndarray, np.ndarray]:
    """Gains on ``u`` and ``u'``: ``f = -(kp u + kv u')`` with ``kp = g1 w / R``, ``kv = g2 / R``."""
    g1, g2 = modal_gains(omega, R)
    return g1 * np.asarray(omega) / R, g2 / R


def closed_loop_poles(omega: np.ndarray, R: float) -> np.ndarray:
    """Continuous closed-loop poles (n, 2) of each controlled mode."""
    kp, kv = feedback_rows(omega, R)
    w = np.asarray(omega, float)
    disc = np.sqrt((kv / 2) ** 2 - (w**2 + kp) + 0j)
    return np.stack([-kv / 2 + disc, -kv / 2 - disc], axis=1)


def damping_ratio(omega: np.ndarray, R: float) -> np.ndarray:
    """Closed-loop damping ratio of each mode when controlled all the time."""
    kp, kv = feedback_rows(omega, R)
    w = np.asarray(omega, float)
    return kv / (2 * np.sqrt(w**2 + kp))


def discrete_feedback_rows(omega: np.ndarray, R: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The sampled-data counterpart of :func:`feedback_rows`: per mode, the LQR gains of the
    zero-order-hold model of ``u'' + w^2 u = f`` at step ``dt`` [s] for the same cost
    ``int (w^2 (w^2 u^2 + u'^2) + R f^2) dt`` (weights times ``dt``, the usual first-order
    discretisation of the cost). As ``dt -> 0`` they tend to the paper's gains; at a few samples
    per period they keep the damping the continuous gains would lose to the hold."""
    import scipy.linalg

    from plant_emulator.discretize import modal_input_matrix, modal_state_matrix, zoh

    w = np.asarray(omega, float)
    kp, kv = np.empty_like(w), np.empty_like(w)
    for i, wi in enumerate(w):
        Ad, Bd = zoh(modal_state_matrix(np.array([wi])), modal_input_matrix(np.array([[1.0]])), dt)
        Q = wi**2 * np.diag([wi**2, 1.0]) * dt
        P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, np.array([[R * dt]]))
        k = np.linalg.solve(R * dt + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        kp[i], kv[i] = k[0, 0], k[0, 1]
    return kp, kv
