"""``piezohil simulate RIG`` (offline closed-loop run of the paper's method, with the paper's
indices) and ``piezohil simulate DESIGN.npz`` (the saved runtime design, as deployed, against the
rig's truth model)."""
from __future__ import annotations

import json
from pathlib import Path

from controller import argtypes
from controller.method.laws import LAWS

MAX_SIM_BYTES = 2 << 30  #: state history of one simulate run


def register(sub) -> None:
    p = sub.add_parser("simulate", help="offline controlled and uncontrolled simulation, indices U_d, U_c, U_E "
                       "(of a rig's MIMSC design, or of a saved runtime design DESIGN.npz)")
    p.add_argument("rig", help="rig file (TOML), built-in rig name, or a runtime design file (.npz) from `design`")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--plot", metavar="FILE.png", help="write the time histories (paper style)")
    p.add_argument("--horizon", type=argtypes.number(1e-3, 100.0, unit="s"), help="override [control] horizon [s]")
    g = p.add_argument_group("rig simulations (the paper's method, at the eq. 29 step)")
    g.add_argument("--reading", choices=["piezohil", "paper"], default="piezohil",
                   help="paper: t* = 0.1 s and the time-shared window switched every step (the settings the "
                        "paper's numbers imply); piezohil (default): [control] horizon and the auto interval")
    g.add_argument("--law", choices=list(LAWS), help="override [control] law")
    g.add_argument("--weighting", "-R", type=argtypes.number(1e-6, 1e6), help="override [control] weighting R")
    g.add_argument("--interval", type=argtypes.number(0.0, 10.0, lo_open=True, unit="s"), help="override the time-sharing interval [s]")
    g.add_argument("--damping", type=argtypes.number(0.0, 0.99), help="override the modal damping ratio of the plant")
    g.add_argument("--skip-singular", action="store_true",
                   help="leave singular time-sharing windows out of the cycle instead of refusing")
    d = p.add_argument_group("design-file simulations (the runtime controller at the loop rate)")
    d.add_argument("--rig-file", metavar="RIG", help="the rig whose [emulator] truth model to run against "
                   "(default: the rig recorded in the design file)")
    d.add_argument("--noise", action="store_true", help="sensor noise and ADC as the emulator's (default ideal)")
    p.set_defaults(func=run)


def overrides(rig, args):
    from controller.method.offline import with_control

    kw = {}
    for a, k in (("law", "law"), ("weighting", "weighting"), ("horizon", "horizon"),
                 ("interval", "time_sharing_interval"), ("damping", "damping")):
        v = getattr(args, a, None)
        if v is not None:
            kw[k] = v
    return with_control(rig, **kw) if kw else rig


def run(args) -> int:
    if Path(args.rig).suffix == ".npz":
        return run_design(args)
    from controller.method import indices, offline
    from controller.cli import UsageError
    from plant_emulator.model import rig as rigmod

    if args.rig_file or args.noise:
        raise UsageError("--rig-file and --noise apply to design files (DESIGN.npz) only")
    if args.reading == "paper" and (args.horizon is not None or args.interval is not None):
        raise UsageError("--reading paper fixes the horizon (0.1 s) and the interval (one step): "
                         "use --reading piezohil with --horizon/--interval")
    if args.plot:
        argtypes.check_output(args.plot, "--plot")
    r = overrides(rigmod.load(args.rig), args)
    if r.control.weighting <= 0 or r.control.horizon <= 0:
        raise UsageError("--weighting and --horizon must be positive")
    try:
        s = offline.setup(r, skip_singular=args.skip_singular, reading=args.reading)
    except ValueError as exc:  # e.g. "time-sharing cycle too long for the stability check": the rig's
        raise UsageError(f"cannot set the simulation up: {exc}") from None
    # The batched simulation holds every state of every step of both runs, and about as much again
    # in outputs and voltages (measured: 2.2 GB peak for 3.9 M steps of 12 states, 3x the states
    # alone): bound it before allocating.
    need = 3 * 2 * (s.horizon / s.dt) * 2 * s.plant.n_modes * 8
    if need > MAX_SIM_BYTES:
        raise UsageError(f"the simulation would hold {need / 2**30:.3g} GiB ({s.horizon:g} s in steps of "
                         f"{s.dt:.3g} s, {s.plant.n_modes} modes): at most {MAX_SIM_BYTES / 2**30:g} GiB; shorten "
                         "--horizon, or set [control] step or plant_modes")
    u, c = offline.run_pair(s)
    out = indices.summary(c)
    out.update({
        "rig": r.name,
        "reading": args.reading,
        "law": r.control.law,
        "weighting": r.control.weighting,
        "frequencies_hz": s.plant.frequencies_hz.tolist(),
        "dt_s": s.dt,
        "horizon_s": s.horizon,
        "time_sharing_interval_s": s.interval,
        "windows": [[m + 1 for m in w.modes] for w in s.law.windows] if s.law else [],
        "skipped_windows": [[m + 1 for m in w[0]] for w in s.law.skipped] if s.law else [],
        "voltage_clamp_v": s.clamp.tolist(),
        "uncontrolled": indices.summary(u),
    })
    if args.plot:
        from controller.method.plotting import time_histories

        time_histories(u, c, args.plot, f"{r.name}: {r.control.law}, R = {r.control.weighting:g} "
                       f"({args.reading} reading)", s.clamp)
        out["plot"] = args.plot
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{r.name} ({args.reading} reading): law {r.control.law}, R = {r.control.weighting:g}, "
          f"dt = {s.dt * 1e6:.2f} us (eq. 29), horizon {s.horizon:g} s, time-sharing interval "
          f"{s.interval * 1e3:.4f} ms ({round(s.interval / s.dt) if s.law else 0} step(s)), {len(out['windows'])} window(s)")
    print("  first frequencies [Hz]: " + ", ".join(f"{f:.1f}" for f in s.plant.frequencies_hz[:6]))
    _print_indices(out, out["uncontrolled"], out["voltage_clamp_v"])
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0


def _print_indices(out: dict, un: dict, clamp) -> None:
    print(f"  {'':14s} {'controlled':>12s} {'uncontrolled':>13s}")
    print(f"  {'U_d':14s} {out['U_d']:12.4e} {un['U_d']:13.4e}")
    print(f"  {'U_c':14s} {out['U_c']:12.4e} {un['U_c']:13.4e}")
    print(f"  {'U_E':14s} {out['U_E']:12.4e} {un['U_E']:13.4e}")
    print(f"  {'peak |y| [m]':14s} {out['peak_displacement_m']:12.4e} {un['peak_displacement_m']:13.4e}")
    for j, (v, lim) in enumerate(zip(out["peak_voltage_v"], clamp)):
        print(f"  actuator {j + 1}: peak {v:.2f} V of clamp {lim:.0f} V")
    print(f"  clamped samples: {out['clamped_samples']}")


def run_design(args) -> int:
    """``simulate DESIGN.npz``: the runtime design against its rig's truth model."""
    import sys

    from controller.method import design_checks, runtime_sim
    from controller.cli import UsageError
    from controller.runtime.design_file import RuntimeDesign

    for flag in ("law", "weighting", "interval", "damping"):
        if getattr(args, flag) is not None:
            raise UsageError(f"--{flag} applies to rig simulations: a design file's law is fixed (rebuild it "
                             "with `piezohil design`)")
    if args.reading != "piezohil" or args.skip_singular:
        raise UsageError("--reading and --skip-singular apply to rig simulations (use `design --skip-singular`)")
    d = RuntimeDesign.load(args.rig)
    from plant_emulator.model.rig import RigError

    try:
        rig = runtime_sim.rig_of(d, args.rig_file)
    except RigError as exc:
        if args.rig_file:
            raise
        raise UsageError(f"{args.rig}: the rig it was designed for: {exc} (give it with --rig-file)") from None
    horizon = rig.control.horizon if args.horizon is None else args.horizon
    if not horizon > 0:
        raise UsageError("--horizon must be positive")
    try:
        plant = runtime_sim.Plant(d, rig)
    except ValueError as exc:
        raise UsageError(f"{args.rig}: does not match rig {rig.name}: {exc}") from None
    c = runtime_sim.simulate(d, plant, horizon, noise=args.noise)
    u = runtime_sim.simulate(d, plant, horizon, controlled=False, noise=args.noise)
    out = runtime_sim.summary(c, plant)
    out["uncontrolled"] = runtime_sim.summary(u, plant)
    tip_u, tip_c = runtime_sim.mode_tip_rms(u, plant), runtime_sim.mode_tip_rms(c, plant)
    roles = design_checks.mode_roles(d, plant.frequencies_hz)
    for r, a, b in zip(roles, tip_u, tip_c):
        r["late_rms_at_load_node_m"] = {"uncontrolled": float(a), "controlled": float(b)}
    warns = design_checks.warnings_for(d, plant.frequencies_hz)
    from controller.runtime.loop import Options

    if out["longest_clamped_run_s"] >= Options().saturation_time:
        warns.append(f"warning: every command clamped for {out['longest_clamped_run_s']:.3g} s: the runtime's "
                     f"saturation guard ({Options().saturation_time:g} s) would stop this run as 'saturated'")
    out.update({"design": args.rig, "rig": rig.name, "rate_hz": 1 / d.dt, "dt_s": d.dt, "horizon_s": horizon,
                "interval_steps": d.interval_steps, "windows": d.meta.get("windows"),
                "voltage_clamp_v": d.clamp.tolist(), "modes": roles, "warnings": warns,
                "truth_modes": plant.truth.n_modes, "noise": bool(args.noise)})
    if args.plot:
        from controller.method.plotting import time_histories

        time_histories(runtime_sim.histories(u, plant, d), runtime_sim.histories(c, plant, d), args.plot,
                       f"{args.rig} on {rig.name}'s truth model at {1 / d.dt:g} Hz (runtime design)", d.clamp)
        out["plot"] = args.plot
    for w in warns:
        print(w, file=sys.stderr)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{args.rig}: runtime design of {rig.name} at {1 / d.dt:g} Hz against its truth model "
          f"({plant.truth.n_modes} modes; sensors {'with noise and ADC' if args.noise else 'ideal'}), "
          f"horizon {horizon:g} s, {d.n_windows} window(s) of {d.interval_steps} step(s)")
    print(f"  {'mode':>4s} {'truth [Hz]':>10s} {'design [Hz]':>11s}  {'the loop gives it':30s} "
          f"RMS at node {rig.excitation_node} over the last quarter [um]: uncontrolled, controlled")
    for r in roles:
        fd = f"{r['design_frequency_hz']:.1f}" if r["design_frequency_hz"] is not None else "-"
        nyq = " (above Nyquist)" if r["above_nyquist"] else ""
        tr = r["late_rms_at_load_node_m"]
        print(f"  {r['mode']:4d} {r['frequency_hz']:10.1f} {fd:>11s}  {r['role'] + nyq:30s} "
              f"{tr['uncontrolled'] * 1e6:10.4f} {tr['controlled'] * 1e6:10.4f}")
    _print_indices(out, out["uncontrolled"], out["voltage_clamp_v"])
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0
