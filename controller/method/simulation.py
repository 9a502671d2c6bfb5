"""Offline closed-loop simulation by exact discretisation.

The plant is the modal model of the FE beam (all its modes unless truncated), stepped exactly
with a zero-order hold at the control step ``dt``: the law is evaluated on the sampled modal
state, its moments are converted to volts by eq. (7), clamped to the actuator's limits, and held
for the step. External loads are integrated exactly too: a rectangular pulse by splitting the
steps it starts or ends in, a sinusoid through the exact step response to ``sin`` and ``cos``.
There is no explicit integration anywhere, so the free undamped response conserves energy to
rounding.

Simulations are batched: several *members* (different loads, or different actuator
placements of the same size) share ``dt`` and the step count and advance together, one numpy
call per operation per step. That is what makes frequency sweeps and placement searches cheap.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh
from plant_emulator.model.modal import ModalModel

from controller.method.laws import ModalLaw


@dataclass(frozen=True)
class Load:
    """External transverse force at ``node`` (1-based): ``kind`` "none", "impulse" (``amplitude``
    N held for ``duration`` s from ``start`` s) or "sine" (``amplitude`` N at ``frequency`` Hz,
    ``amplitude * sin(2 pi f (t - start))`` from ``start``; only ``start = 0`` is supported)."""

    kind: str = "impulse"
    node: int = 4
    amplitude: float = 0.1
    duration: float = 1e-3
    frequency: float = 100.0
    start: float = 0.0


@dataclass
class Member:
    """One simulation: a plant, an optional law (None = uncontrolled), a load, clamps."""

    plant: ModalModel
    law: ModalLaw | None
    load: Load
    damping: float = 0.0
    clamp: np.ndarray | None = None  # (m,) [V]; default the actuators' material clamps


@dataclass
class SimResult:
    """Sampled histories at ``t`` (N,): modal state ``U``, ``U_dot`` (N, n_plant), nodal deflections
    ``delta`` and velocities ``delta_dot`` on the free DOFs (N, n_free) [m or rad], applied moments
    ``F`` (N, m) [N m] and voltages ``v`` (N, m) [V], active ``window`` (N,), and per actuator the
    number of clamped samples ``clamped`` (m,)."""

    t: np.ndarray
    dt: float
    U: np.ndarray
    U_dot: np.ndarray
    F: np.ndarray
    v: np.ndarray
    window: np.ndarray
    clamped: np.ndarray
    member: Member
    delta: np.ndarray = field(init=False)
    delta_dot: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        phi = self.member.plant.phi
        self.delta = self.U @ phi.T
        self.delta_dot = self.U_dot @ phi.T

    @property
    def free_dofs(self) -> np.ndarray:
        return self.member.plant.beam.free

    @property
    def nodal_actuator_loads(self) -> np.ndarray:
        """Actuator loads on the free DOFs (N, n_free) [N m]: the ``F_i`` of eqs. (27)-(28)."""
        return self.F @ self.member.plant.beam.actuator_loads_free.T

    def translation_columns(self) -> np.ndarray:
        """Columns of ``delta`` that are deflections y (the rest are rotations)."""
        return np.flatnonzero(self.free_dofs % 2 == 0)

    def node_of_column(self) -> np.ndarray:
        return self.free_dofs // 2 + 1


def control_step(omega_max: float) -> float:
    """Eq. (29): ``dt = (1/10) 2 pi / omega_max`` [s]."""
    return 0.1 * 2 * np.pi / omega_max


def _pulse_contributions(A: np.ndarray, bf: np.ndarray, load: Load, dt: float, n_steps: int):
    """Exact state increments of a rectangular pulse, keyed by step index."""
    t0, t1 = load.start, load.start + load.duration
    out: dict[int, np.ndarray] = {}
    k0, k1 = int(np.floor(t0 / dt + 1e-12)), int(np.ceil(t1 / dt - 1e-12))
    full_G = None
    for k in range(k0, min(k1, n_steps)):
        a = max(t0 - k * dt, 0.0)
        b = min(t1 - k * dt, dt)
        if b <= a:
            continue
        if a == 0.0 and b == dt:
            if full_G is None:
                _, full_G = zoh(A, bf[:, None], dt)
            inc = full_G[:, 0]
        else:
            _, G = zoh(A, bf[:, None], b - a)
            inc = scipy.linalg.expm(A * (dt - b)) @ G[:, 0]
        out[k] = inc * load.amplitude
    return out


def _sine_gains(A: np.ndarray, bf: np.ndarray, omega_f: float, dt: float):
    """(Gs, Gc): a step's exact response to ``sin(W(t_k + tau))`` is ``Gs sin(W t_k) + Gc cos(W t_k)``."""
    S = A.shape[0]
    aug = np.zeros((S + 2, S + 2))
    aug[:S, :S] = A
    aug[:S, S] = bf  # load = amplitude * s(t)
    aug[S, S + 1] = omega_f  # s' = W c
    aug[S + 1, S] = -omega_f  # c' = -W s
    E = scipy.linalg.expm(aug * dt)
    # From (s, c) = (1, 0) s(tau) = cos(W tau); from (0, 1) s(tau) = sin(W tau).
    return E[:S, S], E[:S, S + 1]


def _loop_single(X, Fh, clamped, Ad, Bu, K, Phi, sched, inv_mpv, mpv, vlim, pulses, sine_s, sine_c, sine_w,
                 dt, controlled) -> None:
    """The step loop for one member, on 2-D arrays (the batch's fancy indexing costs more than
    the arithmetic here). Fills ``X``, ``Fh`` and ``clamped`` in place."""
    x = np.zeros(X.shape[1])
    for k in range(X.shape[0]):
        X[k] = x
        if controlled:
            w = sched[k]
            F = -(K[w] @ x)
            v = F * inv_mpv
            over = np.abs(v) > vlim
            if over.any():
                clamped += over
                F = np.clip(v, -vlim, vlim) * mpv
                x = Ad @ x + Bu @ F
            else:
                x = Phi[w] @ x
            Fh[k] = F
        else:
            x = Ad @ x
        inc = pulses.get(k)
        if inc is not None:
            x = x + inc[0]
        if sine_s is not None:
            tk = k * dt
            x = x + sine_s * np.sin(sine_w * tk) + sine_c * np.cos(sine_w * tk)


def simulate(members: list[Member], dt: float, horizon: float) -> list[SimResult]:
    """Run all ``members`` for ``horizon`` [s] at control step ``dt`` [s] (batched)."""
    n_steps = int(round(horizon / dt))
    if n_steps < 1:
        raise ValueError("horizon shorter than one step")
    nb = len(members)
    sizes = {(m.plant.n_modes, m.plant.B.shape[1]) for m in members}
    if len(sizes) != 1:
        raise ValueError("members of one batch must share the number of plant modes and actuators")
    n_p, n_act = sizes.pop()
    S = 2 * n_p

    Ad = np.empty((nb, S, S))
    Bu = np.empty((nb, S, n_act))
    mpv = np.ones((nb, n_act))
    vlim = np.full((nb, n_act), np.inf)
    K_all, schedules = [], np.zeros((nb, n_steps), dtype=int)
    pulses: dict[int, np.ndarray] = {}
    sine = np.zeros((nb, 2, S))
    sine_w = np.zeros(nb)
    for b, mem in enumerate(members):
        p = mem.plant
        A = modal_state_matrix(p.omega, mem.damping)
        Ad[b], Bu[b] = zoh(A, modal_input_matrix(p.B), dt)
        if n_act:
            mpv[b] = p.beam.moment_per_volt
            vlim[b] = p.beam.material_clamp if mem.clamp is None else mem.clamp
        if mem.law is not None:
            n_c = mem.law.n_modes
            if n_c > n_p:
                raise ValueError("the law models more modes than the plant has")
            stack = np.zeros((len(mem.law.windows), n_act, S))
            g = mem.law.gains_stack()
            stack[:, :, :n_c] = g[:, :, :n_c]  # K acts on [U_1..U_nc, U'_1..U'_nc]
            stack[:, :, n_p:n_p + n_c] = g[:, :, n_c:]
            K_all.append(stack)
            schedules[b] = mem.law.window_schedule(n_steps, dt)
        else:
            K_all.append(np.zeros((1, n_act, S)))
        ld = mem.load
        if ld.kind != "none" and ld.amplitude != 0.0:
            bf = np.concatenate([np.zeros(n_p), p.modal_load(p.beam.load_vector(ld.node, force=1.0))])
            if ld.kind == "impulse":
                for k, inc in _pulse_contributions(A, bf, ld, dt, n_steps).items():
                    pulses.setdefault(k, np.zeros((nb, S)))[b] += inc
            elif ld.kind == "sine":
                if ld.start != 0.0:
                    raise ValueError("sinusoidal loads start at t = 0")
                sine_w[b] = 2 * np.pi * ld.frequency
                sine[b, 0], sine[b, 1] = _sine_gains(A, bf * ld.amplitude, sine_w[b], dt)
            else:
                raise ValueError(f"offline simulation supports impulse and sine loads, not {ld.kind!r}")
    n_win = max(k.shape[0] for k in K_all)
    K = np.zeros((nb, n_win, n_act, S))
    for b, k in enumerate(K_all):
        K[b, : k.shape[0]] = k
    has_sine = bool(np.any(sine_w))
    controlled = any(m.law is not None for m in members)

    X = np.empty((nb, n_steps, S))
    Fh = np.zeros((nb, n_steps, n_act))
    clamped = np.zeros((nb, n_act), dtype=int)
    inv_mpv = 1.0 / mpv
    # Unclamped steps use the closed-loop map of their window, Phi_w = Ad - Bu K_w: one product a step.
    Phi = Ad[:, None] - Bu[:, None] @ K  # (nb, W, S, S)
    sine_s, sine_c = sine[:, 0], sine[:, 1]
    if nb == 1:
        _loop_single(X[0], Fh[0], clamped[0], Ad[0], Bu[0], K[0], Phi[0], schedules[0], inv_mpv[0], mpv[0],
                     vlim[0], pulses, sine_s[0] if has_sine else None, sine_c[0], sine_w[0], dt, controlled and n_act > 0)
    else:
        x = np.zeros((nb, S))
        rows = np.arange(nb)
        for k in range(n_steps):
            X[:, k] = x
            if controlled and n_act:
                w = schedules[:, k]
                F = -np.matmul(K[rows, w], x[:, :, None])[:, :, 0]
                v = F * inv_mpv
                over = np.abs(v) > vlim
                if over.any():
                    clamped += over
                    F = np.clip(v, -vlim, vlim) * mpv
                    x = np.matmul(Ad, x[:, :, None])[:, :, 0] + np.matmul(Bu, F[:, :, None])[:, :, 0]
                else:
                    x = np.matmul(Phi[rows, w], x[:, :, None])[:, :, 0]
                Fh[:, k] = F
            else:
                x = np.matmul(Ad, x[:, :, None])[:, :, 0]
            inc = pulses.get(k)
            if inc is not None:
                x += inc
            if has_sine:
                tk = k * dt
                x += sine_s * np.sin(sine_w * tk)[:, None] + sine_c * np.cos(sine_w * tk)[:, None]

    t = np.arange(n_steps) * dt
    out = []
    for b, mem in enumerate(members):
        out.append(SimResult(t, dt, X[b, :, :n_p], X[b, :, n_p:], Fh[b], Fh[b] * inv_mpv[b],
                             schedules[b], clamped[b], mem))
    return out
