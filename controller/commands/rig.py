"""``piezohil rig RIG [--json]``: print a rig as loaded, defaults filled in."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("rig", help="print a rig file as loaded (defaults filled in)")
    p.add_argument("rig", nargs="?", help="rig file (TOML) or built-in rig name")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--list", action="store_true", help="list the built-in rigs instead (with --json: as JSON)")
    p.add_argument("--toml", action="store_true",
                   help="print the rig as a TOML rig file, every default filled in (a starting file: it loads back "
                        "to the same rig)")
    p.set_defaults(func=run)


def run(args) -> int:
    from plant_emulator.model import rig as rigmod

    if args.list:
        rigs = [rigmod.load(name) for name in rigmod.builtin_names()]
        if args.json:
            print(json.dumps([{"name": x.name, "description": x.description, "source": x.source,
                               "elements": x.beam.n_elements, "actuators": [a.element for a in x.beam.actuators],
                               "sensors": len(x.sensors)} for x in rigs], indent=2))
            return 0
        for x in rigs:
            print(f"{x.name:28s} {x.description}")
        return 0
    if args.rig is None:
        from controller.cli import UsageError
        raise UsageError("give a rig file or built-in name (or --list)")
    r = rigmod.load(args.rig)
    if args.toml:
        print(rigmod.to_toml(r), end="")
        return 0
    d = r.to_dict()
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    print(f"{r.name}: {r.description}  [{r.source}]")
    for section, val in d.items():
        if section == "rig":
            continue
        print(f"  {section}: {json.dumps(val)}")
    return 0
