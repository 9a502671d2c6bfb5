"""Cross-section of a host beam with a piezo layer bonded on top (eqs. 1-8 of the paper).

Index 1 is the piezo layer (thickness ``t1``), index 2 the host beam (``t2``), as in the paper.
Heights are measured from the lower edge of the host; the piezo occupies ``[t2, t2 + t1]``.

Sign convention (kept everywhere in piezohil): a positive voltage makes the piezo layer
expand (d31 > 0), which bends the element hogging (concave down, y up). In the element load
vector this is a couple ``+Mf`` on the rotation of the element's first node and ``-Mf`` on its
second node (eq. 9).
"""
from __future__ import annotations

from dataclasses import dataclass

from plant_emulator.model.materials import Material


@dataclass(frozen=True)
class Section:
    """A rectangular host section of width ``width`` [m], thickness ``thickness`` [m]."""

    width: float
    thickness: float
    material: Material

    @property
    def rigidity(self) -> float:
        """Flexural rigidity EI [N m^2]."""
        return self.material.youngs_modulus * self.width * self.thickness**3 / 12.0

    @property
    def mass_per_length(self) -> float:
        """Mass per unit length [kg/m]."""
        return self.material.density * self.width * self.thickness


@dataclass(frozen=True)
class CompositeSection:
    """Host section with a piezo layer of thickness ``piezo_thickness`` [m] bonded on top."""

    host: Section
    piezo: Material
    piezo_thickness: float

    @property
    def neutral_axis(self) -> float:
        """Distance D [m] of the composite neutral axis from the host's lower edge, eq. (6)."""
        e1, e2 = self.piezo.youngs_modulus, self.host.material.youngs_modulus
        t1, t2 = self.piezo_thickness, self.host.thickness
        return (e1 * t1**2 + 2 * e1 * t1 * t2 + e2 * t2**2) / (2 * (e1 * t1 + e2 * t2))

    def second_moments(self) -> tuple[float, float]:
        """(I1, I2) [m^4]: piezo and host second moments about the composite neutral axis."""
        b, t1, t2, d = self.host.width, self.piezo_thickness, self.host.thickness, self.neutral_axis
        i1 = b * t1**3 / 12 + b * t1 * (t2 + t1 / 2 - d) ** 2
        i2 = b * t2**3 / 12 + b * t2 * (t2 / 2 - d) ** 2
        return i1, i2

    @property
    def rigidity(self) -> float:
        """Composite flexural rigidity E1 I1 + E2 I2 [N m^2], eq. (8)."""
        i1, i2 = self.second_moments()
        return self.piezo.youngs_modulus * i1 + self.host.material.youngs_modulus * i2

    @property
    def moment_per_volt(self) -> float:
        """Piezo bending moment per applied volt, Mf/v [N m/V], eq. (7)."""
        e1, e2 = self.piezo.youngs_modulus, self.host.material.youngs_modulus
        t1, t2 = self.piezo_thickness, self.host.thickness
        return self.piezo.d31 * self.host.width * (t1 + t2) * e1 * e2 * t2 / (2 * (e1 * t1 + e2 * t2))

    @property
    def mass_per_length(self) -> float:
        """Mass per unit length of host plus film, w_b + w_f [kg/m]."""
        return self.host.mass_per_length + self.piezo.density * self.host.width * self.piezo_thickness

    @property
    def voltage_limit(self) -> float:
        """Largest safe |v| [V]: the smaller of the depolarisation limit E_max t1 and the
        strength limit sigma_max t1 / (E1 d) (from E1 d |v| / t1 <= sigma_max)."""
        t1, p = self.piezo_thickness, self.piezo
        limits = []
        if p.max_field is not None:
            limits.append(p.max_field * t1)
        if p.tensile_strength is not None and p.d31 != 0.0:
            limits.append(p.tensile_strength * t1 / (p.youngs_modulus * abs(p.d31)))
        return min(limits) if limits else float("inf")

    @property
    def voltage_limit_kind(self) -> str:
        """Which limit binds: ``"depolarisation"`` or ``"strength"``."""
        t1, p = self.piezo_thickness, self.piezo
        dep = p.max_field * t1 if p.max_field is not None else float("inf")
        return "depolarisation" if dep <= self.voltage_limit else "strength"
