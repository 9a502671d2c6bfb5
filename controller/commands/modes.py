"""``piezohil modes RIG [--modes K] [--json]``: natural frequencies and mode summaries."""
from __future__ import annotations

import json

import numpy as np

from controller import argtypes


def register(sub) -> None:
    p = sub.add_parser("modes", help="natural frequencies and mode shapes of a rig")
    p.add_argument("rig", help="rig file (TOML) or built-in rig name (see `piezohil rig --list x`)")
    p.add_argument("--modes", type=argtypes.count(1, 2002), default=None, metavar="K", help="show the lowest K modes")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


SHAPES = ("shape_y and shape_theta_per_m are the mass-normalised mode (phi^T M phi = I) scaled so that its "
          "largest |y| over the nodes is 1 (sign: its largest entry positive); modal_input_per_volt is per volt on "
          "the mass-normalised mode [N m / (sqrt(kg) m) per V]")


def summary(rig, n_modes: int | None = None) -> dict:
    """The modal summary of ``rig`` as a JSON-ready dict."""
    from plant_emulator.model import beam as beammod, modal

    model = beammod.build(rig.beam)
    mm = modal.analyse(model, n_modes)
    modes = []
    for k in range(mm.n_modes):
        shape = mm.phi_full[:, k]
        y, th = shape[0::2], shape[1::2]
        ref = np.max(np.abs(y)) or 1.0
        modes.append({
            "mode": k + 1,
            "frequency_hz": float(mm.frequencies_hz[k]),
            "omega_rad_s": float(mm.omega[k]),
            "shape_y": (y / ref).round(6).tolist(),
            "shape_theta_per_m": (th / ref).round(6).tolist(),
            "nodal_lines": int(np.sum(np.diff(np.sign(np.round(y / ref, 9)[np.abs(y / ref) > 1e-9])) != 0)),
            "modal_input_per_volt": mm.B_volts[k].tolist(),
        })
    nyq = rig.control.rate / 2
    for m in modes:
        m["above_nyquist"] = m["frequency_hz"] > nyq
    return {
        "rig": rig.name,
        "dofs": int(model.free.size),
        "shape_normalisation": SHAPES,
        "loop_rate_hz": rig.control.rate,
        "nyquist_hz": nyq,
        "mass_matrix": rig.beam.mass_matrix,
        "total_mass_kg": model.total_mass(),
        "frequencies_hz": mm.frequencies_hz.tolist(),
        "actuators": [
            {"element": a.element, "material": a.material.name, "thickness_m": a.thickness,
             "moment_per_volt_Nm_per_V": float(model.moment_per_volt[j]),
             "voltage_limit_v": float(model.material_clamp[j]),
             "limit": model.actuator_sections[j].voltage_limit_kind}
            for j, a in enumerate(rig.beam.actuators)
        ],
        "modes": modes,
    }


def run(args) -> int:
    from plant_emulator.model import rig as rigmod
    from controller.cli import UsageError

    if args.modes is not None and args.modes < 1:
        raise UsageError("--modes must be at least 1")
    r = rigmod.load(args.rig)
    s = summary(r, args.modes)
    high = [m["mode"] for m in s["modes"] if m["above_nyquist"]]
    if high:
        import sys

        span = f"mode {high[0]}" if len(high) == 1 else f"modes {high[0]}..{high[-1]}"
        print(f"piezohil modes: warning: {span} ({len(high)} of {len(s['modes'])}) {'lies' if len(high) == 1 else 'lie'} above {s['nyquist_hz']:g} Hz, the "
              f"Nyquist frequency of the {s['loop_rate_hz']:g} Hz loop ([control] rate): a loop sampling at that rate "
              "sees them aliased and cannot control them", file=sys.stderr)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"{r.name}: {s['dofs']} free DOFs, {s['mass_matrix']} mass, {s['total_mass_kg'] * 1e3:.2f} g")
    for a in s["actuators"]:
        print(f"  actuator on element {a['element']}: {a['material']} {a['thickness_m'] * 1e3:g} mm, "
              f"{a['moment_per_volt_Nm_per_V'] * 1e6:.2f} uN m/V, clamp {a['voltage_limit_v']:.0f} V ({a['limit']})")
    print(f"  {'mode':>4} {'f [Hz]':>11}  {'nodal lines':>11}  deflection y(node 1..), scaled to max |y| = 1")
    for m in s["modes"]:
        shape = " ".join(f"{v:+.3f}" for v in m["shape_y"][:12]) + (" ..." if len(m["shape_y"]) > 12 else "")
        flag = "  above Nyquist" if m["above_nyquist"] else ""
        print(f"  {m['mode']:>4} {m['frequency_hz']:11.2f}  {m['nodal_lines']:>11}  {shape}{flag}")
    print("  (shapes: the mass-normalised modes, phi^T M phi = I, scaled to a largest |y| of 1; --json has theta "
          "and the modal input per volt)")
    return 0
