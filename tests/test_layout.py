"""The layout tells the architecture (NOTES.md section 2): imports point one way between the rooms.

A static scan of every ``import`` in the packages (module level and inside functions alike: a lazy
import is still a dependency), so a wrong-way import fails here before it fails on a bench.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("controller", "plant_emulator", "firmware_protocol")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute (relative imports resolved)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text("utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


GRAPH = {module_name(p): imports_of(p) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def offenders(src_prefix: str, forbidden: tuple[str, ...], allowed: tuple[str, ...] = ()) -> list[str]:
    bad = []
    for mod, deps in sorted(GRAPH.items()):
        if mod != src_prefix and not mod.startswith(src_prefix + "."):
            continue
        for d in sorted(deps):
            if any(d == f or d.startswith(f + ".") for f in forbidden) and d not in allowed:
                bad.append(f"{mod} imports {d}")
    return bad


def test_the_scan_sees_the_packages():
    # A scan that found nothing would pass every rule below: it must see the method's use of the
    # FE model (allowed), and the rule checker must report it when it is forbidden.
    assert len(GRAPH) > 60
    assert "plant_emulator.model.beam" in GRAPH["controller.method.offline"]
    assert "controller.method.offline imports plant_emulator.model.beam" in offenders(
        "controller.method", ("plant_emulator.model",))


@pytest.mark.parametrize("src, forbidden, allowed", [
    # the wire imports nothing of ours
    ("firmware_protocol", ("controller", "plant_emulator"), ()),
    # the plant never reaches into the controller
    ("plant_emulator", ("controller",), ()),
    # the model is the plant's physics: it knows nothing of the emulator process around it
    ("plant_emulator.model", ("plant_emulator.emulator", "plant_emulator.safety", "plant_emulator.wire",
                              "plant_emulator.amplifier", "plant_emulator.truth_log", "plant_emulator.excitation"), ()),
    # the loop kernel is standard library and numpy: both loops import it without the FE code
    ("plant_emulator.realtime", ("plant_emulator.model", "scipy"), ()),
    # a bench runs a saved design: the runtime needs neither the method nor commissioning nor the FE
    # model (the one modal-model type is numpy only, read by `control --model`)
    ("controller.runtime", ("controller.method", "controller.commission", "plant_emulator.model", "scipy"),
     ("plant_emulator.model.modal_model",)),
    # the method does not depend on the bench's loop or on commissioning
    ("controller.method", ("controller.commission", "controller.runtime.loop", "controller.runtime.supervision"), ()),
])
def test_imports_point_one_way(src, forbidden, allowed):
    assert offenders(src, forbidden, allowed) == []
