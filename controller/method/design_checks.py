"""Checks of a runtime design's arrays that a user must hear about: what each mode gets from the
loop (controlled, observed only, neither), modes above the loop's Nyquist frequency, and observer
poles with almost no damping (a mode the sensors barely see, e.g. a sensor on its node line).

Numpy only, on the design file's arrays (``A``, ``C``, ``L``, ``K``, ``meta``), so the checks hold
whatever builder made the design."""
from __future__ import annotations

import numpy as np

#: Observer poles with a damping ratio below this are reported: the estimation error of that
#: mode decays in more than ~16 of its periods, i.e. the sensors hardly see it.
MIN_OBSERVER_DAMPING = 0.01


def _freqs_hz(d) -> np.ndarray:
    """Design-model frequencies [Hz] of the observer's modes, from the metadata or, failing that,
    from ``A`` (aliased above Nyquist)."""
    n = d.A.shape[0] // 2
    f = d.meta.get("frequencies_hz")
    if isinstance(f, list) and len(f) >= n:
        return np.asarray(f[:n], float)
    z = np.linalg.eigvals(d.A)
    return np.sort(np.abs(np.angle(z[np.imag(z) >= 0])) / (2 * np.pi * d.dt))[:n]


def controlled_modes(d) -> list[int]:
    """0-based observer modes some window's law feeds back (a nonzero column of any ``K``)."""
    n = d.A.shape[0] // 2
    used = np.any(d.K != 0.0, axis=(0, 1))
    return [i for i in range(n) if used[i] or used[n + i]]


def mode_roles(d, truth_freqs_hz=None) -> list[dict]:
    """Per mode (the truth model's if given, else the design's): its frequency, what the loop does
    with it, and whether it lies above the Nyquist frequency ``rate / 2``."""
    n_o = d.A.shape[0] // 2
    fd = _freqs_hz(d)
    ctl = set(controlled_modes(d))
    f = fd if truth_freqs_hz is None else np.asarray(truth_freqs_hz, float)
    nyq = 0.5 / d.dt
    out = []
    for i, fi in enumerate(f):
        role = "controlled" if i in ctl else ("observed only" if i < n_o else "neither")
        out.append({"mode": i + 1, "frequency_hz": float(fi),
                    "design_frequency_hz": float(fd[i]) if i < n_o else None,
                    "role": role, "above_nyquist": bool(fi > nyq)})
    return out


def observer_poles(d) -> list[dict]:
    """Poles of the observer error ``A (I - L C)``: discrete ``z``, damping ratio of
    ``s = ln(z) / dt``, and the design mode whose open-loop pole is nearest."""
    S = d.A.shape[0]
    n = S // 2
    z = np.linalg.eigvals(d.A @ (np.eye(S) - d.L @ d.C))
    s = np.log(z.astype(complex)) / d.dt
    w = np.abs(s)
    zeta = np.where(w > 0, -s.real / np.maximum(w, 1e-300), 1.0)
    # Open-loop poles of mode i: exp(+-j w_i dt), aliased by the exponential itself.
    fd = _freqs_hz(d)
    zo = np.exp(1j * 2 * np.pi * fd * d.dt)
    out = []
    for zk, zt, wk in zip(z, zeta, w):
        near = np.minimum(np.abs(zo - zk), np.abs(np.conj(zo) - zk))
        out.append({"z_abs": float(abs(zk)), "frequency_hz": float(wk / (2 * np.pi)), "damping": float(zt),
                    "nearest_mode": int(np.argmin(near)) + 1 if n else None})
    return out


def warnings_for(d, truth_freqs_hz=None) -> list[str]:
    """One line per problem: modes above Nyquist (one line for them all), observer poles with
    near-zero damping."""
    out = []
    nyq = 0.5 / d.dt
    high = [r for r in mode_roles(d, truth_freqs_hz) if r["above_nyquist"]]
    if high:
        def alias(f):
            return abs(f - round(f * d.dt) / d.dt)
        what = ", ".join(f"{r['mode']} ({r['frequency_hz']:.0f} Hz, seen at {alias(r['frequency_hz']):.0f} Hz)"
                         for r in high[:4]) + (f" and {len(high) - 4} more" if len(high) > 4 else "")
        roles = sorted({r["role"] for r in high})
        out.append(f"warning: mode(s) {what} above the loop's Nyquist frequency ({nyq:.0f} Hz at {1 / d.dt:g} Hz): "
                   f"the loop sees them aliased and cannot control them ({', '.join(roles)})")
    seen = set()
    for p in sorted(observer_poles(d), key=lambda p: p["damping"]):
        if p["damping"] >= MIN_OBSERVER_DAMPING:
            break
        key = (p["nearest_mode"], round(p["frequency_hz"]))
        if key in seen:  # conjugate pair
            continue
        seen.add(key)
        tau = -d.dt / np.log(max(min(p["z_abs"], 1 - 1e-16), 1e-300))
        out.append(f"warning: observer pole at {p['frequency_hz']:.1f} Hz has damping {p['damping']:.2g}: the "
                   f"observer hardly corrects its estimate of mode {p['nearest_mode']} (error time constant "
                   f"{tau:.3g} s). The sensors barely see that mode: a sensor on its node line, a mode above "
                   "Nyquist, or too little [observer] process_noise for the sensors' noise")
    return out
