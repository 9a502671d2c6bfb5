"""The closed loop's margin to late setpoints, from the design's own matrices.

The runtime loop predicts exactly one sample of delay: a setpoint computed from sample k is applied
at the amplifier's step k+1. A setpoint that misses that step (link latency, jitter, a stalled
process) is applied a step later. The soak found the branch's base design unstable with one such
extra sample (cycle radius 1.18); the design on main since then must tolerate one. This computes the
sampled closed loop (plant + observer + law of each time-sharing window) with a shift register of
``extra`` old commands between law and plant, on the controlled modes of the built-in
steel-cantilever, and checks: nominal and one late sample decay; two late samples are reported
(they grow: see docs/RELIABILITY.md).
"""
from __future__ import annotations

import numpy as np

from controller.method import runtime_design as rd
from plant_emulator.model import rig as rigmod, truth as truthmod
from plant_emulator.model.rig import EmulatorConfig


def cycle_radius(d: rd.RuntimeDesign, Ap, Bp, Cp, extra: int) -> float:
    A, B, C, L = d.A, d.B, d.C, d.L
    n, S, m = Ap.shape[0], A.shape[0], B.shape[1]
    ALC, AIL = A @ L @ Cp, A @ (np.eye(S) - L @ C)
    N = n + S + m * (1 + extra)
    applied = n + S + m * extra  # the block of the command the plant sees

    def step(w: int) -> np.ndarray:
        K = d.K[w]
        M = np.zeros((N, N))
        M[:n, :n], M[:n, applied:applied + m] = Ap, Bp
        M[n:n + S, :n], M[n:n + S, n:n + S], M[n:n + S, n + S:n + S + m] = ALC, AIL, B  # observer assumes the newest
        M[n + S:n + S + m, :n], M[n + S:n + S + m, n:n + S] = -K @ ALC, -K @ AIL
        M[n + S:n + S + m, n + S:n + S + m] = -K @ B
        for e in range(extra):  # older commands shift along
            a = n + S + m * e
            M[a + m:a + 2 * m, a:a + m] = np.eye(m)
        return M

    P = np.eye(N)
    for w in range(d.n_windows):
        P = np.linalg.matrix_power(step(w), d.interval_steps if d.n_windows > 1 else 1) @ P
    return float(np.max(np.abs(np.linalg.eigvals(P))))


def test_one_late_sample_is_tolerated_and_the_model_matches_the_design_check():
    r = rigmod.load("steel-cantilever")
    d = rd.build(r)
    T = truthmod.build(r, EmulatorConfig())
    Ac, Bc, Cc = rd.plant_matrices(rd._truncated(T, d.meta["control_modes"]), d.dt, r.sensors)
    radii = [cycle_radius(d, Ac, Bc, Cc, e) for e in (0, 1, 2)]
    # With no extra delay this is the design's own controlled-mode check (same construction).
    assert abs(radii[0] - d.meta["stability"]["design"]["controlled_radius"]) < 1e-9
    cycle = d.n_windows * d.interval_steps * d.dt
    rates = [np.log(x) / cycle for x in radii]
    print("\nDELAY MARGIN controlled-mode cycle radius, extra samples 0/1/2: "
          + ", ".join(f"{x:.6f} ({k:+.1f} /s)" for x, k in zip(radii, rates)))
    assert radii[0] < 1 and radii[1] < 1
