"""Robustness of a runtime design to a plant unlike its model: stability (cycle radius) and decay
rate of the designed loop over a grid of frequency scalings and input-gain scalings (sign included).

Works on any :class:`~controller.runtime.design_file.RuntimeDesign`: the design's own modal model is read
back from its arrays (frequencies from the metadata, the input gains from the discrete ``B`` of
the undamped ZOH model, ``B_d = [(1 - cos wT) / w^2; sin(wT) / w] Bv``, the sensor gains from
``C``), scaled, and closed with the design's observer and law by
:func:`controller.method.runtime_design.closed_loop_radius` (one-sample delay and time sharing included).
A scaled plant "stays stable and decays" when no mode grows (radius <= 1 + 1e-9) and the controlled
modes decay (their loop's radius < 1), with every mode given at least :data:`ZETA_FLOOR` damping.
"""
from __future__ import annotations

import numpy as np

#: Frequency scalings of the grid (every mode at once, as a stiffness or mass error would).
FREQ_SCALES = tuple(np.round(np.arange(0.80, 1.2001, 0.025), 3))
#: Input-gain scalings (every actuator's modal gain), negative = the actuator wired the other way.
GAIN_SCALES = (-2.0, -1.0, -0.5, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0)
GROWTH_TOL = 1e-9
#: Damping floor of the scaled plants: a design model is often undamped, where a residual mode the
#: law does not control sits exactly on the unit circle and the slightest spillover from a
#: mismatched observer tips it over (growth rates of 1e-3 /s, far below any beam's own damping).
#: Structural damping of a steel or aluminium beam is 0.001-0.01; the grid assumes its low end.
ZETA_FLOOR = 0.001


def design_plant(d) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(omega, zeta, Bv, Cu)`` of the design's model (its observer modes)."""
    n = d.n_states // 2
    omega = 2 * np.pi * np.asarray(d.meta["frequencies_hz"][:n], float)
    b2 = np.sin(omega * d.dt) / omega
    Bv = d.B[n:] / b2[:, None]
    z = d.meta.get("stability", {}).get("design", {}).get("assumed_damping", 0.0)
    zeta = np.broadcast_to(np.asarray(z, float), (n,)).copy() if np.ndim(z) == 0 else np.asarray(z, float)[:n]
    return omega, zeta, Bv, d.C[:, :n]


def scaled_radii(d, freq: float, gain: float) -> tuple[float, float]:
    """(radius of the loop on all design modes, radius on the controlled modes only), plant scaled."""
    from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh

    from controller.method.runtime_design import closed_loop_radius

    omega, zeta, Bv, Cu = design_plant(d)
    n_c = int(d.meta.get("control_modes", len(omega)))
    out = []
    for k in (len(omega), n_c):
        z = np.maximum(zeta[:k], ZETA_FLOOR)
        A, B = zoh(modal_state_matrix(omega[:k] * freq, z), modal_input_matrix(Bv[:k] * gain), d.dt)
        C = np.hstack([Cu[:, :k], np.zeros_like(Cu[:, :k])])
        out.append(closed_loop_radius(A, B, C, d))
    return out[0], out[1]


def analyse(d, freqs=FREQ_SCALES, gains_=GAIN_SCALES) -> dict:
    """The grid and the ranges (JSON-ready): ``freq_range`` (lowest, highest frequency scaling at
    gain 1 over which every point from 1 outwards stays stable and decays), ``gain_range`` (the same
    in gain at frequency 1), ``stable`` grid of booleans, ``decay_rate`` [1/s] of the controlled modes."""
    cycle = d.interval_steps * d.n_windows * d.dt if d.n_windows > 1 else d.dt
    grid_r, grid_c = [], []
    for g in gains_:
        rr, rc = [], []
        for f in freqs:
            a, c = scaled_radii(d, float(f), float(g))
            rr.append(a)
            rc.append(c)
        grid_r.append(rr)
        grid_c.append(rc)
    R, Rc = np.array(grid_r), np.array(grid_c)
    ok = (R <= 1 + GROWTH_TOL) & (Rc < 1)
    rate = -np.log(np.maximum(Rc, 1e-300)) / cycle
    fi = int(np.argmin(np.abs(np.asarray(freqs) - 1.0)))
    gi = gains_.index(1.0)

    def span(row: np.ndarray, axis_vals, i0) -> list[float] | None:
        if not row[i0]:
            return None
        lo = hi = i0
        while lo - 1 >= 0 and row[lo - 1]:
            lo -= 1
        while hi + 1 < len(row) and row[hi + 1]:
            hi += 1
        return [float(axis_vals[lo]), float(axis_vals[hi])]

    pos = [i for i, g in enumerate(gains_) if g > 0]
    gain_col = ok[pos, fi]
    return {
        "freq_scales": [float(f) for f in freqs], "gain_scales": [float(g) for g in gains_],
        "stable": ok.tolist(), "radius": R.tolist(), "controlled_radius": Rc.tolist(),
        "decay_rate": rate.tolist(), "cycle_s": cycle,
        "freq_range": span(ok[gi], freqs, fi),
        "gain_range": span(gain_col, [gains_[i] for i in pos], pos.index(gi)),
        "negative_gain_stable": bool(np.any(ok[[i for i, g in enumerate(gains_) if g < 0]])),
        "nominal_decay_rate": float(rate[gi, fi]),
        "min_decay_rate_in_range": float(np.min(rate[gi][ok[gi]])) if ok[gi].any() else None,
    }


def describe(rob: dict) -> list[str]:
    fr, gr = rob["freq_range"], rob["gain_range"]
    lines = ["  robustness (all modes' frequencies scaled together; every input gain scaled together; "
             f"damping at least {ZETA_FLOOR:g}):"]
    lines.append(f"    stable and decaying for frequency x{fr[0]:.3f} .. x{fr[1]:.3f} at nominal gain" if fr
                 else "    NOT stable at the nominal plant")
    lines.append(f"    stable and decaying for input gain x{gr[0]:.2f} .. x{gr[1]:.2f} at nominal frequency; "
                 f"reversed sign {'stable' if rob['negative_gain_stable'] else 'UNSTABLE'}" if gr else
                 "    no stable input-gain range")
    lines.append(f"    controlled-mode decay rate {rob['nominal_decay_rate']:.1f} /s nominal"
                 + (f", at least {rob['min_decay_rate_in_range']:.1f} /s over the frequency range"
                    if rob["min_decay_rate_in_range"] is not None else ""))
    gs, fs = rob["gain_scales"], rob["freq_scales"]
    head = "    gain\\freq " + " ".join(f"{f:5.3f}"[1:] if f < 1 else f"{f:4.2f}" for f in fs[::2])
    lines.append(head)
    for g, row in zip(gs, rob["stable"]):
        lines.append(f"    {g:+9.2f} " + " ".join("  ok" if x else "   X" for x in row[::2]))
    return lines


def check_against(rob: dict, design_meta: dict, design_model: tuple, model) -> str | None:
    """Why a design's stable range excludes ``model`` (a :class:`~plant_emulator.model.modal_model.ModalModel`
    of the plant it is run against), or None. Per controlled mode (paired in order), the frequency
    ratio and the gain ratio (measured over designed ``C Bv`` on the sensor the design sees the mode
    best with) must lie inside the design's ranges. Numpy only (``control`` on a bench)."""
    omega, _, Bv, Cu = design_model
    n_c = int(design_meta.get("control_modes", len(omega)))
    fr, gr = rob.get("freq_range"), rob.get("gain_range")
    if fr is None or gr is None:
        return "the design is not stable even on its own model"
    if model.n_modes < n_c:
        return f"the model has {model.n_modes} mode(s), the design controls {n_c}"
    if model.C.shape[0] != Cu.shape[0] or model.Bv.shape[1] != Bv.shape[1]:
        return "the model's sensors or actuators differ from the design's"
    out = []
    for k in range(n_c):
        ratio = model.omega[k] / omega[k]
        gd = np.outer(Cu[:, k], Bv[k])
        gm = np.outer(model.C[:, k], model.Bv[k])
        i, j = np.unravel_index(np.argmax(np.abs(gd)), gd.shape)
        g = gm[i, j] / gd[i, j]
        if not fr[0] <= ratio <= fr[1]:
            out.append(f"mode {k + 1} at {model.omega[k] / 6.283185307:.1f} Hz is x{ratio:.3f} the design's "
                       f"{omega[k] / 6.283185307:.1f} Hz (stable range x{fr[0]:.3f}..x{fr[1]:.3f})")
        if not gr[0] <= g <= gr[1]:
            out.append(f"mode {k + 1}'s gain is x{g:.2f} the design's (stable range x{gr[0]:.2f}..x{gr[1]:.2f})")
    return "; ".join(out) or None
