"""``piezohil sweep RIG|DESIGN.npz --link URL -o SWEEP.npz``: measure the frequency response of
the beam over the link, from each actuator voltage to each sensor (H1, coherence).

The amplifier is armed and driven by the runtime's own loop (:class:`controller.commission.sweep.SweepController`):
the same handshake check, clamp, supervision and 0 V + DISARM on every way out as ``control``.
The excitation's peak is ``--level`` volts, at most half of each actuator's clamp, ramped in and out.
With ``--control on``, the emulator also shakes the beam with its RANDOM force at the rig's
excitation node, once with the loop off (armed, 0 V) and once with the law on: the force-to-sensor
magnitude, open and closed loop, from the readings' PSD over the force's known PSD (the force is
not measured, so there is no phase; a real bench has only the voltage input).

Exit codes: 0 done, 2 usage/rig/design/handshake error, 3 the run ended on a fault (no file).
"""
from __future__ import annotations

import json
import math
import signal
import sys


def register(sub) -> None:
    p = sub.add_parser("sweep", help="measure the frequency response over the link (commissioning)")
    p.add_argument("rig", help="rig file, built-in rig name, or a design file (.npz)")
    p.add_argument("--link", required=True, metavar="URL", help="link URL (serial:///dev/pts/N, can://...)")
    p.add_argument("--signal", choices=("multisine", "chirp", "random"), default="multisine",
                   help="periodic multisine (default), periodic chirp, or random noise (Hann, 50%% overlap)")
    p.add_argument("--band", default=None, metavar="F1:F2", help="band in Hz (default 10 : 0.45 x rate)")
    p.add_argument("--level", type=float, default=None, metavar="V",
                   help="peak excitation voltage (default 2%% of the smallest clamp; at most 50%%)")
    p.add_argument("--duration", type=float, default=12.0, metavar="S",
                   help="seconds per actuator (multisine/chirp drive the actuators in turn; default 12)")
    p.add_argument("--period", type=float, default=2.0, metavar="S",
                   help="period (segment) length: the line spacing is 1/S Hz (default 2)")
    p.add_argument("--settle", type=float, default=2.0, metavar="S",
                   help="seconds after the ramp discarded for the transient to decay (default 2)")
    p.add_argument("--control", choices=("off", "on"), default="off",
                   help="on: also the closed-loop response to the emulator's random force, beside the open loop")
    p.add_argument("--force-level", type=float, default=0.02, metavar="N", help="RMS force for --control on")
    p.add_argument("--force-duration", type=float, default=6.0, metavar="S", help="seconds per force run")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="loop rate when designing from a rig")
    p.add_argument("--seed", type=int, default=0, help="seed of the random signal")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="sweep file to write (.npz)")
    p.set_defaults(func=run)


def parse_band(text: str | None, rate: float) -> tuple[float, float]:
    from controller.errors import UsageError

    if text is None:
        return 10.0, 0.45 * rate
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise UsageError(f"--band must be F1:F2 in Hz, got {text!r}") from None
    if not (0 < a < b < 0.5 * rate) or not (math.isfinite(a) and math.isfinite(b)):
        raise UsageError(f"--band {text}: need 0 < F1 < F2 < {0.5 * rate:g} Hz (half the loop rate)")
    return a, b


def make_plan(args, d):
    from controller.errors import UsageError
    from controller.commission.sweep_signals import MAX_CLAMP_FRACTION, Plan

    dt = d.dt
    rate = 1.0 / dt
    band = parse_band(args.band, rate)
    cmin = float(min(d.clamp))
    level = 0.02 * cmin if args.level is None else args.level
    if not (math.isfinite(level) and 0 < level <= MAX_CLAMP_FRACTION * cmin):
        raise UsageError(f"--level {level:g} V: must be positive and at most {MAX_CLAMP_FRACTION:g} of the "
                         f"smallest clamp ({MAX_CLAMP_FRACTION * cmin:g} V)")
    for name in ("duration", "period", "settle"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= (0 if name == "settle" else 1e-3)):
            raise UsageError(f"--{name} must be a positive number of seconds, got {v:g}")
    period = int(round(args.period / dt))
    if 1.0 / (period * dt) > band[1] - band[0]:
        raise UsageError("--period too short for the band: no frequency line inside it")
    ramp = int(round(min(0.25, 0.1 * args.duration) / dt))
    settle = int(math.ceil(args.settle / (period * dt))) if args.signal != "random" else 0
    left = int(args.duration / dt) - 2 * ramp - settle * period
    periods = left // period
    if args.signal == "random":
        # Welch segments overlap by half: the count of segments, not of periods.
        periods = left // period
        need = 2 * d.n_outputs + 1
    else:
        need = 2
    if periods < need:
        raise UsageError(f"--duration {args.duration:g} s holds {max(periods, 0)} period(s) of {args.period:g} s after "
                         f"the ramps and settling: need at least {need} (lengthen it or shorten --period)")
    plan = Plan(args.signal, dt, period, band, level, ramp, settle, periods, m=d.n_outputs, seed=args.seed)
    return plan


def run(args) -> int:
    import numpy as np

    from controller.commission import frf as frfmod

    from controller.runtime import loop as runtime
    from controller.commands.control import load_design
    from controller.commands.linkopen import open_cli_link
    from controller.errors import DesignFileError, UsageError
    from controller.commission.sweep import SweepController
    from firmware_protocol.messages import CommandCode

    try:
        d = load_design(args.rig, args.rate)
    except DesignFileError as exc:
        raise UsageError(str(exc)) from None
    plan = make_plan(args, d)
    volts = plan.voltages()
    url = args.link
    if url in ("pty", "auto"):
        raise UsageError("give the amplifier's link: the emulator's peer path (serial:///dev/pts/N) or a CAN URL")
    if args.control == "on":
        st = d.stability.get("design", {})
        if not st.get("stable", False):
            raise UsageError("--control on: the design is not stable on its model; sweep with --control off")
        if not (0 < args.force_level <= 10 and 0.5 <= args.force_duration <= 60):
            raise UsageError("--force-level must be in (0, 10] N and --force-duration in [0.5, 60] s")
    link = open_cli_link(url, "controller", d.node_id)
    stopping: list[int] = []
    old = {s: signal.signal(s, lambda n, f: stopping.append(n)) for s in (signal.SIGINT, signal.SIGTERM)}
    runs = {}
    try:
        ctl = SweepController(d, link, volts)
        try:
            hs = ctl.connect()
        except runtime.ControlError as exc:
            ctl.safe_stop()
            raise UsageError(str(exc)) from None
        reason = ctl.run(stop=lambda: ctl.done or bool(stopping))
        runs["voltage"] = (ctl, reason)
        if args.control == "on" and reason == "stopped" and not stopping:
            n = int(round(args.force_duration / d.dt))
            ex = d.excitation
            cutoff = plan.band[1]
            for name, law in (("force_open", False), ("force_closed", True)):
                c = SweepController(d, link, np.zeros((n, d.n_outputs)), runtime.Options(control=law), law=law)
                c.connect()
                # The force starts before arming, and the loop only once samples flow again: the
                # emulator builds its noise filter on the first RANDOM (scipy import and design), a
                # stall longer than the loop's first-sample wait.
                c.command(CommandCode.RANDOM, node=ex.node, amplitude=args.force_level, frequency=cutoff,
                          duration=min(65.0, args.force_duration + 3.0))
                if not wait_for_samples(link, 5.0):
                    runs[name] = (c, "link_loss")
                    break
                r = c.run(stop=lambda c=c: c.done or bool(stopping))
                try:
                    c.command(CommandCode.STOP_EXCITATION)
                except Exception:
                    pass
                runs[name] = (c, r)
                if r != "stopped" or stopping:
                    break
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        link.close()
    bad = {k: r for k, (c, r) in runs.items() if r != "stopped"}
    if stopping:
        print("piezohil sweep: interrupted; nothing written", file=sys.stderr)
        return 0 if not bad else 3
    if bad:
        for k, (c, r) in runs.items():
            for f in c.stats.faults:
                print(f"  fault ({k}): {f}", file=sys.stderr)
        print(f"piezohil sweep: the run ended on {', '.join(f'{k}: {r}' for k, r in bad.items())}; nothing written",
              file=sys.stderr)
        return 3
    c0 = runs["voltage"][0]
    rec = c0.record()
    try:
        est = frfmod.estimate(plan, rec["u"], rec["y"], rec["ok"])
    except ValueError as exc:
        print(f"piezohil sweep: {exc}; nothing written", file=sys.stderr)
        return 3
    out = summary(d, plan, est, rec, c0, hs)
    arrays = {"f": est.f, "H": est.H, "coherence": est.coherence, "y": rec["y"], "u": rec["u"], "ok": rec["ok"],
              "t_us": rec["t_us"], "got": rec["got"], "sent": rec["sent"], "u_held": rec["u_held"]}
    if args.control == "on":
        nper = int(round(1.0 / d.dt))  # 1 Hz lines
        Sff = None
        for name in ("force_open", "force_closed"):
            r = runs[name][0].record()
            skip = int(round(0.5 / d.dt))  # the force and the loop's transient settle
            try:
                f, S, used = frfmod.output_psd(r["y"][skip:], r["ok"][skip:], nper, d.dt)
            except ValueError as exc:
                print(f"piezohil sweep: {name}: {exc}; nothing written", file=sys.stderr)
                return 3
            if Sff is None:
                Sff = frfmod.random_force_psd(f, args.force_level, plan.band[1], 1.0 / hs.rate_hz)
            sel = (f >= plan.band[0]) & (f <= plan.band[1])
            arrays[f"{name}_f"] = f[sel]
            arrays[f"{name}_mag"] = np.sqrt(S[sel] / np.maximum(Sff[sel, None], 1e-300))
            arrays[f"{name}_y"] = r["y"]
            out[name] = {"segments": used, "missed": int((~r["ok"]).sum()),
                         "rms": np.sqrt(np.nanmean(r["y"][skip:] ** 2, axis=0)).tolist(),
                         "max_sent_v": runs[name][0].stats.max_sent_v}
        out["force"] = {"kind": "random", "rms_n": args.force_level, "cutoff_hz": plan.band[1],
                        "node": d.excitation.node}
    meta = json.dumps({"format": "piezohil-sweep", "version": 1, **out})
    with open(args.output, "wb") as fh:
        np.savez(fh, **arrays, meta=np.frombuffer(meta.encode(), np.uint8))
    out["file"] = args.output
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print("\n".join(describe(out)))
    return 0


def wait_for_samples(link, timeout: float, run: float = 0.2) -> bool:
    """Drain the link until samples have come without a gap of a tenth of ``run`` for ``run`` s."""
    import time

    from firmware_protocol.messages import Sample

    end = time.monotonic() + timeout
    since = None
    while time.monotonic() < end:
        m = link.recv(run / 10)
        now = time.monotonic()
        if isinstance(m, Sample):
            since = since or now
            if now - since >= run:
                return True
        elif m is None:
            since = None
    return False


def summary(d, plan, est, rec, ctl, hs) -> dict:
    import numpy as np

    coh = est.coherence
    med = np.nanmedian(coh, axis=0) if np.isfinite(coh).any() else np.full(coh.shape[1:], np.nan)
    return {
        "rig": d.meta["rig"], "rig_source": d.meta.get("rig_source"), "rate_hz": d.meta["rate_hz"], "dt": d.dt,
        "sensor_kinds": d.meta["sensor_kinds"], "sensor_places": d.meta["sensor_places"],
        "sensor_full_scale": d.meta["sensor_full_scale"], "actuator_elements": d.meta["actuator_elements"],
        "clamp_v": [float(c) for c in d.clamp], "design_frequencies_hz": d.meta["frequencies_hz"],
        "signal": plan.kind, "band_hz": list(plan.band), "level_v": plan.level, "line_spacing_hz": plan.df,
        "period_samples": plan.period, "ramp_samples": plan.ramp, "settle_periods": plan.settle,
        "periods": plan.periods, "blocks": [list(map(int, b)) for b in plan.blocks],
        "segments": est.segments,
        ("dropped_segments" if plan.kind == "random" else "unmeasured_positions"): est.dropped,
        "samples": int(len(rec["ok"])), "missed_samples": int((~rec["got"]).sum()),
        "unsent_setpoints": int((~rec["sent"]).sum()), "saturated_samples": rec["saturated"],
        "median_coherence": med.tolist(),
        "max_sent_v": ctl.stats.max_sent_v, "clamped": ctl.stats.clamped,
        "loop": {"cycles": ctl.stats.cycles, "missed_cycles": ctl.stats.missed, "waited": ctl.stats.waited,
                 "sample_gaps": ctl.stats.sample_gaps},
        "amplifier": {"rate_hz": hs.rate_hz, "outputs": len(hs.outputs), "inputs": len(hs.inputs)},
    }


def describe(out: dict) -> list[str]:
    lines = [f"sweep of {out['rig']}: {out['signal']} {out['band_hz'][0]:g}-{out['band_hz'][1]:g} Hz, "
             f"peak {out['level_v']:g} V (clamp {min(out['clamp_v']):g} V), lines every {out['line_spacing_hz']:g} Hz",
             f"  {out['samples']} samples, {out['missed_samples']} missed, {out['unsent_setpoints']} setpoints not sent, "
             f"{out['saturated_samples']} saturated; segments used {out['segments']}, "
             + (f"dropped {out['dropped_segments']}; " if "dropped_segments" in out else
                f"positions of the period never measured (filled for the FRF only) {out['unmeasured_positions']}; ")
             + 
             f"max sent {out['max_sent_v']:.1f} V"]
    for i, (k, p) in enumerate(zip(out["sensor_kinds"], out["sensor_places"])):
        lines.append(f"  sensor {i + 1} ({k} {p}): median coherence in band "
                     + ", ".join(f"{c:.3f}" for c in out["median_coherence"][i]))
    for name in ("force_open", "force_closed"):
        if name in out:
            lines.append(f"  {name}: response RMS " + ", ".join(f"{x:.3g}" for x in out[name]["rms"])
                         + f"; max sent {out[name]['max_sent_v']:.1f} V")
    if "file" in out:
        lines.append(f"  written to {out['file']}")
    return lines
