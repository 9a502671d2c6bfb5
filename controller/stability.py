"""Linear stability of a sampled, time-shared modal law on a plant.

Over one full time-sharing cycle the closed loop (clamp inactive) is the product of the
per-step maps ``Phi_w = Ad - Bd K_w`` in schedule order: the *monodromy* matrix. The loop is
asymptotically stable iff its spectral radius is below 1. ``delay_steps = 1`` models a law whose
output is applied one sample after its measurement (as in the real-time loop).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_emulator.discretize import modal_input_matrix, modal_state_matrix, zoh
from plant_emulator.modal import ModalModel

from .laws import ModalLaw


@dataclass(frozen=True)
class Stability:
    """``radius``: spectral radius of the cycle map; ``cycle_s``: its length [s];
    ``decay_rate``: -ln(radius)/cycle_s [1/s] (negative when unstable)."""

    radius: float
    cycle_s: float
    steps: int

    @property
    def stable(self) -> bool:
        return self.radius < 1.0

    @property
    def decay_rate(self) -> float:
        return -np.log(max(self.radius, 1e-300)) / self.cycle_s


def cycle_map(plant: ModalModel, law: ModalLaw, dt: float, damping: float = 0.0,
              delay_steps: int = 0, max_steps: int = 200000) -> tuple[np.ndarray, int]:
    """Monodromy matrix of one full cycle of ``law`` on ``plant`` at step ``dt`` [s]."""
    n_p, n_c = plant.n_modes, law.n_modes
    S = 2 * n_p
    Ad, Bd = zoh(modal_state_matrix(plant.omega, damping), modal_input_matrix(plant.B), dt)
    Ks = []
    for w in law.windows:
        K = np.zeros((law.n_actuators, S))
        K[:, :n_c] = w.K[:, :n_c]
        K[:, n_p:n_p + n_c] = w.K[:, n_c:]
        Ks.append(K)
    if len(law.windows) == 1:
        steps = 1
    else:
        steps = int(round(len(law.windows) * law.interval / dt))
        if steps > max_steps:
            raise ValueError("time-sharing cycle too long for the stability check")
    sched = law.window_schedule(steps, dt)
    m = law.n_actuators
    if delay_steps == 0:
        maps = [Ad - Bd @ K for K in Ks]
    else:
        # With a one-step delay the held moment is part of the state: z = [x, F_prev].
        maps = []
        for K in Ks:
            step = np.zeros((S + m, S + m))
            step[:S, :S] = Ad
            step[:S, S:] = Bd
            step[S:, :S] = -K
            maps.append(step)
    # The schedule is runs of one window: multiply run powers (log-time) instead of every step.
    P = np.eye(maps[0].shape[0])
    edges = np.flatnonzero(np.diff(sched)) + 1
    for run in np.split(sched, edges):
        P = np.linalg.matrix_power(maps[run[0]], len(run)) @ P
    return P, steps


def check(plant: ModalModel, law: ModalLaw, dt: float, damping: float = 0.0, delay_steps: int = 0) -> Stability:
    """Spectral radius of the cycle map."""
    P, steps = cycle_map(plant, law, dt, damping, delay_steps)
    rho = float(np.max(np.abs(np.linalg.eigvals(P))))
    return Stability(rho, steps * dt, steps)


def interval_candidates(law: ModalLaw, omega_1: float, dt: float, n: int = 14) -> np.ndarray:
    """Candidate time-sharing intervals [s], whole numbers of steps from one step up to the one
    whose full cycle spans two periods of the fundamental ``omega_1`` [rad/s], spaced
    geometrically."""
    W = len(law.windows)
    top = max(1, int(np.ceil(2 * (2 * np.pi / omega_1) / (W * dt))))
    steps = np.unique(np.round(np.geomspace(1, top, n)).astype(int))
    return steps * dt


def choose_interval(plant: ModalModel, law: ModalLaw, dt: float, damping: float = 0.0,
                    delay_steps: int = 0) -> tuple[ModalLaw, list[tuple[float, Stability]]]:
    """The law with the candidate interval whose time-shared loop decays fastest (largest
    ``decay_rate`` of the cycle map), and the whole scan. A law with one window is returned as is.

    Why: the stability of a time-shared loop depends on the interval in a way no simple rule
    captures (switching near modal periods pumps energy into the modes, as in parametric
    resonance); the scan over the paper's cases (docs/STUDY.md) shows fixed rules of 1 or 10 steps
    leave a third of them unstable, while this choice leaves only the over-aggressive R = 1."""
    from dataclasses import replace

    if len(law.windows) == 1:
        return replace(law, interval=dt), []
    scan = []
    for iv in interval_candidates(law, plant.omega[0], dt):
        cand = replace(law, interval=float(iv))
        scan.append((float(iv), check(plant, cand, dt, damping, delay_steps)))
    best = max(scan, key=lambda s: s[1].decay_rate)
    return replace(law, interval=best[0]), scan
