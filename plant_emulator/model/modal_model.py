"""The one modal-model type that the FE model and modal identification both produce, and that the
runtime design is built from (:func:`controller.method.runtime_design.build` ``model=``).

Each mode obeys ``u'' + 2 zeta w u' + w^2 u = Bv v`` (``v`` actuator voltages [V]) and the
sensors read ``y = C u`` (strain [m/m], displacement [m]). The scale of a modal coordinate is
free (a voltage-only test cannot mass-normalise); the product ``C[:, k] Bv[k]`` is what a
measurement fixes, and the runtime law in volts does not depend on that scale (modal LQR per mode
through ``B_CC^-1``).

Only numpy here: a saved model is read by ``piezohil control --model`` on a bench.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "piezohil-modal-model"
VERSION = 1


class ModelFileError(ValueError):
    """A modal-model file that cannot be used (names the file and the problem)."""


@dataclass
class ModalModel:
    """``omega`` (n,) [rad/s], ascending; ``zeta`` (n,) [-]; ``Bv`` (n, m) modal force per volt;
    ``C`` (p, n) reading per unit modal displacement; ``source`` says where it came from (JSON-ready:
    ``{"kind": "fe" | "identified", ...}``); ``meta`` anything else (rig, sensors, fit quality)."""

    omega: np.ndarray
    zeta: np.ndarray
    Bv: np.ndarray
    C: np.ndarray
    source: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.omega = np.asarray(self.omega, float).reshape(-1)
        n = len(self.omega)
        self.zeta = np.broadcast_to(np.asarray(self.zeta, float), (n,)).copy()
        self.Bv = np.asarray(self.Bv, float).reshape(n, -1)
        self.C = np.asarray(self.C, float).reshape(-1, n)

    @property
    def n_modes(self) -> int:
        return len(self.omega)

    @property
    def frequencies_hz(self) -> np.ndarray:
        return self.omega / (2 * np.pi)

    def truncated(self, n: int) -> "ModalModel":
        """The lowest ``n`` modes."""
        return ModalModel(self.omega[:n], self.zeta[:n], self.Bv[:n], self.C[:, :n], dict(self.source), dict(self.meta))

    def with_damping(self, zeta) -> "ModalModel":
        return ModalModel(self.omega, np.broadcast_to(np.asarray(zeta, float), (self.n_modes,)), self.Bv, self.C,
                          dict(self.source), dict(self.meta))

    def scaled(self, freq: float = 1.0, gain: float = 1.0) -> "ModalModel":
        """Every frequency times ``freq`` and every input gain times ``gain`` (robustness grids)."""
        return ModalModel(self.omega * freq, self.zeta, self.Bv * gain, self.C, dict(self.source), dict(self.meta))

    def discrete(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact zero-order-hold ``(A, B, Cx)`` at ``dt`` [s] on the state ``[u, u']`` (closed form per mode)."""
        from plant_emulator.model.discretize import zoh_coefficients  # numpy only: no FE code, no scipy

        n = self.n_modes
        a11, a12, a21, a22, b1, b2 = zoh_coefficients(self.omega, self.zeta, dt)
        A = np.zeros((2 * n, 2 * n))
        i = np.arange(n)
        A[i, i], A[i, n + i], A[n + i, i], A[n + i, n + i] = a11, a12, a21, a22
        B = np.vstack([b1[:, None] * self.Bv, b2[:, None] * self.Bv])
        return A, B, np.hstack([self.C, np.zeros_like(self.C)])

    def frf(self, f_hz: np.ndarray, dt: float | None = None) -> np.ndarray:
        """Frequency response (nf, p, m) from volts to readings at ``f_hz``: continuous
        ``C (w_k^2 - w^2 + 2j zeta w_k w)^-1 Bv`` when ``dt`` is None, else the exact sampled
        (zero-order hold) response ``C (zI - A)^-1 B`` with ``z = exp(j w dt)``, which includes the
        one-sample delay of a voltage held from the sample instant after it is commanded."""
        f = np.asarray(f_hz, float)
        if dt is None:
            s = 2j * np.pi * f[:, None]
            den = self.omega**2 + 2 * self.zeta * self.omega * s + s**2  # (nf, n)
            return np.einsum("pk,fk,km->fpm", self.C, 1.0 / den, self.Bv)
        from plant_emulator.model.discretize import zoh_coefficients

        z = np.exp(2j * np.pi * f * dt)
        # Per mode the 2x2 block is solved in closed form: first row of (zI - A_k)^-1 [b1; b2].
        a11, a12, a21, a22, b1, b2 = zoh_coefficients(self.omega, self.zeta, dt)
        zz = z[:, None]
        det = (zz - a11) * (zz - a22) - a12 * a21
        g = ((zz - a22) * b1 + a12 * b2) / det  # (nf, n): u per unit modal force
        return np.einsum("pk,fk,km->fpm", self.C, g, self.Bv)

    # ------------------------------------------------------------------ file
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = json.dumps({"format": FORMAT, "version": VERSION, "source": self.source, **self.meta})
        with open(path, "wb") as fh:
            np.savez(fh, omega=self.omega, zeta=self.zeta, Bv=self.Bv, C=self.C,
                     meta=np.frombuffer(meta.encode(), np.uint8))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "ModalModel":
        path = Path(path)

        def bad(problem: str) -> ModelFileError:
            return ModelFileError(f"{path}: {problem}")

        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise bad("no such file") from None
        except Exception as exc:
            raise bad(f"not a piezohil modal model ({type(exc).__name__}: {exc})") from None
        if missing := sorted({"omega", "zeta", "Bv", "C", "meta"} - set(arrays)):
            raise bad(f"missing array(s) {', '.join(missing)} (is it a modal model from `piezohil identify`?)")
        try:
            meta = json.loads(arrays["meta"].tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise bad(f"metadata is not JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise bad("metadata is not a piezohil modal model")
        if meta.get("version") != VERSION:
            raise bad(f"modal model version {meta.get('version')!r}, this piezohil reads {VERSION}")
        om, ze, Bv, C = (np.asarray(arrays[k]) for k in ("omega", "zeta", "Bv", "C"))
        for name, a in (("omega", om), ("zeta", ze), ("Bv", Bv), ("C", C)):
            if a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                raise bad(f"array {name} must be finite floats")
        n = om.shape[0] if om.ndim == 1 else -1
        if not (n >= 1 and ze.shape == (n,) and Bv.ndim == 2 and Bv.shape[0] == n and C.ndim == 2 and C.shape[1] == n):
            raise bad("array shapes are inconsistent")
        if np.any(om <= 0) or np.any(np.diff(om) < 0):
            raise bad("frequencies must be positive and ascending")
        if np.any(ze < 0) or np.any(ze >= 1):
            raise bad("damping ratios must be in [0, 1)")
        source = meta.pop("source", {})
        for k in ("format", "version"):
            meta.pop(k, None)
        return cls(om, ze, Bv, C, source if isinstance(source, dict) else {"kind": str(source)}, meta)


def fe_model(rig) -> ModalModel:
    """The rig's FE model as a :class:`ModalModel` (the design model: never the ``[emulator]`` table)."""
    from plant_emulator.model import truth as truthmod
    from plant_emulator.model.rig import EmulatorConfig

    return from_truth(truthmod.build(rig, EmulatorConfig()), rig, {"kind": "fe", "rig": rig.name,
                                                                     "rig_source": str(rig.source)})


def from_truth(truth, rig, source: dict) -> ModalModel:
    """A truth/design model (:class:`plant_emulator.model.truth.TruthModel`) with the rig's sensors."""
    from plant_emulator.model.sensors import output_matrix

    return ModalModel(truth.omega.copy(), truth.zeta.copy(), truth.Bv.copy(), output_matrix(truth, rig.sensors),
                      source, sensor_meta(rig))


def sensor_meta(rig) -> dict:
    return {"rig": rig.name,
            "sensor_kinds": [s.kind for s in rig.sensors],
            "sensor_places": [s.element if s.kind == "strain" else s.node for s in rig.sensors],
            "actuator_elements": [a.element for a in rig.beam.actuators]}
