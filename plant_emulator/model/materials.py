"""Material library: host-beam metals and Table 1's piezo-electric actuators.

The paper gives no constants for its steel and aluminium beams; we use the common textbook
values (steel 210 GPa, 7800 kg/m^3; aluminium 70 GPa, 2700 kg/m^3). Piezo constants are
Table 1 of Baz & Poh verbatim. Kynar's tensile strength is printed as a range (33-55 MPa):
we keep both ends and use the lower one for the strength clamp, which is the safe side.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict


@dataclass(frozen=True)
class Material:
    """An isotropic material, optionally piezo-electric.

    Attributes are SI: ``youngs_modulus`` [Pa], ``density`` [kg/m^3], ``d31`` [m/V],
    ``max_field`` [V/m] (depolarisation limit), ``tensile_strength`` [Pa] (lower bound),
    ``tensile_strength_max`` [Pa] (upper bound when the source gives a range).
    """

    name: str
    youngs_modulus: float
    density: float
    d31: float = 0.0
    max_field: float | None = None
    tensile_strength: float | None = None
    tensile_strength_max: float | None = None

    @property
    def is_piezo(self) -> bool:
        return self.d31 != 0.0

    def to_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}


STEEL = Material("steel", youngs_modulus=210e9, density=7800.0)
ALUMINIUM = Material("aluminium", youngs_modulus=70e9, density=2700.0)
PZT = Material("PZT", youngs_modulus=139e9, density=7500.0, d31=123e-12,
               max_field=1e6, tensile_strength=45e6)
G1278 = Material("G1278", youngs_modulus=60e9, density=7400.0, d31=270e-12,
                 max_field=0.7e6, tensile_strength=47.5e6)
KYNAR = Material("Kynar", youngs_modulus=2e9, density=1780.0, d31=23e-12,
                 max_field=30e6, tensile_strength=33e6, tensile_strength_max=55e6)

LIBRARY: dict[str, Material] = {
    "steel": STEEL,
    "aluminium": ALUMINIUM,
    "aluminum": ALUMINIUM,
    "pzt": PZT,
    "pzt4": PZT,
    "g1278": G1278,
    "kynar": KYNAR,
    "pvf2": KYNAR,
}


def lookup(name: str) -> Material:
    """Return the built-in material called ``name`` (case-insensitive); KeyError if unknown."""
    return LIBRARY[name.strip().lower()]
