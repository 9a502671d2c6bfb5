"""Rig files: built-ins load, bad files fail with a clear, traceback-free message (issue 2)."""
from __future__ import annotations

import json

import pytest

from plant_emulator.model import rig as rigmod

GOOD = """
[beam]
width = 0.0125
mass_matrix = "lumped"
[[beam.segment]]
length = 0.15
thickness = 0.0021
material = "steel"
elements = 3
[[support]]
node = 1
[[actuator]]
element = 1
material = "PZT"
thickness = 0.0042
"""


def test_builtins_load_and_include_the_papers_rigs():
    names = rigmod.builtin_names()
    for n in ("steel-cantilever", "steel-cantilever-two", "aluminium-cantilever",
              "aluminium-cantilever-kynar", "overhung-steel"):
        assert n in names
    over = rigmod.load("overhung-steel")
    assert {(s.node, s.fix) for s in over.beam.supports} == {(1, ("y", "theta")), (3, ("y",))}
    assert rigmod.load("steel-cantilever-two").beam.actuators[1].element == 3


def test_defaults_filled(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text(GOOD)
    r = rigmod.load(p)
    d = r.to_dict()
    assert d["control"]["law"] == "mimsc" and d["excitation"]["node"] == 4
    assert d["support"][0]["fix"] == ["y", "theta"]


BAD = [
    # (replace old, new, field named in the message, words of the problem)
    ("thickness = 0.0042", 'thickness = "thick"', "actuator[1].thickness", "must be a number"),
    ("thickness = 0.0042", "thickness = -0.001", "actuator[1].thickness", "must be positive"),
    ("thickness = 0.0021", "thickness = -0.0021", "beam.segment[1].thickness", "must be positive"),
    ("element = 1\nmaterial", "element = 5\nmaterial", "actuator[1].element", "does not exist"),
    ("node = 1", "node = 9", "support[1].node", "does not exist"),
    ('material = "PZT"', 'material = "unobtainium"', "actuator[1].material", "unknown material"),
    ('material = "PZT"', 'material = "steel"', "actuator[1].material", "not piezo-electric"),
    ("[[support]]\nnode = 1", "", "support", "free beam"),
    ("width = 0.0125", "width = 0.0125\nwidht = 1", "beam.widht", "unknown key"),
    ("elements = 3", "elements = 2.5", "beam.segment[1].elements", "must be an integer"),
    ("[[support]]\nnode = 1", "[[support]]\nnode = 1\nfix = [\"y\"]", "support", "rigid-body"),
    ("[[support]]\nnode = 1", "[[support]]\nnode = 1\nfix = [\"z\"]", "support[1].fix", "must be a non-empty list"),
    ("width = 0.0125", "width = 0.0125 =", "", "not valid TOML"),
]


@pytest.mark.parametrize("old,new,field,problem", BAD)
def test_bad_rig_names_file_field_problem(tmp_path, cli, old, new, field, problem):
    assert old in GOOD
    p = tmp_path / "bad.toml"
    p.write_text(GOOD.replace(old, new, 1))
    for cmd in (["modes", str(p)], ["rig", str(p), "--json"]):
        proc = cli(*cmd)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        assert str(p) in proc.stderr
        if field:
            assert f"'{field}'" in proc.stderr
        assert problem in proc.stderr
        assert proc.stdout == ""


def test_missing_rig(cli):
    proc = cli("modes", "does-not-exist")
    assert proc.returncode == 2 and "no such rig file" in proc.stderr and "steel-cantilever" in proc.stderr


def test_modes_json(cli):
    proc = cli("modes", "steel-cantilever", "--json", check=True)
    d = json.loads(proc.stdout)
    f = d["frequencies_hz"]
    assert d["dofs"] == 6 and len(f) == 6 and f == sorted(f)
    proc = cli("modes", "overhung-steel", "--modes", "2", "--json", check=True)
    d = json.loads(proc.stdout)
    assert d["dofs"] == 5 and len(d["frequencies_hz"]) == 2


def test_rig_json_roundtrip_is_loadable(cli):
    d = json.loads(cli("rig", "steel-cantilever-two", "--json", check=True).stdout)
    assert [a["element"] for a in d["actuator"]] == [1, 3]
    assert d["actuator"][0]["material"]["max_field"] == 1e6


def test_builtin_text_is_what_load_reads():
    """A bench's plant file extends a built-in rig's text; that text loads to the same rig."""
    from plant_emulator.model import rig as rigmod

    for name in rigmod.builtin_names():
        assert rigmod.loads(rigmod.builtin_text(name), f"builtin:{name}", name) == rigmod.load(name)
    with pytest.raises(rigmod.RigError, match="no built-in rig of that name"):
        rigmod.builtin_text("no-such-rig")
