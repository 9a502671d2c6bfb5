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


# Bounds on every number that sizes memory or time, or that goes on the wire (the handshake
# carries at most 64 channels and float32 full scales; rates are whole Hz in a u16). The README's
# rig-file section lists them; a value outside is refused on load with its range in the message.
MAX_ELEMENTS = 500  #: FE elements of the design beam (1002 DOFs: dense matrices of 8 MB)
MAX_TRUTH_ELEMENTS = 1000  #: elements x [emulator] refine of the truth model
MAX_CHANNELS = 64  #: actuators and sensors each (the handshake's limit)
MAX_RATE_HZ = 65535  #: loop and emulator rates, whole Hz (the handshake's u16)
MAX_FILE_BYTES = 1 << 20  #: a rig file larger than 1 MiB is refused before parsing
WATCHDOG_S = (1e-3, 10.0)  #: [link] watchdog, s
LOSS_PERIODS = (1, 100_000)  #: [link] loss_periods (and at most 10 s at the loop rate)
MAX_LOSS_S = 10.0
MAX_HORIZON_S = 100.0  #: offline horizon, s
MAX_CLAMP_V = 1e6  #: an actuator's voltage clamp, V (the paper's 4.2 mm Kynar reaches 126 kV; float32 on the wire)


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
    readings' units (0 = from each sensor's ``noise`` and ``resolution``). ``gains``: "discrete"
    (default: LQR of the sampled modal model on the modes with at least eight samples a period),
    "robust" (per mode the gains, no larger than the sampled LQR's, that damp it fastest in the
    worst of 0..``late_samples`` late setpoints; the law then controls every mode below the Nyquist
    frequency that such gains damp) or "continuous" (the paper's eqs. 22-23 as they are).
    ``late_samples``: setpoint delay beyond the predicted sample a "robust" design must tolerate
    (0-3, default 3). "discrete" stays the default because it is the one that holds on a plant
    unlike its model: simulated on the mismatched plant of issue 16 (refine 10, consistent mass,
    damping 0.003, stiffness -10 %, mass +5 %) the built-in cantilever's discrete design attenuates
    the tip 2.7x, the robust one with late_samples = 3 diverges (0.03x), with 2 gives 4.2x but was
    driven to the clamp in demo runs on a loaded host (docs/RUNTIME_MODES.md)."""

    modes: int = 0
    control_modes: int = 0
    process_noise: float = 1e-4
    measurement_noise: float = 0.0
    gains: str = "discrete"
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


def _range(lo: float | None, hi: float | None, unit: str = "") -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"in [{lo:g}, {hi:g}]{u}"
    return f"at least {lo:g}{u}" if lo is not None else f"at most {hi:g}{u}"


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
              positive: bool = False, nonneg: bool = False, choices: tuple | None = None,
              lo: float | None = None, hi: float | None = None, unit: str = "", zero_ok: bool = False) -> Any:
        """A typed field; ``lo``/``hi`` bound it (inclusive, in ``unit``), ``zero_ok`` lets 0 (an
        "unset" default) pass the bounds."""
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
        if (lo is not None or hi is not None) and not (zero_ok and v == 0):
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise self.fail(p, f"must be {_range(lo, hi, unit)}{' (or 0)' if zero_ok else ''}, got {v!r}")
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
                youngs_modulus=self.value(v, "youngs_modulus", p, float, positive=True, lo=1e3, hi=1e13, unit="Pa"),
                density=self.value(v, "density", p, float, positive=True, lo=1.0, hi=1e5, unit="kg/m^3"),
                d31=self.value(v, "d31", p, float, 0.0, lo=-1e-6, hi=1e-6, unit="m/V"),
                max_field=self.value(v, "max_field", p, float, None, positive=True, lo=1.0, hi=1e10, unit="V/m"),
                tensile_strength=self.value(v, "tensile_strength", p, float, None, positive=True, lo=1.0, hi=1e11,
                                            unit="Pa"),
                tensile_strength_max=self.value(v, "tensile_strength_max", p, float, None, positive=True, lo=1.0,
                                                hi=1e11, unit="Pa"),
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
    width = r.value(beam, "width", "beam", float, positive=True, lo=1e-6, hi=10.0, unit="m")
    mass_matrix = r.value(beam, "mass_matrix", "beam", str, "consistent", choices=("lumped", "consistent"))
    seg_tables = r.tables(beam, "segment", "beam.segment")
    if not seg_tables:
        raise r.fail("beam.segment", "missing: a beam needs at least one [[beam.segment]]")
    segments = []
    for i, s in enumerate(seg_tables, 1):
        p = f"beam.segment[{i}]"
        r.no_unknown(s, {"length", "thickness", "material", "elements"}, p)
        segments.append(Segment(
            length=r.value(s, "length", p, float, positive=True, lo=1e-6, hi=100.0, unit="m"),
            thickness=r.value(s, "thickness", p, float, positive=True, lo=1e-7, hi=1.0, unit="m"),
            material=r.material(s, "material", p, piezo=False),
            elements=r.value(s, "elements", p, int, 1, positive=True, hi=MAX_ELEMENTS),
        ))
    n_el = sum(s.elements for s in segments)
    if n_el > MAX_ELEMENTS:
        raise r.fail("beam.segment", f"{n_el} elements in all: at most {MAX_ELEMENTS}")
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
        prev = next((x for x in supports if x.node == node), None)
        if prev is not None:  # two tables on one node: their restraints add up
            supports.remove(prev)
            fix = [*prev.fix, *fix]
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
                                  r.value(a, "thickness", p, float, positive=True, lo=1e-7, hi=0.1, unit="m")))
        if len(actuators) > MAX_CHANNELS:
            raise r.fail("actuator", f"at most {MAX_CHANNELS} actuators (the handshake's channel limit)")

    sensors = []
    sensor_tables = r.tables(doc, "sensor", "sensor")
    if len(sensor_tables) > MAX_CHANNELS:
        raise r.fail("sensor", f"{len(sensor_tables)} sensors: at most {MAX_CHANNELS} (the handshake's channel limit)")
    for i, s in enumerate(sensor_tables, 1):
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
        # The full scale travels as float32 in the handshake and sets the int16 gain 32767 / fs:
        # 1e-12..10 (m/m or m) is every physical strain gauge or displacement sensor, well inside.
        fs = r.value(s, "full_scale", p, float, default_fs, positive=True, lo=1e-12, hi=10.0,
                     unit="(m/m or m)")
        sensors.append(Sensor(
            kind=kind, element=el, node=node,
            surface=r.value(s, "surface", p, str, "bottom", choices=("top", "bottom")),
            noise=r.value(s, "noise", p, float, 0.0, nonneg=True, hi=fs, unit="(at most the full scale)"),
            resolution=r.value(s, "resolution", p, float, 0.0, nonneg=True, hi=fs,
                               unit="(at most the full scale)"),
            full_scale=fs,
        ))

    ex = r.table(doc, "excitation", "excitation")
    r.no_unknown(ex, set(Excitation.__dataclass_fields__), "excitation")
    d = Excitation()
    excitation = Excitation(
        kind=r.value(ex, "kind", "excitation", str, d.kind, choices=("none", "impulse", "sine", "chirp", "random")),
        node=r.value(ex, "node", "excitation", int, n_nodes),
        amplitude=r.value(ex, "amplitude", "excitation", float, d.amplitude, lo=-1e4, hi=1e4, unit="N"),
        duration=r.value(ex, "duration", "excitation", float, d.duration, positive=True, lo=1e-6, hi=3600.0, unit="s"),
        frequency=r.value(ex, "frequency", "excitation", float, d.frequency, positive=True, lo=1e-3, hi=1e6, unit="Hz"),
        frequency_end=r.value(ex, "frequency_end", "excitation", float, d.frequency_end, positive=True,
                              lo=1e-3, hi=1e6, unit="Hz"),
        start=r.value(ex, "start", "excitation", float, d.start, nonneg=True, hi=3600.0, unit="s"),
        seed=r.value(ex, "seed", "excitation", int, d.seed),
    )
    if not 1 <= excitation.node <= n_nodes:
        raise r.fail("excitation.node", f"node {excitation.node} does not exist (the beam has nodes 1..{n_nodes})")

    c = r.table(doc, "control", "control")
    r.no_unknown(c, set(Control.__dataclass_fields__), "control")
    d = Control()
    control = Control(
        law=r.value(c, "law", "control", str, d.law, choices=("mimsc", "imsc", "pinv")),
        weighting=r.value(c, "weighting", "control", float, d.weighting, positive=True, lo=1e-6, hi=1e6),
        modes=r.value(c, "modes", "control", int, d.modes, nonneg=True),
        time_sharing_interval=r.value(c, "time_sharing_interval", "control", float, d.time_sharing_interval,
                                      nonneg=True, hi=10.0, unit="s"),
        rate=r.value(c, "rate", "control", float, d.rate, positive=True, lo=1.0, hi=float(MAX_RATE_HZ), unit="Hz"),
        step=r.value(c, "step", "control", float, d.step, nonneg=True, lo=1e-8, hi=1.0, unit="s", zero_ok=True),
        horizon=r.value(c, "horizon", "control", float, d.horizon, positive=True, lo=1e-3, hi=MAX_HORIZON_S, unit="s"),
        damping=r.value(c, "damping", "control", float, d.damping, nonneg=True),
        plant_modes=r.value(c, "plant_modes", "control", int, d.plant_modes, nonneg=True),
        enabled=r.value(c, "enabled", "control", bool, d.enabled),
    )
    if not float(control.rate).is_integer():
        raise r.fail("control.rate", f"must be a whole number of Hz (the handshake carries it so), got {control.rate!r}")
    if control.step and control.step > control.horizon:
        raise r.fail("control.step", f"must not exceed the horizon ({control.horizon:g} s), got {control.step!r}")
    if control.plant_modes and control.modes and control.plant_modes < control.modes:
        raise r.fail("control.plant_modes", f"must be at least control.modes ({control.modes}) or 0 (all)")
    if control.damping >= 1:
        raise r.fail("control.damping", f"modal damping ratio must be below 1, got {control.damping}")

    lim = r.table(doc, "limits", "limits")
    r.no_unknown(lim, set(Limits.__dataclass_fields__), "limits")
    limits = Limits(
        voltage=r.value(lim, "voltage", "limits", float, 0.0, nonneg=True, lo=1e-3, hi=MAX_CLAMP_V, unit="V",
                        zero_ok=True),
        slew_rate=r.value(lim, "slew_rate", "limits", float, 0.0, nonneg=True, lo=1e-3, hi=1e12, unit="V/s",
                          zero_ok=True),
    )

    ln = r.table(doc, "link", "link")
    r.no_unknown(ln, set(Link.__dataclass_fields__), "link")
    d = Link()
    link = Link(
        url=r.value(ln, "url", "link", str, d.url),
        node_id=r.value(ln, "node_id", "link", int, d.node_id),
        loss_periods=r.value(ln, "loss_periods", "link", int, d.loss_periods, positive=True,
                             lo=LOSS_PERIODS[0], hi=LOSS_PERIODS[1], unit="periods"),
        watchdog=r.value(ln, "watchdog", "link", float, d.watchdog, positive=True,
                         lo=WATCHDOG_S[0], hi=WATCHDOG_S[1], unit="s"),
    )
    if link.loss_periods / control.rate > MAX_LOSS_S:
        raise r.fail("link.loss_periods", f"{link.loss_periods} periods at {control.rate:g} Hz is "
                                          f"{link.loss_periods / control.rate:g} s: at most {MAX_LOSS_S:g} s")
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
        process_noise=r.value(t, "process_noise", p, float, d.process_noise, positive=True, lo=1e-12, hi=1e6),
        measurement_noise=r.value(t, "measurement_noise", p, float, d.measurement_noise, nonneg=True,
                                  lo=1e-15, hi=10.0, unit="(m/m or m)", zero_ok=True),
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
        stiffness_error=r.value(t, "stiffness_error", p, float, d.stiffness_error, hi=10.0),
        mass_error=r.value(t, "mass_error", p, float, d.mass_error, hi=10.0),
        modes=r.value(t, "modes", p, int, d.modes, nonneg=True),
        rate=r.value(t, "rate", p, float, d.rate, nonneg=True, lo=1.0, hi=float(MAX_RATE_HZ), unit="Hz", zero_ok=True),
        bandwidth=r.value(t, "bandwidth", p, float, d.bandwidth, nonneg=True, lo=1e-3, hi=1e7, unit="Hz",
                          zero_ok=True),
        slew_rate=r.value(t, "slew_rate", p, float, d.slew_rate, hi=1e12, unit="V/s"),
        heartbeat=r.value(t, "heartbeat", p, float, d.heartbeat, positive=True, lo=0.1, hi=1000.0, unit="Hz"),
        stale=r.value(t, "stale", p, float, d.stale, nonneg=True, lo=1e-4, hi=WATCHDOG_S[1], unit="s", zero_ok=True),
        seed=r.value(t, "seed", p, int, d.seed, lo=0, hi=2**63 - 1),
        output_full_scale=r.value(t, "output_full_scale", p, float, d.output_full_scale, nonneg=True,
                                  lo=1e-3, hi=10 * MAX_CLAMP_V, unit="V", zero_ok=True),
    )
    if cfg.rate and not float(cfg.rate).is_integer():
        raise r.fail(f"{p}.rate", f"must be a whole number of Hz, got {cfg.rate!r}")
    for key in ("stiffness_error", "mass_error"):
        if not getattr(cfg, key) > -1.0:
            raise r.fail(f"{p}.{key}", f"a relative error must be in (-1, 10], got {getattr(cfg, key)!r}")
    if cfg.refine > 200:
        raise r.fail(f"{p}.refine", f"at most 200, got {cfg.refine}")
    return cfg


#: two supports that hold only y must be at least this fraction of the beam's length apart: closer
#: pins leave a near-mechanism (a rotation about the pair resisted only by round-off)
MIN_PIN_SPACING = 1e-3


def rigid_body_motions(x, supports) -> int:
    """How many rigid-body motions (0, 1 or 2) the ``supports`` leave a beam with nodes at ``x`` [m].

    Structural, not numerical: the beam is one connected chain of elements of positive rigidity,
    so its only zero-energy motions are the rigid ones, ``y = a + b x``, ``theta = b``. A fixed
    ``y`` at node n removes ``a + b x_n = 0``, a fixed ``theta`` removes ``b = 0``; the motions left
    are 2 minus the rank of those constraints (computed on x scaled by the length, so it holds
    at any mesh size, which the former eigenvalue test on K, mixing m and rad, did not)."""
    import numpy as np

    span = float(x[-1] - x[0]) or 1.0
    rows = [[1.0, (x[s.node - 1] - x[0]) / span] for s in supports if "y" in s.fix]
    rows += [[0.0, 1.0] for s in supports if "theta" in s.fix]
    if not rows:
        return 2
    return 2 - int(np.linalg.matrix_rank(np.asarray(rows), tol=1e-12))


def _check_restrained(rig: Rig, r: _Reader) -> None:
    """Refuse supports that leave a rigid-body motion, pins too close together, and numbers the
    FE model cannot hold; then the bounds that need the built model (clamps, truth size, modes)."""
    import numpy as np

    from .beam import build

    spec = rig.beam
    truth_el = spec.n_elements * rig.emulator_config.refine
    if truth_el > MAX_TRUTH_ELEMENTS:
        raise r.fail("emulator.refine", f"{spec.n_elements} elements x refine {rig.emulator_config.refine} = "
                                        f"{truth_el} truth elements: at most {MAX_TRUTH_ELEMENTS}")
    try:
        with np.errstate(all="raise"):
            model = build(spec)
            Kf, Mf = model.K_free, model.M_free
            if not (np.all(np.isfinite(Kf)) and np.all(np.isfinite(Mf))):
                raise FloatingPointError("non-finite matrix")
    except (FloatingPointError, OverflowError, ZeroDivisionError) as exc:
        raise r.fail("beam", f"the beam's numbers are out of range for the FE model ({exc}): check the "
                             "lengths, thicknesses, moduli and densities") from None
    if rigid_body_motions(model.x, spec.supports):
        raise r.fail("support", "the supports leave a rigid-body motion (the beam can move or turn "
                                "freely); restrain more DOFs")
    pins = sorted(float(model.x[s.node - 1]) for s in spec.supports if s.fix == ("y",))
    if not any("theta" in s.fix for s in spec.supports) and len(pins) >= 2:
        span = float(model.x[-1])
        if pins[-1] - pins[0] < MIN_PIN_SPACING * span:
            raise r.fail("support", f"the pins are {pins[-1] - pins[0]:.3g} m apart on a {span:g} m beam: at least "
                                    f"{MIN_PIN_SPACING:g} of the length, or the beam turns about them almost freely")
    n_free = int(model.free.size)
    for key, v in (("control.modes", rig.control.modes), ("control.plant_modes", rig.control.plant_modes),
                   ("observer.modes", rig.observer_config.modes),
                   ("observer.control_modes", rig.observer_config.control_modes)):
        if v > n_free:
            raise r.fail(key, f"{v} modes, but the beam has {n_free} free DOFs (so {n_free} modes)")
    if rig.emulator_config.modes > 2 * (truth_el + 1):
        raise r.fail("emulator.modes", f"{rig.emulator_config.modes} modes, more than the truth model's DOFs")
    cap, fs = rig.limits.voltage, rig.emulator_config.output_full_scale
    for j, v in enumerate(model.voltage_limits):
        clamp = min(float(v), cap) if cap > 0 else float(v)
        if not 1e-3 <= clamp <= MAX_CLAMP_V:
            raise r.fail(f"actuator[{j + 1}]", f"its voltage clamp is {clamp:.4g} V: must be in [0.001, {MAX_CLAMP_V:g}] V "
                                              "(check max_field, tensile_strength and thickness, or set [limits] voltage)")
        if fs and not fs > clamp * (1 + 1e-6):
            raise r.fail("emulator.output_full_scale", f"{fs:g} V must exceed the clamp {clamp:g} V of actuator "
                                                       f"{j + 1} (beyond-limit setpoints must be representable to be "
                                                       "rejected)")


# --------------------------------------------------------------------------- loading

def builtin_names() -> list[str]:
    """Names of the rigs shipped with piezohil."""
    d = resources.files("plant_emulator") / "rigs"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def loads(text: str, source: str = "<string>", name: str = "") -> Rig:
    """Load a rig from TOML text."""
    if len(text) > MAX_FILE_BYTES:
        raise RigError(source, "", f"{len(text)} characters: a rig file is at most {MAX_FILE_BYTES} bytes")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(source, "", f"not valid TOML: {exc}") from None
    except RecursionError:  # arrays or inline tables nested thousands deep
        raise RigError(source, "", "not a rig: values nested too deep") from None
    return parse(doc, source, name)


def load(ref: str | Path) -> Rig:
    """Load a rig from a path, or a built-in rig by name."""
    p = Path(ref)
    if p.is_file():
        try:
            if p.stat().st_size > MAX_FILE_BYTES:
                raise RigError(str(p), "", f"{p.stat().st_size} bytes: a rig file is at most {MAX_FILE_BYTES}")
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


# --------------------------------------------------------------------------- writing

def _toml_scalar(v) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # shortest repr: reads back to the same float
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string is a JSON string for what we write
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_scalar(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(rig: Rig) -> str:
    """The rig as a TOML rig file, defaults filled in, that loads back to the same rig: a starting
    file for a new rig (``piezohil rig NAME --toml``). Built-in materials are written by name."""
    d = rig.to_dict()

    def mat(m: dict):
        try:
            lib = materials.lookup(m["name"])
        except KeyError:
            return m
        return lib.name if lib.to_dict() == m else m

    lines = [f"# {rig.name}: written by `piezohil rig --toml` from {rig.source or 'a rig'}; every field with its value",
             "", "[rig]", f"name = {_toml_scalar(rig.name)}", f"description = {_toml_scalar(rig.description)}"]

    def table(name: str, t: dict, many: bool = False) -> None:
        lines.append("")
        lines.append(f"[[{name}]]" if many else f"[{name}]")
        for k, v in t.items():
            lines.append(f"{k} = {_toml_scalar(v)}")

    b = d["beam"]
    table("beam", {"width": b["width"], "mass_matrix": b["mass_matrix"]})
    for s in b["segment"]:
        table("beam.segment", {**s, "material": mat(s["material"])}, many=True)
    for s in d["support"]:
        table("support", s, many=True)
    for a in d["actuator"]:
        table("actuator", {**a, "material": mat(a["material"])}, many=True)
    for s in d["sensor"]:
        table("sensor", {k: v for k, v in s.items() if v is not None}, many=True)
    for key in ("excitation", "control", "limits", "link"):
        table(key, d[key])
    em = asdict(rig.emulator_config)
    em["damping"] = list(em["damping"]) if len(em["damping"]) > 1 else em["damping"][0]
    table("emulator", em)
    table("observer", asdict(rig.observer_config))
    return "\n".join(lines) + "\n"
