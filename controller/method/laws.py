"""Control laws on the modal state: MIMSC (time-shared IMSC with spillover), plain IMSC and the
pseudo-inverse baseline.

Each law is a list of *windows*; a window holds the modes it controls and the matrix ``K`` that
maps the modal state ``x = [U, U']`` of the design model to actuator moments ``F = -K x`` [N m].

- ``mimsc`` (the paper's): with ``m`` actuators and ``n`` modelled modes, window ``k`` controls
  modes ``k .. k+m-1`` (k = 1 .. n-m+1) with ``F_C = B_CC^-1 f_C`` (eq. 24), cycling through the
  windows every ``interval`` seconds. The residual modes receive ``f_R = B_RC F_C`` (spillover),
  which every simulation here applies.
- ``imsc``: one window, modes ``1..m`` all the time; its design assumes ``f_R = 0`` (it is blind to
  spillover, which the simulation still applies).
- ``pinv``: one window over all modelled modes, ``F = B^+ f`` (least squares), the baseline of Baz
  and Poh's later work.

A window whose ``B_CC`` is near singular (an actuator on a mode's inflection, where both end
rotations are equal) is detected here and reported, never inverted blindly.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.method.gains import feedback_rows

LAWS = ("mimsc", "imsc", "pinv")

# Smallest singular value of B_CC, relative to the largest of B, below which a window is singular.
SINGULAR_RTOL = 1e-6


class DesignError(ValueError):
    """A controller that cannot be designed as asked (e.g. a singular B_CC window)."""


@dataclass(frozen=True)
class Window:
    """Modes (0-based) controlled together, and the moment law ``F = -K x`` on the full modal state."""

    modes: tuple[int, ...]
    K: np.ndarray  # (m, 2 n)
    condition: float  # cond(B_CC); 1 for pinv


@dataclass
class ModalLaw:
    """A designed law over ``n`` modelled modes and ``m`` actuators."""

    name: str
    omega: np.ndarray  # (n,) modelled modes [rad/s]
    B: np.ndarray  # (n, m) modal input per unit moment
    R: float
    windows: list[Window]
    interval: float  # time-sharing interval [s]
    skipped: list[tuple[tuple[int, ...], float]] = field(default_factory=list)

    @property
    def n_modes(self) -> int:
        return len(self.omega)

    @property
    def n_actuators(self) -> int:
        return self.B.shape[1]

    def window_schedule(self, n_steps: int, dt: float) -> np.ndarray:
        """Active window index at each of ``n_steps`` control steps of ``dt`` [s]."""
        if len(self.windows) == 1:
            return np.zeros(n_steps, dtype=int)
        t = np.arange(n_steps) * dt
        return (np.floor(t / self.interval + 1e-9).astype(int)) % len(self.windows)

    def gains_stack(self) -> np.ndarray:
        """All window matrices as one array (n_windows, m, 2 n)."""
        return np.stack([w.K for w in self.windows])

    def spillover(self, window: int) -> np.ndarray:
        """Modal forces on every modelled mode per unit of each controlled modal force:
        ``B @ B_CC^-1`` restricted to the residual rows is the paper's ``B_RC B_CC^-1``."""
        w = self.windows[window]
        BCC = self.B[list(w.modes)]
        return self.B @ np.linalg.pinv(BCC)


def _windows_for(law: str, n: int, m: int) -> list[tuple[int, ...]]:
    if law == "mimsc":
        if m >= n:
            return [tuple(range(n))]
        return [tuple(range(k, k + m)) for k in range(n - m + 1)]
    if law == "imsc":
        return [tuple(range(min(m, n)))]
    if law == "pinv":
        return [tuple(range(n))]
    raise DesignError(f"unknown law {law!r} (known: {', '.join(LAWS)})")


def design(law: str, omega: np.ndarray, B: np.ndarray, R: float, interval: float,
           skip_singular: bool = False, rows: tuple[np.ndarray, np.ndarray] | None = None) -> ModalLaw:
    """Design ``law`` for modes ``omega`` [rad/s] (n,), modal inputs ``B`` (n, m), weighting ``R``
    and time-sharing ``interval`` [s]. Raises :class:`DesignError` on a singular window unless
    ``skip_singular`` (then the window is left out of the cycle and listed in ``skipped``).
    ``rows`` overrides the modal gains ``(kp, kv)`` of ``f = -(kp u + kv u')`` (e.g. the sampled
    counterparts of :func:`controller.method.gains.discrete_feedback_rows`)."""
    omega = np.asarray(omega, float)
    B = np.asarray(B, float)
    n, m = B.shape
    if m == 0:
        raise DesignError("the rig has no actuators: nothing to control with")
    if law != "pinv" and m > n:
        raise DesignError(f"{m} actuators but only {n} modelled modes: use law 'pinv' or model more modes")
    kp, kv = feedback_rows(omega, R) if rows is None else (np.asarray(rows[0]), np.asarray(rows[1]))
    scale = np.linalg.norm(B, 2) or 1.0
    windows, skipped = [], []
    for modes in _windows_for(law, n, m):
        idx = list(modes)
        G = np.zeros((len(idx), 2 * n))  # modal forces f_C = -G x
        G[np.arange(len(idx)), idx] = kp[idx]
        G[np.arange(len(idx)), n + np.asarray(idx)] = kv[idx]
        if law == "pinv":
            sv = np.linalg.svd(B, compute_uv=False)  # min(n, m) values, descending
            if sv[-1] < SINGULAR_RTOL * scale:
                raise DesignError("B is rank deficient: the actuators cannot act on the modelled modes "
                                  "independently")
            K = np.linalg.pinv(B) @ G
            cond = float(sv[0] / sv[-1])
        else:
            BCC = B[idx]
            sv = np.linalg.svd(BCC, compute_uv=False)
            if sv[-1] < SINGULAR_RTOL * scale:
                if skip_singular:
                    skipped.append((modes, float(sv[0] / max(sv[-1], 1e-300))))
                    continue
                mode_list = ", ".join(str(i + 1) for i in modes)
                raise DesignError(
                    f"window controlling mode(s) {mode_list} has a singular B_CC "
                    f"(smallest singular value {sv[-1]:.3g}, {sv[-1] / scale:.2g} of |B|): an actuator "
                    "sits where those modes' end rotations cancel. Move the actuator, change the "
                    "modes, or allow skipping singular windows")
            K = np.linalg.solve(BCC, G[:, :])
            cond = float(sv[0] / sv[-1])
        windows.append(Window(modes, K, cond))
    if not windows:
        raise DesignError("every time-sharing window is singular: no mode can be controlled")
    return ModalLaw(law, omega, B, float(R), windows, float(interval), skipped)
