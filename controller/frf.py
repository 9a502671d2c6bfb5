"""Frequency-response estimation from a sweep record: H1 with coherence, averaged segments.

- periodic excitation (multisine, chirp): each analysed period is one segment, rectangular window
  (the excitation is periodic in it: no leakage), ``H1 = sum(conj U Y) / sum(|U|^2)`` on the excited
  lines;
- random excitation: Welch segments with a Hann window and 50 % overlap; with several actuators
  driven at once by independent noise, ``H1 = S_yu S_uu^-1`` per line (MIMO H1).

A segment that holds a missed sample (``ok`` False: a lost sample or a setpoint that was not sent)
is dropped, never interpolated. Coherence is the ordinary coherence ``|S_yu|^2 / (S_uu S_yy)`` of each
(sensor, actuator) pair (for MIMO random, the multiple coherence of each sensor).

Conventions (python-control / scipy.signal): ``H[f, i, j]`` is the response of sensor ``i`` to
actuator ``j`` at ``f`` [Hz]; ``u`` is the voltage held over ``[t_k, t_k+1)`` and ``y`` the reading at
``t_k``, so the estimate is the sampled (zero-order hold) response, one-sample delay included.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sweep_signals import excited_lines


@dataclass
class FRF:
    """``f`` (nf,) [Hz]; ``H`` (nf, p, m) reading per volt; ``coherence`` (nf, p, m); ``segments``
    used per actuator; ``dropped`` segments (missed samples)."""

    f: np.ndarray
    H: np.ndarray
    coherence: np.ndarray
    segments: list
    dropped: list


def periodic_h1(u: np.ndarray, y: np.ndarray, ok: np.ndarray, period: int, dt: float,
                band: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """SISO-input H1 over whole periods of one actuator's block: ``u`` (N,), ``y`` (N, p), ``ok``
    (N,). Returns ``(f, H (nf, p), coherence (nf, p), used, dropped)``."""
    n_per = len(u) // period
    k = excited_lines(period, dt, band)
    Suu = np.zeros(len(k))
    Syu = np.zeros((len(k), y.shape[1]), complex)
    Syy = np.zeros((len(k), y.shape[1]))
    used = dropped = 0
    for i in range(n_per):
        sl = slice(i * period, (i + 1) * period)
        if not np.all(ok[sl]):
            dropped += 1
            continue
        U = np.fft.rfft(u[sl])[k]
        Y = np.fft.rfft(y[sl], axis=0)[k]
        Suu += np.abs(U) ** 2
        Syu += Y * np.conj(U)[:, None]
        Syy += np.abs(Y) ** 2
        used += 1
    if used == 0:
        raise ValueError("every period of the sweep holds a missed sample: nothing to estimate from")
    H = Syu / Suu[:, None]
    coh = np.abs(Syu) ** 2 / np.maximum(Suu[:, None] * Syy, 1e-300)
    if used == 1:
        coh[:] = np.nan  # one segment: coherence is 1 by construction, it says nothing
    return k / (period * dt), H, coh, used, dropped


def welch_h1(u: np.ndarray, y: np.ndarray, ok: np.ndarray, nperseg: int, dt: float,
             band: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """MIMO H1 from random excitation: ``u`` (N, m), ``y`` (N, p). Hann window, 50 % overlap.
    Returns ``(f, H (nf, p, m), coherence (nf, p, m), used, dropped)``; coherence is the multiple
    coherence of each sensor (the same for all its actuators)."""
    from scipy.signal import get_window

    N, m = u.shape
    p = y.shape[1]
    w = get_window("hann", nperseg)
    step = nperseg // 2
    f_all = np.fft.rfftfreq(nperseg, dt)
    sel = (f_all >= band[0]) & (f_all <= band[1]) & (f_all > 0)
    nf = int(sel.sum())
    Suu = np.zeros((nf, m, m), complex)
    Syu = np.zeros((nf, p, m), complex)
    Syy = np.zeros((nf, p))
    used = dropped = 0
    for s0 in range(0, N - nperseg + 1, step):
        sl = slice(s0, s0 + nperseg)
        if not np.all(ok[sl]):
            dropped += 1
            continue
        U = np.fft.rfft((u[sl] - u[sl].mean(axis=0)) * w[:, None], axis=0)[sel]
        Y = np.fft.rfft((y[sl] - y[sl].mean(axis=0)) * w[:, None], axis=0)[sel]
        Suu += np.einsum("fa,fb->fab", U, np.conj(U))
        Syu += np.einsum("fi,fb->fib", Y, np.conj(U))
        Syy += np.abs(Y) ** 2
        used += 1
    if used < m + 1:
        raise ValueError(f"only {used} usable segment(s) for {m} actuator(s): lengthen the sweep")
    H = np.einsum("fib,fba->fia", Syu, np.linalg.inv(Suu))
    # Multiple coherence of each output: (H Suu H^H) / Syy.
    num = np.einsum("fia,fab,fib->fi", H, Suu, np.conj(H)).real
    coh = np.repeat((num / np.maximum(Syy, 1e-300))[:, :, None], m, axis=2)
    return f_all[sel], H, coh, used, dropped


def estimate(plan, u: np.ndarray, y: np.ndarray, ok: np.ndarray) -> FRF:
    """The FRF of a sweep recorded with ``plan`` (:class:`~controller.sweep_signals.Plan`):
    ``u`` (N, m) held voltages, ``y`` (N, p) readings, ``ok`` (N,) both valid at that sample."""
    if plan.kind == "random":
        (first, last, _), = plan.blocks
        f, H, coh, used, dropped = welch_h1(u[first:last], y[first:last], ok[first:last], plan.period, plan.dt,
                                            plan.band)
        return FRF(f, H, coh, [used] * plan.m, [dropped] * plan.m)
    cols, cohs, segs, drops = [], [], [], []
    for first, last, a in plan.blocks:
        f, H, coh, used, dropped = periodic_h1(u[first:last, a], y[first:last], ok[first:last], plan.period,
                                               plan.dt, plan.band)
        cols.append(H)
        cohs.append(coh)
        segs.append(used)
        drops.append(dropped)
    return FRF(f, np.stack(cols, axis=2), np.stack(cohs, axis=2), segs, drops)
