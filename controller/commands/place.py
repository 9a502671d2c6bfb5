"""``piezohil place RIG --actuators N``: optimal placement by univariate search (eq. 25)."""
from __future__ import annotations

import json
import math
import sys
import threading
import time

from controller import argtypes


def register(sub) -> None:
    p = sub.add_parser("place", help="optimal actuator placement (univariate search, eq. 25)")
    p.add_argument("rig", help="rig file or built-in name; its first actuator is the prototype")
    p.add_argument("--actuators", "-n", type=argtypes.count(1, 64), required=True, help="number of actuators to place")
    p.add_argument("--start", type=argtypes.count(1, 500), nargs="+", metavar="E",
                   help="one starting placement (default: the first N, the last N and N spread elements)")
    p.add_argument("--exhaustive", action="store_true", help="also try every placement and compare")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--progress", choices=("auto", "on", "off"), default="auto",
                   help="progress on stderr: auto = when stderr is a terminal (default)")
    p.set_defaults(func=run)


class Progress:
    """A thread that reports the evaluator's count on stderr every second (placements evaluated,
    of how many there are in all, elapsed time); silent unless ``show``."""

    def __init__(self, ev, show: bool, total: int, what: str = "univariate search"):
        self.ev, self.show, self.total, self.what = ev, show, total, what
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _line(self) -> str:
        return (f"\rplace: {self.what}: {self.ev.evaluations} evaluations (of {self.total} placements), "
                f"{time.monotonic() - self._t0:.0f} s")

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            print(self._line(), end="", file=sys.stderr, flush=True)

    def __enter__(self):
        if self.show:
            self._thread.start()
        return self

    def __exit__(self, *exc):
        if self.show:
            self._stop.set()
            self._thread.join()
            print(self._line(), file=sys.stderr, flush=True)
        return False


def run(args) -> int:
    from controller.method import placement
    from controller.cli import UsageError
    from plant_emulator.model import rig as rigmod

    r = rigmod.load(args.rig)
    if args.actuators < 1:
        raise UsageError("--actuators must be at least 1")
    if args.actuators > r.beam.n_elements:
        raise UsageError(f"--actuators {args.actuators}: the beam has only {r.beam.n_elements} elements")
    if args.start and (len(args.start) != args.actuators or max(args.start) > r.beam.n_elements
                       or len(set(args.start)) != len(args.start)):
        raise UsageError(f"--start needs {args.actuators} distinct elements in 1..{r.beam.n_elements}")
    ev = placement.Evaluator(r, args.actuators)
    show = args.progress == "on" or (args.progress == "auto" and sys.stderr.isatty())
    with Progress(ev, show, math.comb(r.beam.n_elements, args.actuators)):
        res = placement.univariate(r, args.actuators, tuple(args.start) if args.start else None, evaluator=ev)
    out = {"rig": r.name, "elements": list(res.elements), "J": res.J, "evaluations": res.evaluations,
           "passes": res.passes, "starts": res.starts, "dt_s": res.dt, "weighting": r.control.weighting}
    if args.exhaustive:
        with Progress(ev, show, math.comb(r.beam.n_elements, args.actuators), "exhaustive"):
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
