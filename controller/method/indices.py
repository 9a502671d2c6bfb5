"""Performance indices of eqs. (25)-(28), sums over the sampled histories times ``dt``.

Reading used here (the paper's symbols are overloaded): ``delta`` is the vector of all free nodal
DOFs, deflections [m] and rotations [rad] alike, as eq. (26) sums ``i = 1..N`` over the degrees of
freedom; ``F_i`` in eqs. (27)-(28) is the actuators' nodal load on DOF ``i`` (the ``+/-Mf`` couples),
so ``U_E`` is the absolute power the actuators deliver into the beam. The placement cost of eq. (25),
``J = sum (q'^2 + R F_C^2) dt``, takes ``q`` as the same nodal DOF vector and ``F_C`` as the actuator
moments [N m].
"""
from __future__ import annotations

import numpy as np

from controller.method.simulation import SimResult


def displacement_index(r: SimResult) -> float:
    """U_d = sum_t sum_i delta_i^2 dt, eq. (26)."""
    return float(np.sum(r.delta**2) * r.dt)


def control_force_index(r: SimResult) -> float:
    """U_c = sum_t sum_i F_i^2 dt over the actuators' nodal loads, eq. (27)."""
    return float(np.sum(r.nodal_actuator_loads**2) * r.dt)


def control_energy_index(r: SimResult) -> float:
    """U_E = sum_t sum_i |delta_i' F_i| dt, eq. (28)."""
    return float(np.sum(np.abs(r.delta_dot * r.nodal_actuator_loads)) * r.dt)


def placement_cost(r: SimResult, R: float) -> float:
    """J = sum_t (sum_i delta_i'^2 + R sum_j F_j^2) dt, eq. (25)."""
    return float((np.sum(r.delta_dot**2) + R * np.sum(r.F**2)) * r.dt)


def summary(r: SimResult) -> dict:
    """Indices, peaks and clamp counts of one run, JSON-ready."""
    y = r.delta[:, r.translation_columns()]
    return {
        "U_d": displacement_index(r),
        "U_c": control_force_index(r),
        "U_E": control_energy_index(r),
        "peak_displacement_m": float(np.max(np.abs(y))) if y.size else 0.0,
        "peak_voltage_v": np.max(np.abs(r.v), axis=0).tolist() if r.v.size else [],
        "peak_moment_Nm": np.max(np.abs(r.F), axis=0).tolist() if r.F.size else [],
        "clamped_samples": int(np.sum(r.clamped)),
    }
