"""Linear stability of a sampled, time-shared modal law on a plant.

Over one full time-sharing cycle the closed loop (clamp inactive) is the product of the
per-step maps ``Phi_w = Ad - Bd K_w`` in schedule order: the *monodromy* matrix. The loop is
asymptotically stable iff its spectral radius is below 1. ``delay_steps = 1`` models a law whose
output is applied one sample after its measurement (as in the real-time loop).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh
from plant_emulator.model.modal import ModalModel

from controller.method.laws import ModalLaw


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


#: Candidate intervals of the offline study's scan (docs/STUDY.md's results were computed with 14).
STUDY_CANDIDATES = 14
#: Candidate intervals of the runtime design's scan: each candidate there costs a whole-loop
#: evaluation per timing (nominal, 1..late_samples late, missed cycles), so fewer.
RUNTIME_CANDIDATES = 12


def interval_steps_candidates(n_windows: int, omega_1: float, dt: float, n: int = STUDY_CANDIDATES) -> np.ndarray:
    """Candidate time-sharing intervals in whole loop steps of ``dt`` [s]: from one step up to the
    one whose full cycle of ``n_windows`` windows spans two periods of the fundamental ``omega_1``
    [rad/s], ``n`` of them spaced geometrically (rounded, duplicates removed). The one scan of the
    study (:func:`choose_interval`) and of the runtime design (:func:`controller.method.runtime_design.build`)."""
    top = max(1, int(np.ceil(2 * (2 * np.pi / omega_1) / (max(n_windows, 1) * dt))))
    return np.unique(np.round(np.geomspace(1, top, n)).astype(int))


def scan_intervals(n_windows: int, omega_1: float, dt: float, evaluate, rate, tiers=(), n: int = STUDY_CANDIDATES):
    """The interval scan shared by the study and the runtime design: every candidate of
    :func:`interval_steps_candidates` is evaluated once (``evaluate(steps)``, any result), and the
    best by ``rate(result)`` (a decay rate [1/s], larger is better) is chosen among the candidates
    of the first of ``tiers`` (predicates on the result, tried in order) that admits any, else
    among all. Returns ``(best_steps, [(steps, result), ...])``.

    Why a scan: the stability of a time-shared loop depends on the interval in a way no simple rule
    captures (switching near modal periods pumps energy into the modes, as in parametric
    resonance); the scan over the paper's cases (docs/STUDY.md) shows fixed rules of 1 or 10 steps
    leave a third of them unstable. Ties go to the shorter interval (the first in the scan)."""
    scan = [(int(c), evaluate(int(c))) for c in interval_steps_candidates(n_windows, omega_1, dt, n)]
    pool = scan
    for ok in tiers:
        held = [x for x in scan if ok(x[1])]
        if held:
            pool = held
            break
    best = max(pool, key=lambda x: rate(x[1]))
    return best[0], scan


def interval_candidates(law: ModalLaw, omega_1: float, dt: float, n: int = STUDY_CANDIDATES) -> np.ndarray:
    """Candidate time-sharing intervals [s] (:func:`interval_steps_candidates` times ``dt``)."""
    return interval_steps_candidates(len(law.windows), omega_1, dt, n) * dt


def choose_interval(plant: ModalModel, law: ModalLaw, dt: float, damping: float = 0.0,
                    delay_steps: int = 0) -> tuple[ModalLaw, list[tuple[float, Stability]]]:
    """The law with the candidate interval whose time-shared loop decays fastest (largest
    ``decay_rate`` of the cycle map), and the whole scan (:func:`scan_intervals`, no tiers: the
    study reports unstable cases as they are). A law with one window is returned as is; with it
    the study leaves only the over-aggressive R = 1 unstable."""
    from dataclasses import replace

    if len(law.windows) == 1:
        return replace(law, interval=dt), []
    best, scan = scan_intervals(len(law.windows), plant.omega[0], dt,
                                lambda c: check(plant, replace(law, interval=float(c * dt)), dt, damping, delay_steps),
                                lambda st: st.decay_rate, n=STUDY_CANDIDATES)
    return replace(law, interval=float(best * dt)), [(float(c * dt), st) for c, st in scan]
