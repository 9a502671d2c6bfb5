"""Frequency-response estimation from a sweep record: H1 with coherence, averaged segments.

- periodic excitation (multisine, chirp): each analysed period is one segment, rectangular window
  (the excitation is periodic in it: no leakage), ``H1 = sum(conj U Y) / sum(|U|^2)`` on the excited
  lines;
- random excitation: Welch segments with a Hann window and 50 % overlap; with several actuators
  driven at once by independent noise, ``H1 = S_yu S_uu^-1`` per line (MIMO H1).

Missed samples (``ok`` False) are never interpolated into H: periodic excitation averages each
position of the period over the periods in which it was measured (synchronous averaging, which a
host that skips steps needs: no long segment is ever complete there); Welch drops a segment with
a missed sample. Coherence is the ordinary coherence ``|S_yu|^2 / (S_uu S_yy)`` of each
(sensor, actuator) pair (for MIMO random, the multiple coherence of each sensor).

Conventions (python-control / scipy.signal): ``H[f, i, j]`` is the response of sensor ``i`` to
actuator ``j`` at ``f`` [Hz]; ``u`` is the voltage held over ``[t_k, t_k+1)`` and ``y`` the reading at
``t_k``, so the estimate is the sampled (zero-order hold) response, one-sample delay included.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.commission.sweep_signals import excited_lines


@dataclass
class FRF:
    """``f`` (nf,) [Hz]; ``H`` (nf, p, m) reading per volt; ``coherence`` (nf, p, m); ``segments``
    used per actuator; ``dropped``: for random excitation the segments dropped (missed samples),
    for periodic excitation the positions of the period never measured (filled, see
    :func:`periodic_h1`)."""

    f: np.ndarray
    H: np.ndarray
    coherence: np.ndarray
    segments: list
    dropped: list


def periodic_h1(u: np.ndarray, y: np.ndarray, ok: np.ndarray, period: int, dt: float,
                band: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """H1 of a periodic excitation over whole periods of one actuator's block: ``u`` (N,) the
    planned (periodic) voltage, ``y`` (N, p), ``ok`` (N,) whether ``y`` was measured.

    Synchronous averaging: each position of the period is averaged over the periods in which it
    was measured (a missed sample is left out of its position's mean, not filled), then one DFT
    gives ``Y_k``, and ``H1 = Y_k / U_k``. A position measured in no period at all is filled from
    its neighbours and counted (returned as ``holes``; 0 unless the link lost the same position
    in every period). Coherence per line is ``|sum_p Y_p|^2 / (P sum_p |Y_p|^2)`` of the per-period
    spectra, where a missed sample takes its position's mean (the coherence alone sees that fill:
    it under-reports the noise of the few missed samples, never the response).
    Returns ``(f, H (nf, p), coherence (nf, p), periods, holes)``."""
    P = len(u) // period
    k = excited_lines(period, dt, band)
    yp = y[: P * period].reshape(P, period, -1)
    okp = ok[: P * period].reshape(P, period)
    cnt = okp.sum(axis=0)
    ysum = np.where(okp[:, :, None], np.nan_to_num(yp), 0.0).sum(axis=0)
    mean = ysum / np.maximum(cnt, 1)[:, None]
    holes = np.flatnonzero(cnt == 0)
    if holes.size:
        if holes.size > period // 2:
            raise ValueError(f"{holes.size} of {period} positions of the period were never measured: "
                             "the link lost too many samples (lengthen --duration for more periods)")
        good = np.flatnonzero(cnt > 0)
        for i in range(mean.shape[1]):
            mean[holes, i] = np.interp(holes, good, mean[good, i], period=period)
    U = np.fft.rfft(u[:period])[k]
    Y = np.fft.rfft(mean, axis=0)[k]
    H = Y / U[:, None]
    filled = np.where(okp[:, :, None], np.nan_to_num(yp), mean[None])
    Yp = np.fft.rfft(filled, axis=1)[:, k]  # (P, nf, p)
    coh = np.abs(Yp.sum(axis=0)) ** 2 / np.maximum(P * np.sum(np.abs(Yp) ** 2, axis=0), 1e-300)
    if P == 1:
        coh[:] = np.nan  # one period: coherence is 1 by construction, it says nothing
    return k / (period * dt), H, coh, P, int(holes.size)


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
    """The FRF of a sweep recorded with ``plan`` (:class:`~controller.commission.sweep_signals.Plan`):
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


def output_psd(y: np.ndarray, ok: np.ndarray, nperseg: int, dt: float) -> tuple[np.ndarray, np.ndarray, int]:
    """One-sided PSD (nf, p) [unit^2/Hz] of the readings by Welch (Hann, 50 % overlap). Missed
    samples are masked out of each segment (zero weight, never filled) and the segment's scale is
    the window energy over the samples it kept, so the level stays right; the mask's own spectrum
    spreads a little power between lines (a magnitude-only estimate, where that is acceptable).
    Segments keeping under half their samples are dropped. Returns ``(f, S, segments used)``."""
    from scipy.signal import get_window

    w = get_window("hann", nperseg)
    S = np.zeros((nperseg // 2 + 1, y.shape[1]))
    used = 0
    for s0 in range(0, len(y) - nperseg + 1, nperseg // 2):
        sl = slice(s0, s0 + nperseg)
        m = ok[sl]
        if m.mean() < 0.5:
            continue
        seg = np.where(m[:, None], np.nan_to_num(y[sl]), 0.0)
        seg = np.where(m[:, None], seg - seg[m].mean(axis=0), 0.0)
        wm = w * m
        Y = np.fft.rfft(seg * wm[:, None], axis=0)
        S += (2.0 * dt / np.sum(wm**2)) * np.abs(Y) ** 2
        used += 1
    if used == 0:
        raise ValueError("no segment kept half of its samples: the link lost too many")
    S /= used
    S[0] /= 2
    return np.fft.rfftfreq(nperseg, dt), S, used


def random_force_psd(f: np.ndarray, amplitude: float, cutoff: float, dt: float) -> np.ndarray:
    """One-sided PSD [N^2/Hz] of the emulator's RANDOM force (RMS ``amplitude`` [N], 4th-order
    Butterworth below ``cutoff`` [Hz], generated at ``dt``): white noise of variance ``gain^2``
    through the filter, ``2 dt gain^2 |H_b(exp(j w dt))|^2`` (plant_emulator.excitation.Random)."""
    from scipy.signal import sosfreqz

    from plant_emulator.excitation import Random

    src = Random(1, amplitude, 0.0, 1.0, cutoff, dt)
    _, h = sosfreqz(np.array(src._sos), worN=np.asarray(f, float), fs=1.0 / dt)
    return 2.0 * dt * src._gain**2 * np.abs(h) ** 2
