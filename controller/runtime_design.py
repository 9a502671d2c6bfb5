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
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.linalg

from plant_emulator import truth as truthmod
from plant_emulator.discretize import modal_input_matrix, modal_state_matrix, zoh
from plant_emulator.rig import EmulatorConfig, Rig
from plant_emulator.sensors import output_matrix

from . import gains, laws
from .modal_model import ModalModel, fe_model
from .design_file import DesignFileError, RuntimeDesign  # noqa: F401 (re-exported: the file format lives there)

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


def kalman_gain(A: np.ndarray, C: np.ndarray, Q: np.ndarray, Rn: np.ndarray) -> np.ndarray:
    """Steady-state Kalman filter gain ``L = P C^T (C P C^T + Rn)^-1`` of the measurement update,
    with ``P`` the predicted covariance of the discrete Riccati equation (scipy's solver, or the
    doubling algorithm where scipy's reordering fails)."""
    try:
        P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, Rn)
    except (ValueError, np.linalg.LinAlgError):
        P = dare_doubling(A.T, C.T, Q, Rn)
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + Rn)


def closed_loop_step(Ap, Bp, Cp, d: RuntimeDesign, w: int, late: int = 0) -> np.ndarray:
    """One loop step of plant (``Ap, Bp, Cp``) + observer + law of window ``w`` + delay, on the
    state ``[x_plant, x_hat_pred, v_newest, v_older...]`` (clamp inactive).

    ``late = 0`` is the nominal timing (the voltage commanded after sample k is held from sample
    k+1 on, as the observer assumes); ``late = 1`` models setpoints that always arrive one sample
    late, so the plant holds the command before the one the observer thinks it holds."""
    A, B, C, L, K = d.A, d.B, d.C, d.L, d.K[w]
    n, S, m = Ap.shape[0], A.shape[0], B.shape[1]
    N = n + S + m * (1 + late)
    applied = n + S + m * late  # where the command the plant holds sits in the state
    ALC = A @ L @ Cp
    AIL = A @ (np.eye(S) - L @ C)
    M = np.zeros((N, N))
    M[:n, :n], M[:n, applied:applied + m] = Ap, Bp
    M[n:n + S, :n], M[n:n + S, n:n + S], M[n:n + S, n + S:n + S + m] = ALC, AIL, B
    M[n + S:n + S + m] = -K @ M[n:n + S]
    for j in range(1, late + 1):  # the queue of commands not yet applied shifts by one
        M[n + S + m * j:n + S + m * (j + 1), n + S + m * (j - 1):n + S + m * j] = np.eye(m)
    return M


def closed_loop_radius(Ap, Bp, Cp, d: RuntimeDesign, interval_steps: int | None = None, late: int = 0) -> float:
    """Spectral radius of one full time-sharing cycle of the sampled closed loop."""
    iv = d.interval_steps if interval_steps is None else interval_steps
    maps = [closed_loop_step(Ap, Bp, Cp, d, w, late) for w in range(d.n_windows)]
    P = np.eye(maps[0].shape[0])
    for M in maps:
        P = np.linalg.matrix_power(M, iv if d.n_windows > 1 else 1) @ P
    return float(np.max(np.abs(np.linalg.eigvals(P))))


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


def build(rig: Rig, rate: float | None = None, check_truth: bool = False,
          interval_steps: int | None = None, model: ModalModel | None = None) -> RuntimeDesign:
    """The runtime design of ``rig`` at ``rate`` [Hz] (default ``[control] rate``) from ``model``
    (a :class:`~controller.modal_model.ModalModel`: identified by ``piezohil identify``; default
    the rig's FE model). The rig's ``[emulator]`` table (the truth a bench would not give) is read
    only with ``check_truth``."""
    rate = float(rate or rig.control.rate)
    dt = 1.0 / rate
    if not rig.beam.actuators:
        raise laws.DesignError("the rig has no actuators")
    if not rig.sensors:
        raise laws.DesignError("the rig has no sensors: the observer needs at least one [[sensor]]")
    ob = rig.observer_config
    # --- the design model (commissioning, issue 11): one ModalModel type, FE or identified.
    design = _design_model(rig, model)
    m = design.Bv.shape[1]
    n_all = design.n_modes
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
    L = kalman_gain(A, C, Q, np.diag(rn))

    # The law: the paper's modal LQR (sampled counterpart by default) through B_CC^-1 per window.
    R = rig.control.weighting
    rows = (gains.discrete_feedback_rows(design.omega[:n_c], R, dt) if ob.gains == "discrete"
            else gains.feedback_rows(design.omega[:n_c], R))
    Bm = Bv[:n_c] / _mpv(rig)  # modal input per unit moment
    law = laws.design(rig.control.law, design.omega[:n_c], Bm, R, dt, rows=rows)
    mpv = _mpv(rig)
    W = len(law.windows)
    K = np.zeros((W, m, 2 * n_o))
    for i, win in enumerate(law.windows):
        Kv = win.K / mpv[:, None]  # moments -> volts
        K[i, :, :n_c] = Kv[:, :n_c]
        K[i, :, n_o:n_o + n_c] = Kv[:, n_c:]
    from plant_emulator.beam import build as build_beam

    vlim = build_beam(rig.beam).voltage_limits.astype(float)
    if rig.limits.voltage:
        vlim = np.minimum(vlim, rig.limits.voltage)

    meta = {
        "rig": rig.name, "rig_source": rig.source, "rate_hz": rate, "dt": dt, "law": rig.control.law,
        "weighting": R, "gains": ob.gains, "control_modes": n_c, "observer_modes": n_o,
        "design_modes": n_all, "windows": [[k + 1 for k in w.modes] for w in law.windows],
        "window_condition": [w.condition for w in law.windows],
        "frequencies_hz": (design.omega[:n_o] / (2 * np.pi)).tolist(),
        "actuator_elements": [a.element for a in rig.beam.actuators],
        "moment_per_volt": mpv.tolist(),
        "sensor_kinds": [s.kind for s in rig.sensors],
        "sensor_full_scale": [s.full_scale for s in rig.sensors],
        "sensor_places": [s.element if s.kind == "strain" else s.node for s in rig.sensors],
        "process_noise": q, "measurement_noise": rn.tolist(),
        "node_id": rig.link.node_id, "loss_periods": rig.link.loss_periods,
        "excitation": {"node": rig.excitation_node, "amplitude": rig.excitation.amplitude,
                       "duration": rig.excitation.duration},
    }
    d = RuntimeDesign(A, B, C, L, K, vlim, 1, meta)

    # Interval: among whole-step intervals whose loop on the whole design plant has no growing
    # mode, the one whose controlled modes decay fastest in the worst of three timings: nominal,
    # and every setpoint one or two samples late (a loaded host; switching near modal periods makes some
    # intervals fragile to that). Modes the law never controls stay undamped in an undamped design
    # model, radius exactly 1: "no growing mode" is radius <= 1 + 1e-9.
    zeta = rig.control.damping
    design_d = design.with_damping(zeta) if design.source.get("kind") == "fe" else design
    Ap, Bp, Cp = model_matrices(design_d, dt)
    ctl = design_d.truncated(n_c)
    Ac, Bc, Cc = model_matrices(ctl, dt)
    cycle = lambda c: c * W * dt  # noqa: E731
    rate_of = lambda r, c: -np.log(max(r, 1e-300)) / cycle(c)  # noqa: E731
    if W == 1:
        best = 1
    elif interval_steps:
        best = int(interval_steps)
    else:
        top = max(1, int(np.ceil(2 * (2 * np.pi / design.omega[0]) / (W * dt))))
        cands = np.unique(np.round(np.geomspace(1, top, 12)).astype(int))
        scan = {}
        for c in cands:
            c = int(c)
            ra = closed_loop_radius(Ap, Bp, Cp, d, c)
            worst = min(rate_of(closed_loop_radius(Ac, Bc, Cc, d, c, late), c) for late in (0, 1, 2))
            scan[c] = (ra, worst)
        ok = [c for c, v in scan.items() if v[0] <= 1 + GROWTH_TOL] or list(scan)
        best = max(ok, key=lambda c: scan[c][1])
        d.meta["interval_scan"] = {str(c): {"radius": v[0], "worst_controlled_decay_rate": v[1]}
                                   for c, v in scan.items()}
    d.interval_steps = best
    d.meta["interval_steps"] = best
    d.meta["interval_s"] = best * dt
    d.meta["stability"] = {"design": _stability(Ap, Bp, Cp, Ac, Bc, Cc, d, cycle(best))}
    d.meta["stability"]["design"]["assumed_damping"] = zeta if design.source.get("kind") == "fe" else design.zeta.tolist()
    d.meta["model_source"] = design.source  # where the design model came from (FE or an identification)
    if check_truth and rig.emulator:
        truth = truthmod.build(rig)
        At, Bt, Ct = plant_matrices(truth, dt, rig.sensors)
        rt = closed_loop_radius(At, Bt, Ct, d)
        d.meta["stability"]["truth"] = {"radius": rt, "stable": bool(rt <= 1 + GROWTH_TOL), "modes": truth.n_modes}
    obs = np.linalg.eigvals(A @ (np.eye(2 * n_o) - L @ C))
    d.meta["observer_poles"] = {
        "discrete_abs": sorted(np.abs(obs).tolist()),
        "continuous": [[float(z.real), float(z.imag)] for z in np.log(obs.astype(complex)) / dt],
    }
    return d


def _design_model(rig: Rig, model: ModalModel | None) -> ModalModel:
    """``model`` checked against the rig's actuators and sensors, or the rig's FE model."""
    if model is None:
        return fe_model(rig)
    m, p = len(rig.beam.actuators), len(rig.sensors)
    if model.Bv.shape[1] != m or model.C.shape[0] != p:
        raise laws.DesignError(f"the model has {model.Bv.shape[1]} actuator(s) and {model.C.shape[0]} sensor(s), "
                               f"the rig {m} and {p}")
    return model


def model_matrices(model: ModalModel, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete ``(Ap, Bp, Cp)`` of a modal model at ``dt`` (exact ZOH, its own damping)."""
    Ap, Bp = _modal_dss(model.omega, model.Bv, dt, model.zeta)
    return Ap, Bp, np.hstack([model.C, np.zeros_like(model.C)])


#: Up to this many design modes the observer models them all by default.
MAX_FULL_OBSERVER = 20

#: A radius above 1 + this is a growing mode (the design model's uncontrolled modes sit at 1).
GROWTH_TOL = 1e-9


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


def _mpv(rig: Rig) -> np.ndarray:
    from plant_emulator.beam import build as build_beam

    return build_beam(rig.beam).moment_per_volt.astype(float)
