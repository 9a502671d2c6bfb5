"""From a rig to an offline closed-loop run: design model, law, step, load, and both the
controlled and the uncontrolled simulation.

Choices the paper leaves open, fixed here and used throughout a study:
- control step: eq. (29), ``dt = (1/10) 2 pi / omega_max`` with ``omega_max`` the highest
  *modelled* mode (all modes unless ``[control] modes`` truncates), unless ``[control] step`` is set;
- horizon ``t*``: ``[control] horizon``, default 0.2 s: long enough that the controlled indices
  of the paper's baseline (one 4.2 mm PZT on element 1, R = 50) are within 0.3 % of their 0.4 s
  values, so an index measures the whole controlled transient (28 periods of the first mode);
- time-sharing interval: ``[control] time_sharing_interval``; 0 (the default) means *auto*: the
  interval, from one control step up to a full cycle of two fundamental periods, whose linearised
  time-shared loop decays fastest (:func:`controller.method.stability.choose_interval`). Fixed rules
  (one step, or one period of the fastest mode) leave a third of the paper's cases unstable through
  switching effects; the study shows the scan.

Two *readings* of the paper's open settings (``setup(..., reading=...)``):
- ``"piezohil"`` (the default): the choices above, horizon ``[control] horizon`` and the auto
  interval; our improvement on the paper (the auto interval keeps every two-actuator case of the
  studies stable, where switching every step leaves them growing).
- ``"paper"``: what the paper's printed numbers imply it used: horizon ``t* = 0.1 s``, the
  eq. (29) step, and the time-shared window switched at every step. Under it 11 of the 14
  single-actuator U_d of Tables 2, 4 and 6 fall within 5 % of the printed values (docs/STUDY.md).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from plant_emulator.model import beam as beammod, modal
from plant_emulator.model.rig import Rig

from controller.method import laws
from controller.method.simulation import Load, Member, SimResult, control_step, simulate


@dataclass
class Setup:
    """Everything needed to simulate a rig offline."""

    rig: Rig
    plant: modal.ModalModel
    law: laws.ModalLaw | None
    dt: float
    horizon: float
    load: Load
    clamp: np.ndarray

    @property
    def interval(self) -> float:
        return self.law.interval if self.law else 0.0


def load_of(rig: Rig) -> Load:
    ex = rig.excitation
    if ex.kind in ("impulse", "sine", "none"):
        return Load(ex.kind, rig.excitation_node, ex.amplitude, ex.duration, ex.frequency, ex.start)
    raise laws.DesignError(f"offline simulation supports impulse and sine excitation, not {ex.kind!r}")


def modelled_modes(rig: Rig, plant: modal.ModalModel) -> int:
    return plant.n_modes if rig.control.modes in (0, None) else min(rig.control.modes, plant.n_modes)


READINGS = ("piezohil", "paper")

#: The paper reading's horizon t* [s].
PAPER_HORIZON = 0.1


def setup(rig: Rig, skip_singular: bool = False, reading: str = "piezohil") -> Setup:
    """Design the rig's law on its FE model and choose the step, horizon and load under
    ``reading`` ("piezohil" or "paper", see the module docstring)."""
    if reading not in READINGS:
        raise ValueError(f"unknown reading {reading!r} (known: {', '.join(READINGS)})")
    model = beammod.build(rig.beam)
    plant = modal.analyse(model, rig.control.plant_modes or None)
    n_c = modelled_modes(rig, plant)
    omega_max = plant.omega[n_c - 1]
    if reading == "paper":
        step = control_step(omega_max)
        rig = replace(rig, control=replace(rig.control, step=step, horizon=PAPER_HORIZON,
                                           time_sharing_interval=step))
    c = rig.control
    dt = c.step or control_step(omega_max)
    law = None
    if c.enabled and rig.beam.actuators:
        law = design_law(rig, plant, dt, skip_singular)
    vlim = beammod.voltage_clamp(model.material_clamp, rig.limits.voltage)
    return Setup(rig, plant, law, dt, c.horizon, load_of(rig), vlim)


def design_law(rig: Rig, plant: modal.ModalModel, dt: float, skip_singular: bool = False,
               delay_steps: int = 0) -> laws.ModalLaw:
    """The rig's law on ``plant``'s modelled modes, with the auto interval when none is set."""
    from controller.method.stability import choose_interval

    c = rig.control
    n_c = modelled_modes(rig, plant)
    law = laws.design(c.law, plant.omega[:n_c], plant.B[:n_c], c.weighting,
                      c.time_sharing_interval or dt, skip_singular)
    if not c.time_sharing_interval:
        law, _ = choose_interval(plant, law, dt, c.damping, delay_steps)
    return law


def run(s: Setup, controlled: bool = True) -> SimResult:
    """One simulation of ``s`` (controlled or not)."""
    m = Member(s.plant, s.law if controlled else None, s.load, s.rig.control.damping, s.clamp)
    return simulate([m], s.dt, s.horizon)[0]


def run_pair(s: Setup) -> tuple[SimResult, SimResult]:
    """(uncontrolled, controlled) runs of ``s`` in one batch."""
    mems = [Member(s.plant, None, s.load, s.rig.control.damping, s.clamp),
            Member(s.plant, s.law, s.load, s.rig.control.damping, s.clamp)]
    u, c = simulate(mems, s.dt, s.horizon)
    return u, c


def with_actuators(rig: Rig, elements: list[int], thickness: float | None = None, material=None) -> Rig:
    """A copy of ``rig`` with its actuators (the first actuator's kind, or the given one) moved to
    ``elements``."""
    proto = rig.beam.actuators[0] if rig.beam.actuators else None
    mat = material or (proto.material if proto else None)
    t = thickness or (proto.thickness if proto else None)
    if mat is None or t is None:
        raise laws.DesignError("no actuator to copy: give material and thickness")
    acts = [beammod.Actuator(e, mat, t) for e in elements]
    return replace(rig, beam=rig.beam.with_actuators(acts))


def with_control(rig: Rig, **kw) -> Rig:
    return replace(rig, control=replace(rig.control, **kw))
