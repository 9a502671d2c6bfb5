"""Rig files: TOML descriptions of a beam, its supports, actuators, sensors, load, control
and link, validated on load.

Every problem is reported as a :class:`RigError` naming the file, the field (a dotted path
such as ``actuator[2].thickness``) and what is wrong; the command line turns it into one line
on stderr and exit code 2. Built-in rigs (the paper's) can be named instead of a path.

The schema is declared once, here: each table a frozen dataclass whose fields carry their
:class:`~plant_emulator.model.rig_schema.Spec` (type, default, bounds, unit, doc) and check themselves
on construction, so ``dataclasses.replace`` with a bad value raises the loader's RigError; the
beam's tables (built into beam.py's dataclasses) are spec dicts the loader reads by name. The
loader adds only the file name, array indices and the checks that need the whole rig (node and
element numbers, mode counts, clamps, loss_periods at the loop rate). :func:`schema_markdown`
generates the README's rig-file reference (``tools/rig_reference``).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field, asdict
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from plant_emulator.model import materials
from plant_emulator.model.beam import Actuator, BeamSpec, Segment, Support, DOF_NAMES
from plant_emulator.model.materials import Material
from plant_emulator.model import rig_schema as _schema
from plant_emulator.model.rig_schema import REQUIRED, RigError, Spec, Table, _range, spec


# Bounds on every number that sizes memory or time, or that goes on the wire (the handshake
# carries at most 64 channels and float32 full scales; rates are whole Hz in a u16). The fields'
# specs below use them; a value outside is refused on load with its range in the message.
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


# --------------------------------------------------------------------------- the schema

@dataclass(frozen=True)
class Sensor(Table):
    """A strain gauge on an element (``kind="strain"``, surface strain from the element's mean
    curvature at ``surface`` "top" or "bottom" of the host) or a displacement sensor at a node
    (``kind="displacement"``, reads y [m]). ``noise`` is the RMS noise and ``resolution`` the
    ADC step, both in the reading's unit (m/m or m); ``full_scale`` the ADC range (+/-)."""

    TABLE = "sensor"
    kind: str = spec(str, choices=("strain", "displacement"),
                     doc="a strain gauge on an element's host surface, or y at a node")
    element: int | None = spec(int, None, note="1..elements; strain only", doc="the element of a strain gauge (1..elements)")
    node: int | None = spec(int, None, note="1..nodes; displacement only", doc="the node of a displacement sensor (1..nodes)")
    # The full scale travels as float32 in the handshake and sets the int16 gain 32767 / fs:
    # 1e-12..10 (m/m or m) is every physical strain gauge or displacement sensor, well inside.
    full_scale: float = spec(float, 1e-3, positive=True, lo=1e-12, hi=10.0, unit="(m/m or m)",
                             doc="ADC range +/- (float32 on the wire; 1e-3: 1000 microstrain or 1 mm)")
    surface: str = spec(str, "bottom", choices=("top", "bottom"), doc="host surface of a strain gauge")
    noise: float = spec(float, 0.0, nonneg=True, note="at most the full scale",
                        doc="RMS noise in the reading's unit")
    resolution: float = spec(float, 0.0, nonneg=True, note="at most the full scale",
                             doc="ADC step in the reading's unit")

    def _check(self) -> None:
        if self.kind == "strain":
            if self.element is None:
                raise self._fail("element", "missing (required)")
            if self.node is not None:
                raise self._fail("node", "a strain sensor sits on an element: give 'element', not 'node'")
        else:
            if self.node is None:
                raise self._fail("node", "missing (required)")
            if self.element is not None:
                raise self._fail("element", "a displacement sensor sits at a node: give 'node', not 'element'")
        for key in ("noise", "resolution"):
            v = getattr(self, key)
            if v > self.full_scale:
                raise self._fail(key, f"must be {_range(None, self.full_scale, '(at most the full scale)')}, got {v!r}")


@dataclass(frozen=True)
class Excitation(Table):
    """External load at ``node``: ``kind`` "none", "impulse" (``amplitude`` N for ``duration``
    s), "sine" (``amplitude`` N at ``frequency`` Hz), "chirp" (``frequency`` to
    ``frequency_end`` Hz over ``duration`` s) or "random" (band-limited to ``frequency`` Hz,
    RMS ``amplitude`` N); starting at ``start`` s."""

    TABLE = "excitation"
    kind: str = spec(str, "impulse", choices=("none", "impulse", "sine", "chirp", "random"), doc="the load's shape")
    # 0 (unset) is the tip: the loader fills in the last node and checks the number against the beam
    node: int = spec(int, 0, note="1..nodes; unset = the tip", doc="where the load acts")
    amplitude: float = spec(float, 0.1, lo=-1e4, hi=1e4, unit="N", doc="peak (impulse, sine, chirp) or RMS (random) force (at most 10 N sent as a command)")
    duration: float = spec(float, 1e-3, positive=True, lo=1e-6, hi=3600.0, unit="s", doc="impulse length, chirp sweep time")
    frequency: float = spec(float, 100.0, positive=True, lo=1e-3, hi=1e6, unit="Hz",
                            doc="sine frequency, chirp start, random band limit")
    frequency_end: float = spec(float, 1000.0, positive=True, lo=1e-3, hi=1e6, unit="Hz", doc="chirp end")
    start: float = spec(float, 0.0, nonneg=True, hi=3600.0, unit="s", doc="when the load starts")
    seed: int = spec(int, 0, doc="of the random load")


@dataclass(frozen=True)
class Control(Table):
    """Controller settings. ``law``: "mimsc", "imsc" or "pinv". ``weighting`` is R.
    ``modes``: how many modes the controller models (0 = all). ``time_sharing_interval`` [s]
    (0 = one control step). ``rate`` [Hz] of the runtime loop; ``step`` [s] of the offline
    simulation (0 = eq. 29). ``horizon`` [s] of the offline simulation and indices.
    ``damping``: modal damping ratio of the plant in offline studies. ``plant_modes``: FE modes
    kept in the offline plant (0 = all; the exact discretisation needs no small step for the stiff
    ones, so truncating only saves time)."""

    TABLE = "control"
    law: str = spec(str, "mimsc", choices=("mimsc", "imsc", "pinv"), doc="the control law")
    weighting: float = spec(float, 50.0, positive=True, lo=1e-6, hi=1e6, doc="R, the control weighting")
    modes: int = spec(int, 0, nonneg=True, note="at most the beam's free DOFs",
                      doc="modes the offline design models (0 = all)")
    time_sharing_interval: float = spec(float, 0.0, nonneg=True, hi=10.0, unit="s",
                                        doc="offline time-sharing interval (0 = one control step)")
    rate: float = spec(float, 5000.0, positive=True, lo=1.0, hi=float(MAX_RATE_HZ), unit="Hz",
                       note="a whole number", doc="the runtime loop rate (a u16 in the handshake)")
    step: float = spec(float, 0.0, nonneg=True, lo=1e-8, hi=1.0, unit="s", zero_ok=True,
                       note="at most the horizon", doc="offline simulation step (0 = eq. 29)")
    horizon: float = spec(float, 0.2, positive=True, lo=1e-3, hi=MAX_HORIZON_S, unit="s",
                          doc="offline simulation and indices")
    damping: float = spec(float, 0.0, nonneg=True, note="below 1", doc="modal damping ratio of the offline plant")
    plant_modes: int = spec(int, 0, nonneg=True, note="0 or at least modes",
                            doc="FE modes kept in the offline plant (0 = all)")
    enabled: bool = spec(bool, True, doc="false: no control law (an open-loop run)")

    def _check(self) -> None:
        if not float(self.rate).is_integer():
            raise self._fail("rate", f"must be a whole number of Hz (the handshake carries it so), got {self.rate!r}")
        if self.step and self.step > self.horizon:
            raise self._fail("step", f"must not exceed the horizon ({self.horizon:g} s), got {self.step!r}")
        if self.plant_modes and self.modes and self.plant_modes < self.modes:
            raise self._fail("plant_modes", f"must be at least control.modes ({self.modes}) or 0 (all)")
        if self.damping >= 1:
            raise self._fail("damping", f"modal damping ratio must be below 1, got {self.damping}")


@dataclass(frozen=True)
class Limits(Table):
    """Extra limits: ``voltage`` [V] caps every actuator below its material clamp (0 = none);
    ``slew_rate`` [V/s] of the amplifier (0 = unlimited)."""

    TABLE = "limits"
    voltage: float = spec(float, 0.0, nonneg=True, lo=1e-3, hi=MAX_CLAMP_V, unit="V", zero_ok=True,
                          doc="caps every actuator below its material clamp (0 = none)")
    slew_rate: float = spec(float, 0.0, nonneg=True, lo=1e-3, hi=1e12, unit="V/s", zero_ok=True,
                            doc="of the amplifier (0 = unlimited)")


@dataclass(frozen=True)
class Link(Table):
    """How controller and amplifier talk: a link URL (see firmware_protocol) and node id.
    ``loss_periods``: loop periods without a sample before the controller declares the link lost
    and stops (1000 = 0.2 s at 5 kHz). ``watchdog`` [s]: the amplifier drives 0 V and faults when
    no valid setpoint arrives within it (0.2 s). Both defaults are generous, for a shared,
    non-real-time host that stalls for tens of milliseconds; tighten them on a real-time one."""

    TABLE = "link"
    url: str = spec(str, "auto", doc="a link URL (pty, can://..., serial://..., auto)")
    node_id: int = spec(int, 1, note="0..15", doc="the amplifier's node id")
    loss_periods: int = spec(int, 1000, positive=True, lo=LOSS_PERIODS[0], hi=LOSS_PERIODS[1], unit="periods",
                             note=f"at most {MAX_LOSS_S:g} s at the loop rate",
                             doc="periods without a sample before the controller stops")
    watchdog: float = spec(float, 0.2, positive=True, lo=WATCHDOG_S[0], hi=WATCHDOG_S[1], unit="s",
                           doc="without a valid setpoint the amplifier drives 0 V and faults")

    def _check(self) -> None:
        if not 0 <= self.node_id <= 15:
            raise self._fail("node_id", f"must be in 0..15, got {self.node_id}")


@dataclass(frozen=True)
class EmulatorConfig(Table):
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

    TABLE = "emulator"
    refine: int = spec(int, 1, positive=True, note=f"at most 200; elements x refine at most {MAX_TRUTH_ELEMENTS}",
                       doc="split every element into this many")
    mass_matrix: str = spec(str, "", choices=("", "lumped", "consistent"), doc='"" = the beam\'s')
    damping: tuple[float, ...] = spec("ratios", (0.0,), doc="modal damping ratio, or a list for modes 1..")
    stiffness_error: float = spec(float, 0.0, hi=10.0, note="above -1", doc="relative error on K")
    mass_error: float = spec(float, 0.0, hi=10.0, note="above -1", doc="relative error on M")
    modes: int = spec(int, 0, nonneg=True, note="at most the truth model's DOFs", doc="truth modes kept (0 = all)")
    rate: float = spec(float, 0.0, nonneg=True, lo=1.0, hi=float(MAX_RATE_HZ), unit="Hz", zero_ok=True,
                       note="a whole number", doc="of the emulator (0 = the control rate)")
    bandwidth: float = spec(float, 0.0, nonneg=True, lo=1e-3, hi=1e7, unit="Hz", zero_ok=True,
                            doc="amplifier -3 dB (0 = unlimited)")
    slew_rate: float = spec(float, -1.0, hi=1e12, unit="V/s", doc="negative = the [limits] one")
    heartbeat: float = spec(float, 50.0, positive=True, lo=0.1, hi=1000.0, unit="Hz", doc="of Status messages")
    stale: float = spec(float, 0.0, nonneg=True, lo=1e-4, hi=WATCHDOG_S[1], unit="s", zero_ok=True,
                        doc="setpoints older on arrival are rejected (0 = the watchdog)")
    seed: int = spec(int, 0, lo=0, hi=2**63 - 1, doc="of the sensor noise")
    output_full_scale: float = spec(float, 0.0, nonneg=True, lo=1e-3, hi=10 * MAX_CLAMP_V, unit="V", zero_ok=True,
                                    note="above every clamp", doc="of setpoint scaling (0 = 1.25 x the clamp)")

    def _check(self) -> None:
        if self.rate and not float(self.rate).is_integer():
            raise self._fail("rate", f"must be a whole number of Hz, got {self.rate!r}")
        for key in ("stiffness_error", "mass_error"):
            if not getattr(self, key) > -1.0:
                raise self._fail(key, f"a relative error must be in (-1, 10], got {getattr(self, key)!r}")
        if self.refine > 200:
            raise self._fail("refine", f"at most 200, got {self.refine}")


@dataclass(frozen=True)
class ObserverConfig(Table):
    """The ``[observer]`` table of the runtime controller's modal Kalman filter. ``modes``: modes
    the observer models (0 = every design mode when there are at most 20, else those below half
    the loop rate; at least the controlled ones). ``control_modes``: modes the runtime law controls (0 = chosen by the
    gains: see below; at least one per actuator). ``process_noise``: RMS modal force disturbance intensity
    [N/sqrt(kg) per sqrt(Hz)] on each mode. ``measurement_noise``: RMS sensor noise in the
    readings' units (0 = from each sensor's ``noise`` and ``resolution``). ``gains``:
    "robust-model" (default, issue 16: every mode below 0.9 x the Nyquist frequency is a candidate;
    per mode the gains, no larger than the sampled LQR's, that decay it fastest in the worst of its
    model band (the FE model's mesh error against a converged mesh, +-10 %) and 0..2 late
    setpoints; the law controls the leading modes such gains damp whose whole loop also holds on
    the converged-mesh and own-mesh check plants at 0.2 % damping, at reduced authority on the
    top mode if need be), "discrete" (LQR of the sampled modal model on the modes with at least
    eight samples a period, the default before issue 16), "robust" (the delay-robust gains for
    0..``late_samples`` late setpoints, no model band) or "continuous" (the paper's eqs. 22-23 as
    they are). ``late_samples``: setpoint delay beyond the predicted sample a "robust" design must
    tolerate (0-3, default 3; "robust-model" uses at most 2). Simulated on the mismatched plant of
    issue 16 (refine 10, consistent mass, damping 0.003, stiffness -10 %, mass +5 %), the
    "discrete" design of the built-in cantilever at 5 kHz decays on time but grows with one late
    setpoint (cycle radius 1.09), "robust" with late_samples = 3 diverges; "robust-model" decays
    on it with 0, 1 and 2 late setpoints at 5, 10 and 20 kHz (docs/RUNTIME_MODES.md)."""

    TABLE = "observer"
    modes: int = spec(int, 0, nonneg=True, note="at most the beam's free DOFs",
                      doc="modes it models (0 = all design modes up to 20, else those below rate/2)")
    control_modes: int = spec(int, 0, nonneg=True, note="at most the beam's free DOFs",
                              doc="modes the law controls (0 = chosen by the gains, at least one per actuator)")
    process_noise: float = spec(float, 1e-4, positive=True, lo=1e-12, hi=1e6,
                                doc="modal force intensity, N/sqrt(kg) per sqrt(Hz)")
    measurement_noise: float = spec(float, 0.0, nonneg=True, lo=1e-15, hi=10.0, unit="(m/m or m)", zero_ok=True,
                                    doc="RMS (0 = from each sensor's noise and resolution)")
    gains: str = spec(str, "robust-model", choices=("discrete", "robust", "robust-model", "continuous"),
                      doc="delay- and model-robust (default), the sampled LQR, delay-robust only, or the paper's eqs. 22-23")
    late_samples: int = spec(int, 3, choices=(0, 1, 2, 3),
                             doc="setpoint delay beyond the predicted sample a robust design tolerates")


@dataclass
class Rig:
    """A loaded, validated rig. ``emulator_config`` and ``observer_config`` are the ``[emulator]``
    and ``[observer]`` tables, validated once, defaults filled in; ``tables`` names those of them
    the file gave (non-empty)."""

    name: str
    description: str
    source: str
    beam: BeamSpec
    sensors: tuple[Sensor, ...] = ()
    excitation: Excitation = field(default_factory=Excitation)
    control: Control = field(default_factory=Control)
    limits: Limits = field(default_factory=Limits)
    link: Link = field(default_factory=Link)
    emulator_config: EmulatorConfig = field(default_factory=EmulatorConfig)
    observer_config: ObserverConfig = field(default_factory=ObserverConfig)
    tables: frozenset[str] = frozenset()

    @property
    def emulator(self) -> EmulatorConfig | None:
        """The ``[emulator]`` table if the file gave one (the truth model differs from the design)."""
        return self.emulator_config if "emulator" in self.tables else None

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
        em = asdict(self.emulator_config)
        em["damping"] = list(em["damping"]) if len(em["damping"]) > 1 else em["damping"][0]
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
            "emulator": em,
            "observer": asdict(self.observer_config),
        }


# The tables that build beam.py's BeamSpec (its dataclasses carry no validation of their own): their
# fields' specs, read by the loader below, and documented with the rest.
RIG_FIELDS = {
    "name": Spec(str, "", doc="the rig's name (unset: the file's stem)"),
    "description": Spec(str, "", doc="one line"),
}
BEAM_FIELDS = {
    "width": Spec(float, positive=True, lo=1e-6, hi=10.0, unit="m", doc="common to all segments"),
    "mass_matrix": Spec(str, "consistent", choices=("lumped", "consistent"), doc='"lumped" is the paper\'s'),
}
SEGMENT_FIELDS = {
    "length": Spec(float, positive=True, lo=1e-6, hi=100.0, unit="m", doc="one [[beam.segment]] per step, from node 1 outwards"),
    "thickness": Spec(float, positive=True, lo=1e-7, hi=1.0, unit="m", doc="of the host"),
    "material": Spec(str, note="a built-in name or an inline table", doc="the host's: the material.* fields inline, or a built-in name"),
    "elements": Spec(int, 1, positive=True, hi=MAX_ELEMENTS, note=f"their sum at most {MAX_ELEMENTS}",
                     doc="FE elements of the segment"),
}
SUPPORT_FIELDS = {
    "node": Spec(int, note="1..nodes", doc="the supported node"),
    "fix": Spec(list, ["y", "theta"], note='a non-empty list of "y" and "theta"',
                doc="the restrained DOFs; two tables on one node add up"),
}
ACTUATOR_FIELDS = {
    "element": Spec(int, note="1..elements, one actuator each", doc="the element the piezo layer covers"),
    "material": Spec(str, note="piezo-electric, with max_field or tensile_strength", doc="a built-in name or an inline table"),
    "thickness": Spec(float, positive=True, lo=1e-7, hi=0.1, unit="m", doc="of the piezo layer"),
}
MATERIAL_FIELDS = {  # an inline material table
    "name": Spec(str, "custom", doc="for messages and the export"),
    "youngs_modulus": Spec(float, positive=True, lo=1e3, hi=1e13, unit="Pa", doc="E"),
    "density": Spec(float, positive=True, lo=1.0, hi=1e5, unit="kg/m^3", doc="rho"),
    "d31": Spec(float, 0.0, lo=-1e-6, hi=1e-6, unit="m/V", doc="piezo-electric constant (0 = not piezo)"),
    "max_field": Spec(float, None, positive=True, lo=1.0, hi=1e10, unit="V/m", doc="the field limit of a piezo"),
    "tensile_strength": Spec(float, None, positive=True, lo=1.0, hi=1e11, unit="Pa", doc="the strength limit"),
    "tensile_strength_max": Spec(float, None, positive=True, lo=1.0, hi=1e11, unit="Pa", doc="the upper strength quoted"),
}


def schema() -> list[tuple[str, dict[str, Spec]]]:
    """Every table of a rig file with its fields' specs, in file order."""
    return [("rig", RIG_FIELDS), ("beam", BEAM_FIELDS), ("beam.segment", SEGMENT_FIELDS),
            ("support", SUPPORT_FIELDS), ("actuator", ACTUATOR_FIELDS), ("material", MATERIAL_FIELDS),
            *((t.TABLE, t.schema()) for t in (Sensor, Excitation, Control, Limits, Link, ObserverConfig,
                                              EmulatorConfig))]


def schema_markdown() -> str:
    """The README's rig-file reference, generated from :func:`schema`."""
    return _schema.markdown(schema())


# --------------------------------------------------------------------------- the loader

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

    def read(self, t: dict, key: str, path: str, fields: dict[str, Spec], default: Any = ...) -> Any:
        """Field ``key`` of table ``t`` at ``path``, checked against ``fields[key]`` (its default
        unless ``default`` is given)."""
        s = fields[key]
        p = f"{path}.{key}" if path else key
        if key not in t:
            d = s.default if default is ... else default
            if d is REQUIRED:
                raise self.fail(p, "missing (required)")
            return d
        try:
            return s.check(p, t[key])
        except RigError as exc:
            raise self.fail(exc.field, exc.problem) from None

    def no_unknown(self, t: dict, known, path: str) -> None:
        extra = sorted(set(t) - set(known))
        if extra:
            raise self.fail(f"{path}.{extra[0]}" if path else extra[0],
                            f"unknown key (known: {', '.join(sorted(known))})")

    def entry(self, cls: type[Table], t: dict, path: str, **given: Any):
        return cls.from_table(t, path, self.source, **given)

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
            self.no_unknown(v, MATERIAL_FIELDS, p)
            m = Material(**{k: self.read(v, k, p, MATERIAL_FIELDS) for k in MATERIAL_FIELDS})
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
    r.no_unknown(meta, RIG_FIELDS, "rig")
    rig_name = r.read(meta, "name", "rig", RIG_FIELDS, name or Path(source).stem or "rig")
    description = r.read(meta, "description", "rig", RIG_FIELDS)

    beam = r.table(doc, "beam", "beam", required=True)
    r.no_unknown(beam, {*BEAM_FIELDS, "segment"}, "beam")
    width = r.read(beam, "width", "beam", BEAM_FIELDS)
    mass_matrix = r.read(beam, "mass_matrix", "beam", BEAM_FIELDS)
    seg_tables = r.tables(beam, "segment", "beam.segment")
    if not seg_tables:
        raise r.fail("beam.segment", "missing: a beam needs at least one [[beam.segment]]")
    segments = []
    for i, s in enumerate(seg_tables, 1):
        p = f"beam.segment[{i}]"
        r.no_unknown(s, SEGMENT_FIELDS, p)
        segments.append(Segment(**{k: r.material(s, k, p, piezo=False) if k == "material"
                                   else r.read(s, k, p, SEGMENT_FIELDS) for k in SEGMENT_FIELDS}))
    n_el = sum(s.elements for s in segments)
    if n_el > MAX_ELEMENTS:
        raise r.fail("beam.segment", f"{n_el} elements in all: at most {MAX_ELEMENTS}")
    n_nodes = n_el + 1

    supports = []
    for i, s in enumerate(r.tables(doc, "support", "support"), 1):
        p = f"support[{i}]"
        r.no_unknown(s, SUPPORT_FIELDS, p)
        node = r.read(s, "node", p, SUPPORT_FIELDS)
        if not 1 <= node <= n_nodes:
            raise r.fail(f"{p}.node", f"node {node} does not exist (the beam has nodes 1..{n_nodes})")
        fix = r.read(s, "fix", p, SUPPORT_FIELDS)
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
        r.no_unknown(a, ACTUATOR_FIELDS, p)
        el = r.read(a, "element", p, ACTUATOR_FIELDS)
        if not 1 <= el <= n_el:
            raise r.fail(f"{p}.element", f"element {el} does not exist (the beam has elements 1..{n_el})")
        if any(x.element == el for x in actuators):
            raise r.fail(f"{p}.element", f"element {el} already has an actuator")
        actuators.append(Actuator(element=el, material=r.material(a, "material", p, piezo=True),
                                  thickness=r.read(a, "thickness", p, ACTUATOR_FIELDS)))
        if len(actuators) > MAX_CHANNELS:
            raise r.fail("actuator", f"at most {MAX_CHANNELS} actuators (the handshake's channel limit)")

    sensors = []
    sensor_tables = r.tables(doc, "sensor", "sensor")
    if len(sensor_tables) > MAX_CHANNELS:
        raise r.fail("sensor", f"{len(sensor_tables)} sensors: at most {MAX_CHANNELS} (the handshake's channel limit)")
    for i, s in enumerate(sensor_tables, 1):
        p = f"sensor[{i}]"
        sensor = r.entry(Sensor, s, p)
        if sensor.element is not None and not 1 <= sensor.element <= n_el:
            raise r.fail(f"{p}.element", f"element {sensor.element} does not exist (the beam has elements 1..{n_el})")
        if sensor.node is not None and not 1 <= sensor.node <= n_nodes:
            raise r.fail(f"{p}.node", f"node {sensor.node} does not exist (the beam has nodes 1..{n_nodes})")
        sensors.append(sensor)

    excitation = r.entry(Excitation, r.table(doc, "excitation", "excitation"), "excitation", node=n_nodes)
    if not 1 <= excitation.node <= n_nodes:
        raise r.fail("excitation.node", f"node {excitation.node} does not exist (the beam has nodes 1..{n_nodes})")
    control = r.entry(Control, r.table(doc, "control", "control"), "control")
    limits = r.entry(Limits, r.table(doc, "limits", "limits"), "limits")
    link = r.entry(Link, r.table(doc, "link", "link"), "link")
    if link.loss_periods / control.rate > MAX_LOSS_S:
        raise r.fail("link.loss_periods", f"{link.loss_periods} periods at {control.rate:g} Hz is "
                                          f"{link.loss_periods / control.rate:g} s: at most {MAX_LOSS_S:g} s")
    emulator = r.entry(EmulatorConfig, r.table(doc, "emulator", "emulator"), "emulator")
    observer = r.entry(ObserverConfig, r.table(doc, "observer", "observer"), "observer")

    spec = BeamSpec(width, tuple(segments), tuple(supports), tuple(actuators), mass_matrix)
    rig = Rig(rig_name, description, source, spec, tuple(sensors), excitation, control, limits, link,
              emulator_config=emulator, observer_config=observer,
              tables=frozenset(k for k in ("emulator", "observer") if doc.get(k)))  # an empty table gives nothing
    _check_restrained(rig, r)
    return rig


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

    from plant_emulator.model.beam import build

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
    for j, v in enumerate(model.material_clamp):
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


def builtin_text(name: str) -> str:
    """The TOML text of the built-in rig ``name`` (to extend it, as a bench's plant file does)."""
    if name not in builtin_names():
        raise RigError(name, "", f"no built-in rig of that name (built in: {', '.join(builtin_names())})")
    return (resources.files("plant_emulator") / "rigs" / f"{name}.toml").read_text("utf-8")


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
        return loads(builtin_text(name), f"builtin:{name}", name)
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
