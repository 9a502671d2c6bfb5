"""Modal analysis, eqs. (13)-(16): mass-normalised modes and the modal input matrix.

``phi`` satisfies ``phi.T @ M @ phi = I`` and ``phi.T @ K @ phi = diag(omega**2)``; the
modal equations are ``U'' + Lambda U = phi.T F``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from plant_emulator.model.beam import BeamModel


@dataclass
class ModalModel:
    """Modes of a beam over its free DOFs.

    ``omega`` [rad/s] ascending; ``phi`` (n_free, n_modes) mass-normalised; ``phi_full``
    (n_dof, n_modes) with zeros at restrained DOFs; ``B`` (n_modes, m) modal input per unit
    actuator moment [1/(kg^0.5 m)-ish: modal force per N m]; ``mpv`` moment per volt [N m/V].
    """

    beam: BeamModel
    omega: np.ndarray
    phi: np.ndarray
    phi_full: np.ndarray
    B: np.ndarray

    @property
    def frequencies_hz(self) -> np.ndarray:
        return self.omega / (2 * np.pi)

    @property
    def n_modes(self) -> int:
        return len(self.omega)

    @property
    def B_volts(self) -> np.ndarray:
        """Modal input per volt, (n_modes, m)."""
        return self.B * self.beam.moment_per_volt[None, :]

    def modal_load(self, full_load: np.ndarray) -> np.ndarray:
        """Modal forces ``phi.T F`` of a full-size nodal load vector (or (n_dof, k) array)."""
        return self.phi_full.T @ full_load


def analyse(beam: BeamModel, n_modes: int | None = None) -> ModalModel:
    """Solve ``K phi = M phi Lambda`` on the free DOFs, keeping the lowest ``n_modes``."""
    Kf, Mf = beam.K_free, beam.M_free
    n = Kf.shape[0]
    k = n if n_modes is None else min(int(n_modes), n)
    lam, vec = scipy.linalg.eigh(Kf, Mf, subset_by_index=[0, k - 1])
    if lam[0] <= 0 or not np.all(np.isfinite(lam)):
        raise ValueError("the beam has a rigid-body mode: it needs supports that stop it moving freely")
    # A deterministic sign: the largest-magnitude entry of each mode is positive.
    piv = np.argmax(np.abs(vec), axis=0)
    vec = vec * np.sign(vec[piv, np.arange(k)])[None, :]
    full = np.zeros((beam.n_dof, k))
    full[beam.free] = vec
    B = full.T @ beam.actuator_loads
    return ModalModel(beam, np.sqrt(lam), vec, full, B)
