"""Exact zero-order-hold discretisation of the modal equations.

The continuous modal model is ``U'' + 2 zeta Omega U' + Omega^2 U = Bu u + Bf f`` with state
``x = [U, U']``. With inputs held constant over a step ``dt`` the discrete update
``x+ = Ad x + Bd u`` is exact (no integration error); ``Ad = expm(A dt)`` and
``Bd = int_0^dt expm(A s) ds B``, both from one matrix exponential of the augmented matrix.
"""
from __future__ import annotations

import numpy as np


def modal_state_matrix(omega: np.ndarray, zeta: float | np.ndarray = 0.0) -> np.ndarray:
    """Continuous state matrix A (2n, 2n) for modal frequencies ``omega`` [rad/s] and damping."""
    n = len(omega)
    z = np.broadcast_to(np.asarray(zeta, float), (n,))
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -np.diag(omega**2)
    A[n:, n:] = -np.diag(2 * z * omega)
    return A


def modal_input_matrix(modal_inputs: np.ndarray) -> np.ndarray:
    """Continuous input matrix (2n, k): the modal forces per unit input act on U''."""
    n, k = modal_inputs.shape
    return np.vstack([np.zeros((n, k)), modal_inputs])


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``x' = A x + B u`` over ``dt`` [s]."""
    n, k = B.shape
    aug = np.zeros((n + k, n + k))
    aug[:n, :n] = A * dt
    aug[:n, n:] = B * dt
    import scipy.linalg  # here, so the closed form below needs numpy only

    e = scipy.linalg.expm(aug)
    return e[:n, :n], e[:n, n:]


def zoh_coefficients(omega: np.ndarray, zeta: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """Closed-form ZOH update per mode over ``dt`` [s]: ``(a11, a12, a21, a22, b1, b2)`` with
    ``u+ = a11 u + a12 u' + b1 g`` and ``u'+ = a21 u + a22 u' + b2 g`` (underdamped modes)."""
    w = np.asarray(omega, float)
    z = np.asarray(zeta, float)
    wd = w * np.sqrt(1.0 - z**2)
    e = np.exp(-z * w * dt)
    c, s = np.cos(wd * dt), np.sin(wd * dt)
    a12 = e * s / wd
    a11 = e * c + z * w * a12
    a22 = e * c - z * w * a12
    a21 = -(w**2) * a12
    b1 = (1.0 - a11) / w**2
    b2 = a12  # velocity step response = displacement impulse response
    return a11, a12, a21, a22, b1, b2
