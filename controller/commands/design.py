"""``piezohil design RIG -o FILE``: the runtime design (gains, windows, observer, clamps), saved."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("design", help="build the runtime controller's arrays from a rig and save them")
    p.add_argument("rig", help="rig file (TOML) or built-in rig name")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="design file to write (.npz)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="loop rate (default [control] rate)")
    p.add_argument("--json", action="store_true", help="print the design's summary as JSON")
    # Commissioning (issue 11): design from a measured model; read the emulator's truth only on request.
    p.add_argument("--model", default=None, metavar="MODEL.npz",
                   help="design from this modal model (from `piezohil identify`) instead of the FE model")
    p.add_argument("--check-truth", action="store_true",
                   help="also check the loop on the rig's [emulator] truth model (what a bench would not know)")
    p.set_defaults(func=run)


def describe(meta: dict) -> list[str]:
    st = meta["stability"]["design"]
    src = meta.get("model_source", {})
    lines = [
        f"design model: {src.get('kind', 'fe')}" + (f" ({src.get('method')}, from {src.get('sweep')})"
                                                    if src.get("kind") == "identified" else " (the rig's FE model)"),
        f"{meta['rig']}: {meta['law']} at {meta['rate_hz']:g} Hz, R = {meta['weighting']:g} ({meta['gains']} gains)",
        f"  controlled modes {meta['control_modes']}, observer modes {meta['observer_modes']} "
        f"(of {meta['design_modes']}): " + ", ".join(f"{f:.1f}" for f in meta["frequencies_hz"]) + " Hz",
        f"  windows {meta['windows']}, interval {meta['interval_steps']} step(s) = {meta['interval_s'] * 1e3:.3f} ms",
        f"  closed loop on the design model (observer, law, one-sample delay, time sharing): radius "
        f"{st['radius']:.6f}, controlled modes {st['controlled_radius']:.4f} per {st['cycle_s'] * 1e3:.2f} ms "
        f"cycle -> {'STABLE' if st['stable'] else 'UNSTABLE'}",
        f"  with setpoints one / two samples late: radius {st['late_radius']:.6f} / {st['two_late_radius']:.6f} -> "
        f"{'tolerated' if st['robust_to_late_setpoints'] else 'NOT tolerated'} / "
        f"{'tolerated' if st['robust_to_two_late_setpoints'] else 'NOT tolerated'}",
    ]
    if "truth" in meta["stability"]:
        t = meta["stability"]["truth"]
        lines.append(f"  on the emulator's truth model ({t['modes']} modes): radius {t['radius']:.6f} -> "
                     f"{'stable' if t['stable'] else 'UNSTABLE'}")
    poles = meta["observer_poles"]["continuous"]
    slow = sorted(poles, key=lambda p: abs(complex(*p)))[:6:2]
    lines.append("  observer poles (slowest): " + ", ".join(
        f"{abs(complex(*p)) / 6.283185:.0f} Hz zeta {-p[0] / max(abs(complex(*p)), 1e-12):.2f}" for p in slow))
    lines.append("  clamps [V]: " + ", ".join(f"{c:.0f}" for c in meta["clamp_v"]))
    return lines


def _load_model(path: str, rig):
    """A modal model for ``rig`` (identified from a sweep of it), or a one-line error."""
    from controller.cli import UsageError
    from controller.modal_model import ModalModel, ModelFileError

    try:
        mm = ModalModel.load(path)
    except ModelFileError as exc:
        raise UsageError(str(exc)) from None
    if mm.meta.get("rig") not in (None, rig.name):
        raise UsageError(f"{path}: the model is of rig {mm.meta['rig']!r}, not {rig.name!r}")
    kinds = [s.kind for s in rig.sensors]
    if mm.meta.get("sensor_kinds") not in (None, kinds):
        raise UsageError(f"{path}: the model's sensors {mm.meta['sensor_kinds']} are not the rig's {kinds}")
    mm.source = {**mm.source, "file": str(path)}
    return mm


def run(args) -> int:
    from controller import runtime_design as rd
    from plant_emulator import rig as rigmod

    r = rigmod.load(args.rig)
    model = _load_model(args.model, r) if args.model else None
    d = rd.build(r, args.rate, check_truth=args.check_truth, model=model)
    from controller import robustness

    d.meta["robustness"] = robustness.analyse(d)
    d.meta["clamp_v"] = d.clamp.tolist()
    d.save(args.output)
    if args.json:
        print(json.dumps({**d.meta, "file": args.output}, indent=2))
    else:
        print("\n".join(describe(d.meta)))
        print("\n".join(robustness.describe(d.meta["robustness"])))
        print(f"  written to {args.output}")
    return 0
