"""Optimal actuator placement, eq. (25): univariate search with an exhaustive check.

The cost of a placement is ``J = sum_t (sum_i delta_i'^2 + R sum_j F_j^2) dt`` of the controlled
response to the rig's load (see :mod:`controller.method.indices` for the reading of ``q``). Every
candidate is a new FE model: bonding an actuator changes the modes. A placement whose design has a
singular time-sharing window is infeasible (``J = inf``).

So that costs of one search compare on one time grid, the whole search uses one control step:
eq. (29) for the stiffest candidate (the highest ``omega_max`` over single-actuator placements).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from plant_emulator.model import beam as beammod, modal
from plant_emulator.model.rig import Rig

from controller.method import laws
from controller.method.indices import placement_cost
from controller.method.offline import design_law, load_of, modelled_modes, with_actuators
from controller.method.simulation import Member, control_step, simulate


@dataclass
class Placement:
    """Result of a search: ``elements`` (1-based, per actuator), cost ``J``, number of FE
    evaluations, and the cost of every placement tried."""

    elements: tuple[int, ...]
    J: float
    evaluations: int
    tried: dict[tuple[int, ...], float] = field(default_factory=dict)
    passes: int = 0
    dt: float = 0.0
    starts: int = 1


class Evaluator:
    """Memoised, batched cost of placements of the rig's actuator kind."""

    def __init__(self, rig: Rig, n_actuators: int, batch: int = 64):
        if not rig.beam.actuators:
            raise laws.DesignError("the rig has no actuator to place: add one [[actuator]] as the prototype")
        self.rig, self.m, self.batch = rig, n_actuators, batch
        self.n_el = rig.beam.n_elements
        if n_actuators > self.n_el:
            raise laws.DesignError(f"{n_actuators} actuators but only {self.n_el} elements")
        self.cache: dict[tuple[int, ...], float] = {}
        self.evaluations = 0
        c = rig.control
        if c.step:
            self.dt = c.step
        else:
            wmax = 0.0
            for e in range(1, self.n_el + 1):
                p = modal.analyse(beammod.build(with_actuators(rig, [e]).beam), rig.control.plant_modes or None)
                wmax = max(wmax, p.omega[modelled_modes(rig, p) - 1])
            self.dt = control_step(wmax)
        self.load = load_of(rig)

    def _member(self, elements: tuple[int, ...]) -> Member | None:
        r = with_actuators(self.rig, list(elements))
        model = beammod.build(r.beam)
        plant = modal.analyse(model, r.control.plant_modes or None)
        c = r.control
        try:
            law = design_law(r, plant, self.dt)
        except laws.DesignError:
            return None
        vlim = beammod.voltage_clamp(model.material_clamp, r.limits.voltage)
        return Member(plant, law, self.load, c.damping, vlim)

    def costs(self, configs: list[tuple[int, ...]]) -> list[float]:
        todo = [c for c in dict.fromkeys(configs) if c not in self.cache]
        for i in range(0, len(todo), self.batch):
            chunk = todo[i:i + self.batch]
            members = [self._member(c) for c in chunk]
            live = [(c, m) for c, m in zip(chunk, members) if m is not None]
            for c, m in zip(chunk, members):
                if m is None:
                    self.cache[c] = float("inf")
            if live:
                res = simulate([m for _, m in live], self.dt, self.rig.control.horizon)
                for (c, _), r in zip(live, res):
                    self.cache[c] = placement_cost(r, self.rig.control.weighting)
            self.evaluations += len(chunk)
        return [self.cache[c] for c in configs]


def default_starts(n_el: int, m: int) -> list[tuple[int, ...]]:
    """Starting placements of the search: the first ``m`` elements, the last ``m``, and ``m``
    spread evenly along the beam (one-at-a-time search stops at local optima; on a 30-element
    cantilever a single start from elements 1, 2 stops at twice the best cost)."""
    spread = tuple(sorted({int(round(x)) for x in np.linspace(1, n_el, m + 2)[1:-1]}))
    starts = [tuple(range(1, m + 1)), tuple(range(n_el - m + 1, n_el + 1))]
    if len(spread) == m:
        starts.append(spread)
    return list(dict.fromkeys(starts))


def univariate(rig: Rig, n_actuators: int, start: tuple[int, ...] | None = None,
               max_passes: int = 20, evaluator: Evaluator | None = None) -> Placement:
    """Move one actuator at a time to its best free element while the others stay, until a full
    pass changes nothing (eq. 25); from ``start``, or from each of :func:`default_starts` keeping
    the best (costs are cached, so the starts share their evaluations)."""
    ev = evaluator or Evaluator(rig, n_actuators)
    starts = [tuple(start)] if start else default_starts(ev.n_el, n_actuators)
    best = None
    for st in starts:
        res = _univariate_from(ev, n_actuators, st, max_passes)
        if best is None or res.J < best.J:
            best = res
    best.evaluations = ev.evaluations
    best.tried = dict(ev.cache)
    best.starts = len(starts)
    return best


def _univariate_from(ev: Evaluator, n_actuators: int, start: tuple[int, ...], max_passes: int) -> Placement:
    n_el = ev.n_el
    cur = tuple(sorted(start))
    if len(cur) != n_actuators or len(set(cur)) != n_actuators or not all(1 <= e <= n_el for e in cur):
        raise laws.DesignError(f"start placement {cur} is not {n_actuators} distinct elements in 1..{n_el}")
    J = ev.costs([cur])[0]
    passes = 0
    for passes in range(1, max_passes + 1):
        changed = False
        for j in range(n_actuators):
            others = set(cur) - {cur[j]}
            # Identical actuators: a placement is a set of elements, kept sorted.
            cands = [tuple(sorted(others | {e})) for e in range(1, n_el + 1) if e not in others]
            costs = ev.costs(cands)
            b = int(np.argmin(costs))
            if costs[b] < J * (1 - 1e-12):
                cur, J, changed = cands[b], costs[b], True
        if not changed:
            break
    return Placement(cur, J, ev.evaluations, {}, passes, ev.dt)


def exhaustive(rig: Rig, n_actuators: int, evaluator: Evaluator | None = None) -> Placement:
    """Every placement of ``n_actuators`` identical actuators on distinct elements."""
    ev = evaluator or Evaluator(rig, n_actuators)
    configs = list(itertools.combinations(range(1, ev.n_el + 1), n_actuators))
    costs = ev.costs(configs)
    best = int(np.argmin(costs))
    return Placement(configs[best], costs[best], ev.evaluations, dict(ev.cache), 0, ev.dt)
