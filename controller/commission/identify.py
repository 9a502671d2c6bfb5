"""Modal identification from a sweep: natural frequencies, damping ratios, and per mode the input
gain of each actuator and the output gain of each sensor.

1. Modes are located on the measured FRF (peaks of the mode indicator function, the sum over all
   (sensor, actuator) pairs of ``|H|^2`` normalised per pair).
2. Poles: LSCF (least-squares complex frequency, a common-denominator fit of every FRF at once)
   from sdypy-ema, with its stabilisation and the stable pole closest to each peak.
3. Refinement in the time domain (output error, variable projection): every mode's exact
   zero-order-hold response to the voltage the amplifier really held (see
   :func:`controller.commission.sweep.held_voltages`) is fitted to every measured sample, with a
   quasi-static term per (sensor, actuator) for the modes outside the band and an offset per
   sensor. Frequencies and damping are the nonlinear parameters (scipy least_squares); the modal
   gains are linear (least squares) given them. This is what makes the estimate immune to the
   samples a loaded host skips: missing readings are left out of the fit, and the input is
   exactly what was held, so no hold error becomes noise.
4. Per mode the (sensor x actuator) gain matrix is split into its rank-one factors
   ``C[:, k] Bv[k]`` (SVD); the free scale of the modal coordinate is fixed by the FE model's input
   gain of the mode it pairs with when one is given (else ``|Bv[k]| = 1``).
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant_emulator.model.modal_model import ModalModel


class IdentifyError(ValueError):
    """A sweep that cannot be identified (names why)."""


#: Refuse a sweep whose median coherence over the lines near the modes is below this.
MIN_COHERENCE = 0.3
#: A mode is a peak at least this much (dB) above its surroundings in the mode indicator function.
PEAK_PROMINENCE_DB = 20.0


@dataclass
class Sweep:
    path: str
    meta: dict
    arrays: dict

    @property
    def dt(self) -> float:
        return float(self.meta["dt"])


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except FileNotFoundError:
        raise IdentifyError(f"{path}: no such file") from None
    except Exception as exc:
        raise IdentifyError(f"{path}: not a sweep file ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != "piezohil-sweep":
        raise IdentifyError(f"{path}: not a sweep file from `piezohil sweep`")
    need = {"f", "H", "coherence", "y", "u_held", "ok"}
    if missing := sorted(need - set(arrays)):
        raise IdentifyError(f"{path}: missing array(s) {', '.join(missing)}")
    return Sweep(str(path), meta, arrays)


def check_rig(sw: Sweep, rig) -> None:
    """Refuse a sweep of another rig (name, actuators or sensors differ)."""
    m = sw.meta
    problems = []
    if m["rig"] != rig.name:
        problems.append(f"the sweep is of rig {m['rig']!r}, not {rig.name!r}")
    kinds = [s.kind for s in rig.sensors]
    places = [s.element if s.kind == "strain" else s.node for s in rig.sensors]
    if kinds != m["sensor_kinds"] or places != m["sensor_places"]:
        problems.append(f"sensors differ (sweep {list(zip(m['sensor_kinds'], m['sensor_places']))}, "
                        f"rig {list(zip(kinds, places))})")
    acts = [a.element for a in rig.beam.actuators]
    if acts != m["actuator_elements"]:
        problems.append(f"actuators differ (sweep on elements {m['actuator_elements']}, rig {acts})")
    if problems:
        raise IdentifyError("refusing the sweep: " + "; ".join(problems))


def mode_indicator(H: np.ndarray) -> np.ndarray:
    """Sum over (sensor, actuator) pairs of ``|H|^2`` normalised by each pair's peak (nf,)."""
    a = np.abs(H.reshape(H.shape[0], -1)) ** 2
    return np.sum(a / np.maximum(a.max(axis=0), 1e-300), axis=1)


def find_modes(f: np.ndarray, H: np.ndarray, k: int | None) -> np.ndarray:
    """Frequencies [Hz] of the ``k`` most prominent peaks (all above the prominence threshold
    when ``k`` is None), ascending."""
    from scipy.signal import find_peaks

    mif = 10 * np.log10(mode_indicator(H) + 1e-300)
    df = f[1] - f[0]
    # Smooth over about 1 Hz: the noise of a single line must not make a peak.
    w = max(1, int(round(1.0 / df)))
    sm = np.convolve(mif, np.ones(w) / w, mode="same") if w > 1 else mif
    peaks, props = find_peaks(sm, prominence=3.0, distance=max(1, int(round(5.0 / df))))
    prom = props["prominences"]
    order = np.argsort(prom)[::-1]
    if k is None:
        order = order[prom[order] >= PEAK_PROMINENCE_DB]
    else:
        order = order[:k]
    # Each peak at the highest raw line within +-w lines.
    out = []
    for i in peaks[order]:
        lo, hi = max(0, i - w), min(len(f), i + w + 1)
        out.append(f[lo + int(np.argmax(mif[lo:hi]))])
    return np.sort(np.array(out, float))


def lscf_poles(f: np.ndarray, H: np.ndarray, approx_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LSCF poles (sdypy-ema) nearest ``approx_hz``: ``(f_n [Hz], zeta)``; NaN where none is found."""
    import sdypy.EMA as EMA

    frf = H.reshape(H.shape[0], -1).T  # (pairs, nf)
    order = int(min(60, max(12, 4 * len(approx_hz) + 8)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = EMA.Model(frf=frf, freq=f, lower=float(f[0]), upper=float(f[-1]), pol_order_high=order,
                      frf_form="receptance")
        import contextlib
        import io

        with contextlib.redirect_stderr(io.StringIO()):
            m.get_poles(show_progress=False)
        fn, zn = np.full(len(approx_hz), np.nan), np.full(len(approx_hz), np.nan)
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                m.select_closest_poles(list(approx_hz), f_window=max(4.0, 20 * (f[1] - f[0])))
            fn[:], zn[:] = np.asarray(m.nat_freq, float), np.asarray(m.nat_xi, float)
        except Exception:  # no stable pole near a peak: the refinement starts from the peak
            pass
    return fn, zn


def zoh_filter(omega: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(b, a)`` of the exact ZOH response of ``u'' + 2 zeta w u' + w^2 u = v`` (output ``u``)
    for scipy.signal.lfilter: ``y_k`` answers ``v`` held up to ``t_k`` (one-sample delay included)."""
    from plant_emulator.model.discretize import zoh_coefficients  # the emulator's own closed-form ZOH

    a11, a12, a21, a22, b1, b2 = (float(c) for c in zoh_coefficients(omega, zeta, dt))
    return (np.array([0.0, b1, a12 * b2 - a22 * b1]),
            np.array([1.0, -(a11 + a22), a11 * a22 - a12 * a21]))


class OutputError:
    """The time-domain fit: readings ``y`` (N, p) where ``ok``, held voltages ``u`` (N, m)."""

    def __init__(self, y, ok, u, dt, stride: int = 1):
        self.dt = dt
        self.u = np.asarray(u, float)
        self.ok = np.asarray(ok, bool).copy()
        if stride > 1:  # every stride-th measured sample: the iterations' cheaper residual
            keep = np.zeros(len(self.ok), bool)
            keep[np.flatnonzero(self.ok)[::stride]] = True
            self.ok = keep
        y = np.asarray(y, float)
        self.y = y[self.ok]
        self.scale = np.sqrt(np.mean(self.y**2, axis=0)) + 1e-300
        self.yn = self.y / self.scale
        N, m = self.u.shape
        static = np.vstack([np.zeros((1, m)), self.u[:-1]])  # quasi-static: the held voltage
        self.fixed = np.hstack([static, np.ones((N, 1))])[self.ok]
        idx = np.flatnonzero(self.ok)
        self._prev = np.maximum(idx - 1, 0)  # the sample before each measured one (z^-1 column)
        self._first_ok = idx == 0

    def basis(self, omega, zeta) -> np.ndarray:
        """Per mode two columns per actuator: the response through ``z^-1 / a(z)`` and
        ``z^-2 / a(z)``, so the fitted numerator is free (any residue phase). A setpoint that reached
        the amplifier a sample late now and then (a loaded host) tilts the phase of the modal
        constant; with a free numerator that tilt goes into the numerator, not into the damping.
        Then the fixed columns (quasi-static term, offset). Rows: the measured samples only."""
        from scipy.signal import lfilter

        N, m = self.u.shape
        Phi = np.empty((int(self.ok.sum()), 2 * len(omega) * m + self.fixed.shape[1]))
        col = 0
        for w, z in zip(omega, zeta):
            _, a = zoh_filter(w, z, self.dt)
            for j in range(m):
                x = lfilter([0.0, 1.0], a, self.u[:, j])
                Phi[:, col] = x[self.ok]
                Phi[:, col + 1] = x[self._prev]
                Phi[self._first_ok, col + 1] = 0.0
                col += 2
        Phi[:, col:] = self.fixed
        return Phi

    def solve(self, omega, zeta) -> tuple[np.ndarray, np.ndarray]:
        """Linear gains ``G`` ((2 n m + m + 1), p) and the normalised residual (n_ok, p)."""
        Phi = self.basis(omega, zeta)
        cs = np.sqrt(np.einsum("ij,ij->j", Phi, Phi)) + 1e-300
        Pn = Phi / cs
        # Normal equations of the column-scaled basis (a handful of columns: far cheaper than an
        # SVD of the tall matrix, and well enough conditioned once the columns are normalised).
        G = np.linalg.solve(Pn.T @ Pn + 1e-12 * np.eye(Pn.shape[1]), Pn.T @ self.yn)
        return G / cs[:, None], self.yn - Pn @ G

    def refine(self, f0, z0, max_nfev: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        from scipy.optimize import least_squares

        n = len(f0)
        x0 = np.concatenate([np.log(2 * np.pi * np.asarray(f0)), np.log(np.clip(z0, 1e-5, 0.5))])

        def res(x):
            _, r = self.solve(np.exp(x[:n]), np.exp(x[n:]))
            return r.ravel()

        # Frequencies within +-5 % of the start (LSCF is far closer than that), damping in [1e-5, 0.3].
        lo = np.concatenate([x0[:n] - 0.05, np.full(n, np.log(1e-5))])
        hi = np.concatenate([x0[:n] + 0.05, np.full(n, np.log(0.3))])
        x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
        sol = least_squares(res, x0, bounds=(lo, hi), x_scale=np.concatenate([np.full(n, 1e-3), np.full(n, 0.3)]),
                            diff_step=np.concatenate([np.full(n, 1e-7), np.full(n, 1e-4)]),
                            max_nfev=max_nfev or 60 * (n + 1))
        om, ze = np.exp(sol.x[:n]), np.exp(sol.x[n:])
        G, r = self.solve(om, ze)
        fit = 1.0 - float(np.sum(r**2) / np.sum(self.yn**2))
        return om, ze, G, fit


def output_error_fit(y, ok, u, dt, f0, z0):
    """The refinement in two stages: iterate on a thinned residual (at most :data:`FIT_ROWS`
    measured samples: the cost is in the residual's length), then polish on every measured sample."""
    stride = max(1, int(np.ceil(np.sum(ok) / FIT_ROWS)))
    om, ze, _, _ = OutputError(y, ok, u, dt, stride).refine(f0, z0)
    full = OutputError(y, ok, u, dt)
    return full, full.refine(om / (2 * np.pi), ze, max_nfev=2 * len(om) + 2)


#: Samples the iterations of the time-domain fit use (every k-th measured one).
FIT_ROWS = 6000


#: A mode must explain at least this share of the (per-sensor normalised) measured signal energy:
#: a noise peak taken for a mode explains ~5e-5 of it, the weakest real mode of the steel
#: cantilever ~2e-3 even from a sweep at a load of 15 on 2 cores (0.06 on a usable one). A spurious
#: mode is worse than none: below 1/8 of the loop rate it is controlled, through a tiny input gain.
MIN_CONTRIBUTION = 1e-3


def prune(oe: "OutputError", om, ze, G, fit):
    """Drop, one at a time, the mode whose removal costs the fit least, while that cost is below
    :data:`MIN_CONTRIBUTION`; refine the others again after each drop."""
    dropped = []
    while len(om) > 1:
        _, r = oe.solve(om, ze)
        base, tot = np.sum(r**2), np.sum(oe.yn**2)
        cost = []
        for k in range(len(om)):
            keep = np.arange(len(om)) != k
            _, r2 = oe.solve(om[keep], ze[keep])
            cost.append((np.sum(r2**2) - base) / tot)
        k = int(np.argmin(cost))
        if cost[k] >= MIN_CONTRIBUTION:
            break
        dropped.append({"frequency_hz": float(om[k] / (2 * np.pi)), "damping": float(ze[k]),
                        "contribution": float(cost[k])})
        keep = np.arange(len(om)) != k
        om, ze, G, fit = oe.refine(om[keep] / (2 * np.pi), ze[keep], max_nfev=4 * int(keep.sum()) + 2)
    return om, ze, G, fit, dropped


def identify(sw: Sweep, k: int | None = None, fe: ModalModel | None = None) -> tuple[ModalModel, dict]:
    """The modal model of a sweep and its report (per mode: frequency, damping, fit quality).

    BLAS runs on one thread here: the fit's products are tall and thin, where a second thread only
    spins (measured 2.8 s of CPU on one thread against 9.5 s CPU, 5.6 s wall, on two)."""
    import contextlib

    try:
        from threadpoolctl import threadpool_limits

        limit = threadpool_limits(limits=1)
    except Exception:  # optional: without it BLAS keeps its default threads
        limit = contextlib.nullcontext()
    with limit:
        return _identify(sw, k, fe)


def _identify(sw: Sweep, k: int | None, fe: ModalModel | None) -> tuple[ModalModel, dict]:
    a = sw.arrays
    f, H, coh = a["f"], a["H"], a["coherence"]
    dt = sw.dt
    if np.any(np.asarray(sw.meta.get("segments", [2])) < 2):
        raise IdentifyError("the sweep has fewer than 2 averaged periods per actuator: no coherence to judge it by")
    peaks = find_modes(f, H, k)
    if peaks.size == 0:
        raise IdentifyError(f"no resonance stands {PEAK_PROMINENCE_DB:g} dB out of the FRF in "
                            f"{f[0]:g}-{f[-1]:g} Hz: raise --level or check the actuator and sensors")
    # Coherence near the modes (within 1 % of each peak): too little is a sweep drowned in noise.
    near = np.zeros(len(f), bool)
    for fp in peaks:
        near |= np.abs(f - fp) <= max(0.01 * fp, 2 * (f[1] - f[0]))
    coh_near = float(np.nanmedian(coh[near])) if np.isfinite(coh[near]).any() else float("nan")
    coh_band = float(np.nanmedian(coh)) if np.isfinite(coh).any() else float("nan")
    if not coh_near >= MIN_COHERENCE:
        raise IdentifyError(f"refusing the sweep: median coherence {coh_near:.2f} near the resonances "
                            f"(band {f[0]:g}-{f[-1]:g} Hz) is below {MIN_COHERENCE:g}: too much noise or "
                            "lost samples; raise --level, lengthen --duration, or check the link")
    fl, zl = lscf_poles(f, H, peaks)
    fl = np.where(fl > 0, fl, np.nan)
    zl = np.where(np.isfinite(fl), zl, np.nan)
    f0 = np.where(np.isfinite(fl) & (np.abs(fl - peaks) < 0.02 * peaks), fl, peaks)
    z0 = np.where(np.isfinite(zl) & (zl > 0) & (zl < 0.3), zl, 0.01)
    oe, (om, ze, G, fit) = output_error_fit(a["y"], a["ok"], a["u_held"], dt, f0, z0)
    om, ze, G, fit, dropped = prune(oe, om, ze, G, fit)
    om_raw, ze_raw = om.copy(), ze.copy()
    if not np.all(np.isfinite(om)) or fit <= 0:
        raise IdentifyError(f"the time-domain fit failed (fit {fit:.3f}): too much noise or too few samples")
    order = np.argsort(om)
    om, ze = om[order], ze[order]
    n, m, p = len(om), oe.u.shape[1], oe.y.shape[1]
    num = (G[: 2 * n * m] * oe.scale[None, :]).reshape(n, 2, m, p)  # mode, numerator coefficient, actuator, sensor
    gains, late, tilt = modal_gains(num, om_raw, ze_raw, dt)
    if late > 0:
        # Keep the lateness only if the real-gain model it gives fits the samples better than the
        # plain one does (a phase from an unmodelled alias can also look like lateness).
        g0, _, t0 = modal_gains(num, om_raw, ze_raw, dt, late=0.0)
        fixed = G[2 * n * m:] * oe.scale[None, :]
        u = np.asarray(a["u_held"], float)
        if (real_gain_residual(a["y"], a["ok"], u, dt, om_raw, ze_raw, gains, fixed, late)
                >= real_gain_residual(a["y"], a["ok"], u, dt, om_raw, ze_raw, g0, fixed, 0.0)):
            gains, late, tilt = g0, 0.0, t0
    gains, tilt = gains[order], tilt[order]
    Bv = np.zeros((n, m))
    C = np.zeros((p, n))
    rank1 = []
    for i in range(n):
        U, s, Vt = np.linalg.svd(gains[i].T)  # (p, m)
        c, b = U[:, 0] * s[0], Vt[0]
        rank1.append(float(s[0] ** 2 / max(np.sum(s**2), 1e-300)))
        Bv[i], C[:, i] = b, c
    pairs = pair_with(om, C, fe) if fe is not None else [None] * n
    for i, j in enumerate(pairs):
        ref = fe.Bv[j] if j is not None else None
        scale = np.linalg.norm(ref) if ref is not None and np.linalg.norm(ref) > 0 else 1.0
        sign = np.sign(Bv[i] @ ref) if ref is not None and Bv[i] @ ref != 0 else 1.0
        Bv[i] *= scale * sign
        C[:, i] /= scale * sign
    model = ModalModel(om, ze, Bv, C, {"kind": "identified", "sweep": str(Path(sw.path).resolve()),
                                       "method": "LSCF (sdypy-ema) poles, time-domain output-error refinement",
                                       "rig": sw.meta["rig"], "band_hz": sw.meta["band_hz"]},
                       {"rig": sw.meta["rig"], "sensor_kinds": sw.meta["sensor_kinds"],
                        "sensor_places": sw.meta["sensor_places"], "actuator_elements": sw.meta["actuator_elements"]})
    # Fit quality on the FRF: per mode, 1 - relative residual over the lines within +-1 % of it.
    Hm = model.frf(f, dt)
    modes = []
    for i in range(n):
        fi = om[i] / (2 * np.pi)
        sel = np.abs(f - fi) <= max(0.01 * fi, 3 * (f[1] - f[0]))
        num = np.sum(np.abs(H[sel] - Hm[sel]) ** 2)
        den = np.sum(np.abs(H[sel]) ** 2) + 1e-300
        j = pairs[i]
        q = int(np.argmin(np.abs(peaks - fi)))  # the peak this mode grew from
        modes.append({"mode": i + 1, "frequency_hz": float(fi), "damping": float(ze[i]),
                      "lscf_frequency_hz": float(fl[q]) if np.isfinite(fl[q]) else None,
                      "lscf_damping": float(zl[q]) if np.isfinite(zl[q]) else None,
                      "frf_fit": float(1 - num / den), "rank_one": rank1[i], "phase_tilt_deg": float(tilt[i]),
                      "coherence": float(np.nanmedian(coh[sel])) if np.isfinite(coh[sel]).any() else None,
                      "fe_mode": None if j is None else j + 1,
                      "fe_frequency_hz": None if j is None else float(fe.omega[j] / (2 * np.pi))})
    report = {"rig": sw.meta["rig"], "sweep": sw.path, "frequencies_hz": model.frequencies_hz.tolist(),
              "damping": model.zeta.tolist(), "modes": modes, "time_fit": fit,
              "median_coherence_near_modes": coh_near, "median_coherence_band": coh_band,
              "peaks_hz": peaks.tolist(), "band_hz": sw.meta["band_hz"], "dropped_modes": dropped,
              "late_setpoints": late}
    model.meta["fit"] = {"time_fit": fit, "modes": modes}
    # The fitted quasi-static term of the modes outside the band (p x m, reading per volt, held one
    # sample): not part of the modal model (the observer does not model it), kept for the figures.
    model.meta["static_residual"] = (G[2 * n * m: 2 * n * m + m] * oe.scale[None, :]).T.tolist()
    return model, report


def real_gain_residual(y, ok, u, dt, omega, zeta, gains, fixed, late: float) -> float:
    """Sum of squared residuals (per-sensor normalised) of the real-gain modal model: each mode's
    exact ZOH response to ``(1 - late) u_k + late u_k-1`` times its gains, plus the fitted static
    term and offset ``fixed`` ((m + 1), p)."""
    from scipy.signal import lfilter

    u_eff = (1 - late) * u + late * np.vstack([u[:1], u[:-1]])
    pred = np.zeros((len(u), gains.shape[2]))
    for i in range(len(omega)):
        b, a_ = zoh_filter(omega[i], zeta[i], dt)
        pred += lfilter(b, a_, u_eff, axis=0) @ gains[i]
    m = u.shape[1]
    pred += np.vstack([np.zeros((1, m)), u[:-1]]) @ fixed[:m] + fixed[m]
    res = (np.asarray(y, float) - pred)[ok]
    return float(np.sum((res / (np.sqrt(np.mean(np.asarray(y, float)[ok] ** 2, axis=0)) + 1e-300)) ** 2))


def modal_gains(num: np.ndarray, omega, zeta, dt: float, late: float | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """Real modal gains (n, m, p) from the fitted free numerators ``num`` (n, 2, m, p), the share
    of setpoints that reached the amplifier a sample late, and each mode's residual phase [deg].

    At each mode's resonance ``z_k = exp(j w_k dt)`` the fitted numerator over the exact ZOH one is
    ``r = g F(z_k)``: ``g`` the real modal gain and ``F(z) = 1 - a + a z^-1`` the mean effect of a
    fraction ``a`` of setpoints applied one sample late (a loaded host: the record holds the voltage
    the amplifier should have held). ``a`` is one number for the whole sweep, fitted to the phases of
    every mode and pair (weighted by ``|r|^2``); then ``g = Re(r / F)``. Without this the gain of a
    high mode shrinks and flips sign as ``a`` grows (1683 Hz is 121 deg per sample at 5 kHz)."""
    from scipy.optimize import minimize_scalar

    n = len(omega)
    r = np.zeros(num.shape[:1] + num.shape[2:], complex)  # (n, m, p)
    zk = np.exp(1j * np.asarray(omega) * np.sqrt(1 - np.asarray(zeta) ** 2) * dt)
    for i in range(n):
        b, _ = zoh_filter(omega[i], zeta[i], dt)
        nz = b[1] / zk[i] + b[2] / zk[i] ** 2
        r[i] = (num[i, 0] / zk[i] + num[i, 1] / zk[i] ** 2) / nz
    # Each mode weighs the same; within a mode, its pairs by |r|^2.
    w = np.abs(r) ** 2 / np.maximum(np.sum(np.abs(r) ** 2, axis=(1, 2), keepdims=True), 1e-300)

    def F(a):
        return (1 - a + a / zk)[:, None, None]

    def tilts(q):
        t = np.degrees(np.abs(np.arctan(np.tan(np.angle(q)))))  # folded to [0, 90]
        return np.sum(w * t, axis=(1, 2))

    use = np.ones(n, bool)
    if late is not None:
        return (r / F(late)).real, late, tilts(r / F(late))
    while True:
        def cost(a):
            return float(np.sum((w * np.sin(np.angle(r / F(a))) ** 2)[use]))

        a = float(minimize_scalar(cost, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-4}).x)
        mode_tilt = tilts(r / F(a))
        # A mode whose phase no lateness explains (the alias of a mode above the Nyquist frequency
        # has another numerator than a ZOH mode at its alias) must not set the lateness of the others.
        worst = int(np.argmax(np.where(use, mode_tilt, -1.0)))
        if use.sum() <= 2 or mode_tilt[worst] <= 20.0:
            break
        use[worst] = False
    return (r / F(a)).real, a, mode_tilt


def pair_with(omega: np.ndarray, C: np.ndarray, fe: ModalModel) -> list[int | None]:
    """Each identified mode's FE partner: the unused FE mode whose sensor pattern (column of C)
    is most alike (MAC), ties to the nearer frequency (a plant can be 30 % off its FE model, which
    puts the nearest FE frequency on another mode)."""
    out: list[int | None] = []
    used: set[int] = set()
    for i, w in enumerate(omega):
        cands = [j for j in range(fe.n_modes) if j not in used]
        if not cands or fe.C.shape[0] != C.shape[0]:
            out.append(None)
            continue

        def score(j):
            a, b = C[:, i], fe.C[:, j]
            mac = (a @ b) ** 2 / max((a @ a) * (b @ b), 1e-300)
            return (round(mac, 2), -abs(np.log(fe.omega[j] / w)))

        j = max(cands, key=score)
        used.add(j)
        out.append(j)
    return out
