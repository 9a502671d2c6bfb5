"""The rig schema is the one place a field is declared: the README's rig-file section is generated
from it (and names no field it lacks), every default passes its own bounds, and a table changed with
``dataclasses.replace`` is refused with the loader's own message."""
from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest

from plant_emulator.model import rig as rigmod
from plant_emulator.model.rig import RigError
from plant_emulator.model.rig_schema import REQUIRED

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
SECTION = README[README.index("## Rig files"):README.index("\n## ", README.index("## Rig files") + 1)]
FIELDS = {f"{table}.{key}": s for table, fields in rigmod.schema() for key, s in fields.items()}


def test_readme_reference_is_the_generated_one():
    """Every field with its default and range is in README.md's rig-file section exactly as the
    schema generates it (tools/rig_reference rewrites it)."""
    assert rigmod.schema_markdown() in SECTION, "README.md's rig-file reference is stale: run tools/rig_reference"
    for name, s in FIELDS.items():
        row = next(line for line in SECTION.splitlines() if line.startswith(f"| `{name}` |"))
        assert s.range_text().replace("|", "\\|") in row and s.doc.replace("|", "\\|") in row, name
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "rig_reference"), "--check"],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_readme_names_no_field_the_schema_lacks():
    """The example rig file loads (so its keys are all known) and every dotted field the section
    names in backticks is a schema field; the check fails on a made-up name."""
    example = re.search(r"```toml\n(.*?)```", SECTION, re.S).group(1)
    rigmod.loads(example, "README.md")
    tables = {t for t, _ in rigmod.schema()} | {"segment"}
    named = set(re.findall(r"`\[?([a-z_.]+)\]?[ .]([a-z_]+)`", SECTION)) | {
        tuple(m.rsplit(".", 1)) for m in re.findall(r"`([a-z_]+(?:\.[a-z_]+)+)`", SECTION)}
    named = {(t, k) for t, k in named if t in tables}
    assert len(named) > 50  # the reference table itself is read
    for t, k in named:
        t = "beam.segment" if t == "segment" else t
        assert f"{t}.{k}" in FIELDS, f"README names {t}.{k}, which the rig schema lacks"
    assert "control.sped" not in FIELDS  # the check above can fail


def test_every_default_passes_its_own_spec():
    for name, s in FIELDS.items():
        if s.default is REQUIRED or s.default is None:
            continue
        default = tuple(s.default) if isinstance(s.default, list) else s.default
        checked = s.check(name, s.default)
        assert checked == default or list(checked) == s.default, name


def test_table_defaults_equal_the_loader_defaults():
    """A rig file that gives only the required fields loads to the dataclasses' own defaults (no
    default restated: the sensor full scale was 1e-3 in the parser and 0 in the dataclass)."""
    r = rigmod.loads('[beam]\nwidth = 0.01\n[[beam.segment]]\nlength = 0.1\nthickness = 0.002\nmaterial = "steel"\n'
                     '[[support]]\nnode = 1\n[[sensor]]\nkind = "displacement"\nnode = 2\n')
    assert r.sensors[0] == rigmod.Sensor(kind="displacement", node=2) and r.sensors[0].full_scale == 1e-3
    assert r.control == rigmod.Control() and r.link == rigmod.Link() and r.limits == rigmod.Limits()
    assert dataclasses.replace(r.excitation, node=0) == rigmod.Excitation()
    assert r.emulator_config == rigmod.EmulatorConfig() and r.observer_config == rigmod.ObserverConfig()
    assert r.emulator is None and r.tables == frozenset()


BASE = (ROOT / "plant_emulator" / "rigs" / "steel-cantilever.toml").read_text()

# (table attribute, field, bad value, the TOML line that gives it in the file)
BAD = [
    ("control", "rate", 2.5, "[control]\nrate = 2.5"),
    ("control", "rate", 0.0, "[control]\nrate = 0.0"),
    ("control", "law", "lqr", '[control]\nlaw = "lqr"'),
    ("control", "damping", 1.0, "[control]\ndamping = 1.0"),
    ("control", "enabled", 1, "[control]\nenabled = 1"),
    ("link", "watchdog", 100.0, "[link]\nwatchdog = 100.0"),
    ("link", "node_id", 16, "[link]\nnode_id = 16"),
    ("limits", "voltage", 1e-6, "[limits]\nvoltage = 1e-6"),
    ("excitation", "amplitude", float("nan"), "[excitation]\namplitude = nan"),
    ("emulator_config", "damping", (0.01, 1.5), "[emulator]\ndamping = [0.01, 1.5]"),
    ("emulator_config", "refine", 201, "[emulator]\nrefine = 201"),
    ("emulator_config", "stiffness_error", -1.0, "[emulator]\nstiffness_error = -1.0"),
    ("observer_config", "gains", "fast", '[observer]\ngains = "fast"'),
    ("observer_config", "late_samples", 4, "[observer]\nlate_samples = 4"),
]


def _with(text: str, table_line: str) -> str:
    """``BASE`` with ``table_line`` ("[t]\\nkey = v") set: replaced in the table if BASE has it."""
    head, line = table_line.split("\n", 1)
    key = line.split(" = ")[0]
    if head not in text:
        return text + "\n" + table_line + "\n"
    start = text.index(head) + len(head)
    end = text.find("\n[", start)
    end = len(text) if end < 0 else end
    body = "\n".join(x for x in text[start:end].split("\n") if not x.startswith(f"{key} ="))
    return text[:start] + "\n" + line + body + text[end:]


@pytest.mark.parametrize("attr,key,value,line", BAD, ids=[f"{a}.{k}={v!r}" for a, k, v, _ in BAD])
def test_replace_is_refused_with_the_loaders_message(attr, key, value, line):
    rig = rigmod.loads(BASE, "steel.toml")
    with pytest.raises(RigError) as loaded:
        rigmod.loads(_with(BASE, line), "steel.toml")
    with pytest.raises(RigError) as replaced:
        dataclasses.replace(getattr(rig, attr), **{key: value})
    assert loaded.value.field.startswith(replaced.value.field), (loaded.value, replaced.value)
    assert replaced.value.problem == loaded.value.problem
    assert str(replaced.value) == f"field '{replaced.value.field}': {replaced.value.problem}"
    assert str(loaded.value) == f"steel.toml: {replaced.value}"


def test_replace_on_a_sensor_checks_its_cross_field_rules():
    s = rigmod.Sensor(kind="strain", element=1, full_scale=1e-4)
    with pytest.raises(RigError, match=r"sensor.noise.*at most 0.0001 \(at most the full scale\)"):
        dataclasses.replace(s, noise=1e-3)
    with pytest.raises(RigError, match=r"sensor.node.*give 'element', not 'node'"):
        dataclasses.replace(s, node=2)
    with pytest.raises(RigError, match=r"sensor.element.*give 'node', not 'element'"):
        dataclasses.replace(s, kind="displacement", node=2)
    with pytest.raises(RigError, match=r"sensor.element.*missing \(required\)"):
        rigmod.Sensor(kind="strain")
    assert dataclasses.replace(s, resolution=1e-6).resolution == 1e-6  # a valid change passes


def test_tables_are_held_once_validated():
    """``[emulator]`` and ``[observer]`` are parsed once and held as their validated dataclasses;
    ``rig.emulator`` says whether the file gave an ``[emulator]`` table."""
    r = rigmod.loads(BASE + "\n[emulator]\ndamping = [0.01, 0.02]\n[observer]\ngains = \"discrete\"\n")
    assert r.observer_config is r.observer_config and r.observer_config.gains == "discrete"
    assert r.emulator is r.emulator_config and r.emulator_config.damping == (0.01, 0.02)
    assert r.tables == {"emulator", "observer"}
    assert rigmod.loads(rigmod.to_toml(r)).to_dict() | {"rig": None} == r.to_dict() | {"rig": None}


def test_beam_tables_match_the_beam_dataclasses():
    """The beam's tables build beam.py's dataclasses from their specs by name: the two lists agree."""
    from plant_emulator.model import beam, materials

    names = lambda cls: [f.name for f in dataclasses.fields(cls)]  # noqa: E731
    assert list(rigmod.SEGMENT_FIELDS) == names(beam.Segment)
    assert list(rigmod.ACTUATOR_FIELDS) == names(beam.Actuator)
    assert list(rigmod.SUPPORT_FIELDS) == names(beam.Support)
    assert set(rigmod.MATERIAL_FIELDS) == set(names(materials.Material))
    assert set(rigmod.BEAM_FIELDS) <= set(names(beam.BeamSpec))


def test_an_empty_emulator_table_is_no_emulator_table():
    """As when ``rig.emulator`` was the raw table: an empty ``[emulator]`` is falsy (the design's
    ``--check-truth`` builds no separate truth model for it)."""
    assert rigmod.loads(BASE + "\n[emulator]\n").emulator is None
    assert rigmod.loads(BASE + "\n[emulator]\nrefine = 2\n").emulator.refine == 2
