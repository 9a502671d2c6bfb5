"""Assembly of a stepped, multi-material beam with bonded piezo actuators.

Nodes and elements are numbered from 1 as in the paper; internally DOF ``2 (n - 1)`` is
node n's deflection y [m] and ``2 (n - 1) + 1`` its rotation theta [rad].
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plant_emulator.model import elements
from plant_emulator.model.composite import CompositeSection, Section
from plant_emulator.model.materials import Material

DOF_NAMES = ("y", "theta")


@dataclass(frozen=True)
class Segment:
    """A step of the beam: ``length`` [m], ``thickness`` [m], ``material``, ``elements`` count."""

    length: float
    thickness: float
    material: Material
    elements: int = 1


@dataclass(frozen=True)
class Support:
    """Restraint of node ``node`` (1-based) in the DOFs named by ``fix`` ("y", "theta")."""

    node: int
    fix: tuple[str, ...] = ("y", "theta")


@dataclass(frozen=True)
class Actuator:
    """A piezo layer of ``thickness`` [m] bonded on top of element ``element`` (1-based)."""

    element: int
    material: Material
    thickness: float


@dataclass(frozen=True)
class BeamSpec:
    """Everything the FE model needs; ``mass_matrix`` is "lumped" (paper) or "consistent"."""

    width: float
    segments: tuple[Segment, ...]
    supports: tuple[Support, ...]
    actuators: tuple[Actuator, ...] = ()
    mass_matrix: str = "lumped"

    @property
    def n_elements(self) -> int:
        return sum(s.elements for s in self.segments)

    def with_actuators(self, actuators) -> "BeamSpec":
        return BeamSpec(self.width, self.segments, self.supports, tuple(actuators), self.mass_matrix)

    def refined(self, factor: int) -> "BeamSpec":
        """The same beam with every element split into ``factor``; actuators follow their element."""
        if factor == 1:
            return self
        segs = tuple(Segment(s.length, s.thickness, s.material, s.elements * factor) for s in self.segments)
        # Node n of the coarse mesh is node (n - 1) * factor + 1 of the fine one.
        sups = tuple(Support((s.node - 1) * factor + 1, s.fix) for s in self.supports)
        acts = tuple(
            Actuator((a.element - 1) * factor + k + 1, a.material, a.thickness)
            for a in self.actuators
            for k in range(factor)
        )
        return BeamSpec(self.width, segs, sups, acts, self.mass_matrix)


def dof_index(node: int, name: str) -> int:
    """Global DOF index of ``name`` ("y" or "theta") at 1-based ``node``."""
    return 2 * (node - 1) + DOF_NAMES.index(name)


@dataclass
class BeamModel:
    """Assembled FE model. Full-size arrays cover all ``2 * n_nodes`` DOFs; ``free`` indexes
    the unrestrained ones and the ``*_free`` arrays are reduced to them."""

    spec: BeamSpec
    x: np.ndarray  # node positions [m]
    lengths: np.ndarray  # element lengths [m]
    sections: list  # Section or CompositeSection per element
    K: np.ndarray
    M: np.ndarray
    free: np.ndarray
    actuator_loads: np.ndarray  # (n_dof, m) nodal loads per unit actuator moment [1/m * m]
    moment_per_volt: np.ndarray  # (m,) [N m / V]
    material_clamp: np.ndarray  # (m,) [V]
    actuator_sections: list = field(default_factory=list)

    @property
    def n_nodes(self) -> int:
        return len(self.x)

    @property
    def n_dof(self) -> int:
        return 2 * self.n_nodes

    @property
    def K_free(self) -> np.ndarray:
        return self.K[np.ix_(self.free, self.free)]

    @property
    def M_free(self) -> np.ndarray:
        return self.M[np.ix_(self.free, self.free)]

    @property
    def actuator_loads_free(self) -> np.ndarray:
        return self.actuator_loads[self.free]

    def load_vector(self, node: int, force: float = 0.0, moment: float = 0.0) -> np.ndarray:
        """Full-size nodal load vector: ``force`` [N] in y and ``moment`` [N m] at ``node``."""
        f = np.zeros(self.n_dof)
        f[dof_index(node, "y")] = force
        f[dof_index(node, "theta")] = moment
        return f

    def total_mass(self) -> float:
        return float(sum(s.mass_per_length * L for s, L in zip(self.sections, self.lengths)))


def voltage_clamp(material_clamp, cap: float) -> np.ndarray:
    """The clamp per actuator [V]: each material's ``material_clamp`` [V], capped by ``cap`` [V]
    (``[limits] voltage``; 0 = no cap). The one place the clamp is computed."""
    v = np.array(material_clamp, dtype=float)
    return np.minimum(v, cap) if cap > 0 else v


def build(spec: BeamSpec) -> BeamModel:
    """Assemble stiffness, mass and actuator load matrices of ``spec``."""
    mass_fn = elements.MASS_MATRICES[spec.mass_matrix]
    lengths, hosts = [], []
    for seg in spec.segments:
        for _ in range(seg.elements):
            lengths.append(seg.length / seg.elements)
            hosts.append(Section(spec.width, seg.thickness, seg.material))
    lengths = np.asarray(lengths)
    n_el = len(lengths)
    x = np.concatenate([[0.0], np.cumsum(lengths)])
    n_dof = 2 * (n_el + 1)

    by_element = {a.element: a for a in spec.actuators}
    sections: list = []
    K = np.zeros((n_dof, n_dof))
    M = np.zeros((n_dof, n_dof))
    for e in range(n_el):
        host = hosts[e]
        act = by_element.get(e + 1)
        sec = CompositeSection(host, act.material, act.thickness) if act else host
        sections.append(sec)
        idx = slice(2 * e, 2 * e + 4)
        K[idx, idx] += elements.stiffness(sec.rigidity, lengths[e])
        M[idx, idx] += mass_fn(sec.mass_per_length, lengths[e])

    loads = np.zeros((n_dof, len(spec.actuators)))
    mpv, vlim, act_secs = [], [], []
    for j, a in enumerate(spec.actuators):
        e = a.element - 1
        loads[2 * e : 2 * e + 4, j] = elements.ACTUATOR_COUPLE
        sec = sections[e]
        act_secs.append(sec)
        mpv.append(sec.moment_per_volt)
        vlim.append(sec.voltage_limit)

    fixed = {dof_index(s.node, name) for s in spec.supports for name in s.fix}
    free = np.array([i for i in range(n_dof) if i not in fixed], dtype=int)
    return BeamModel(spec, x, lengths, sections, K, M, free, loads,
                     np.asarray(mpv, float), np.asarray(vlim, float), act_secs)
