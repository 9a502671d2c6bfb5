"""The rig's sensors on the truth model: what the geometry says, then noise and an ADC.

Strain gauge on rig element ``e`` (the host's ``surface``): the mean curvature of the element,
``kappa = (theta_b - theta_a) / L`` over its end nodes (exact for a gauge that covers the element,
whatever the truth mesh inside it), times the surface's distance from the section's neutral
axis. With ``z`` up from the neutral axis, the bending strain is ``-z kappa``: the host's lower
surface (``z = -D``, D from eq. 6) reads ``+D kappa`` and its upper surface (``z = t2 - D``)
reads ``-(t2 - D) kappa``. Hogging (``kappa < 0``, what a positive voltage makes) thus
compresses the lower surface. Displacement sensor at rig node ``n``: its deflection y [m].

The ADC adds Gaussian noise of the declared RMS, rounds to the declared resolution and
saturates at +-full scale, as a real converter would (in that order: noise is analogue).
"""
from __future__ import annotations

import numpy as np

from plant_emulator.model.composite import CompositeSection
from plant_emulator.model.rig import Sensor
from plant_emulator.model.truth import TruthModel

#: Rows of pre-drawn unit noise; drawn in blocks so a step costs no RNG call.
NOISE_BLOCK = 2048


def surface_offset(section, surface: str) -> float:
    """Height z [m] of the host's ``surface`` ("top"/"bottom") above the section's neutral axis."""
    if isinstance(section, CompositeSection):
        d, t2 = section.neutral_axis, section.host.thickness
    else:
        d, t2 = section.thickness / 2.0, section.thickness
    return (t2 - d) if surface == "top" else -d


def output_matrix(truth: TruthModel, sensors: tuple[Sensor, ...]) -> np.ndarray:
    """C (p, n): the true reading of each sensor per unit modal displacement [m/m or m]."""
    rows = []
    f = truth.refine
    for s in sensors:
        if s.kind == "displacement":
            rows.append(truth.Y[s.node - 1])
            continue
        e = s.element  # rig element, 1-based: rig nodes e and e + 1
        first_fine = (e - 1) * f  # 0-based index of its first truth element
        length = float(np.sum(truth.beam.lengths[first_fine: first_fine + f]))
        kappa = (truth.Theta[e] - truth.Theta[e - 1]) / length
        z = surface_offset(truth.beam.sections[first_fine], s.surface)
        rows.append(-z * kappa)
    return np.array(rows, float).reshape(len(sensors), truth.n_modes)


class ADC:
    """Noise, quantisation and saturation of ``p`` channels (in the readings' units).

    A rig has a handful of sensors, for which plain floats beat numpy's per-call overhead
    several times over; wide banks (more than ``VECTOR_MIN`` channels) use numpy."""

    VECTOR_MIN = 16

    def __init__(self, noise, resolution, full_scale, seed: int = 0):
        self.noise = np.asarray(noise, float)
        self.resolution = np.asarray(resolution, float)
        self.full_scale = np.asarray(full_scale, float)
        self.p = len(self.full_scale)
        self._noisy = bool(np.any(self.noise > 0))
        self._rng = np.random.default_rng(seed)
        self._row = NOISE_BLOCK
        self._block: list | np.ndarray = []
        self.saturated = 0  # count of saturated channel readings
        # Channels without a declared resolution (0) pass unrounded.
        self._res = [float(r) for r in self.resolution]
        self._inv = [1.0 / r if r > 0 else 0.0 for r in self._res]
        self._fs = [float(f) for f in self.full_scale]
        self._vector = self.p > self.VECTOR_MIN
        self._rounded = self.resolution > 0
        self._step = np.where(self._rounded, self.resolution, 1.0)

    def _refill(self) -> None:
        block = self._rng.standard_normal((NOISE_BLOCK, self.p)) * self.noise
        self._block = block if self._vector else block.tolist()
        self._row = 0

    def convert(self, true) -> list[float]:
        """Readings of the true values ``true`` (p,) as a list of floats."""
        if self._vector:
            return self._convert_vector(np.asarray(true, float))
        x = true.tolist() if isinstance(true, np.ndarray) else list(true)
        if self._noisy:
            if self._row >= NOISE_BLOCK:
                self._refill()
            row = self._block[self._row]
            self._row += 1
        else:
            row = None
        res, inv, fs = self._res, self._inv, self._fs
        for i in range(self.p):
            v = x[i] + row[i] if row is not None else x[i]
            if inv[i]:
                v = round(v * inv[i]) * res[i]
            f = fs[i]
            if v > f:
                v = f
                self.saturated += 1
            elif v < -f:
                v = -f
                self.saturated += 1
            x[i] = v
        return x

    def _convert_vector(self, true: np.ndarray) -> list[float]:
        out = true.copy()
        if self._noisy:
            if self._row >= NOISE_BLOCK:
                self._refill()
            out += self._block[self._row]
            self._row += 1
        q = np.rint(out / self._step) * self._step
        np.copyto(out, q, where=self._rounded)
        over = np.abs(out) > self.full_scale
        if over.any():
            self.saturated += int(over.sum())
            np.clip(out, -self.full_scale, self.full_scale, out=out)
        return out.tolist()


class SensorBank:
    """The rig's sensors: ``C`` (true readings per modal displacement) and their ADC."""

    def __init__(self, truth: TruthModel, sensors: tuple[Sensor, ...] | None = None, seed: int = 0):
        self.sensors = tuple(truth.rig.sensors if sensors is None else sensors)
        self.C = output_matrix(truth, self.sensors)
        self.adc = ADC([s.noise for s in self.sensors], [s.resolution for s in self.sensors],
                       [s.full_scale for s in self.sensors], seed)

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(s.kind for s in self.sensors)

    def read(self, q: np.ndarray) -> list[float]:
        """ADC readings for modal displacements ``q``."""
        return self.adc.convert(self.C @ q)
