"""The runtime design: everything the fixed-rate loop needs, as plain arrays, built from a rig and
saved to a file, so that a bench deployment loads it without the FE code.

At loop rate ``1/dt`` the design holds
- the observer's discrete modal model ``x+ = A x + B v`` (``x = [U, U']`` of ``n_o`` modes, ``v``
  the applied voltages [V]) and its sensor matrix ``y = C x`` (strain [m/m], displacement [m]);
- the steady-state Kalman gain ``L`` of the measurement update ``x <- x + L (y - C x)``;
- one law matrix per time-sharing window, ``v = -K[w] x`` in volts on the observer's state, and
  the interval in loop steps;
- the clamps [V] (the smaller of each actuator's depolarisation/strength limit and the rig's
  ``[limits] voltage``), the sensor kinds and full scales the amplifier must report;
- the closed-loop stability of plant + observer + law + one-sample delay + time sharing.

Timing model, matching the amplifier/emulator: sample ``y_k`` is taken at ``t_k``; the voltage
held over ``[t_k, t_k+1]`` is the one commanded after ``y_k-1``. So after ``y_k`` the loop updates,
predicts ``x_k+1`` with that voltage and commands ``v_k+1 = -K x_k+1`` for the next interval: the
one-sample delay is compensated by prediction.

Which modes the law controls (issue 16): with ``[observer] gains = "robust-model"`` (the
default) every mode below ``f_s / 2 * (1 - NYQUIST_MARGIN)`` is a candidate; each gets the gains,
no larger than the sampled LQR's, that decay it fastest in the worst of its model band (the FE
mesh's error against a converged mesh of the rig's beam, +-MODEL_TOLERANCE) and 0..2 late
setpoints (:func:`controller.method.gains.band_robust_rows`); the law time-shares the leading modes such
gains damp at ``MIN_ROBUST_DAMPING`` whose whole loop also decays on the design model (0..2 late,
missed cycles) and grows on none of the check plants (:func:`model_check_plants`), the top mode at
reduced authority if need be; every other mode is observed only, with its reason in
``meta["modes"][i]["why_not_controlled"]``. ``gains = "robust"`` (delay only, no model band) and
"discrete" (the sampled LQR on the modes with eight samples a period) are the earlier rules
(docs/RUNTIME_MODES.md). Every mode's decay rate, controlled or not, is in
``meta["modes"]`` (and ``meta["truth_modes"]``): :func:`mode_report`.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.linalg

from plant_emulator.model import truth as truthmod
from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh
from plant_emulator.model.rig import EmulatorConfig, Rig
from plant_emulator.model.sensors import output_matrix

from controller.method import gains, laws, stability
from plant_emulator.model.modal_model import ModalModel, fe_model
from controller.runtime.design_file import DesignFileError, RuntimeDesign  # noqa: F401 (re-exported: the file format lives there)

# ---------------------------------------------------------------------- building

def _modal_dss(omega: np.ndarray, Bv: np.ndarray, dt: float, zeta=0.0) -> tuple[np.ndarray, np.ndarray]:
    return zoh(modal_state_matrix(omega, zeta), modal_input_matrix(Bv), dt)


def dare_doubling(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, iters: int = 80) -> np.ndarray:
    """Stabilising solution of ``X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q`` by the structured
    doubling algorithm (quadratic convergence; no Schur reordering, so it copes with lightly
    damped modes where scipy's QZ-based solver gives up)."""
    n = A.shape[0]
    Ak, Gk, Hk = A.copy(), B @ np.linalg.solve(R, B.T), Q.copy()
    I = np.eye(n)
    for _ in range(iters):
        W = np.linalg.inv(I + Gk @ Hk)
        A1 = Ak @ W @ Ak
        G1 = Gk + Ak @ W @ Gk @ Ak.T
        H1 = Hk + Ak.T @ Hk @ W @ Ak
        done = np.linalg.norm(H1 - Hk) <= 1e-13 * max(np.linalg.norm(H1), 1e-300)
        Ak, Gk, Hk = A1, (G1 + G1.T) / 2, (H1 + H1.T) / 2
        if done:
            break
    return Hk


def kalman_gain(A: np.ndarray, C: np.ndarray, Q: np.ndarray, Rn: np.ndarray) -> tuple[np.ndarray, str]:
    """Steady-state Kalman filter gain ``L = P C^T (C P C^T + Rn)^-1`` of the measurement update,
    with ``P`` the predicted covariance of the discrete Riccati equation, and the solver that gave
    ``P``: "scipy" (its QZ solver), or "doubling" where scipy's reordering fails."""
    try:
        P, solver = scipy.linalg.solve_discrete_are(A.T, C.T, Q, Rn), "scipy"
    except (ValueError, np.linalg.LinAlgError):
        P, solver = dare_doubling(A.T, C.T, Q, Rn), "doubling"
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + Rn), solver


def closed_loop_step(Ap, Bp, Cp, d: RuntimeDesign, w: int, late: int = 0, hold: bool = False) -> np.ndarray:
    """One loop step of plant (``Ap, Bp, Cp``) + observer + law of window ``w`` + delay, on the
    state ``[x_plant, x_hat_pred, v_newest, v_older...]`` (clamp inactive).

    ``late = 0`` is the nominal timing (the voltage commanded after sample k is held from sample
    k+1 on, as the observer assumes); ``late = 1`` models setpoints that always arrive one sample
    late, so the plant holds the command before the one the observer thinks it holds. ``hold``:
    a missed cycle, no new command (the observer still takes the sample at the next cycle, with the
    command last sent, as the runtime does with the samples that queued up)."""
    A, B, C, L, K = d.A, d.B, d.C, d.L, d.K[w]
    n, S, m = Ap.shape[0], A.shape[0], B.shape[1]
    N = n + S + m * (1 + late)
    applied = n + S + m * late  # where the command the plant holds sits in the state
    ALC = A @ L @ Cp
    AIL = A @ (np.eye(S) - L @ C)
    M = np.zeros((N, N))
    M[:n, :n], M[:n, applied:applied + m] = Ap, Bp
    M[n:n + S, :n], M[n:n + S, n:n + S], M[n:n + S, n + S:n + S + m] = ALC, AIL, B
    if hold:
        M[n + S:n + S + m, n + S:n + S + m] = np.eye(m)
    else:
        M[n + S:n + S + m] = -K @ M[n:n + S]
    for j in range(1, late + 1):  # the queue of commands not yet applied shifts by one
        M[n + S + m * j:n + S + m * (j + 1), n + S + m * (j - 1):n + S + m * j] = np.eye(m)
    return M


def cycle_map(Ap, Bp, Cp, d: RuntimeDesign, interval_steps: int | None = None, late: int = 0) -> np.ndarray:
    """The map of one full time-sharing cycle of the sampled closed loop (see
    :func:`closed_loop_step`); one step when there is a single window."""
    iv = d.interval_steps if interval_steps is None else interval_steps
    maps = [closed_loop_step(Ap, Bp, Cp, d, w, late) for w in range(d.n_windows)]
    P = np.eye(maps[0].shape[0])
    for M in maps:
        P = np.linalg.matrix_power(M, iv if d.n_windows > 1 else 1) @ P
    return P


def cadence_map(Ap, Bp, Cp, d: RuntimeDesign, cadence: int, interval_steps: int | None = None
                ) -> tuple[np.ndarray, float]:
    """The loop when the controller runs only every ``cadence``-th cycle (it misses the others:
    a loaded host), over the least common multiple of that and the time-sharing cycle; the map and
    its duration [s]. A one-step interval then aliases: every command comes from the same window."""
    import math

    iv = d.interval_steps if interval_steps is None else interval_steps
    W = d.n_windows
    per = W * iv if W > 1 else 1
    steps = per * cadence // math.gcd(per, cadence)
    P = np.eye(closed_loop_step(Ap, Bp, Cp, d, 0).shape[0])
    for k in range(steps):
        P = closed_loop_step(Ap, Bp, Cp, d, (k // iv) % W if W > 1 else 0, hold=(k % cadence) != cadence - 1) @ P
    return P, steps * d.dt


def cycle_seconds(d: RuntimeDesign, interval_steps: int | None = None) -> float:
    """Duration [s] of the cycle of :func:`cycle_map`."""
    iv = d.interval_steps if interval_steps is None else interval_steps
    return (d.n_windows * iv if d.n_windows > 1 else 1) * d.dt


def closed_loop_radius(Ap, Bp, Cp, d: RuntimeDesign, interval_steps: int | None = None, late: int = 0) -> float:
    """Spectral radius of one full time-sharing cycle of the sampled closed loop."""
    return float(np.max(np.abs(np.linalg.eigvals(cycle_map(Ap, Bp, Cp, d, interval_steps, late)))))


def mode_decay_rates(Ap, Bp, Cp, d: RuntimeDesign, omega: np.ndarray, interval_steps: int | None = None,
                     late: int = 0, cadence: int = 1) -> np.ndarray:
    """Closed-loop decay rate [1/s] of each plant mode (``omega`` [rad/s], the modes of the modal
    plant ``Ap, Bp, Cp`` in order), controlled or not: ``-ln|lambda| / T_cycle`` of the slower of
    the two eigenvalues of the whole loop's cycle map that belong to the mode.

    Belonging: each eigenvector's modal energy ``w^2 |u|^2 + |u'|^2`` per plant mode, and that of
    the estimation error (observer minus plant, on the modes both model), as shares of the whole;
    each mode takes two eigenvalues, the observer ``2 n_o``, the queue of commands the rest, in
    the one-to-one assignment of largest total share (scipy's linear_sum_assignment). A controlled
    mode's eigenvector also carries the forced response of undamped modes its window's command
    spills into, often with more energy than the mode itself: the assignment gives those modes
    their own eigenvalues and the controlled mode its own. ``cadence > 1``: the loop of
    :func:`cadence_map` (the controller runs every ``cadence``-th cycle)."""
    from scipy.optimize import linear_sum_assignment

    if cadence > 1:
        P, T = cadence_map(Ap, Bp, Cp, d, cadence, interval_steps)
    else:
        P, T = cycle_map(Ap, Bp, Cp, d, interval_steps, late), cycle_seconds(d, interval_steps)
    lam, V = np.linalg.eig(P)
    rates = -np.log(np.maximum(np.abs(lam), 1e-300)) / T
    n, n_o, N = len(omega), d.n_states // 2, len(lam)
    w = np.asarray(omega, float)[:, None]
    w_o = 2 * np.pi * np.asarray(d.meta.get("frequencies_hz", []), float)[:n_o]
    w_o = w_o[:, None] if len(w_o) == n_o else np.ones((n_o, 1))
    E = w**2 * np.abs(V[:n]) ** 2 + np.abs(V[n:2 * n]) ** 2  # (n, N)
    e = V[2 * n:2 * n + 2 * n_o].copy()
    k = min(n, n_o)
    e[:k] -= V[:k]
    e[n_o:n_o + k] -= V[n:n + k]
    err = (w_o**2 * np.abs(e[:n_o]) ** 2 + np.abs(e[n_o:]) ** 2).sum(axis=0)  # (N,)
    tot = np.maximum(E.sum(axis=0) + err, 1e-300)
    score = np.zeros((N, N))
    score[:, :2 * n] = np.repeat(E / tot, 2, axis=0).T  # columns 2i, 2i+1: mode i
    score[:, 2 * n:2 * n + 2 * n_o] = (err / tot)[:, None]
    rows, cols = linear_sum_assignment(score, maximize=True)
    out = np.full(n, np.inf)
    for r, c in zip(rows, cols):
        if c < 2 * n:
            out[c // 2] = min(out[c // 2], rates[r])
    return out


def plant_matrices(truth, dt: float, sensors) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete ``(Ap, Bp, Cp)`` of a truth/design model at ``dt`` with the rig's sensors."""
    Ap, Bp = _modal_dss(truth.omega, truth.Bv, dt, truth.zeta)
    Cu = output_matrix(truth, sensors)
    Cp = np.hstack([Cu, np.zeros_like(Cu)])
    return Ap, Bp, Cp


def default_control_modes(omega: np.ndarray, rate: float, m: int) -> int:
    """Modes below an eighth of the loop rate (at least eight samples a period), at least ``m``.

    Why eight: at five samples a period (the steel cantilever's third mode at 5 kHz) a setpoint
    two samples late makes the loop grow; at eight the design tolerates it (docs/RELIABILITY.md)."""
    n = int(np.sum(omega / (2 * np.pi) < rate / 8))
    return max(n, m, 1)


#: A mode below the Nyquist frequency is controlled (by default, ``gains = "robust"``) when its
#: delay-robust gains damp it, in the worst of 0..late_samples late setpoints, at least at this
#: equivalent damping ratio (rate / w). Near ``f_s / (2 L)`` the best worst case tends to 0: the
#: threshold keeps modes whose damping would vanish under any model error out of the windows (each
#: window costs the others a share of the time). 0.2 % is the damping of a bare steel beam.
MIN_ROBUST_DAMPING = 0.002


def robust_control_modes(omega: np.ndarray, worst_rate: np.ndarray, rate: float, m: int,
                         limit_hz: float | None = None) -> int:
    """The leading modes below ``limit_hz`` (default the Nyquist frequency ``rate / 2``) whose
    robust worst decay rate ``worst_rate`` [1/s] is at least ``MIN_ROBUST_DAMPING * omega`` (a
    prefix: the time-sharing windows are consecutive modes); at least ``m``."""
    w = np.asarray(omega, float)[:len(worst_rate)]
    lim = rate / 2 if limit_hz is None else limit_hz
    ok = (w / (2 * np.pi) < lim) & (np.asarray(worst_rate) >= MIN_ROBUST_DAMPING * w)
    n = int(np.argmin(ok)) if not ok.all() else len(ok)
    return max(n, m, 1)


#: Modes within this fraction below the Nyquist frequency are not candidates for control: at
#: ``f -> f_s / 2`` a sampled mode's two phases per sample (0 and pi) leave no phase to damp it
#: with, and a model error of a few percent puts it on the other side.
NYQUIST_MARGIN = 0.10

#: Relative frequency tolerance of a design model beyond its mesh error (stiffness and mass known
#: to +-10 % each give frequencies within about +-10 %; the issue-16 mismatch is x0.926).
MODEL_TOLERANCE = 0.10

#: Relative frequency tolerance of an identified design model: its frequencies are measured on the
#: bench (within 0.01-0.1 % of the emulated truth over every commissioning run so far), so its band
#: is what the beam may drift by between the sweep and the run (temperature, clamping), not a
#: model's error. At +-10 % the identified design on the mismatched plant gave mode 1 a quarter of
#: its authority (simulated 2.94x, no better than the FE design's 3.05x); at +-3 % a half (3.99x).
IDENTIFIED_TOLERANCE = 0.03

#: The finer mesh (elements per design element) whose frequencies bound an FE design model's
#: discretisation error (the built-in cantilever's modes 1-5 converge to 1 % by 8).
MESH_CHECK_REFINE = 8

#: Late samples the model-robust gains must tolerate, on top of the model band (three would leave
#: only the modes below f_s / 6 even on an exact model: the half-plane limit of gains.py).
MODEL_BAND_LATE = 2


#: Whether the model-robust gains design on the converged mesh (:func:`converged_fe_model`)
#: instead of the rig's own mesh. No: the emulator's built-in plant is the rig's own mesh,
#: undamped, and a converged-mesh design grows on it (cycle radius 1.0004 / 1.0001 / 1.013 at
#: 5 / 10 / 20 kHz, measured); on the rig's own mesh the design is exact there, and the converged
#: meshes are check plants instead (docs/RUNTIME_MODES.md).
CONVERGED_DESIGN_MODEL = False


def nyquist_limit(rate: float) -> float:
    """The highest frequency [Hz] a model-robust design controls: ``rate / 2 * (1 - NYQUIST_MARGIN)``."""
    return rate / 2 * (1 - NYQUIST_MARGIN)


def model_bands(rig: Rig, design: ModalModel) -> list[tuple[float, float]]:
    """Per design mode, the range ``(lo, hi)`` of true-over-model frequency ratios the design must
    decay over. An FE design model: from 1 to the ratio of the rig's beam on a finer mesh
    (``MESH_CHECK_REFINE`` times the rig's, or twice the design's; lumped and consistent mass)
    to the design mesh, widened
    by ``MODEL_TOLERANCE`` either way. An identified model: ``1 -+ IDENTIFIED_TOLERANCE`` (its
    frequencies are measured). Reads the rig's beam, never its ``[emulator]`` table."""
    n = design.n_modes
    if design.source.get("kind") != "fe":
        return [(1 - IDENTIFIED_TOLERANCE, 1 + IDENTIFIED_TOLERANCE)] * n
    from plant_emulator.model import beam as beammod, modal as modalmod

    lo, hi = np.ones(n), np.ones(n)
    fine = max(MESH_CHECK_REFINE, 2 * int(design.source.get("refine", 1)))
    meshes = [(fine, "lumped"), (fine, "consistent"), (1, rig.beam.mass_matrix)]
    for refine, mass in meshes:
        spec = replace(rig.beam.refined(refine), mass_matrix=mass)
        w = modalmod.analyse(beammod.build(spec), n).omega[:n]
        r = w / design.omega[:len(w)]
        lo[:len(r)], hi[:len(r)] = np.minimum(lo[:len(r)], r), np.maximum(hi[:len(r)], r)
    return [(float(a * (1 - MODEL_TOLERANCE)), float(b * (1 + MODEL_TOLERANCE))) for a, b in zip(lo, hi)]


def model_check_plants(rig: Rig, dt: float) -> list[tuple[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """The plants a model-robust design is checked on: the rig's beam on a ``MESH_CHECK_REFINE``
    times finer mesh, lumped and consistent mass, and on its own mesh (the paper's model, which
    the emulator runs by default), frequencies scaled by ``1 -+ MODEL_TOLERANCE``,
    with ``ZETA_CHECK`` modal damping (an undamped uncontrolled mode would sit on the unit circle)."""
    out = []
    for refine, mass in ((MESH_CHECK_REFINE, "lumped"), (MESH_CHECK_REFINE, "consistent"), (1, "")):
        cfg = EmulatorConfig(refine=refine, mass_matrix=mass, damping=(ZETA_CHECK,))
        t = truthmod.build(rig, cfg)
        # Modes above CHECK_BAND loop rates left out: their modal gains and per-sample decay
        # make their spillover negligible next to the aliased modes below (and they cost most).
        t = _truncated(t, max(1, int(np.sum(t.omega * dt / (2 * np.pi) < CHECK_BAND))))
        for s in np.linspace(1 - MODEL_TOLERANCE, 1 + MODEL_TOLERANCE, CHECK_SCALINGS):
            ts = replace(t, omega=t.omega * s)
            name = f"{refine}x finer {mass}-mass mesh" if refine > 1 else "rig's own mesh"
            out.append((f"{name} x{s:.3f}", plant_matrices(ts, dt, rig.sensors)))
    return out


#: Frequency scalings of each check plant, evenly over 1 -+ MODEL_TOLERANCE: spillover through a
#: mis-modelled mode turns its loop phase continuously with the frequency error, so a sparse grid
#: misses unstable ones; five points (steps of 5 %) keep a design's build to seconds.
CHECK_SCALINGS = 5

#: Check plants keep their modes below this many loop rates.
CHECK_BAND = 4.0

#: Modal damping of the check plants: that of a bare steel beam (0.2 %, as MIN_ROBUST_DAMPING).
#: The stated assumption of the default design: on a plant with less structural damping than this
#: the spillover through its mis-modelled modes may outweigh their own damping (at 0.1 % the 5 kHz
#: design would have to drop mode 1's authority to a tenth).
ZETA_CHECK = 0.002


def _why_default(row: dict, rate: float, gains_kind: str) -> str:
    if row["role"] == "residual":
        return "outside the observer's modes"
    if row["above_nyquist"]:
        return "above the Nyquist frequency: aliased, no sampled feedback controls it"
    if gains_kind == "discrete":
        return "fewer than eight samples a period (the discrete gains' rule)"
    return "not chosen by the gains' rule"


def build(rig: Rig, rate: float | None = None, check_truth: bool = False,
          interval_steps: int | None = None, skip_singular: bool = False,
          model: ModalModel | None = None) -> RuntimeDesign:
    """The runtime design of ``rig`` at ``rate`` [Hz] (default ``[control] rate``) from ``model``
    (a :class:`~plant_emulator.model.modal_model.ModalModel`: identified by ``piezohil identify``; default
    the rig's FE model). The rig's ``[emulator]`` table (the truth a bench would not give) is read
    only with ``check_truth``. With ``skip_singular`` a singular time-sharing window is left out of
    the cycle (listed in ``meta["skipped_windows"]``) instead of refusing."""
    rate = float(rate or rig.control.rate)
    dt = 1.0 / rate
    if not rig.beam.actuators:
        raise laws.DesignError("the rig has no actuators")
    if not rig.sensors:
        raise laws.DesignError("the rig has no sensors: the observer needs at least one [[sensor]]")
    ob = rig.observer_config
    from plant_emulator.model.beam import build as build_beam, voltage_clamp

    beam = build_beam(rig.beam)  # once per design: moments per volt, the clamp, the amplifier
    mpv = beam.moment_per_volt.astype(float)
    vlim = voltage_clamp(beam.material_clamp, rig.limits.voltage)
    amplifier = _amplifier(rig, rate, beam)  # what its handshake must say (DBC, checks)
    # --- the design model (commissioning, issue 11): one ModalModel type, FE or identified.
    design = _design_model(rig, model, rate if ob.gains == "robust-model" and CONVERGED_DESIGN_MODEL else None)
    m = design.Bv.shape[1]
    n_all = design.n_modes
    R = rig.control.weighting
    late_max = int(getattr(ob, "late_samples", 3))
    zeta = rig.control.damping
    robust = None
    bands = None
    why: dict[int, str] = {}
    if ob.gains == "robust-model":
        # Every mode below the Nyquist frequency less its margin is a candidate; each gets the
        # gains that decay it fastest in the worst of its model band and 0..late samples late.
        late_max = min(late_max, MODEL_BAND_LATE)
        n_r = max(int(np.sum(design.omega / (2 * np.pi) < nyquist_limit(rate))), ob.control_modes, rig.control.modes, m)
        n_r = min(n_r, n_all)
        bands = model_bands(rig, design)
        robust = gains.band_robust_rows(design.omega[:n_r], R, dt, late_max, bands[:n_r], zeta)
        n_c = ob.control_modes or rig.control.modes or robust_control_modes(design.omega, robust[2], rate, m,
                                                                            nyquist_limit(rate))
        for i in range(n_all):
            f = design.omega[i] / (2 * np.pi)
            if f >= nyquist_limit(rate):
                why[i] = (f"above {1 - NYQUIST_MARGIN:g} x the Nyquist frequency ({nyquist_limit(rate):.0f} Hz): "
                          "aliased, no sampled feedback controls it")
            elif robust[2][i] < MIN_ROBUST_DAMPING * design.omega[i]:
                why[i] = (f"no gain decays it at damping >= {MIN_ROBUST_DAMPING:g} over its model band "
                          f"x{bands[i][0]:.2f}..x{bands[i][1]:.2f} with 0..{late_max} late samples "
                          f"(best worst-case rate {robust[2][i]:.3g} /s)")
            elif i >= n_c:
                why[i] = "a lower mode cannot be made robust (the time-sharing windows are consecutive modes)"
    elif ob.gains == "robust":
        # Delay-robust gains for every mode below the Nyquist frequency (and any asked for above).
        n_r = max(int(np.sum(design.omega / (2 * np.pi) < rate / 2)), ob.control_modes, rig.control.modes, m)
        robust = gains.robust_feedback_rows(design.omega[:min(n_r, n_all)], R, dt, late_max, zeta)
        n_c = ob.control_modes or rig.control.modes or robust_control_modes(design.omega, robust[2], rate, m)
    else:
        n_c = ob.control_modes or rig.control.modes or default_control_modes(design.omega, rate, m)
    n_c = min(n_c, n_all)
    # Observer: every design mode when there are few (then the design model has no observation
    # spillover at all, which is what makes the loop robust to a late setpoint), else those below
    # the Nyquist frequency.
    n_o = ob.modes or (n_all if n_all <= MAX_FULL_OBSERVER else int(np.sum(design.omega / (2 * np.pi) < rate / 2)))
    n_o = min(max(n_o, n_c), n_all)
    if rig.control.law != "pinv" and m > n_c:
        raise laws.DesignError(f"{m} actuators but only {n_c} controlled modes at {rate:g} Hz: "
                               "raise [observer] control_modes or the loop rate")
    omega_o = design.omega[:n_o]
    Bv = design.Bv[:n_o]
    A, B = _modal_dss(omega_o, Bv, dt)
    Cu = design.C[:, :n_o]
    C = np.hstack([Cu, np.zeros_like(Cu)])

    # Kalman: white modal-force disturbance of intensity q on every mode, sampled; sensor noise.
    q = ob.process_noise
    G = np.vstack([np.zeros((n_o, n_o)), np.eye(n_o)])
    Q = q**2 * dt * (G @ G.T)
    # A whisper of noise on the displacement states keeps the Riccati pencil well conditioned.
    Q[:n_o, :n_o] += np.diag((q**2 * dt) * (dt * omega_o) ** 2 * 1e-3 + 1e-300)
    if ob.measurement_noise:
        rn = np.full(len(rig.sensors), ob.measurement_noise**2)
    else:
        rn = np.array([s.noise**2 + s.resolution**2 / 12 for s in rig.sensors])
        rn = np.where(rn > 0, rn, (1e-6 * np.array([s.full_scale for s in rig.sensors])) ** 2)
    L, solver = kalman_gain(A, C, Q, np.diag(rn))

    design_d = design.with_damping(zeta) if design.source.get("kind") == "fe" else design
    Ap, Bp, Cp = model_matrices(design_d, dt)

    # The model-robust gains are also checked on the whole loop against the rig's own beam on a
    # converged mesh (both mass matrices, frequencies scaled by the tolerance): the plants the
    # model band stands for, computable on a bench (no [emulator] table).
    checks = model_check_plants(rig, dt) if bands is not None else []

    def assemble(n_c: int, lqr: bool = False, top_authority: float = 1.0) -> RuntimeDesign:
        """Law, windows and interval for the first ``n_c`` modes (``lqr``: the sampled LQR gains
        even when the robust ones were asked for: the fallback; ``top_authority``: the highest
        controlled mode's gains scaled by that)."""
        # The law: the paper's modal LQR (sampled counterpart by default) through B_CC^-1 per window.
        if robust is not None and not lqr:
            sc = np.ones(n_c)
            sc[-1] = top_authority
            rows = (robust[0][:n_c] * sc, robust[1][:n_c] * sc)
        elif ob.gains in ("discrete", "robust", "robust-model"):
            rows = gains.discrete_feedback_rows(design.omega[:n_c], R, dt)
        else:
            rows = gains.feedback_rows(design.omega[:n_c], R)
        Bm = Bv[:n_c] / mpv  # modal input per unit moment
        law = laws.design(rig.control.law, design.omega[:n_c], Bm, R, dt, skip_singular=skip_singular, rows=rows)
        W = len(law.windows)
        K = np.zeros((W, m, 2 * n_o))
        for i, win in enumerate(law.windows):
            Kv = win.K / mpv[:, None]  # moments -> volts
            K[i, :, :n_c] = Kv[:, :n_c]
            K[i, :, n_o:n_o + n_c] = Kv[:, n_c:]
        meta = {
            "rig": rig.name, "rig_source": rig.source, "rate_hz": rate, "dt": dt, "law": rig.control.law,
            "weighting": R, "gains": ob.gains, "late_samples": late_max, "control_modes": n_c, "observer_modes": n_o,
            "design_modes": n_all, "windows": [[k + 1 for k in w.modes] for w in law.windows],
            "window_condition": [w.condition for w in law.windows],
            "skipped_windows": [[k + 1 for k in w[0]] for w in law.skipped],
            "frequencies_hz": (design.omega[:n_o] / (2 * np.pi)).tolist(),
            "actuator_elements": [a.element for a in rig.beam.actuators],
            "moment_per_volt": mpv.tolist(),
            "sensor_kinds": [s.kind for s in rig.sensors],
            "sensor_full_scale": [s.full_scale for s in rig.sensors],
            "sensor_places": [s.element if s.kind == "strain" else s.node for s in rig.sensors],
            "process_noise": q, "measurement_noise": rn.tolist(), "kalman_solver": solver,
            "node_id": rig.link.node_id, "loss_periods": rig.link.loss_periods,
            "excitation": {"node": rig.excitation_node, "amplitude": rig.excitation.amplitude,
                           "duration": rig.excitation.duration},
        }
        meta["amplifier"] = amplifier
        # The interval scan passes each candidate explicitly; this probe's own interval is unused.
        probe = RuntimeDesign(A, B, C, L, K, vlim, 1, meta)

        # Interval: among whole-step intervals whose loop on the whole design plant has no growing
        # mode, the one whose controlled modes decay fastest in the worst of the timings: nominal,
        # every setpoint 1..late_samples samples late, and the controller missing every other or two
        # cycles in three (a loaded host; switching near modal periods makes some intervals fragile
        # to that, and a one-step interval aliases with a missed-cycle cadence: every command then
        # comes from one window). Modes the law never controls stay undamped in an undamped design
        # model, radius exactly 1: "no growing mode" is radius <= 1 + 1e-9.
        if W == 1:
            best = 1
        elif interval_steps:
            best = int(interval_steps)
        else:
            def evaluate(c: int) -> tuple[float, float, bool]:
                ra = closed_loop_radius(Ap, Bp, Cp, probe, c)
                worst = worst_controlled_rate(Ap, Bp, Cp, probe, design_d.omega, n_c, late_max, c)
                # No mode of the whole plant grows in any of the timings (evaluated only where the
                # nominal loop holds), nor on the model-robust check plants.
                held = ra <= 1 + GROWTH_TOL and worst > 0 and all(
                    closed_loop_radius(Ap, Bp, Cp, probe, c, late) <= 1 + GROWTH_TOL for late in range(1, late_max + 1)) \
                    and _check_plants_hold(checks, probe, late_max, c)
                return ra, worst, held

            best, scan = stability.scan_intervals(
                W, design.omega[0], dt, evaluate, lambda v: v[1],
                tiers=(lambda v: v[2], lambda v: v[0] <= 1 + GROWTH_TOL), n=stability.RUNTIME_CANDIDATES)
            meta["interval_scan"] = {str(c): {"radius": v[0], "worst_controlled_decay_rate": v[1],
                                              "holds_every_check": v[2]} for c, v in scan}
        meta["interval_steps"] = best
        meta["interval_s"] = best * dt
        return RuntimeDesign(A, B, C, L, K, vlim, best, meta)

    # With the default mode choice, the single-mode robust prediction is checked on the whole loop
    # (observer, time sharing, spillover): while some timing of 0..late_samples makes it grow, the
    # highest controlled mode becomes observed only.
    # When the rig also describes the plant it runs on ([emulator]: the emulator's truth model), the
    # loop on that plant must not grow either: a mode whose model is too far from the plant's (the
    # paper's 3-element lumped mesh puts mode 3 at 978 Hz where a fine mesh has 1.8 kHz) is then left
    # observed only rather than driven with the wrong phase.
    truth = truthmod.build(rig) if check_truth and rig.emulator else None
    At, Bt, Ct = plant_matrices(truth, dt, rig.sensors) if truth is not None else (None, None, None)
    auto = robust is not None and not (ob.control_modes or rig.control.modes)
    model_warning = None

    def failure(d: RuntimeDesign, n_c: int) -> str | None:
        if not _holds(Ap, Bp, Cp, d, design_d.omega, n_c, late_max):
            return f"the whole loop on the design model grows or stops decaying with 0..{late_max} late samples or missed cycles"
        bad = _check_plants_hold(checks, d, late_max, why=True)
        if bad:
            return f"the whole loop grows on the {bad}"
        if truth is not None and closed_loop_radius(At, Bt, Ct, d) > 1 + GROWTH_TOL:
            return "the whole loop grows on the [emulator] truth model (--check-truth)"
        return None

    authority = np.ones(n_all)
    while True:
        d = assemble(n_c)
        if not auto:
            break
        fail = failure(d, n_c)
        if fail is None:
            break
        if bands is not None:
            # Lower authority on the mode whose model fails the checks before giving it up: its
            # gains at a half, then a quarter (still decaying in its band: the band loop is
            # linear in the gains' size only to first order, so the rate is re-checked).
            for a in TOP_AUTHORITY:
                d_a = assemble(n_c, top_authority=a)
                if failure(d_a, n_c) is None:
                    d, fail, authority[n_c - 1] = d_a, None, a
                    break
            if fail is None:
                break
        if bands is not None and n_c > max(m, 1):
            why[n_c - 1] = f"dropped: with it controlled {fail}"
        if n_c <= max(m, 1):
            if bands is not None:  # said in the report (meta["warnings_model"]) rather than hidden
                model_warning = f"even with only mode(s) 1..{n_c} controlled {fail}"
            # No robust design passes every check: never worse than before issue 16, the sampled
            # LQR on the modes with eight samples a period (the old default), when its loop on the
            # truth model decays where the robust one's does not.
            n_l = min(default_control_modes(design.omega, rate, m), n_all)
            d_l = assemble(n_l, lqr=True)
            if truth is not None and closed_loop_radius(At, Bt, Ct, d) > 1 + GROWTH_TOL \
                    and closed_loop_radius(At, Bt, Ct, d_l) <= 1 + GROWTH_TOL:
                d, n_c = d_l, n_l
                d.meta["gains"] = "discrete (fallback: no delay-robust choice passed the checks)"
            break
        n_c -= 1
    W = d.n_windows
    ctl = design_d.truncated(n_c)
    Ac, Bc, Cc = model_matrices(ctl, dt)
    cycle = lambda c: c * W * dt  # noqa: E731
    best = d.interval_steps
    d.meta["stability"] = {"design": _stability(Ap, Bp, Cp, Ac, Bc, Cc, d, cycle(best))}
    d.meta["stability"]["design"]["assumed_damping"] = zeta if design.source.get("kind") == "fe" else design.zeta.tolist()
    d.meta["model_source"] = design.source  # where the design model came from (FE or an identification)
    d.meta["modes"] = mode_report(Ap, Bp, Cp, d, design_d.omega, design_d.zeta, n_c, n_o, late_max,
                                  None if robust is None else robust[2])
    for i, row in enumerate(d.meta["modes"]):
        if i >= n_c:
            row["why_not_controlled"] = why.get(i, _why_default(row, rate, ob.gains))
        if bands is not None and i < len(bands):
            row["model_band"] = [float(bands[i][0]), float(bands[i][1])]
            if i < n_c:
                row["authority"] = float(authority[i])
    if bands is not None:
        # Spillover into the check plants' modes above the Nyquist frequency (the bound stated
        # for a plant the design does not know): the smallest ratio of closed- to open-loop decay
        # rate over those modes and 0..late timings, on the nominal converged meshes.
        ratios, radii = [], []
        for name, (Ac_, Bc_, Cc_) in checks:
            radii.append(closed_loop_radius(Ac_, Bc_, Cc_, d))
            if name.endswith("x1.000"):
                mass = "consistent" if "consistent" in name else "lumped" if "lumped" in name else ""
                refine = 1 if name.startswith("rig's own") else MESH_CHECK_REFINE
                t = truthmod.build(rig, EmulatorConfig(refine=refine, mass_matrix=mass, damping=(ZETA_CHECK,)))
                t = _truncated(t, Ac_.shape[0] // 2)
                ratios.append(spillover_ratio(mode_report(Ac_, Bc_, Cc_, d, t.omega, t.zeta, n_c, n_o, late_max)))
        ratios = [x for x in ratios if x is not None]
        d.meta["stability"]["check_plants"] = {
            "plants": [name for name, _ in checks], "max_radius": float(max(radii)) if radii else None,
            "stable": bool(radii and max(radii) <= 1 + GROWTH_TOL),
            "above_nyquist_min_rate_ratio": float(min(ratios)) if ratios else None}
        d.meta["model_check_failure"] = model_warning
        d.meta["nyquist_margin"] = NYQUIST_MARGIN
        d.meta["model_checks"] = [name for name, _ in checks]
    if truth is not None:
        rt = closed_loop_radius(At, Bt, Ct, d)
        d.meta["stability"]["truth"] = {"radius": rt, "stable": bool(rt <= 1 + GROWTH_TOL), "modes": truth.n_modes}
        d.meta["truth_modes"] = mode_report(At, Bt, Ct, d, truth.omega, truth.zeta, n_c, n_o, late_max)
        d.meta["stability"]["truth"]["above_nyquist_min_rate_ratio"] = spillover_ratio(d.meta["truth_modes"])
    obs = np.linalg.eigvals(A @ (np.eye(2 * n_o) - L @ C))
    d.meta["observer_poles"] = {
        "discrete_abs": sorted(np.abs(obs).tolist()),
        "continuous": [[float(z.real), float(z.imag)] for z in np.log(obs.astype(complex)) / dt],
    }
    return d


#: Up to this many design modes the observer models them all by default.
MAX_FULL_OBSERVER = 20

#: A radius above 1 + this is a growing mode (the design model's uncontrolled modes sit at 1).
GROWTH_TOL = 1e-9


#: Missed-cycle cadences the design must also decay under: the controller running every other
#: cycle, or one in three (50 % and 67 % missed, seen on this shared host under load).
MISSED_CADENCES = (2, 3)


def worst_controlled_rate(Ap, Bp, Cp, d: RuntimeDesign, omega: np.ndarray, n_c: int, late_max: int,
                          interval_steps: int | None = None) -> float:
    """The slowest decay rate [1/s] of a controlled mode (the first ``n_c`` of the modal plant
    with ``omega`` [rad/s]) over the timings: on time, 1..``late_max`` samples late, and the
    controller running every ``MISSED_CADENCES``-th cycle."""
    rates = [mode_decay_rates(Ap, Bp, Cp, d, omega, interval_steps, late=k)[:n_c] for k in range(late_max + 1)]
    rates += [mode_decay_rates(Ap, Bp, Cp, d, omega, interval_steps, cadence=c)[:n_c] for c in MISSED_CADENCES]
    return float(min(r.min() for r in rates))


#: Gain scalings tried, in order, on the highest controlled mode of a model-robust design whose
#: whole loop fails a check, before that mode is left observed only.
TOP_AUTHORITY = (0.5, 0.25, 0.1)

#: Late samples under which the model-robust check plants must not grow (the delay itself is
#: checked on the design model up to late_samples; model error and one late sample together).
CHECK_LATE = 1


def _check_plants_hold(checks, d: RuntimeDesign, late_max: int, interval_steps: int | None = None,
                       why: bool = False):
    """Whether no mode grows on any of the model-robust check plants (``(name, (A, B, C))``, from
    :func:`model_check_plants`) on time and up to ``CHECK_LATE`` samples late; with ``why`` the
    first failing plant's description (None when all hold)."""
    for name, (Ac, Bc, Cc) in checks:
        for late in range(min(late_max, CHECK_LATE) + 1):
            if closed_loop_radius(Ac, Bc, Cc, d, interval_steps, late) > 1 + GROWTH_TOL:
                return (name + (" with a late setpoint" if late else "")) if why else False
    return None if why else True


def _holds(Ap, Bp, Cp, d: RuntimeDesign, omega: np.ndarray, n_c: int, late_max: int) -> bool:
    """Whether the design's loop decays on its controlled modes in every timing of
    :func:`worst_controlled_rate` and grows on no mode of the whole design plant (``omega``
    [rad/s]), on time and with every setpoint 1..``late_max`` samples late."""
    return all(closed_loop_radius(Ap, Bp, Cp, d, late=k) <= 1 + GROWTH_TOL for k in range(late_max + 1)) and \
        worst_controlled_rate(Ap, Bp, Cp, d, omega, n_c, late_max) > 0


def mode_report(Ap, Bp, Cp, d: RuntimeDesign, omega: np.ndarray, zeta: np.ndarray, n_c: int, n_o: int,
                late_max: int, robust_worst: np.ndarray | None = None) -> list[dict]:
    """Every plant mode (design or truth model ``Ap, Bp, Cp`` with ``omega`` [rad/s] and ``zeta``):
    frequency, samples a period, role (``controlled`` by the law, ``observed only`` by the Kalman
    filter, or ``residual``: outside the design model's observer), open-loop decay rate
    ``zeta w`` and closed-loop decay rate [1/s] with setpoints on time and 1..``late_max`` late."""
    rate_hz = 1.0 / d.dt
    T = cycle_seconds(d)
    late = [mode_decay_rates(Ap, Bp, Cp, d, omega, late=k) for k in range(late_max + 1)]
    out = []
    for i, w in enumerate(np.asarray(omega, float)):
        f = w / (2 * np.pi)
        row = {"mode": i + 1, "frequency_hz": float(f), "samples_per_period": float(rate_hz / f),
               "above_nyquist": bool(f >= rate_hz / 2),
               "role": "controlled" if i < n_c else "observed only" if i < n_o else "residual",
               "open_loop_decay_rate_per_s": float(zeta[i] * w), "decay_rate_per_s": float(late[0][i]),
               "late_decay_rates_per_s": [float(r[i]) for r in late[1:]],
               # A mode that loses more than 1e-6 of its amplitude per cycle on its own (the truth
               # model's MHz modes) sits in the cycle map's cluster of eigenvalues near 0, where
               # which eigenvalue is whose cannot be resolved in double precision.
               "resolved": bool(zeta[i] * w * T < RESOLVED_DECAY)}
        if robust_worst is not None and i < len(robust_worst):
            row["robust_gain_worst_rate_per_s"] = float(robust_worst[i])
        out.append(row)
    return out


#: Open-loop decay per cycle (``zeta w T``, in e-folds) above which a mode's rate is not resolved.
RESOLVED_DECAY = float(np.log(1e6))


def spillover_ratio(modes: list[dict]) -> float | None:
    """The bound on control spillover into the modes above the Nyquist frequency: the smallest
    ratio, over those modes and every timing, of the closed-loop decay rate to the open-loop one
    (1: untouched; below 1: spillover takes some of their damping; negative: it drives them).
    Only modes up to ``CHECK_BAND`` loop rates: above, a mode loses e^-4 of its amplitude a step
    or more and the eigenvalues of such modes crowd near the origin, so the one assigned to a mode
    is not reliably its own (at 5 kHz a 1.1 MHz truth mode read 0.014 through a neighbour's).
    None when no such mode has damping to compare with."""
    r = [min([x["decay_rate_per_s"], *x["late_decay_rates_per_s"]]) / x["open_loop_decay_rate_per_s"]
         for x in modes if x["above_nyquist"] and x["open_loop_decay_rate_per_s"] > 0 and x["resolved"]
         and x["samples_per_period"] * CHECK_BAND >= 1.0]
    return float(min(r)) if r else None


def _truncated(truth, n: int):
    """The first ``n`` modes of a truth/design model."""
    return replace(truth, omega=truth.omega[:n], zeta=truth.zeta[:n], Bv=truth.Bv[:n], Bn=truth.Bn[:n],
                   Y=truth.Y[:, :n], Theta=truth.Theta[:, :n],
                   modal=replace(truth.modal, omega=truth.modal.omega[:n], phi=truth.modal.phi[:, :n],
                                 phi_full=truth.modal.phi_full[:, :n], B=truth.modal.B[:n]))


def _stability(Ap, Bp, Cp, Ac, Bc, Cc, d: RuntimeDesign, cycle_s: float) -> dict:
    ra = closed_loop_radius(Ap, Bp, Cp, d)
    rc = closed_loop_radius(Ac, Bc, Cc, d)
    ra1 = closed_loop_radius(Ap, Bp, Cp, d, late=1)
    rc1 = closed_loop_radius(Ac, Bc, Cc, d, late=1)
    ra2 = closed_loop_radius(Ap, Bp, Cp, d, late=2)
    rc2 = closed_loop_radius(Ac, Bc, Cc, d, late=2)
    return {"radius": ra, "controlled_radius": rc, "cycle_s": cycle_s,
            "controlled_decay_rate": -np.log(max(rc, 1e-300)) / cycle_s,
            "stable": bool(ra <= 1 + GROWTH_TOL and rc < 1),
            "late_radius": ra1, "late_controlled_radius": rc1,
            "robust_to_late_setpoints": bool(ra1 <= 1 + GROWTH_TOL and rc1 < 1),
            "two_late_radius": ra2, "two_late_controlled_radius": rc2,
            "robust_to_two_late_setpoints": bool(ra2 <= 1 + GROWTH_TOL and rc2 < 1)}


def _amplifier(rig, rate: float, beam=None) -> dict | None:
    """The amplifier the rig describes at the loop rate (plant_emulator.wire), for the design file;
    None when the wire cannot carry it (a fractional rate): the emulator refuses such a rig anyway."""
    from plant_emulator.wire import describe

    try:
        return describe(rig, rate, beam=beam).as_dict()
    except ValueError:
        return None


def converged_fe_model(rig: Rig, rate: float) -> ModalModel:
    """The rig's FE model on a ``MESH_CHECK_REFINE`` times finer mesh (its own mass matrix),
    truncated to as many modes as the rig's own mesh has, or to those below the loop rate
    ``rate`` [Hz] when there are more: the design model of the model-robust gains. A mode
    between the Nyquist frequency and the loop rate aliases onto the controlled band; left out
    of the observer, it feeds the estimates of the modes it aliases onto (at 20 kHz the
    cantilever's 11 kHz mode 7 grows on the lumped-mesh check plants). Why: the paper's 3-element lumped mesh is 15 % low on the cantilever's mode 1, 34 % on
    mode 2, 46 % on mode 3; an observer on those frequencies feeds a plant's true mode 2 into its
    mode-1 estimate, and the loop grows on a converged-mesh plant even with mode 1 alone
    controlled (docs/RUNTIME_MODES.md). Up to 10 kHz the same observer size as the rig's mesh."""
    t = truthmod.build(rig, EmulatorConfig(refine=MESH_CHECK_REFINE))
    n = max(fe_model(rig).n_modes, int(np.sum(t.omega / (2 * np.pi) < rate)))
    from plant_emulator.model.modal_model import from_truth

    return from_truth(t, rig, {"kind": "fe", "rig": rig.name, "rig_source": str(rig.source),
                               "refine": MESH_CHECK_REFINE}).truncated(n)


def default_model(rig: Rig, rate: float | None = None) -> ModalModel:
    """The design model :func:`build` uses without ``model``: the converged-mesh FE model
    (:func:`converged_fe_model`) with the default "robust-model" gains, else the rig's own FE model."""
    rate = float(rate or rig.control.rate)
    return _design_model(rig, None, rate if rig.observer_config.gains == "robust-model" and CONVERGED_DESIGN_MODEL else None)


def design_truth(rig: Rig, d: RuntimeDesign):
    """The design's own FE model as a truth model (:class:`plant_emulator.model.truth.TruthModel`, the
    emulator's stepper can run it): the mesh it was designed on (``meta["model_source"]``),
    truncated to its observer's modes. For tests and checks of the loop on its exact model."""
    src = d.meta.get("model_source", {})
    if src.get("kind") != "fe":
        raise ValueError("the design's model is not an FE model")
    t = truthmod.build(rig, EmulatorConfig(refine=int(src.get("refine", 1))))
    return _truncated(t, d.n_states // 2) if src.get("refine", 1) != 1 else t


def _design_model(rig: Rig, model: ModalModel | None, converged_rate: float | None = None) -> ModalModel:
    """``model`` checked against the rig's actuators and sensors, or the rig's FE model (on the
    converged mesh of :func:`converged_fe_model` at that loop rate when ``converged_rate``)."""
    if model is None:
        return converged_fe_model(rig, converged_rate) if converged_rate else fe_model(rig)
    m, p = len(rig.beam.actuators), len(rig.sensors)
    if model.Bv.shape[1] != m or model.C.shape[0] != p:
        raise laws.DesignError(f"the model has {model.Bv.shape[1]} actuator(s) and {model.C.shape[0]} sensor(s), "
                               f"the rig {m} and {p}")
    return model


def model_matrices(model: ModalModel, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete ``(Ap, Bp, Cp)`` of a modal model at ``dt`` (exact ZOH, its own damping)."""
    Ap, Bp = _modal_dss(model.omega, model.Bv, dt, model.zeta)
    return Ap, Bp, np.hstack([model.C, np.zeros_like(model.C)])
