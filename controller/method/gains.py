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

    from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh

    w = np.asarray(omega, float)
    kp, kv = np.empty_like(w), np.empty_like(w)
    for i, wi in enumerate(w):
        Ad, Bd = zoh(modal_state_matrix(np.array([wi])), modal_input_matrix(np.array([[1.0]])), dt)
        Q = wi**2 * np.diag([wi**2, 1.0]) * dt
        P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, np.array([[R * dt]]))
        k = np.linalg.solve(R * dt + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        kp[i], kv[i] = k[0, 0], k[0, 1]
    return kp, kv


# ---------------------------------------------------------------------- delay-robust gains
#
# The runtime predicts one sample of delay away (the command computed from sample k is held from
# sample k+1 on). A setpoint that misses its step adds whole samples of delay the prediction does
# not know about. For a lightly damped mode that turns ``theta = w dt`` radians a sample, ``l``
# extra samples rotate the feedback's phase by ``l theta``; small-gain damping is proportional to
# the cosine of that phase error, so one feedback can damp the mode for every delay 0..L only if
# the phases 0, theta, ..., L theta fit in a half plane: ``L theta < pi``, i.e. ``f < f_s / (2 L)``.
# For L = 1 that is the Nyquist frequency itself; for L = 2 a quarter of the loop rate.


def _mode_zoh(w: float, dt: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh

    return zoh(modal_state_matrix(np.array([w]), zeta), modal_input_matrix(np.array([[1.0]])), dt)


def _loop_matrices(model: tuple[np.ndarray, np.ndarray], plant: tuple[np.ndarray, np.ndarray], kp, kv,
                   late: int) -> np.ndarray:
    """One cycle map per gain pair: the plant ``(Ap, Bp)`` holding the command ``late`` samples
    old, the command ``-K x_pred`` from the prediction on the model ``(Am, Bm)``. State
    ``[u, u', c_0 .. c_late]``."""
    (Am, Bm), (Ap, Bp) = model, plant
    kp, kv = np.atleast_1d(np.asarray(kp, float)), np.atleast_1d(np.asarray(kv, float))
    K = np.stack([kp, kv], axis=1)
    d = 3 + late
    M = np.zeros((len(kp), d, d))
    M[:, :2, :2] = Ap
    M[:, :2, 2 + late] = Bp[:, 0]
    M[:, 2, :2] = -K @ Am  # the command from the prediction x_k+1 = Am x_k + Bm c_0
    M[:, 2, 2] = -(K @ Bm)[:, 0]
    for j in range(1, late + 1):
        M[:, 2 + j, 1 + j] = 1.0
    return M


def delay_loop_matrices(w: float, dt: float, kp: np.ndarray, kv: np.ndarray, late: int,
                        zeta: float = 0.0, zoh_: tuple | None = None) -> np.ndarray:
    """Batched one-step maps (N, 3 + late, 3 + late) of one mode ``u'' + 2 zeta w u' + w^2 u = f``
    under ``f = -(kp u + kv u')`` on the state predicted one sample ahead (as the runtime does),
    when the plant holds the command ``late`` samples older than the prediction assumes. State
    ``[u, u', c_0 .. c_late]``, ``c_0`` the newest command, ``c_late`` the one the plant holds."""
    Ad, Bd = zoh_ if zoh_ is not None else _mode_zoh(w, dt, zeta)
    return _loop_matrices((Ad, Bd), (Ad, Bd), kp, kv, late)


def worst_decay_rate(w: float, dt: float, kp, kv, late_samples: int, zeta: float = 0.0) -> np.ndarray:
    """Slowest decay rate [1/s] over 0..``late_samples`` extra samples of delay of the loop of
    :func:`delay_loop_matrices` (negative: the mode grows for some delay), per gain pair."""
    out = None
    z = _mode_zoh(w, dt, zeta)
    for late in range(late_samples + 1):
        rho = np.abs(np.linalg.eigvals(delay_loop_matrices(w, dt, kp, kv, late, zeta, z))).max(axis=1)
        r = -np.log(np.maximum(rho, 1e-300)) / dt
        out = r if out is None else np.minimum(out, r)
    return out


def _finer_cell(gain_ratio: float, phase: float, lg: np.ndarray, ph: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The next, finer search grid (9 x 9) around the best cell (``gain_ratio`` of the LQR's gain,
    ``phase`` [rad]) of the grid ``lg`` (log10 gain ratios) x ``ph``, gains kept within the LQR's."""
    g0 = np.log10(gain_ratio)
    dlg, dph = (lg[1] - lg[0]), (ph[1] - ph[0])
    return np.clip(np.linspace(g0 - dlg, g0 + dlg, 9), -3.0, 0.0), np.linspace(phase - dph, phase + dph, 9)


def robust_feedback_rows(omega: np.ndarray, R: float, dt: float, late_samples: int = 2,
                         zeta: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per mode, the gains ``(kp, kv)`` of ``f = -(kp u + kv u')`` that maximise the worst decay
    rate over 0..``late_samples`` extra samples of delay (the delay-augmented single-mode loop of
    :func:`delay_loop_matrices`), among gains no larger than the sampled LQR's for weighting ``R``
    (so ``R`` still bounds the effort), and that worst rate [1/s].

    Search: gains ``g w (w sin(phi) u + cos(phi) u')`` (``phi = 0`` is pure velocity feedback)
    over ``g`` from 1e-3 to 1 times the LQR's and every phase, then finer grids around the best;
    the LQR gains themselves are a candidate, so the result is never worse than the LQR's worst."""
    w_all = np.asarray(omega, float)
    kpL, kvL = discrete_feedback_rows(w_all, R, dt)
    kp_out, kv_out, rate_out = np.empty_like(w_all), np.empty_like(w_all), np.empty_like(w_all)
    for i, w in enumerate(w_all):
        gL = np.hypot(kpL[i] / w, kvL[i]) / w
        lg = np.linspace(-3.0, 0.0, 16)
        ph = np.linspace(-np.pi, np.pi, 72, endpoint=False)
        best = (worst_decay_rate(w, dt, kpL[i], kvL[i], late_samples, zeta)[0], kpL[i], kvL[i])
        for _ in range(4):  # a coarse grid (5 degrees), then three finer ones around the best cell
            G, P = np.meshgrid(gL * 10.0 ** lg, ph)
            kp, kv = G.ravel() * w * w * np.sin(P.ravel()), G.ravel() * w * np.cos(P.ravel())
            r = worst_decay_rate(w, dt, kp, kv, late_samples, zeta)
            j = int(np.argmax(r))
            if r[j] > best[0]:
                best = (float(r[j]), float(kp[j]), float(kv[j]))
            lg, ph = _finer_cell(G.ravel()[j] / gL, P.ravel()[j], lg, ph)
        rate_out[i], kp_out[i], kv_out[i] = best
    return kp_out, kv_out, rate_out


# ---------------------------------------------------------------------- delay- and model-robust gains
#
# A design model's frequencies are uncertain: the FE model's discretisation error grows with the
# mode number (the paper's 3-element lumped mesh puts mode 3 at 978 Hz, a converged mesh at
# 1.8 kHz), an identified model's is small. A mode whose true frequency is ``s w`` while the
# prediction rotates its state by ``w dt`` a sample gets a phase error ``(s - 1) w dt`` a sample on
# top of each late sample's ``s w dt``: one feedback must damp the mode for every (s, delay) pair.


def mismatch_loop_matrices(w: float, s: float, dt: float, kp: np.ndarray, kv: np.ndarray, late: int,
                           zeta: float = 0.0, zohs: tuple | None = None) -> np.ndarray:
    """As :func:`delay_loop_matrices` when the plant's mode is at ``s w`` [rad/s] (damping
    ``zeta``) while the prediction and the gains assume ``w`` (undamped). ``zohs``: the two ZOH
    models ``((Am, Bm), (Ap, Bp))`` when already computed."""
    (Am, Bm), (Ap, Bp) = zohs if zohs is not None else (_mode_zoh(w, dt, 0.0), _mode_zoh(s * w, dt, zeta))
    return _loop_matrices((Am, Bm), (Ap, Bp), kp, kv, late)


def worst_band_rate(w: float, dt: float, kp, kv, late_samples: int, scales, zeta: float = 0.0) -> np.ndarray:
    """Slowest decay rate [1/s] per gain pair over 0..``late_samples`` extra samples of delay and
    every plant frequency scaling in ``scales`` (see :func:`mismatch_loop_matrices`)."""
    out = None
    model = _mode_zoh(w, dt, 0.0)
    for s in scales:
        z = (model, _mode_zoh(float(s) * w, dt, zeta))
        for late in range(late_samples + 1):
            rho = np.abs(np.linalg.eigvals(mismatch_loop_matrices(w, float(s), dt, kp, kv, late, zeta, z))).max(axis=1)
            r = -np.log(np.maximum(rho, 1e-300)) / dt
            out = r if out is None else np.minimum(out, r)
    return out


def band_scales(lo: float, hi: float, n: int = 9) -> np.ndarray:
    """Frequency scalings sampled over ``[lo, hi]`` (geometric, both ends and 1 included)."""
    s = np.geomspace(lo, hi, n) if hi > lo else np.array([lo])
    return np.unique(np.r_[s, 1.0] if lo <= 1.0 <= hi else s)


def band_robust_rows(omega: np.ndarray, R: float, dt: float, late_samples: int, bands, zeta: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per mode, the gains ``(kp, kv)`` (no larger than the sampled LQR's for ``R``) that maximise
    the worst decay rate over 0..``late_samples`` late samples and the plant frequency scalings
    ``bands[i] = (lo, hi)`` of mode ``i`` (:func:`worst_band_rate`), and that worst rate [1/s].
    The same grid search as :func:`robust_feedback_rows`."""
    w_all = np.asarray(omega, float)
    key = (tuple(w_all.tolist()), float(R), float(dt), int(late_samples), tuple(map(tuple, bands[:len(w_all)])), float(zeta))
    if key in _BAND_CACHE:  # a pure function of its arguments, costly (seconds), asked for again and again
        return tuple(a.copy() for a in _BAND_CACHE[key])
    kpL, kvL = discrete_feedback_rows(w_all, R, dt)
    kp_out, kv_out, rate_out = np.empty_like(w_all), np.empty_like(w_all), np.empty_like(w_all)
    for i, w in enumerate(w_all):
        sc = band_scales(*bands[i])
        gL = np.hypot(kpL[i] / w, kvL[i]) / w
        lg = np.linspace(-3.0, 0.0, 16)
        ph = np.linspace(-np.pi, np.pi, 72, endpoint=False)
        best = (worst_band_rate(w, dt, kpL[i], kvL[i], late_samples, sc, zeta)[0], kpL[i], kvL[i])
        for it in range(4):
            G, P = np.meshgrid(gL * 10.0 ** lg, ph)
            kp, kv = G.ravel() * w * w * np.sin(P.ravel()), G.ravel() * w * np.cos(P.ravel())
            # The coarse grid on the band's ends and 1 only (the worst case sits at an end or
            # at 1 for all but the sharpest gains; the finer grids, and the result, use them all).
            r = worst_band_rate(w, dt, kp, kv, late_samples, band_scales(*bands[i], n=2) if it == 0 else sc, zeta)
            if it == 0:
                j = int(np.argmax(r))
                r = np.full_like(r, -np.inf)
                r[j] = worst_band_rate(w, dt, kp[j], kv[j], late_samples, sc, zeta)[0]
            j = int(np.argmax(r))
            if r[j] > best[0]:
                best = (float(r[j]), float(kp[j]), float(kv[j]))
            lg, ph = _finer_cell(G.ravel()[j] / gL, P.ravel()[j], lg, ph)
        rate_out[i], kp_out[i], kv_out[i] = best
    _BAND_CACHE[key] = (kp_out.copy(), kv_out.copy(), rate_out.copy())
    return kp_out, kv_out, rate_out


_BAND_CACHE: dict = {}
