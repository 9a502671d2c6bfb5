"""``piezohil simulate RIG``: offline closed-loop run with the paper's indices."""
from __future__ import annotations

import json

from controller import argtypes

MAX_SIM_BYTES = 2 << 30  #: state history of one simulate run


def register(sub) -> None:
    p = sub.add_parser("simulate", help="offline controlled and uncontrolled simulation, indices U_d, U_c, U_E")
    p.add_argument("rig", help="rig file (TOML) or built-in rig name")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--plot", metavar="FILE.png", help="write the time histories (paper style)")
    p.add_argument("--law", choices=["mimsc", "imsc", "pinv"], help="override [control] law")
    p.add_argument("--weighting", "-R", type=argtypes.number(1e-6, 1e6), help="override [control] weighting R")
    p.add_argument("--horizon", type=argtypes.number(1e-3, 100.0, unit="s"), help="override [control] horizon [s]")
    p.add_argument("--interval", type=argtypes.number(0.0, 10.0, lo_open=True, unit="s"), help="override the time-sharing interval [s]")
    p.add_argument("--damping", type=argtypes.number(0.0, 0.99), help="override the modal damping ratio of the plant")
    p.add_argument("--skip-singular", action="store_true",
                   help="leave singular time-sharing windows out of the cycle instead of refusing")
    p.set_defaults(func=run)


def overrides(rig, args):
    from controller.offline import with_control

    kw = {}
    for a, k in (("law", "law"), ("weighting", "weighting"), ("horizon", "horizon"),
                 ("interval", "time_sharing_interval"), ("damping", "damping")):
        v = getattr(args, a, None)
        if v is not None:
            kw[k] = v
    return with_control(rig, **kw) if kw else rig


def run(args) -> int:
    from controller import indices, offline
    from controller.cli import UsageError
    from plant_emulator import rig as rigmod

    if args.plot:
        argtypes.check_output(args.plot, "--plot")
    r = overrides(rigmod.load(args.rig), args)
    if r.control.weighting <= 0 or r.control.horizon <= 0:
        raise UsageError("--weighting and --horizon must be positive")
    try:
        s = offline.setup(r, skip_singular=args.skip_singular)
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
        "law": r.control.law,
        "weighting": r.control.weighting,
        "frequencies_hz": s.plant.frequencies_hz.tolist(),
        "dt_s": s.dt,
        "horizon_s": s.horizon,
        "time_sharing_interval_s": s.interval,
        "windows": [[m + 1 for m in w.modes] for w in s.law.windows] if s.law else [],
        "skipped_windows": [[m + 1 for m in w[0]] for w in s.law.skipped] if s.law else [],
        "voltage_clamp_v": s.voltage_limits.tolist(),
        "uncontrolled": indices.summary(u),
    })
    if args.plot:
        from controller.plotting import time_histories

        time_histories(u, c, args.plot, f"{r.name}: {r.control.law}, R = {r.control.weighting:g}",
                       s.voltage_limits)
        out["plot"] = args.plot
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{r.name}: law {r.control.law}, R = {r.control.weighting:g}, dt = {s.dt * 1e6:.2f} us (eq. 29), "
          f"horizon {s.horizon:g} s, time-sharing interval {s.interval * 1e3:.3f} ms, {len(out['windows'])} window(s)")
    print("  first frequencies [Hz]: " + ", ".join(f"{f:.1f}" for f in s.plant.frequencies_hz[:6]))
    un = out["uncontrolled"]
    print(f"  {'':14s} {'controlled':>12s} {'uncontrolled':>13s}")
    print(f"  {'U_d':14s} {out['U_d']:12.4e} {un['U_d']:13.4e}")
    print(f"  {'U_c':14s} {out['U_c']:12.4e} {un['U_c']:13.4e}")
    print(f"  {'U_E':14s} {out['U_E']:12.4e} {un['U_E']:13.4e}")
    print(f"  {'peak |y| [m]':14s} {out['peak_displacement_m']:12.4e} {un['peak_displacement_m']:13.4e}")
    for j, (v, lim) in enumerate(zip(out["peak_voltage_v"], out["voltage_clamp_v"])):
        print(f"  actuator {j + 1}: peak {v:.2f} V of clamp {lim:.0f} V")
    print(f"  clamped samples: {out['clamped_samples']}")
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0
