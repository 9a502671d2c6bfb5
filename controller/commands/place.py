"""``piezohil place RIG --actuators N``: optimal placement by univariate search (eq. 25)."""
from __future__ import annotations

import json

from controller import argtypes


def register(sub) -> None:
    p = sub.add_parser("place", help="optimal actuator placement (univariate search, eq. 25)")
    p.add_argument("rig", help="rig file or built-in name; its first actuator is the prototype")
    p.add_argument("--actuators", "-n", type=argtypes.count(1, 64), required=True, help="number of actuators to place")
    p.add_argument("--start", type=argtypes.count(1, 500), nargs="+", metavar="E",
                   help="one starting placement (default: the first N, the last N and N spread elements)")
    p.add_argument("--exhaustive", action="store_true", help="also try every placement and compare")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args) -> int:
    from controller import placement
    from controller.cli import UsageError
    from plant_emulator import rig as rigmod

    r = rigmod.load(args.rig)
    if args.actuators < 1:
        raise UsageError("--actuators must be at least 1")
    ev = placement.Evaluator(r, args.actuators)
    res = placement.univariate(r, args.actuators, tuple(args.start) if args.start else None, evaluator=ev)
    out = {"rig": r.name, "elements": list(res.elements), "J": res.J, "evaluations": res.evaluations,
           "passes": res.passes, "starts": res.starts, "dt_s": res.dt, "weighting": r.control.weighting}
    if args.exhaustive:
        ex = placement.exhaustive(r, args.actuators, evaluator=ev)
        out["exhaustive"] = {"elements": list(ex.elements), "J": ex.J, "evaluations": ex.evaluations}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{r.name}: {args.actuators} actuator(s) of {r.beam.actuators[0].material.name} "
          f"{r.beam.actuators[0].thickness * 1e3:g} mm, R = {r.control.weighting:g}")
    print(f"  univariate search: elements {', '.join(map(str, res.elements))}, J = {res.J:.6e} "
          f"({res.evaluations} evaluations, best of {res.starts} start(s), {res.passes} pass(es))")
    if args.exhaustive:
        e = out["exhaustive"]
        same = "same" if e["elements"] == out["elements"] else "DIFFERENT"
        print(f"  exhaustive search: elements {', '.join(map(str, e['elements']))}, J = {e['J']:.6e} "
              f"({e['evaluations']} evaluations in all): {same}")
    return 0
