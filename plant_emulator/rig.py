"""Rig files: TOML descriptions of a beam, its supports, actuators, sensors, load, control
and link, validated on load.

Every problem is reported as a :class:`RigError` naming the file, the field (a dotted path
such as ``actuator[2].thickness``) and what is wrong; the command line turns it into one line
on stderr and exit code 2. Built-in rigs (the paper's) can be named instead of a path.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, asdict
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from . import materials
from .beam import Actuator, BeamSpec, Segment, Support, DOF_NAMES
from .materials import Material


class RigError(ValueError):
    """A rig file problem: ``source`` (file or rig name), ``field`` (dotted path), ``problem``."""

    def __init__(self, source: str, field: str, problem: str):
        self.source, self.field, self.problem = source, field, problem
        where = f"{source}: " if source else ""
        at = f"field '{field}': " if field else ""
        super().__init__(f"{where}{at}{problem}")


@dataclass(frozen=True)
class Sensor:
    """A strain gauge on an element (``kind="strain"``, surface strain from the element's mean
    curvature at ``surface`` "top" or "bottom" of the host) or a displacement sensor at a node
    (``kind="displacement"``, reads y [m]). ``noise`` is the RMS noise and ``resolution`` the
    ADC step, both in the reading's unit (m/m or m); ``full_scale`` the ADC range (+/-)."""

    kind: str
    element: int | None = None
    node: int | None = None
    surface: str = "bottom"
    noise: float = 0.0
    resolution: float = 0.0
    full_scale: float = 0.0


@dataclass(frozen=True)
class Excitation:
    """External load at ``node``: ``kind`` "none", "impulse" (``amplitude`` N for ``duration``
    s), "sine" (``amplitude`` N at ``frequency`` Hz), "chirp" (``frequency`` to
    ``frequency_end`` Hz over ``duration`` s) or "random" (band-limited to ``frequency`` Hz,
    RMS ``amplitude`` N); starting at ``start`` s."""

    kind: str = "impulse"
    node: int = 0  # unset: the loader fills in the last node (the tip)
    amplitude: float = 0.1
    duration: float = 1e-3
    frequency: float = 100.0
    frequency_end: float = 1000.0
    start: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class Control:
    """Controller settings. ``law``: "mimsc", "imsc" or "pinv". ``weighting`` is R.
    ``modes``: how many modes the controller models (0 = all). ``time_sharing_interval`` [s]
    (0 = one control step). ``rate`` [Hz] of the runtime loop; ``step`` [s] of the offline
    simulation (0 = eq. 29). ``horizon`` [s] of the offline simulation and indices.
    ``damping``: modal damping ratio of the plant in offline studies. ``plant_modes``: FE modes
    kept in the offline plant (0 = all; the exact discretisation needs no small step for the stiff
    ones, so truncating only saves time)."""

    law: str = "mimsc"
    weighting: float = 50.0
    modes: int = 0
    time_sharing_interval: float = 0.0
    rate: float = 5000.0
    step: float = 0.0
    horizon: float = 0.2
    damping: float = 0.0
    plant_modes: int = 0
    enabled: bool = True


@dataclass(frozen=True)
class Limits:
    """Extra limits: ``voltage`` [V] caps every actuator below its material clamp (0 = none);
    ``slew_rate`` [V/s] of the amplifier (0 = unlimited)."""

    voltage: float = 0.0
    slew_rate: float = 0.0


@dataclass(frozen=True)
class Link:
    """How controller and amplifier talk: a link URL (see firmware_protocol) and node id.
    ``loss_periods``: loop periods without a sample before the controller declares the link lost
    and stops (1000 = 0.2 s at 5 kHz). ``watchdog`` [s]: the amplifier drives 0 V and faults when
    no valid setpoint arrives within it (0.2 s). Both defaults are generous, for a shared,
    non-real-time host that stalls for tens of milliseconds; tighten them on a real-time one."""

    url: str = "auto"
    node_id: int = 1
    loss_periods: int = 1000
    watchdog: float = 0.2


@dataclass(frozen=True)
class EmulatorConfig:
    """The ``[emulator]`` table: how the plant emulator's truth model and amplifier differ from
    the design model. ``refine``: split every element into this many (>= 1). ``mass_matrix``:
    "lumped" or "consistent" ("" = the beam's). ``damping``: modal damping ratio(s) in [0, 1),
    one number for all modes or a list for modes 1.. (later modes take the last entry).
    ``stiffness_error`` / ``mass_error``: relative errors (> -1) applied to K and M.
    ``modes``: keep the lowest this many modes (0 = all). ``rate`` [Hz] of the emulator (0 = the
    control rate). ``bandwidth`` [Hz]: amplifier -3 dB bandwidth (0 = unlimited). ``slew_rate``
    [V/s] (negative = the ``[limits]`` one). ``heartbeat`` [Hz] of Status messages. ``stale`` [s]:
    setpoints older than this on arrival are rejected (0 = the link watchdog). ``seed`` of the
    sensor noise. ``output_full_scale`` [V] of setpoint scaling (0 = 1.25 x the clamp)."""

    refine: int = 1
    mass_matrix: str = ""
    damping: tuple[float, ...] = (0.0,)
    stiffness_error: float = 0.0
    mass_error: float = 0.0
    modes: int = 0
    rate: float = 0.0
    bandwidth: float = 0.0
    slew_rate: float = -1.0
    heartbeat: float = 50.0
    stale: float = 0.0
    seed: int = 0
    output_full_scale: float = 0.0


@dataclass(frozen=True)
class ObserverConfig:
    """The ``[observer]`` table of the runtime controller's modal Kalman filter. ``modes``: modes
    the observer models (0 = every design mode when there are at most 20, else those below half
    the loop rate; at least the controlled ones). ``control_modes``: modes the runtime law controls (0 = chosen by the
    gains: see below; at least one per actuator). ``process_noise``: RMS modal force disturbance intensity
    [N/sqrt(kg) per sqrt(Hz)] on each mode. ``measurement_noise``: RMS sensor noise in the
    readings' units (0 = from each sensor's ``noise`` and ``resolution``). ``gains``: "robust"
    (default: per mode the gains, no larger than the sampled LQR's, that damp it fastest in the worst
    of 0..``late_samples`` late setpoints; the law then controls every mode below the Nyquist
    frequency that such gains damp), "discrete" (LQR of the sampled modal model) or "continuous"
    (the paper's eqs. 22-23 as they are). ``late_samples``: setpoint delay beyond the predicted
    sample the design must tolerate (0-3; default 3: with 2, modes up to a quarter of the loop rate
    qualify, and on a loaded host that 3-mode design at 5 kHz was driven to the clamp in demo runs
    where the 3-sample one never was, docs/RUNTIME_MODES.md)."""

    modes: int = 0
    control_modes: int = 0
    process_noise: float = 1e-4
    measurement_noise: float = 0.0
    gains: str = "robust"
    late_samples: int = 3


@dataclass
class Rig:
    """A loaded, validated rig."""

    name: str
    description: str
    source: str
    beam: BeamSpec
    sensors: tuple[Sensor, ...] = ()
    excitation: Excitation = field(default_factory=Excitation)
    control: Control = field(default_factory=Control)
    limits: Limits = field(default_factory=Limits)
    link: Link = field(default_factory=Link)
    emulator: dict = field(default_factory=dict)
    observer: dict = field(default_factory=dict)

    @property
    def observer_config(self) -> ObserverConfig:
        return _observer_config(_Reader(self.source), self.observer)
    #: the ``[emulator]`` table validated, defaults filled in (``emulator`` keeps it raw)
    emulator_config: EmulatorConfig = field(default_factory=EmulatorConfig)

    @property
    def n_nodes(self) -> int:
        return self.beam.n_elements + 1

    @property
    def excitation_node(self) -> int:
        return self.excitation.node or self.n_nodes

    def to_dict(self) -> dict:
        """The rig as loaded, defaults filled in, in the rig file's own shape."""
        def mat(m: Material) -> dict:
            return m.to_dict()

        b = self.beam
        return {
            "rig": {"name": self.name, "description": self.description, "source": self.source},
            "beam": {
                "width": b.width,
                "mass_matrix": b.mass_matrix,
                "segment": [
                    {"length": s.length, "thickness": s.thickness, "material": mat(s.material),
                     "elements": s.elements} for s in b.segments
                ],
            },
            "support": [{"node": s.node, "fix": list(s.fix)} for s in b.supports],
            "actuator": [
                {"element": a.element, "material": mat(a.material), "thickness": a.thickness}
                for a in b.actuators
            ],
            "sensor": [asdict(s) for s in self.sensors],
            "excitation": {**asdict(self.excitation), "node": self.excitation_node},
            "control": asdict(self.control),
            "limits": asdict(self.limits),
            "link": asdict(self.link),
            "emulator": dict(self.emulator),
            "observer": dict(self.observer),
        }


# --------------------------------------------------------------------------- validation helpers

_TYPES = {float: "a number", int: "an integer", str: "a string", bool: "true or false",
          list: "a list", dict: "a table"}


class _Reader:
    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, problem: str) -> RigError:
        return RigError(self.source, path, problem)

    def table(self, doc: dict, key: str, path: str, required: bool = False) -> dict:
        if key not in doc:
            if required:
                raise self.fail(path, "missing table")
            return {}
        val = doc[key]
        if not isinstance(val, dict):
            raise self.fail(path, f"must be a table, got {type(val).__name__}")
        return val

    def tables(self, doc: dict, key: str, path: str) -> list[dict]:
        val = doc.get(key, [])
        if isinstance(val, dict):
            val = [val]
        if not isinstance(val, list) or not all(isinstance(v, dict) for v in val):
            raise self.fail(path, f"must be an array of tables ([[{path}]])")
        return val

    def value(self, t: dict, key: str, path: str, typ: type, default: Any = ...,
              positive: bool = False, nonneg: bool = False, choices: tuple | None = None) -> Any:
        p = f"{path}.{key}" if path else key
        if key not in t:
            if default is ...:
                raise self.fail(p, "missing (required)")
            return default
        v = t[key]
        if typ is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.fail(p, f"must be {_TYPES[float]}, got {v!r}")
            v = float(v)
            if not math.isfinite(v):
                raise self.fail(p, f"must be finite, got {v!r}")
        elif typ is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise self.fail(p, f"must be {_TYPES[int]}, got {v!r}")
        elif not isinstance(v, typ) or (typ is not bool and isinstance(v, bool)):
            raise self.fail(p, f"must be {_TYPES.get(typ, typ.__name__)}, got {v!r}")
        if positive and not v > 0:
            raise self.fail(p, f"must be positive, got {v!r}")
        if nonneg and v < 0:
            raise self.fail(p, f"must not be negative, got {v!r}")
        if choices is not None:
            key_v = v.lower() if isinstance(v, str) else v
            if key_v not in choices:
                raise self.fail(p, f"must be one of {', '.join(map(str, choices))}; got {v!r}")
            v = key_v
        return v

    def no_unknown(self, t: dict, known: set[str], path: str) -> None:
        extra = sorted(set(t) - known)
        if extra:
            raise self.fail(f"{path}.{extra[0]}" if path else extra[0],
                            f"unknown key (known: {', '.join(sorted(known))})")

    def material(self, t: dict, key: str, path: str, piezo: bool) -> Material:
        p = f"{path}.{key}"
        if key not in t:
            raise self.fail(p, "missing (required)")
        v = t[key]
        if isinstance(v, str):
            try:
                m = materials.lookup(v)
            except KeyError:
                known = sorted({m.name for m in materials.LIBRARY.values()})
                raise self.fail(p, f"unknown material {v!r} (built in: {', '.join(known)}; "
                                   "or give an inline table)") from None
        elif isinstance(v, dict):
            self.no_unknown(v, {"name", "youngs_modulus", "density", "d31", "max_field",
                                "tensile_strength", "tensile_strength_max"}, p)
            m = Material(
                name=self.value(v, "name", p, str, "custom"),
                youngs_modulus=self.value(v, "youngs_modulus", p, float, positive=True),
                density=self.value(v, "density", p, float, positive=True),
                d31=self.value(v, "d31", p, float, 0.0),
                max_field=self.value(v, "max_field", p, float, None, positive=True),
                tensile_strength=self.value(v, "tensile_strength", p, float, None, positive=True),
                tensile_strength_max=self.value(v, "tensile_strength_max", p, float, None, positive=True),
            )
        else:
            raise self.fail(p, f"must be a material name or an inline table, got {v!r}")
        if piezo and not m.is_piezo:
            raise self.fail(p, f"{m.name} is not piezo-electric (d31 = 0): an actuator needs d31")
        if piezo and m.max_field is None and m.tensile_strength is None:
            raise self.fail(p, f"{m.name} has neither max_field nor tensile_strength: "
                               "an actuator needs a voltage limit")
        return m


_TOP = {"rig", "beam", "support", "actuator", "sensor", "excitation", "control", "limits",
        "link", "emulator", "observer"}


def parse(doc: dict, source: str = "", name: str = "") -> Rig:
    """Validate a parsed TOML document and build a :class:`Rig`."""
    r = _Reader(source)
    r.no_unknown(doc, _TOP, "")

    meta = r.table(doc, "rig", "rig")
    r.no_unknown(meta, {"name", "description"}, "rig")
    rig_name = r.value(meta, "name", "rig", str, name or Path(source).stem or "rig")
    description = r.value(meta, "description", "rig", str, "")

    beam = r.table(doc, "beam", "beam", required=True)
    r.no_unknown(beam, {"width", "mass_matrix", "segment"}, "beam")
    width = r.value(beam, "width", "beam", float, positive=True)
    mass_matrix = r.value(beam, "mass_matrix", "beam", str, "consistent", choices=("lumped", "consistent"))
    seg_tables = r.tables(beam, "segment", "beam.segment")
    if not seg_tables:
        raise r.fail("beam.segment", "missing: a beam needs at least one [[beam.segment]]")
    segments = []
    for i, s in enumerate(seg_tables, 1):
        p = f"beam.segment[{i}]"
        r.no_unknown(s, {"length", "thickness", "material", "elements"}, p)
        segments.append(Segment(
            length=r.value(s, "length", p, float, positive=True),
            thickness=r.value(s, "thickness", p, float, positive=True),
            material=r.material(s, "material", p, piezo=False),
            elements=r.value(s, "elements", p, int, 1, positive=True),
        ))
    n_el = sum(s.elements for s in segments)
    n_nodes = n_el + 1

    supports = []
    for i, s in enumerate(r.tables(doc, "support", "support"), 1):
        p = f"support[{i}]"
        r.no_unknown(s, {"node", "fix"}, p)
        node = r.value(s, "node", p, int)
        if not 1 <= node <= n_nodes:
            raise r.fail(f"{p}.node", f"node {node} does not exist (the beam has nodes 1..{n_nodes})")
        fix = r.value(s, "fix", p, list, ["y", "theta"])
        if not fix or any(f not in DOF_NAMES for f in fix):
            raise r.fail(f"{p}.fix", f"must be a non-empty list of \"y\" and/or \"theta\", got {fix!r}")
        supports.append(Support(node, tuple(dict.fromkeys(fix))))
    if not supports:
        raise r.fail("support", "no supports: a free beam has rigid-body modes; "
                                "add at least one [[support]] (e.g. node = 1 for a cantilever)")

    actuators = []
    for i, a in enumerate(r.tables(doc, "actuator", "actuator"), 1):
        p = f"actuator[{i}]"
        r.no_unknown(a, {"element", "material", "thickness"}, p)
        el = r.value(a, "element", p, int)
        if not 1 <= el <= n_el:
            raise r.fail(f"{p}.element", f"element {el} does not exist (the beam has elements 1..{n_el})")
        if any(x.element == el for x in actuators):
            raise r.fail(f"{p}.element", f"element {el} already has an actuator")
        actuators.append(Actuator(el, r.material(a, "material", p, piezo=True),
                                  r.value(a, "thickness", p, float, positive=True)))

    sensors = []
    for i, s in enumerate(r.tables(doc, "sensor", "sensor"), 1):
        p = f"sensor[{i}]"
        r.no_unknown(s, {"kind", "element", "node", "surface", "noise", "resolution", "full_scale"}, p)
        kind = r.value(s, "kind", p, str, choices=("strain", "displacement"))
        el = node = None
        if kind == "strain":
            el = r.value(s, "element", p, int)
            if not 1 <= el <= n_el:
                raise r.fail(f"{p}.element", f"element {el} does not exist (the beam has elements 1..{n_el})")
            if "node" in s:
                raise r.fail(f"{p}.node", "a strain sensor sits on an element: give 'element', not 'node'")
        else:
            node = r.value(s, "node", p, int)
            if not 1 <= node <= n_nodes:
                raise r.fail(f"{p}.node", f"node {node} does not exist (the beam has nodes 1..{n_nodes})")
            if "element" in s:
                raise r.fail(f"{p}.element", "a displacement sensor sits at a node: give 'node', not 'element'")
        default_fs = 1e-3  # 1000 microstrain or 1 mm
        sensors.append(Sensor(
            kind=kind, element=el, node=node,
            surface=r.value(s, "surface", p, str, "bottom", choices=("top", "bottom")),
            noise=r.value(s, "noise", p, float, 0.0, nonneg=True),
            resolution=r.value(s, "resolution", p, float, 0.0, nonneg=True),
            full_scale=r.value(s, "full_scale", p, float, default_fs, positive=True),
        ))

    ex = r.table(doc, "excitation", "excitation")
    r.no_unknown(ex, set(Excitation.__dataclass_fields__), "excitation")
    d = Excitation()
    excitation = Excitation(
        kind=r.value(ex, "kind", "excitation", str, d.kind, choices=("none", "impulse", "sine", "chirp", "random")),
        node=r.value(ex, "node", "excitation", int, n_nodes),
        amplitude=r.value(ex, "amplitude", "excitation", float, d.amplitude),
        duration=r.value(ex, "duration", "excitation", float, d.duration, positive=True),
        frequency=r.value(ex, "frequency", "excitation", float, d.frequency, positive=True),
        frequency_end=r.value(ex, "frequency_end", "excitation", float, d.frequency_end, positive=True),
        start=r.value(ex, "start", "excitation", float, d.start, nonneg=True),
        seed=r.value(ex, "seed", "excitation", int, d.seed),
    )
    if not 1 <= excitation.node <= n_nodes:
        raise r.fail("excitation.node", f"node {excitation.node} does not exist (the beam has nodes 1..{n_nodes})")

    c = r.table(doc, "control", "control")
    r.no_unknown(c, set(Control.__dataclass_fields__), "control")
    d = Control()
    control = Control(
        law=r.value(c, "law", "control", str, d.law, choices=("mimsc", "imsc", "pinv")),
        weighting=r.value(c, "weighting", "control", float, d.weighting, positive=True),
        modes=r.value(c, "modes", "control", int, d.modes, nonneg=True),
        time_sharing_interval=r.value(c, "time_sharing_interval", "control", float, d.time_sharing_interval, nonneg=True),
        rate=r.value(c, "rate", "control", float, d.rate, positive=True),
        step=r.value(c, "step", "control", float, d.step, nonneg=True),
        horizon=r.value(c, "horizon", "control", float, d.horizon, positive=True),
        damping=r.value(c, "damping", "control", float, d.damping, nonneg=True),
        plant_modes=r.value(c, "plant_modes", "control", int, d.plant_modes, nonneg=True),
        enabled=r.value(c, "enabled", "control", bool, d.enabled),
    )
    if control.plant_modes and control.modes and control.plant_modes < control.modes:
        raise r.fail("control.plant_modes", f"must be at least control.modes ({control.modes}) or 0 (all)")
    if control.damping >= 1:
        raise r.fail("control.damping", f"modal damping ratio must be below 1, got {control.damping}")

    lim = r.table(doc, "limits", "limits")
    r.no_unknown(lim, set(Limits.__dataclass_fields__), "limits")
    limits = Limits(
        voltage=r.value(lim, "voltage", "limits", float, 0.0, nonneg=True),
        slew_rate=r.value(lim, "slew_rate", "limits", float, 0.0, nonneg=True),
    )

    ln = r.table(doc, "link", "link")
    r.no_unknown(ln, set(Link.__dataclass_fields__), "link")
    d = Link()
    link = Link(
        url=r.value(ln, "url", "link", str, d.url),
        node_id=r.value(ln, "node_id", "link", int, d.node_id),
        loss_periods=r.value(ln, "loss_periods", "link", int, d.loss_periods, positive=True),
        watchdog=r.value(ln, "watchdog", "link", float, d.watchdog, positive=True),
    )
    if not 0 <= link.node_id <= 15:
        raise r.fail("link.node_id", f"must be in 0..15, got {link.node_id}")

    spec = BeamSpec(width, tuple(segments), tuple(supports), tuple(actuators), mass_matrix)
    rig = Rig(rig_name, description, source, spec, tuple(sensors), excitation, control, limits, link,
              emulator=r.table(doc, "emulator", "emulator"), observer=r.table(doc, "observer", "observer"),
              emulator_config=_emulator_config(r, r.table(doc, "emulator", "emulator")))
    _observer_config(r, rig.observer)  # validate now: a bad [observer] fails at load, not at design
    _check_restrained(rig, r)
    return rig


def _observer_config(r: _Reader, t: dict) -> ObserverConfig:
    p = "observer"
    r.no_unknown(t, set(ObserverConfig.__dataclass_fields__), p)
    d = ObserverConfig()
    return ObserverConfig(
        modes=r.value(t, "modes", p, int, d.modes, nonneg=True),
        control_modes=r.value(t, "control_modes", p, int, d.control_modes, nonneg=True),
        process_noise=r.value(t, "process_noise", p, float, d.process_noise, positive=True),
        measurement_noise=r.value(t, "measurement_noise", p, float, d.measurement_noise, nonneg=True),
        gains=r.value(t, "gains", p, str, d.gains, choices=("robust", "discrete", "continuous")),
        late_samples=r.value(t, "late_samples", p, int, d.late_samples, choices=(0, 1, 2, 3)),
    )


def _emulator_config(r: _Reader, t: dict) -> EmulatorConfig:
    """Validate the ``[emulator]`` table (see :class:`EmulatorConfig`)."""
    p = "emulator"
    r.no_unknown(t, set(EmulatorConfig.__dataclass_fields__), p)
    d = EmulatorConfig()
    damping = t.get("damping", 0.0)
    ratios = damping if isinstance(damping, list) else [damping]
    if not ratios:
        raise r.fail(f"{p}.damping", "must be a number or a non-empty list of numbers")
    zeta = []
    for i, z in enumerate(ratios):
        z = r.value({"damping": z}, "damping", p, float)
        if not 0.0 <= z < 1.0:
            where = f"{p}.damping" + (f"[{i + 1}]" if isinstance(damping, list) else "")
            raise r.fail(where, f"modal damping ratio must be in [0, 1), got {z!r}")
        zeta.append(z)
    cfg = EmulatorConfig(
        refine=r.value(t, "refine", p, int, d.refine, positive=True),
        mass_matrix=r.value(t, "mass_matrix", p, str, d.mass_matrix, choices=("", "lumped", "consistent")),
        damping=tuple(zeta),
        stiffness_error=r.value(t, "stiffness_error", p, float, d.stiffness_error),
        mass_error=r.value(t, "mass_error", p, float, d.mass_error),
        modes=r.value(t, "modes", p, int, d.modes, nonneg=True),
        rate=r.value(t, "rate", p, float, d.rate, nonneg=True),
        bandwidth=r.value(t, "bandwidth", p, float, d.bandwidth, nonneg=True),
        slew_rate=r.value(t, "slew_rate", p, float, d.slew_rate),
        heartbeat=r.value(t, "heartbeat", p, float, d.heartbeat, positive=True),
        stale=r.value(t, "stale", p, float, d.stale, nonneg=True),
        seed=r.value(t, "seed", p, int, d.seed),
        output_full_scale=r.value(t, "output_full_scale", p, float, d.output_full_scale, nonneg=True),
    )
    for key in ("stiffness_error", "mass_error"):
        if not getattr(cfg, key) > -1.0:
            raise r.fail(f"{p}.{key}", f"a relative error must be above -1, got {getattr(cfg, key)!r}")
    if cfg.refine > 200:
        raise r.fail(f"{p}.refine", f"at most 200, got {cfg.refine}")
    return cfg


def _check_restrained(rig: Rig, r: _Reader) -> None:
    """A beam held only in y at one node (or only in theta) still has a rigid-body mode."""
    import numpy as np

    from .beam import build

    try:
        with np.errstate(all="raise"):
            model = build(rig.beam)
            Kf, Mf = model.K_free, model.M_free
            if not (np.all(np.isfinite(Kf)) and np.all(np.isfinite(Mf))):
                raise FloatingPointError("non-finite matrix")
            # Rank test on the stiffness: a mechanism gives a zero eigenvalue.
            eig = np.linalg.eigvalsh(Kf)
    except (FloatingPointError, OverflowError, ZeroDivisionError, np.linalg.LinAlgError) as exc:
        raise r.fail("beam", f"the beam's numbers are out of range for the FE model ({exc}): check the "
                             "lengths, thicknesses, moduli and densities") from None
    if eig[0] <= 1e-9 * eig[-1]:
        raise r.fail("support", "the supports leave a rigid-body motion (the beam can move or turn "
                                "freely); restrain more DOFs")


# --------------------------------------------------------------------------- loading

def builtin_names() -> list[str]:
    """Names of the rigs shipped with piezohil."""
    d = resources.files("plant_emulator") / "rigs"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def loads(text: str, source: str = "<string>", name: str = "") -> Rig:
    """Load a rig from TOML text."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(source, "", f"not valid TOML: {exc}") from None
    return parse(doc, source, name)


def load(ref: str | Path) -> Rig:
    """Load a rig from a path, or a built-in rig by name."""
    p = Path(ref)
    if p.is_file():
        try:
            text = p.read_bytes().decode("utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise RigError(str(p), "", f"cannot read: {exc}") from None
        return loads(text, str(p), p.stem)
    name = str(ref)
    if name in builtin_names():
        text = (resources.files("plant_emulator") / "rigs" / f"{name}.toml").read_text("utf-8")
        return loads(text, f"builtin:{name}", name)
    if p.exists():
        raise RigError(str(p), "", "is not a file")
    raise RigError(str(ref), "", f"no such rig file, and no built-in rig of that name "
                                 f"(built in: {', '.join(builtin_names())})")
