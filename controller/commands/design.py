"""``piezohil design RIG -o FILE``: the runtime design (gains, windows, observer, clamps), saved."""
from __future__ import annotations

import json

from controller import argtypes


def register(sub) -> None:
    p = sub.add_parser("design", help="build the runtime controller's arrays from a rig and save them")
    p.add_argument("rig", help="rig file (TOML) or built-in rig name")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="design file to write (.npz)")
    p.add_argument("--rate", type=argtypes.rate_hz(), default=None, metavar="HZ", help="loop rate (default [control] rate)")
    p.add_argument("--json", action="store_true", help="print the design's summary as JSON")
    p.add_argument("--skip-singular", action="store_true",
                   help="leave singular time-sharing windows out of the cycle instead of refusing")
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
    lines += mode_table(meta.get("modes", []), "design model", meta.get("late_samples", 2))
    if meta.get("truth_modes"):
        lines += mode_table(meta["truth_modes"], "emulator's truth model", meta.get("late_samples", 2))
    return lines


def mode_table(modes: list[dict], which: str, late: int) -> list[str]:
    """Every mode's role and closed-loop decay rate [1/s] (on time, then 1..late samples late)."""
    if not modes:
        return []
    head = " / ".join(["on time"] + [f"{k} late" for k in range(1, late + 1)])
    out = [f"  every mode on the {which}: decay rate [1/s] control off -> on ({head})"]
    shown = modes if len(modes) <= 12 else modes[:10]
    for r in shown:
        lat = " / ".join(f"{x:.1f}" for x in [r["decay_rate_per_s"], *r["late_decay_rates_per_s"]])
        out.append(f"    {r['mode']:3d} {r['frequency_hz']:8.1f} Hz {r['samples_per_period']:6.1f} samples/period "
                   f"{r['role']:13s}{' (above Nyquist)' if r['above_nyquist'] else '':16s} "
                   f"{r['open_loop_decay_rate_per_s']:7.1f} -> {lat}")
    whys = [(r["mode"], r["why_not_controlled"]) for r in shown if r.get("why_not_controlled")]
    if whys and which == "design model":
        out.append("  why a mode is not controlled:")
        out += [f"    {k:3d}: {w}" for k, w in whys]
    rest = modes[len(shown):]
    if rest and any(r["open_loop_decay_rate_per_s"] > 0 and r.get("resolved", True) for r in rest):
        ratio = min(min([r["decay_rate_per_s"], *r["late_decay_rates_per_s"]]) / r["open_loop_decay_rate_per_s"]
                    for r in rest if r["open_loop_decay_rate_per_s"] > 0 and r.get("resolved", True))
        out.append(f"    ... modes {rest[0]['mode']}-{rest[-1]['mode']} ({rest[0]['frequency_hz']:.0f} Hz and up, {rest[0]['role']}): "
                   f"decay rate with control at least {ratio:.2f} of its open-loop rate where the cycle map resolves "
                   "it (--json lists them all)")
    return out


def _load_model(path: str, rig):
    """A modal model for ``rig`` (identified from a sweep of it), or a one-line error."""
    from controller.cli import UsageError
    from plant_emulator.model.modal_model import ModalModel, ModelFileError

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
    from controller.method import runtime_design as rd
    from plant_emulator.model import rig as rigmod

    import sys

    from controller.method import design_checks

    argtypes.check_output(args.output, "-o/--output")
    r = rigmod.load(args.rig)
    model = _load_model(args.model, r) if args.model else None
    d = rd.build(r, args.rate, check_truth=args.check_truth, skip_singular=args.skip_singular, model=model)
    from controller.method import robustness
    from controller.commands.linkopen import link_capacity

    d.meta["robustness"] = robustness.analyse(d)
    amp = d.meta.get("amplifier") or {}
    load = link_capacity(r.link.url, d.n_outputs, d.n_inputs, d.meta["rate_hz"],
                         1000.0 / amp.get("heartbeat_ms", 20))  # refuse a loop the link cannot carry
    d.meta["link_load"] = load.describe()
    d.meta["clamp_v"] = d.clamp.tolist()
    d.save(args.output)
    # Warnings on stderr (modes above Nyquist, observer poles the sensors cannot damp).
    warns = design_checks.warnings_for(d)
    for w in warns:
        print(w, file=sys.stderr)
    if d.meta.get("skipped_windows"):
        print(f"warning: singular window(s) left out of the cycle: {d.meta['skipped_windows']}", file=sys.stderr)
    if args.json:
        st = d.meta["stability"]["design"]
        print(json.dumps({**d.meta, "cycle_radius": st["radius"], "cycle_s": st["cycle_s"], "file": args.output,
                          "warnings": warns}, indent=2))
    else:
        print("\n".join(describe(d.meta)))
        print(f"  {d.meta['link_load']}")
        print("\n".join(robustness.describe(d.meta["robustness"])))
        print(f"  written to {args.output}")
    return 0
