"""Fuzzing the rig loader: random and mutated TOML gives a Rig or a RigError, never anything else;
through the command line: exit code 2, one line on stderr, no traceback, no hang.

Mutations start from the built-in rigs (parsed, mutated as data, written back as TOML, then maybe
damaged as text): a leaf set to a value of another type or out of range (NaN, inf, negative, huge,
strings, lists, tables), a key or table deleted, an unknown key added, a line deleted or duplicated
(duplicate keys), the text truncated, garbage characters inserted. Input counts are in each
test's docstring.
"""
from __future__ import annotations

import math
import random
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant_emulator.model import rig as rigmod

ROOT = Path(__file__).resolve().parents[1]
RIGS = sorted(rigmod.builtin_names())
SOURCES = {n: (ROOT / "plant_emulator" / "rigs" / f"{n}.toml").read_text() for n in RIGS}
DOCS = {n: rigmod.tomllib.loads(t) for n, t in SOURCES.items()}


# ---------------------------------------------------------------------- a small TOML writer
def _scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_scalar(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else _scalar(k)


def dumps(doc: dict, prefix: str = "") -> str:
    """TOML for nested dicts and lists of dicts (arrays of tables)."""
    lines, sub = [], []
    for k, v in doc.items():
        if isinstance(v, dict):
            sub.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            sub.append((k, v, True))
        else:
            lines.append(f"{_key(k)} = {_scalar(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v, many in sub:
        name = f"{prefix}{_key(k)}"
        for t in (v if many else [v]):
            out += f"\n[[{name}]]\n" if many else f"\n[{name}]\n"
            out += dumps(t, name + ".")
    return out


def test_writer_round_trips_the_builtin_rigs():
    for n, doc in DOCS.items():
        assert rigmod.tomllib.loads(dumps(doc)) == doc, n


# ---------------------------------------------------------------------- mutations
def _paths(doc, here=()):
    """Every (container, key) in the document: leaves and tables alike."""
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for k, v in items:
        yield doc, k
        if isinstance(v, (dict, list)):
            yield from _paths(v, here + (k,))


ODD_VALUES = [0, -1, 1, 10**12, -(10**12), 2**63 - 1, 0.0, -0.0, -1e-3, 1e300, -1e300, 1e-300, math.nan, math.inf,
              -math.inf, "", "x", "steel", "PZT", "lumped", "consistent", "y", "mimsc", "none", True, False, [],
              [1, 2], ["y", "theta", "z"], [math.nan], {}, {"a": 1}, [{"x": 1}]]


def mutate_doc(doc: dict, rng: random.Random, n: int) -> dict:
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(n):
        spots = list(_paths(doc))
        if not spots:
            break
        c, k = rng.choice(spots)
        op = rng.randrange(4)
        if op == 0:  # replace with an odd value
            c[k] = copy.deepcopy(rng.choice(ODD_VALUES))
        elif op == 1:  # scale a number
            if isinstance(c[k], (int, float)) and not isinstance(c[k], bool):
                c[k] = c[k] * rng.choice([-1, 0, 1e-9, 1e9, 1.5]) + rng.choice([0, 1, -1])
            else:
                c[k] = copy.deepcopy(rng.choice(ODD_VALUES))
        elif op == 2:  # delete
            if isinstance(c, dict):
                del c[k]
            elif len(c) > 0:
                c.pop(k)
        else:  # an unknown key
            target = c[k] if isinstance(c[k], dict) else (c if isinstance(c, dict) else None)
            if target is not None:
                target[rng.choice(["colour", "lenght", "node", "x y"])] = rng.choice(ODD_VALUES[:12])
    return doc


def mutate_text(text: str, rng: random.Random) -> str:
    lines = text.splitlines()
    op = rng.randrange(5)
    if op == 0 and lines:
        del lines[rng.randrange(len(lines))]
    elif op == 1 and lines:  # duplicate a line: duplicate keys or tables
        i = rng.randrange(len(lines))
        lines.insert(i, lines[i])
    elif op == 2:
        return text[: rng.randrange(len(text) + 1)]
    elif op == 3:
        i = rng.randrange(len(text) + 1)
        junk = "".join(rng.choice('[]{}="\'\\#.,=\x00\x7f\ufffd\n 0123') for _ in range(rng.randint(1, 8)))
        return text[:i] + junk + text[i:]
    return "\n".join(lines)


def mutant(seed: int) -> str:
    rng = random.Random(seed)
    name = rng.choice(RIGS)
    doc = mutate_doc(DOCS[name], rng, rng.randint(1, 3))
    text = dumps(doc)
    if rng.random() < 0.4:
        text = mutate_text(text, rng)
    return text


def load_or_rig_error(text: str) -> str:
    try:
        rigmod.loads(text, source="fuzz.toml")
        return "ok"
    except rigmod.RigError as exc:
        assert str(exc).startswith("fuzz.toml")
        return "error"


# ---------------------------------------------------------------------- in-process
@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_mutated_builtin_rigs_load_or_raise_rig_error(seed):
    """600 hypothesis examples: mutants of the built-in rigs (1-3 data mutations, 40 % also damaged
    as text)."""
    load_or_rig_error(mutant(seed))


@settings(max_examples=300, deadline=None)
@given(text=st.text(max_size=400))
def test_random_text_raises_rig_error(text):
    """300 hypothesis examples of random text (up to 400 characters)."""
    assert load_or_rig_error(text) == "error"


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=600))
def test_random_bytes_in_a_file_raise_rig_error(tmp_path_factory, data):
    """200 hypothesis examples of random bytes (up to 600) in a .toml file, through ``load``."""
    p = tmp_path_factory.mktemp("fuzz") / "bad.toml"
    p.write_bytes(data)
    with pytest.raises(rigmod.RigError):
        rigmod.load(p)


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_values_of_every_type_in_every_field(data):
    """200 hypothesis examples: one field of a built-in rig set to a hypothesis-drawn value of any
    TOML type (floats with NaN and inf, integers beyond 64 bits excluded: TOML cannot hold them)."""
    name = data.draw(st.sampled_from(RIGS))
    import copy

    doc = copy.deepcopy(DOCS[name])
    spots = list(_paths(doc))
    c, k = data.draw(st.sampled_from(spots))
    leaf = st.one_of(st.integers(-(2**63), 2**63 - 1), st.floats(), st.text(max_size=10), st.booleans())
    c[k] = data.draw(st.one_of(leaf, st.lists(leaf, max_size=4), st.dictionaries(st.text(max_size=5), leaf, max_size=3)))
    load_or_rig_error(dumps(doc))


def test_former_rig_loader_bug_huge_thickness():
    """Found by this fuzzing and fixed in rig.py: a thickness of about 1e100 or more overflowed in
    the restraint check's FE build (OverflowError / LinAlgError, a traceback from ``piezohil rig``)."""
    text = SOURCES["steel-cantilever"].replace("thickness = 0.0021", "thickness = 1e300", 1)
    with pytest.raises(rigmod.RigError):
        rigmod.loads(text, source="fuzz.toml")


# ---------------------------------------------------------------------- through the CLI
def test_cli_rejects_bad_rigs_with_one_line_and_exit_2(tmp_path):
    """A sample of 12 mutants that fail in-process (deterministic seeds), each through ``piezohil
    rig FILE`` in its own process with a 60 s timeout: exit 2, exactly one stderr line naming the
    file, no traceback."""
    bad = []
    seed = 0
    while len(bad) < 12:
        text = mutant(10_000 + seed)
        seed += 1
        if load_or_rig_error(text) == "error":
            bad.append(text)
    for i, text in enumerate(bad):
        p = tmp_path / f"mutant{i}.toml"
        p.write_text(text)
        r = subprocess.run([sys.executable, "-m", "controller.cli", "rig", str(p)], capture_output=True, text=True,
                           timeout=60, cwd=ROOT)
        assert r.returncode == 2, (text, r.stderr)
        assert "Traceback" not in r.stderr and r.stdout == ""
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(p) in lines[0], r.stderr
