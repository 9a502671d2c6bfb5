"""The emulator's truth model and its exact zero-order-hold stepping.

The truth model is the rig's beam as the emulator believes it really is, which may differ from
the controller's design model (the ``[emulator]`` table, :class:`~plant_emulator.model.rig.EmulatorConfig`):
a finer mesh, another mass matrix, relative stiffness/mass errors, modal damping, truncation to
the lowest modes. It keeps the rig's node and element numbering for inputs and outputs: rig node
``n`` is truth node ``(n - 1) * refine + 1``.

Each mode obeys ``u'' + 2 zeta w u' + w^2 u = g`` with modal force ``g = Bv v + Bn f`` (``v``
actuator voltages [V], ``f`` transverse forces [N] at the rig's nodes). With ``v`` and ``f`` held
over a step ``dt`` the closed-form 2x2 update per mode is exact at any ``dt``; the stepper
applies it either as one dense matrix product (small models, where numpy's per-call overhead
dominates) or as vectorised per-mode blocks (large models, where a dense product would cost
O(n^2)).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from plant_emulator.model import beam as beammod, modal as modalmod
from plant_emulator.model.beam import BeamModel, dof_index
from plant_emulator.model.discretize import zoh_coefficients  # noqa: F401 (the closed form lives there; callers use it here too)
from plant_emulator.model.modal import ModalModel
from plant_emulator.model.rig import EmulatorConfig, Rig

#: Above this many states the stepper switches from one dense product to per-mode blocks.
DENSE_MAX_STATES = 48


@dataclass
class TruthModel:
    """Modal truth model in the rig's numbering.

    ``omega`` [rad/s], ``zeta`` [-] per mode; ``Bv`` (n, m) modal force per volt; ``Bn``
    (n, n_nodes) modal force per newton of transverse force at each rig node; ``Y`` (n_nodes, n)
    deflection y [m] at each rig node per unit modal coordinate; ``Theta`` the same for rotations.
    """

    rig: Rig
    config: EmulatorConfig
    beam: BeamModel
    modal: ModalModel
    omega: np.ndarray
    zeta: np.ndarray
    Bv: np.ndarray
    Bn: np.ndarray
    Y: np.ndarray
    Theta: np.ndarray

    @property
    def n_modes(self) -> int:
        return len(self.omega)

    @property
    def n_nodes(self) -> int:
        return self.Y.shape[0]

    @property
    def refine(self) -> int:
        return self.config.refine


def build(rig: Rig, config: EmulatorConfig | None = None) -> TruthModel:
    """The truth model of ``rig`` per ``config`` (default: the rig's own ``[emulator]`` table)."""
    cfg = rig.emulator_config if config is None else config
    spec = rig.beam.refined(cfg.refine)
    if cfg.mass_matrix:
        spec = dataclasses.replace(spec, mass_matrix=cfg.mass_matrix)
    model = beammod.build(spec)
    if cfg.stiffness_error or cfg.mass_error:
        # A uniform relative error scales the matrices: w -> w sqrt((1 + ek) / (1 + em)).
        model = dataclasses.replace(model, K=model.K * (1.0 + cfg.stiffness_error),
                                    M=model.M * (1.0 + cfg.mass_error))
    mm = modalmod.analyse(model, cfg.modes or None)
    n = mm.n_modes
    z = np.asarray(cfg.damping, float)
    zeta = np.concatenate([z[:n], np.full(max(0, n - len(z)), z[-1])])
    nodes = rig.n_nodes
    f = cfg.refine
    y_rows = [dof_index((k - 1) * f + 1, "y") for k in range(1, nodes + 1)]
    t_rows = [dof_index((k - 1) * f + 1, "theta") for k in range(1, nodes + 1)]
    Y = mm.phi_full[y_rows, :].copy()
    Theta = mm.phi_full[t_rows, :].copy()
    # refined() splits each actuator into ``f`` consecutive pieces driven by one voltage.
    m = len(rig.beam.actuators)
    Bv = mm.B_volts.reshape(n, m, f).sum(axis=2)
    return TruthModel(rig, cfg, model, mm, mm.omega.copy(), zeta, Bv, Y.T.copy(), Y, Theta)


class Stepper:
    """Exact ZOH stepping of a :class:`TruthModel` with ``m`` voltages and nodal forces held.

    The state is ``q`` (modal displacements) and ``qd`` (modal velocities); ``outputs`` are
    ``C @ q`` of the current state for an optional output matrix ``C`` (p, n), e.g. the sensors,
    computed in the same product as the update.
    """

    def __init__(self, truth: TruthModel, dt: float, C: np.ndarray | None = None,
                 dense: bool | None = None):
        self.truth, self.dt = truth, float(dt)
        n = truth.n_modes
        self.n = n
        self.m = truth.Bv.shape[1]
        self.n_nodes = truth.n_nodes
        self.C = np.zeros((0, n)) if C is None else np.asarray(C, float)
        self.B_in = np.hstack([truth.Bv, truth.Bn])  # (n, m + n_nodes)
        self.n_in = self.B_in.shape[1]
        self.dense = (2 * n <= DENSE_MAX_STATES) if dense is None else bool(dense)
        self._coef = zoh_coefficients(truth.omega, truth.zeta, self.dt)
        a11, a12, a21, a22, b1, b2 = self._coef
        self.u = np.zeros(self.n_in)  # held inputs: volts then nodal forces
        if self.dense:
            p = self.C.shape[0]
            # H maps [q, qd, u] to [q+, qd+, C q+]: one product per step.
            G = np.zeros((2 * n, 2 * n + self.n_in))
            idx = np.arange(n)
            G[idx, idx], G[idx, n + idx] = a11, a12
            G[n + idx, idx], G[n + idx, n + idx] = a21, a22
            G[:n, 2 * n:] = b1[:, None] * self.B_in
            G[n:, 2 * n:] = b2[:, None] * self.B_in
            self._H = np.vstack([G, self.C @ G[:n]])
            self._xu = np.zeros(2 * n + self.n_in)
            self._out = np.zeros(2 * n + p)
            self.u = self._xu[2 * n:]  # the held inputs live inside the product's operand
        else:
            self._q = np.zeros(n)
            self._qd = np.zeros(n)
            self._g = np.zeros(n)
            self._t = np.zeros(n)
            self._outputs = np.zeros(self.C.shape[0])

    # ------------------------------------------------------------------ state access
    @property
    def q(self) -> np.ndarray:
        """Modal displacements (a view; do not write)."""
        return self._xu[: self.n] if self.dense else self._q

    @property
    def qd(self) -> np.ndarray:
        """Modal velocities (a view; do not write)."""
        return self._xu[self.n: 2 * self.n] if self.dense else self._qd

    @property
    def outputs(self) -> np.ndarray:
        """``C @ q`` of the current state."""
        return self._out[2 * self.n:] if self.dense else self._outputs

    def set_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Set the modal state (e.g. an initial condition) and its outputs."""
        if self.dense:
            self._xu[: self.n] = q
            self._xu[self.n: 2 * self.n] = qd
            self._out[: 2 * self.n] = self._xu[: 2 * self.n]
            self._out[2 * self.n:] = self.C @ self._xu[: self.n]
        else:
            self._q[:] = q
            self._qd[:] = qd
            self._outputs[:] = self.C @ self._q

    def set_inputs(self, volts, forces=None) -> None:
        """Hold ``volts`` (m,) [V] and nodal ``forces`` (n_nodes,) [N] over the next steps."""
        self.u[: self.m] = volts
        if forces is not None:
            self.u[self.m:] = forces

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """Advance one ``dt`` with the held inputs (exact)."""
        if self.dense:
            np.dot(self._H, self._xu, out=self._out)
            self._xu[: 2 * self.n] = self._out[: 2 * self.n]
            return
        a11, a12, a21, a22, b1, b2 = self._coef
        self._advance(a11, a12, a21, a22, b1, b2)

    def advance(self, steps: int) -> None:
        """Advance ``steps`` whole steps at once with the held inputs (exact, one update): used
        when the real-time loop skips steps, so the beam keeps moving in real time."""
        if steps == 1:
            self.step()
            return
        coef = zoh_coefficients(self.truth.omega, self.truth.zeta, self.dt * steps)
        if self.dense:
            q = self._xu[: self.n].copy()
            qd = self._xu[self.n: 2 * self.n].copy()
            u = self._xu[2 * self.n:]
            g = self.B_in @ u
            a11, a12, a21, a22, b1, b2 = coef
            self.set_state(a11 * q + a12 * qd + b1 * g, a21 * q + a22 * qd + b2 * g)
        else:
            self._advance(*coef)

    def _advance(self, a11, a12, a21, a22, b1, b2) -> None:
        q, qd, g, t = self._q, self._qd, self._g, self._t
        np.dot(self.B_in, self.u, out=g)
        # t = a11 q + a12 qd + b1 g ; qd = a21 q + a22 qd + b2 g ; q = t  (in place, no temporaries)
        np.multiply(a11, q, out=t)
        t += a12 * qd
        t += b1 * g
        qd *= a22
        qd += a21 * q
        qd += b2 * g
        q[:] = t
        np.dot(self.C, q, out=self._outputs)
